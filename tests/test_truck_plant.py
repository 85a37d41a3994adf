"""The independent truck plant (airbrake_diag/sim/truck.py): physics and its relation to the
thesis model it must differ from in structure but agree with when the structure is the bench's.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from airbrake_diag.errors import ScenarioError
from airbrake_diag.model import hold_pressure_pa
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.records import PressureSample
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import (
    PLUNGER_TRAVEL_FULL_M,
    InputSeries,
    force_for_gauge_n,
    full_force_n,
    snap,
    snap_cycles,
)
from airbrake_diag.sim.sensors import SensorSpec
from airbrake_diag.sim.truck import (
    HOSE_SCALE_RANGE,
    TruckPlant,
    bench_hose_volume_m3,
    bench_truck,
    leak_rate_psi_per_min,
    random_truck,
    simulate_truck_frames,
)
from airbrake_diag.units import PSI_PA
from airbrake_diag.vehicle import load_vehicle


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def params(vehicle):
    return vehicle.model_for(vehicle.chambers[0])


def hold_inputs(params, gauge_pa, supply_psig=100.0, total_s=2.0):
    """A pedal ramped in 0.1 s to the force whose (4.15) balance is ``gauge_pa``, held."""
    ps = params.flow.p_atm_pa + supply_psig * PSI_PA
    force = force_for_gauge_n(params, gauge_pa, ps)
    plunger = PLUNGER_TRAVEL_FULL_M * force / full_force_n(params, ps)
    t = np.arange(0.0, total_s + 1e-9, 1e-3)
    frac = np.clip(t / 0.1, 0.0, 1.0)
    return InputSeries(t, force * frac, plunger * frac, np.full_like(t, ps)), force, plunger, ps


def kpa(pa_abs, params):
    return (np.asarray(pa_abs) - params.flow.p_atm_pa) * 1e-3


@pytest.mark.parametrize("structure", [
    {}, {"hose": 3.0}, {"hose": 0.5, "delay_s": 0.03}, {"delay_s": 0.015, "friction": 26.0}])
def test_steady_state_is_the_valves_4_15_delivery(params, structure):
    """Held, the chamber sits at the (4.15) balance of the valve whatever hose, delay and
    friction the truck has: they change the transient, never the delivery."""
    base = bench_truck(params)
    truck = replace(base, hose_volume_m3=base.hose_volume_m3 * structure.get("hose", 1.0),
                    delay_s=structure.get("delay_s", 0.0),
                    friction_max_n=structure.get("friction", 0.0))
    inputs, force, plunger, ps = hold_inputs(params, 40 * PSI_PA)
    out = TruckPlant(truck, np.random.default_rng(1)).run(inputs)
    target = hold_pressure_pa(params, force, plunger, ps)
    assert kpa(out[-1, 0], params) == pytest.approx(kpa(target, params), abs=0.5)
    assert kpa(out[-1, 3], params) == pytest.approx(kpa(target, params), abs=0.5)  # hose too
    # the push rod sits where the spring balances the pressure (within the friction band)
    x_spring = ((target - params.flow.p_atm_pa) * truck.diaphragm_area_m2
                - truck.return_spring_preload_n) / truck.return_spring_rate_n_per_m
    x_spring = min(x_spring, truck.pushrod_contact_stroke_m)
    band = truck.friction_max_n / truck.return_spring_rate_n_per_m
    assert abs(out[-1, 1] - x_spring) <= band + 1e-6


def test_the_hose_fills_before_the_chamber(params):
    """On a snap application the valve delivers into the hose: its pressure leads the
    chamber's, by more with a longer hose, and they meet at the delivery."""
    inputs = snap(params, 100.0)
    base = bench_truck(params)
    for hose_scale in (1.0, 3.0):
        out = TruckPlant(replace(base, hose_volume_m3=base.hose_volume_m3 * hose_scale)).run(
            inputs)
        hose, chamber = kpa(out[:, 3], params), kpa(out[:, 0], params)
        rising = slice(100, 300)  # the first 0.2 s of the apply
        assert np.all(hose[rising] >= chamber[rising] - 0.05)
        assert np.argmax(hose > 100.0) < np.argmax(chamber > 100.0)
        assert abs(hose[1399] - chamber[1399]) < 0.5


def test_a_transport_delay_shifts_the_response(params):
    """A 20 ms delay line: the chamber starts to rise ~20 ms later (the time to 20 kPa)."""
    inputs = snap(params, 100.0)
    base = bench_truck(params)
    t20 = {}
    for delay in (0.0, 0.020):
        out = TruckPlant(replace(base, delay_s=delay)).run(inputs)
        t20[delay] = inputs.t_s[np.argmax(kpa(out[:, 0], params) > 20.0)]
    assert t20[0.020] - t20[0.0] == pytest.approx(0.020, abs=0.004)


