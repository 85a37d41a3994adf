#!/usr/bin/env python3
"""Writes the "different truck" logs of replay_logs/ from the independent truck plant
(``airbrake_diag/sim/truck.py``), deterministically.

One truck, the bench's valve and chamber but a delivery hose twice the bench's (199 cm^3
instead of 99 cm^3: the dead volume is 264 cm^3 where Table I says V_o1 = 164 cm^3), a 15 ms
transport delay on the valve's delivery, push-rod friction with a breakaway force of 0-13 N
drawn per application (the push-out plateau moves by up to 1 kPa), a 30 L reservoir at 100
psig with the compressor off, and 0.3 kPa chamber sensor noise:

* ``truck_longhose_commission.mcap``: healthy, push rod adjusted to 38 mm at shoe contact (the
  stroke a technician measured: commission with ``stated_stroke_mm = 38``), five snap
  applications held 1.1 s, 1.2 s apart (the log stays under 1.5 MB; after 1.0 s the push rod
  of this truck is still retracting, at 27 kPa);
* ``truck_longhose_healthy.mcap``: the same brake, three snap applications held 2 s, 2 s
  apart (the inspection sequence of the other logs);
* ``truck_longhose_pushrod57.mcap``: the same truck with the push rod out of adjustment, 57 mm
  at shoe contact (Type-20 limit 44.5 mm, 1/4 in past it 50.8 mm), three snap applications.

Usage: ``.venv/bin/python replay_logs/make_truck_logs.py [OUT_DIR]`` (default: replay_logs/).
"""

from __future__ import annotations

import heapq
import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from airbrake_diag import __version__  # noqa: E402
from airbrake_diag.io.mcap_log import McapLog, json_object, truth_topic  # noqa: E402
from airbrake_diag.sim.frames import FrameSchedule  # noqa: E402
from airbrake_diag.sim.scenarios import snap_cycles  # noqa: E402
from airbrake_diag.sim.sensors import SensorSpec  # noqa: E402
from airbrake_diag.sim.truck import bench_truck, simulate_truck_frames  # noqa: E402
from airbrake_diag.units import PSI_PA  # noqa: E402
from airbrake_diag.vehicle import load_vehicle  # noqa: E402

SEED = 7
COMMISSION_STROKE_MM = 38.0
FAULT_STROKE_MM = 57.0


def longhose_truck(params, stroke_mm: float):
    """The logs' truck: 2x the bench hose, 15 ms delay, 0-13 N friction, reservoir."""
    base = bench_truck(params)
    supply = replace(params.supply, mode="reservoir", compressor_enabled=False,
                     reservoir_initial_pa=params.flow.p_atm_pa + 100.0 * PSI_PA)
    return replace(base, hose_volume_m3=2.0 * base.hose_volume_m3, delay_s=0.015,
                   friction_min_n=0.0, friction_max_n=13.0, supply=supply,
                   pushrod_contact_stroke_m=stroke_mm * 1e-3)


def _truth(channel_id: int, order: int, t0_ns: int, t_first_s: float, ts, kpa, mm):
    """The truth samples on the frame clock, as (t_ns, order, index, payload)."""
    for j in range(len(ts)):
        yield (t0_ns + int(round((float(ts[j]) - t_first_s) * 1e9)), order, j,
               (channel_id, float(kpa[j]), float(mm[j])))


def write_log(path: Path, vehicle, inputs, truck, what: str) -> str:
    schedule = FrameSchedule()
    bus = simulate_truck_frames(vehicle, inputs, truck, SensorSpec(noise_std=0.3), seed=SEED,
                                schedule=schedule)
    channel = vehicle.bus.channel
    frames = [f if f.channel else replace(f, channel=channel) for f in bus.frames]
    extra = {"source": "replay_logs/make_truck_logs.py", "scenario": inputs.name,
             "plant": "airbrake_diag.sim.truck", "truck": truck.describe(), "what": what,
             "seed": str(SEED), "sensor": "noise 0.3 kPa"}
    t_first = float(inputs.t_s[0])
    with McapLog.open(path, vehicle, __version__, extra) as log:
        streams = [((f.t_ns, 0, k, f) for k, f in enumerate(frames))]
        for n, cid in enumerate(bus.truth_t_s):
            streams.append(_truth(log.add_topic(truth_topic(cid), "airbrake_diag.SimTruth"),
                                  1 + n, schedule.t0_ns, t_first, bus.truth_t_s[cid],
                                  bus.truth_kpa[cid], bus.truth_pushrod_mm[cid]))
        for t_ns, order, _, item in heapq.merge(*streams, key=lambda x: x[:3]):
            if order == 0:
                log.write_frame(item)
            else:
                ch, kpa, mm = item
                log.write_raw(ch, t_ns, json_object(
                    (("t_ns", t_ns), ("chamber_kpa", kpa), ("pushrod_mm", mm))))
    return f"{path} ({len(frames)} frames, {path.stat().st_size / 1e6:.2f} MB): {what}"


def main(argv: list[str]) -> int:
    out = Path(argv[1]) if len(argv) > 1 else ROOT / "replay_logs"
    vehicle = load_vehicle()
    params = vehicle.model_for(vehicle.chambers[0])
    jobs = [
        ("truck_longhose_commission.mcap",
         snap_cycles(params, 100.0, cycles=5, hold_s=1.1, rest_s=1.2,
                     name="snap_cycles_100_x5"),
         COMMISSION_STROKE_MM, "healthy, stroke 38 mm stated: the commissioning log"),
        ("truck_longhose_healthy.mcap", snap_cycles(params, 100.0, cycles=3,
                                                    name="snap_cycles_100"),
         COMMISSION_STROKE_MM, "healthy, stroke 38 mm"),
        ("truck_longhose_pushrod57.mcap", snap_cycles(params, 100.0, cycles=3,
                                                      name="snap_cycles_100"),
         FAULT_STROKE_MM, "push rod out of adjustment: 57 mm at shoe contact"),
    ]
    for name, inputs, stroke_mm, what in jobs:
        print(write_log(out / name, vehicle, inputs, longhose_truck(params, stroke_mm), what))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
