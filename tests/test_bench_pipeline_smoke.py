"""benchmarks/bench_replay.py and benchmarks/bench_live.py work, on tiny inputs.

No timing is asserted (the figures depend on the machine and its load): what is asserted is that
the scripts run end to end and that what they time does the whole job -- the replayed log holds
every frame, unchanged, from either input format; the live daemon, fed at a low rate, receives,
processes and logs every frame without a drop and measures the latency of each.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

from airbrake_diag.canbus import j1939
from airbrake_diag.io.mcap_log import TOPIC_FRAMES, read_frames
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.vehicle import load_vehicle

BENCH_DIR = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench_replay():
    yield _load("bench_replay")
    sys.modules.pop("bench_replay", None)


@pytest.fixture(scope="module")
def bench_live():
    yield _load("bench_live")
    sys.modules.pop("bench_live", None)


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle(None)


def _affinity():
    return os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None


# ------------------------------------------------------------------------------ replay
def test_replay_bench_log_and_stages(bench_replay, vehicle, tmp_path):
    frames, inputs = bench_replay.build_frames(vehicle, 0.5)
    assert len(inputs) == 501
    # one treadle, one supply and one frame per chamber for every 1 ms input sample
    assert len(frames) == (2 + len(vehicle.chambers)) * 501
    pgns = {j1939.pgn_of(f.arbitration_id) for f in frames}
    assert len(pgns) == 3
    paths = bench_replay.write_inputs(vehicle, frames, tmp_path)
    outputs = {}
    for kind in bench_replay.FORMATS:
        assert bench_replay.read_only(paths[kind]) == len(frames)
        out = tmp_path / f"out-{kind}.mcap"
        res = bench_replay.replay_once(paths[kind], out)
        assert res["frames"] == len(frames)
        assert 0.0 <= res["loop_cpu_s"] <= res["cpu_s"]
        assert list(read_frames(out)) == frames  # every frame, unchanged
        outputs[kind] = res["records"]
    assert outputs["mcap"] == outputs["candump"]
    records = bench_replay.pipeline_records(vehicle, frames)
    assert len(records) == len(frames)
    n_records = sum(len(r) for r in records)
    # the timed step stage and its baseline do the same work
    assert bench_replay.pipeline_only(vehicle, frames) == n_records
    assert bench_replay.pipeline_only(vehicle, frames, reference=True) == n_records
    assert bench_replay.decode_only(vehicle, frames) == len(frames)
    counts = bench_replay.write_only(vehicle, frames, records, tmp_path / "write.mcap")
    assert counts == outputs["mcap"]  # the write stage writes what a replay writes
    assert counts[TOPIC_FRAMES] == len(frames)


def test_replay_bench_main_quick(bench_replay, tmp_path, capsys):
    affinity = _affinity()
    out_file = tmp_path / "replay.json"
    assert bench_replay.main(["--quick", "--seconds", "0.5", "--profile", "5",
                              "--json", str(out_file)]) == 0
    printed = capsys.readouterr().out
    assert "Verdicts" in printed and ("PASS" in printed or "MISS" in printed)
    assert _affinity() == affinity  # the pin is undone
    data = json.loads(out_file.read_text())
    n = data["log"]["frames"]
    for kind in bench_replay.FORMATS:
        check = data["output_check"][kind]
        assert check["complete"] and check["frames_in_output"] == check["frames_replayed"] == n
        for stage in ("e2e", "loop", "read", "step", "reference", "decode", "write"):
            row = data["stages"][f"{stage}_{kind}"]
            assert row["us_per_frame"] > 0 and row["x_budget"] > 0
    assert data["output_check"]["same_records_both_formats"]
    assert set(data["verdicts"]) == {*bench_replay.FORMATS, "diag_periodic", "diag_inspection"}
    for key in ("diag_periodic", "diag_inspection"):
        row = data["diagnostics"][key]
        assert row["cpu_s"] > 0 and row["log_s"] > 0 and row["realtime_x"] > 0
    # the diagnostics stage costs something on top of the plain replay of the same log
    assert data["diagnostics"]["diag_vs_plain_x"] > 1.0
    assert len(data["profile"]) == 5
    assert data["step_vs_reference_x"] > 0
    assert data["meta"]["loadavg_at_start"] is not None


# -------------------------------------------------------------------------------- live
def test_live_frames_tile_seamlessly(bench_live, vehicle):
    """The repeated stretch runs on without a counter jump or a step back in time."""
    base, period_ns = bench_live.base_frames(vehicle, cycles=1)
    assert period_ns % (bench_live.COUNTER_MODULO * 1_000_000) == 0
    frames = bench_live.tile_frames(base, period_ns, 2 * len(base) + 10)
    assert len(frames) == 2 * len(base) + 10
    assert all(a.t_ns < b.t_ns for a, b in zip(frames, frames[1:], strict=False))
    pipeline = Pipeline(vehicle)
    pipeline.run(frames)
    c = pipeline.counters
    assert c["frames"] == len(frames)
    assert c["lost"] == c["out_of_order"] == c["duplicate"] == c["time_jump_back"] == 0
    assert c["resync"] == len(vehicle.chambers)  # only at the start


def test_live_bench_low_rate_no_drops(bench_live, vehicle, tmp_path):
    r = bench_live.run_live(vehicle, 500.0, 1.0, directory=tmp_path)
    assert r["failure"] is None and r["drained"] and r["finished"]
    assert r["sent"] == r["received"] == r["processed"] == r["written"] == 500
    assert r["frames_in_log"] == 500
    assert r["dropped"] == 0 and r["pass_dropped"]
    assert r["lost_counted_by_pipeline"] == 0 and r["pipeline_errors"] == 0
    assert r["latency_frames"] == r["bus_delay_frames"] == 500
    lat = [r[f"latency_p{q}_us"] for q in (50, 95, 99)] + [r["latency_max_us"]]
    assert all(x is not None and x >= 0 for x in lat) and lat == sorted(lat)
    assert r["bus_delay_p99_us"] is not None
    assert list(tmp_path.iterdir()) == []  # the temporary log is gone


def test_live_bench_main_quick_with_sweep(bench_live, tmp_path, capsys):
    affinity = _affinity()
    out_file = tmp_path / "live.json"
    assert bench_live.main(["--quick", "--sweep", "--sweep-rates", "500,250",
                            "--json", str(out_file)]) == 0
    printed = capsys.readouterr().out
    assert "Verdicts" in printed and "Sweep" in printed
    assert _affinity() == affinity
    data = json.loads(out_file.read_text())
    assert data["run"]["rate_offered"] == 500 and data["run"]["dropped"] == 0
    assert [row["rate_offered"] for row in data["sweep"]] == [500, 250]
    assert data["sweep"][1]["sent"] == data["sweep"][1]["processed"] == 250
    assert set(data["verdicts"]) >= {"dropped", "p99", "sweep_pass_rates"}


def test_live_bench_whole_vehicle_quick(bench_live, tmp_path, capsys):
    """--vehicle: the tractor-trailer's own packed frames at the contract's rate (about
    400 frames/s), every frame through the daemon with its diagnostics, none lost."""
    out_file = tmp_path / "live.json"
    config = Path(__file__).resolve().parents[1] / "configs" / "vehicle_tractor_trailer.toml"
    assert bench_live.main(["--quick", "--vehicle", str(config), "--period-s", "1",
                            "--json", str(out_file)]) == 0
    printed = capsys.readouterr().out
    assert "10 chambers on its packed contract" in printed
    run = json.loads(out_file.read_text())["run"]
    assert 395 <= run["rate_offered"] <= 405
    assert run["sent"] == run["processed"] == run["frames_in_log"]
    assert run["dropped"] == 0 and run["lost_counted_by_pipeline"] == 0
    assert run["failure"] is None and run["pipeline_errors"] == 0