def pushout_pressures_kpa(params, truck, seed, cycles=6):
    """Chamber pressure [kPa] at which the push rod first passes 0.5 mm, per application."""
    inputs = snap_cycles(params, 100.0, cycles=cycles)
    out = TruckPlant(truck, np.random.default_rng(seed)).run(inputs)
    moving = out[:, 1] > 0.5e-3
    starts = np.flatnonzero(moving[1:] & ~moving[:-1]) + 1
    assert len(starts) == cycles
    return kpa(out[starts, 0], params)


def test_friction_varies_the_pushout_plateau_per_application(params):
    """Coulomb friction with a breakaway force drawn per application moves the push-out
    plateau from one application to the next by tenths of a kPa to ~2 kPa; without it every
    application pushes out at the same pressure."""
    base = bench_truck(params)
    plain = pushout_pressures_kpa(params, base, seed=3)
    assert np.ptp(plain) < 0.05
    rough = pushout_pressures_kpa(params, replace(base, friction_max_n=26.0), seed=3)
    assert 0.3 < np.ptp(rough) < 2.5
    assert np.all(rough >= plain.min() - 0.05)  # friction only ever delays the push-out


def test_mass_balance_of_the_air_in_hose_transit_and_chamber(params):
    """Through a snap application and hold with a leak, a delay line and friction, the air
    in hose + transit + chamber changes by exactly what crossed the valve inlet, exhaust and
    leak (the supply reference holds throughout: the valve never exhausts)."""
    truck = replace(bench_truck(params), hose_volume_m3=2.0 * bench_hose_volume_m3(),
                    delay_s=0.015, friction_max_n=20.0).with_faults(leak_psi_per_min=10.0)
    inputs = snap(params, 90.0)
    keep = inputs.t_s < 1.45  # the apply and hold, before the release
    inputs = InputSeries(inputs.t_s[keep], inputs.pedal_force_n[keep], inputs.plunger_m[keep],
                         inputs.supply_pa[keep])
    plant = TruckPlant(truck, np.random.default_rng(0))
    ps = float(inputs.supply_pa[0])
    m0 = plant.air_mass_kg(ps)
    plant.run(inputs)
    m_in, m_ex, m_leak = plant.port_masses_kg()
    assert m_leak > 0.0 and m_in > 0.0
    gained = plant.air_mass_kg(ps) - m0
    assert gained == pytest.approx(m_in - m_ex - m_leak, rel=1e-9, abs=1e-12)


def test_bench_truck_follows_the_thesis_model_and_a_long_hose_does_not(vehicle, params):
    """Hose 1x, no delay, no friction, multipliers 1: the snap application (apply, hold and
    release) stays within 6 kPa of the thesis model's; a 3x hose is far off (> 50 kPa) and
    slower to 60 psig."""
    inputs = snap(params, 100.0)
    cid = vehicle.chambers[0].id
    thesis = simulate_frames(vehicle, inputs).truth_kpa[cid]
    base = bench_truck(params)
    bench = simulate_truck_frames(vehicle, inputs, base).truth_kpa[cid]
    assert np.max(np.abs(bench - thesis)) < 6.0
    long = simulate_truck_frames(vehicle, inputs, replace(
        base, hose_volume_m3=3.0 * base.hose_volume_m3)).truth_kpa[cid]
    assert np.max(np.abs(long - thesis)) > 50.0
    t60 = 60 * PSI_PA * 1e-3
    assert np.argmax(long > t60) - np.argmax(thesis > t60) > 30  # ms


def test_bus_goes_through_the_pipeline(vehicle, params):
    """simulate_truck_frames keeps the simulate_frames contract: treadle, supply and chamber
    frames at 1 kHz that the pipeline decodes into the truth within the sensor noise."""
    inputs = snap(params, 100.0)
    truck = random_truck(np.random.default_rng(5), params)
    bus = simulate_truck_frames(vehicle, inputs, truck, SensorSpec(noise_std=0.3), seed=2)
    assert len(bus.frames) == 3 * len(inputs)
    cid = vehicle.chambers[0].id
    pipe = Pipeline(vehicle)
    measured = [r.pressure_kpa for f in bus.frames for r in pipe.step(f)
                if type(r) is PressureSample and r.kind == "chamber"]
    assert len(measured) == len(inputs)
    err = np.asarray(measured) - bus.truth_kpa[cid]
    assert np.sqrt(np.mean(err ** 2)) < 0.5
    again = simulate_truck_frames(vehicle, inputs, truck, SensorSpec(noise_std=0.3), seed=2)
    assert again.frames == bus.frames  # deterministic


def test_random_trucks_stay_in_the_issue_ranges_and_are_healthy(params):
    base = bench_truck(params)
    rng = np.random.default_rng(11)
    trucks = [random_truck(rng, params) for _ in range(50)]
    hose = np.array([t.hose_volume_m3 / base.hose_volume_m3 for t in trucks])
    assert HOSE_SCALE_RANGE[0] <= hose.min() and hose.max() <= HOSE_SCALE_RANGE[1]
    assert np.ptp(hose) > 1.5
    assert all(0.0 <= t.delay_s <= 0.030 for t in trucks)
    for name in ("return_spring_preload_n", "return_spring_rate_n_per_m",
                 "valve_lift_max_m", "valve_area_factor"):
        ratio = np.array([getattr(t, name) / getattr(base, name) for t in trucks])
        assert 0.7 <= ratio.min() and ratio.max() <= 1.3, name
    assert all(t.leak_area_m2 == 0.0 and t.orifice_area_scale == 1.0
               and t.pushrod_contact_stroke_m == base.pushrod_contact_stroke_m for t in trucks)


def test_a_leak_given_as_a_rate_leaks_at_that_rate(params):
    truck = replace(bench_truck(params), supply=replace(params.supply, mode="reservoir"))
    leaky = truck.with_faults(leak_psi_per_min=6.0)
    assert leak_rate_psi_per_min(leaky, leaky.leak_area_m2) == pytest.approx(6.0)
    # 3 psi/min in a 30 L reservoir is a hole of about 0.24 mm (sim/faults.py: 4.6e-8 m^2)
    assert truck.with_faults(leak_psi_per_min=3.0).leak_area_m2 == pytest.approx(4.6e-8,
                                                                                  rel=0.05)


@pytest.mark.parametrize("field, value", [
    ("hose_volume_m3", 0.0), ("delay_s", -0.001), ("delay_s", 0.5), ("friction_max_n", -1.0),
    ("orifice_area_scale", 1.5), ("return_spring_rate_n_per_m", float("nan")),
    ("valve_lift_max_m", True)])
def test_bad_structure_is_a_clear_error(params, field, value):
    with pytest.raises(ScenarioError, match=field):
        replace(bench_truck(params), **{field: value})


def test_committed_longhose_logs_commission_and_show_the_push_rod():
    """The committed "different truck" logs (replay_logs/make_truck_logs.py): commissioned on
    the healthy log with the stated 38 mm, the healthy pair log raises nothing and reads
    ~38 mm, the 57 mm push rod raises PUSHROD_OUT_OF_ADJUSTMENT; uncommissioned the healthy
    log raises no parameter fault (the truck is not Table I's, which is not a fault)."""
    commissioning = pytest.importorskip("airbrake_diag.diagnostics.commissioning")
    from pathlib import Path

    from airbrake_diag.diagnostics.engine import Diagnostics
    from airbrake_diag.diagnostics.faults import FaultEdge
    from airbrake_diag.replay import open_frames

    logs = Path(__file__).resolve().parents[1] / "replay_logs"
    vehicle = load_vehicle()

    def frames(name):
        src = open_frames(logs / name)
        return list(getattr(src, "frames", src))

    baseline = commissioning.commission_frames(
        vehicle, frames("truck_longhose_commission.mcap"), stated_stroke_mm={"front_left": 38.0})

    def diagnose(name, base):
        pipe, diag, raised = Pipeline(vehicle), Diagnostics(vehicle, baseline=base), set()
        fr = frames(name)
        for f in fr:
            raised |= {r.code for r in diag.consume(pipe.step(f))
                       if type(r) is FaultEdge and r.raised}
        raised |= {r.code for r in diag.finish(fr[-1].t_ns) if type(r) is FaultEdge and r.raised}
        return raised, diag.estimates()["front_left"]

    raised, est = diagnose("truck_longhose_healthy.mcap", baseline)
    assert raised == set()
    assert abs(est["stroke_mm"] - 38.0) < 3.8
    raised, est = diagnose("truck_longhose_pushrod57.mcap", baseline)
    assert "PUSHROD_OUT_OF_ADJUSTMENT" in raised
    assert est["stroke_mm"] > 50.8
    # uncommissioned, the healthy long-hose truck is not taken for a faulty brake
    raised, _ = diagnose("truck_longhose_healthy.mcap", None)
    assert not raised & {"PUSHROD_OUT_OF_ADJUSTMENT", "RESTRICTED_FLOW", "LEAK"}
