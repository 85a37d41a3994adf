"""The whole-vehicle model: bench equivalence, relay balance, timing per unit, conservation.

Physics checks of :mod:`airbrake_diag.model.vehicle_model` / ``vehicle_kernel`` on the
shipped vehicles (``configs/vehicle_*.toml``) and on small topologies built in the tests.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest

from airbrake_diag.errors import ConfigError
from airbrake_diag.model import BrakeModel, Faults
from airbrake_diag.model.vehicle_model import (
    ChamberFaults,
    ChamberSpec,
    VehicleModel,
    chamber_model_params,
    load_topology,
    topology_from_mapping,
)
from airbrake_diag.sim.scenarios import (
    PLUNGER_TRAVEL_FULL_M,
    InputSeries,
    build_scenario,
    force_for_gauge_n,
    full_force_n,
)
from airbrake_diag.units import PSI_PA
from airbrake_diag.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
KPA = 1e3


def snap_run(topo, rate_hz=1000.0, faults=None):
    inputs = build_scenario("snap_100", topo.model, rate_hz=rate_hz)
    m = VehicleModel(topo, t0_s=inputs.t_s[0], supply_pa=inputs.supply_pa[0], faults=faults)
    return inputs, m.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m,
                                inputs.supply_pa)


def crossing_s(t, y, level, after_s=0.0, rising=True):
    sel = t >= after_s
    hit = (y[sel] >= level) if rising else (y[sel] <= level)
    idx = np.flatnonzero(hit)
    assert idx.size, f"never crosses {level}"
    return float(t[sel][idx[0]])


@pytest.fixture(scope="module")
def trailer_snap():
    topo = load_topology(CONFIGS / "vehicle_tractor_trailer.toml")
    inputs, r = snap_run(topo, rate_hz=10000.0)
    psi = (r.chamber_pa - topo.model.flow.p_atm_pa) / PSI_PA
    return topo, inputs, r, psi


def relay_topology(n_chambers=1, delay_s=0.0, line_m3=0.0002, crack_kpa=27.6, reservoir=None):
    data = {"vehicle": {"name": "relay test", "model_config": "table1.toml"},
            "relay_valves": [{"id": "r", "unit": "tractor", "pilot": "primary",
                              "control_line_volume_m3": line_m3,
                              "control_line_delay_s": delay_s,
                              "crack_pressure_kpa": crack_kpa}],
            "chambers": [{"id": f"c{i}", "type": "30", "feed": "r", "axle": 2}
                         for i in range(n_chambers)]}
    topo = topology_from_mapping(data, "<relay test>", CONFIGS)
    if reservoir is not None:
        from dataclasses import replace
        topo = replace(topo, relays=tuple(replace(rv, params=replace(
            rv.params, reservoir_volume_m3=reservoir)) for rv in topo.relays))
    return topo


def hold_series(topo, gauge_pa, hold_s=2.0, rate_hz=1000.0):
    """A ramp to the pedal force whose (4.15) balance is ``gauge_pa``, then held."""
    model = topo.model
    ps = model.flow.p_atm_pa + 100.0 * PSI_PA
    f_full = full_force_n(model, ps)
    f = force_for_gauge_n(model, gauge_pa, ps)
    t = np.arange(0.0, hold_s, 1.0 / rate_hz)
    ramp = np.clip((t - 0.1) / 0.2, 0.0, 1.0)
    force = f * ramp
    return InputSeries(t, force, PLUNGER_TRAVEL_FULL_M * force / f_full, np.full(len(t), ps))


# ------------------------------------------------------------------ bench equivalence
def test_bench_topology_equals_the_bench_brake_model_over_a_snap_application():
    """configs/vehicle_bench.toml through the vehicle model = BrakeModel (kernel.py), < 0.1 kPa
    at every 1 kHz sample of snap_100 (apply, hold, release), against both the vehicle
    model's own Type-20 chamber and the chamber the pipeline uses (vehicle.model_for: the
    chamber_types.toml area), which are the same chamber."""
    topo = load_topology(CONFIGS / "vehicle_bench.toml")
    inputs, r = snap_run(topo)
    vehicle = load_vehicle(CONFIGS / "vehicle_bench.toml")
    for params in (topo.chamber_params("front_left"),
                   vehicle.model_for(vehicle.chambers[0])):
        bm = BrakeModel(params, t0_s=inputs.t_s[0], supply_pa=inputs.supply_pa[0])
        rb = bm.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m,
                           inputs.supply_pa)
        assert np.max(np.abs(r.chamber_pa[:, 0] - rb.chamber_pa)) < 0.1 * KPA
        assert np.max(np.abs(r.pushrod_m[:, 0] - rb.pushrod_m)) < 1e-4
    # and the run is a real application: 95 psig and back to atmosphere
    g = (r.chamber_pa[:, 0] - topo.model.flow.p_atm_pa) / PSI_PA
    assert g.max() > 95.0 and g[-1] < 1.0


def test_a_restriction_on_the_bench_matches_the_bench_models_flow_scale():
    topo = load_topology(CONFIGS / "vehicle_bench.toml")
    inputs, r = snap_run(topo, faults={"front_left": ChamberFaults(flow_area_scale=0.5)})
    params = topo.chamber_params("front_left")
    bm = BrakeModel(params.with_faults(Faults(flow_area_scale=0.5)),
                    t0_s=inputs.t_s[0], supply_pa=inputs.supply_pa[0])
    rb = bm.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    assert np.max(np.abs(r.chamber_pa[:, 0] - rb.chamber_pa)) < 0.1 * KPA


# ---------------------------------------------------------------------- relay balance
@pytest.mark.parametrize("target_psig", [20.0, 45.0, 80.0])
def test_relay_delivers_its_control_pressure_at_steady_state(target_psig):
    """Partial applications held 2 s: the chamber behind the relay holds the control-line
    pressure within 3 kPa (the balance's K x_st / A = 2.2 kPa) above the 4 psi crack."""
    topo = relay_topology(delay_s=0.017)
    inputs = hold_series(topo, target_psig * PSI_PA)
    m = VehicleModel(topo, supply_pa=inputs.supply_pa[0])
    r = m.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    ctrl = r.control_line_pa[-1, 0]
    assert ctrl - topo.model.flow.p_atm_pa > 27.6 * KPA  # above crack
    assert abs(r.chamber_pa[-1, 0] - ctrl) < 3.0 * KPA
    assert r.chamber_pa[-1, 0] <= ctrl  # the balance holds delivery just below control
    # steady: the last 0.5 s moved the chamber by less than 0.1 kPa
    last = r.t_s > r.t_s[-1] - 0.5
    assert np.ptp(r.chamber_pa[last, 0]) < 0.1 * KPA


def test_relay_does_not_deliver_below_its_crack_pressure():
    """A control pressure of ~3 psi (below the 4 psi crack) leaves the chamber at atmosphere;
    a relay with no crack pressure delivers it."""
    for crack_kpa, delivers in ((27.6, False), (0.0, True)):
        topo = relay_topology(crack_kpa=crack_kpa)
        inputs = hold_series(topo, 3.0 * PSI_PA)
        m = VehicleModel(topo, supply_pa=inputs.supply_pa[0])
        r = m.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
        gauge_kpa = (r.chamber_pa[-1, 0] - topo.model.flow.p_atm_pa) / KPA
        ctrl_kpa = (r.control_line_pa[-1, 0] - topo.model.flow.p_atm_pa) / KPA
        assert 10.0 < ctrl_kpa < 27.6
        if delivers:
            assert gauge_kpa > ctrl_kpa - 3.0
        else:
            assert abs(gauge_kpa) < 0.05


def test_secondary_delivery_follows_the_primary_4_psi_lower(trailer_snap):
    """Steer chambers (secondary) hold the primary delivery (the rear control line) minus the
    Bendix BW1622 offset of about 4 psi at a full application."""
    topo, inputs, r, psi = trailer_snap
    i = np.searchsorted(r.t_s, 1.4)
    primary = (r.control_line_pa[i, r.relay_ids.index("tractor_rear")]
               - topo.model.flow.p_atm_pa) / PSI_PA
    steer = psi[i, r.chamber_ids.index("steer_left")]
    assert 3.0 < primary - steer < 5.0


# ------------------------------------------------------------------------- timing
def test_fmvss_121_apply_and_release_timing_is_plausible_for_each_unit(trailer_snap):
    """Snap application from 100 psig: tractor chambers 60 psi within 0.45 s of the pedal
    (S5.3.3), trailer chambers within 0.60 s (the single-trailer figure) and after every
    tractor chamber; releases 95 -> 5 psi within 0.55 s (tractor) and 1.20 s (trailer)."""
    topo, inputs, r, psi = trailer_snap
    t_move = float(inputs.t_s[np.flatnonzero(inputs.pedal_force_n > 0)[0]])
    t_release = float(inputs.t_s[np.flatnonzero(np.diff(inputs.pedal_force_n) < 0)[0] + 1])
    apply = {}
    for k, c in enumerate(topo.chambers):
        apply[c.id] = crossing_s(r.t_s, psi[:, k], 60.0) - t_move
        t95 = crossing_s(r.t_s, psi[:, k], 95.0 if psi[:, k].max() > 95 else psi[:, k].max(),
                         after_s=t_release, rising=False)
        t5 = crossing_s(r.t_s, psi[:, k], 5.0, after_s=t_release, rising=False)
        limit = 0.55 if c.unit == "tractor" else 1.20
        assert 0.05 < t5 - t95 <= limit, c.id
    tractor = [apply[c.id] for c in topo.chambers if c.unit == "tractor"]
    trailer = [apply[c.id] for c in topo.chambers if c.unit == "trailer"]
    assert all(0.1 < t <= 0.45 for t in tractor)
    assert all(max(tractor) < t <= 0.60 for t in trailer)


def test_drive_chambers_lag_the_steer_and_the_trailer_lags_more(trailer_snap):
    """Order of arrival at 10 psi and at 60 psi: steer, then drive (control line + relay),
    then trailer (a longer delay and a larger control line)."""
    topo, inputs, r, psi = trailer_snap
    for level in (10.0, 60.0):
        t = {c.id: crossing_s(r.t_s, psi[:, k], level) for k, c in enumerate(topo.chambers)}
        steer = max(t["steer_left"], t["steer_right"])
        drive = [t[c] for c in t if c.startswith("drive")]
        trailer = [t[c] for c in t if c.startswith("trailer")]
        assert steer < min(drive)
        assert max(drive) + 0.03 < min(trailer)


def test_the_trailer_lag_comes_from_the_control_line_delay_and_volume(trailer_snap):
    """Without its 70 ms delay the trailer arrives earlier by about the delay; with the small
    tractor control line instead of its 1.45 L line, earlier still."""
    from dataclasses import replace
    topo, inputs, r, psi = trailer_snap
    k = r.chamber_ids.index("trailer1_left")
    base = crossing_s(r.t_s, psi[:, k], 60.0)

    def t60(**changes):
        relays = tuple(replace(rv, **changes) if rv.id == "trailer" else rv
                       for rv in topo.relays)
        _i, rr = snap_run(replace(topo, relays=relays), rate_hz=10000.0)
        g = (rr.chamber_pa[:, k] - topo.model.flow.p_atm_pa) / PSI_PA
        return crossing_s(rr.t_s, g, 60.0)

    no_delay = t60(control_line_delay_s=0.0)
    assert 0.05 < base - no_delay < 0.09
    small_line = t60(control_line_delay_s=0.0, control_line_volume_m3=0.00021)
    assert no_delay - small_line > 0.02


# ------------------------------------------------------------------ conservation
def test_mass_is_conserved_through_lines_chambers_and_the_relay_reservoir():
    """Snap application held (no exhaust): each volume on the treadle gains exactly the air its
    inlet admitted (reference: the regulated supply, constant); the relay's reservoir loses
    exactly what its inlets gave minus what its charging orifice brought (isothermal tank);
    the relay's junction passes on what its inlet admits; the relay's chambers gain it, to the
    accuracy of their moving (reservoir) temperature reference."""
    topo = relay_topology(n_chambers=4, delay_s=0.017)
    model = topo.model
    ps = model.flow.p_atm_pa + 100.0 * PSI_PA
    m = VehicleModel(topo, supply_pa=ps)
    t_o = model.flow.t_o_k
    mass0 = m.volume_air_mass_kg(ps, t_o)
    res0 = m.reservoir_air_mass_kg("r")
    res_pa0 = m.relay_supply_pa("r")
    m.set_inputs(full_force_n(model, ps), PLUNGER_TRAVEL_FULL_M, ps)
    m.advance_to(1.0)
    pm = m.port_mass_kg
    n_ch = 4
    assert np.all(pm[1] == 0.0) and np.all(pm[2] == 0.0)  # no exhaust, no leak
    line = m.volume_air_mass_kg(ps, t_o)[n_ch] - mass0[n_ch]
    assert line > 1e-4
    # exact but for the stage clamps at supply pressure, which the line reaches
    assert abs(line - pm[0, n_ch]) < 1e-5 * line
    inlets = m.relay_inlet_mass_kg("r")
    charge = m.relay_port_mass_kg("r")
    res_loss = res0 - m.reservoir_air_mass_kg("r")
    assert charge > 0.0 and inlets > 0.01
    assert abs(res_loss - (inlets - charge)) < 1e-9 * inlets
    # the massless junction passes on what the inlet admits
    assert abs(pm[0, :n_ch].sum() - inlets) < 1e-6 * inlets
    # chambers: the mass form's reference is the relay's supply, which fell over the run
    p_res = m.relay_supply_pa("r")
    assert 0.9 * res_pa0 < p_res < res_pa0
    gained = (m.volume_air_mass_kg(p_res, t_o) - mass0)[:n_ch].sum()
    assert abs(gained - inlets) < 0.01 * inlets


def test_a_leak_and_a_restriction_act_on_their_own_wheel(trailer_snap):
    """A 20 psi/min leak in drive1_left, held at 50 psig: the tractor rear relay makes it up,
    so its four chambers sag together by well under a psi, the leaking one the most (the four
    share the relay's delivery port; the leak's signature is the make-up flow, not a pressure
    offset), while the steer and trailer chambers do not move. A restriction on steer_left
    slows steer_left most."""
    topo, inputs, r0, psi0 = trailer_snap
    from airbrake_diag.sim.faults import leak_area_for_rate_m2
    leak = leak_area_for_rate_m2(topo.chamber_params("drive1_left"), 20.0)
    held = hold_series(topo, 50.0 * PSI_PA, hold_s=2.0)
    runs = []
    made_up = []
    for faults in ({}, {"drive1_left": ChamberFaults(leak_area_m2=leak)}):
        m = VehicleModel(topo, supply_pa=held.supply_pa[0], faults=faults)
        runs.append(m.run_series(held.t_s, held.pedal_force_n, held.plunger_m,
                                 held.supply_pa).chamber_pa[-1])
        made_up.append(m.relay_inlet_mass_kg("tractor_rear"))
    col = r0.chamber_ids.index
    sag = (runs[0] - runs[1]) / KPA
    rear = [col(c) for c in ("drive1_left", "drive1_right", "drive2_left", "drive2_right")]
    assert sag[col("drive1_left")] == max(sag)
    assert all(0.2 < sag[k] < 3.0 for k in rear)
    others = [k for k in range(len(sag)) if k not in rear]
    assert all(abs(sag[k]) < 0.05 for k in others)
    # the make-up: the rear relay's inlet admitted most of the leaked air on top of the
    # fault-free run's (the rest came out of the four chambers' sag and the thermal reference)
    leaked = -m.port_mass_kg[2, col("drive1_left")]
    assert 0.5 * leaked < made_up[1] - made_up[0] < leaked
    _i, r = snap_run(topo, rate_hz=10000.0,
                     faults={"steer_left": ChamberFaults(flow_area_scale=0.5)})
    psi = (r.chamber_pa - topo.model.flow.p_atm_pa) / PSI_PA
    slow = crossing_s(r.t_s, psi[:, col("steer_left")], 60.0)
    fast = crossing_s(r.t_s, psi[:, col("steer_right")], 60.0)
    healthy = crossing_s(r0.t_s, psi0[:, col("steer_right")], 60.0)
    # the right chamber shares the delivery port and lends the left some air, but the
    # restricted wheel is the slow one
    assert slow - fast > 0.05
    assert slow - healthy > 2.0 * abs(fast - healthy)


def test_a_longer_contact_stroke_is_a_larger_chamber_that_fills_later(trailer_snap):
    topo, inputs, r0, psi0 = trailer_snap
    k = r0.chamber_ids.index("drive2_right")
    _i, r = snap_run(topo, rate_hz=10000.0,
                     faults={"drive2_right": ChamberFaults(contact_stroke_m=0.057)})
    psi = (r.chamber_pa - topo.model.flow.p_atm_pa) / PSI_PA
    assert r.pushrod_m[np.searchsorted(r.t_s, 1.4), k] == pytest.approx(0.057)
    assert crossing_s(r.t_s, psi[:, k], 60.0) > crossing_s(r0.t_s, psi0[:, k], 60.0) + 0.01


# ---------------------------------------------------------------------- chambers
def test_chamber_types_scale_table_i(params):
    topo = load_topology(CONFIGS / "vehicle_tractor_6x4.toml")
    t20 = chamber_model_params(params, topo.chamber("steer_left")).chamber
    t30 = chamber_model_params(params, topo.chamber("drive1_left")).chamber
    # Type 20 is the chamber the bench pipeline uses: Table I with 20 in^2
    vehicle = load_vehicle(CONFIGS / "vehicle_bench.toml")
    assert t20 == vehicle.model_for(vehicle.chambers[0]).chamber
    assert t30.a_b_m2 == pytest.approx(30 * 0.0254 ** 2)
    # same push-out pressure, longer healthy stroke, the drive hose added to V_o1
    assert t30.pushout_pressure_pa(101356.0) == pytest.approx(
        t20.pushout_pressure_pa(101356.0))
    assert t30.x_bmax_m == pytest.approx(0.0381)
    assert t30.v_o1_m3 == pytest.approx(1.5 * params.chamber.v_o1_m3 + 0.00004)


# --------------------------------------------------------------------- validation
@pytest.mark.parametrize("change, message", [
    (lambda d: d["chambers"][0].update(feed="nowhere"), "neither 'treadle' nor a relay"),
    (lambda d: d["chambers"][0].update(type="22"), "type must be one of"),
    (lambda d: d["relay_valves"][0].update(pilot="tertiary"), "pilot must be one of"),
    (lambda d: d["relay_valves"][0].update(control_line_volume_m3=0.0), "must be > 0"),
    (lambda d: d["relay_valves"][0].update(control_line_delay_s="fast"), "finite number"),
    (lambda d: d["chambers"][0].update(side="middle"), "side must be one of"),
    (lambda d: d["chambers"][0].update(axle=0), "axle must be an integer"),
    (lambda d: d["relay_valves"].append(dict(d["relay_valves"][0], id="spare")),
     "feeds no chamber"),
])
def test_bad_topologies_are_one_line_config_errors(change, message):
    import tomllib
    data = tomllib.loads((CONFIGS / "vehicle_tractor_6x4.toml").read_text())
    change(data)
    with pytest.raises(ConfigError, match=message):
        topology_from_mapping(data, "bad.toml", CONFIGS)


def test_faults_on_unknown_wheels_are_rejected():
    topo = load_topology(CONFIGS / "vehicle_tractor_6x4.toml")
    with pytest.raises(ConfigError, match="unknown chambers"):
        VehicleModel(topo, faults={"steer_middle": ChamberFaults(leak_area_m2=1e-8)})


# ---------------------------------------------------------------- the C reference
@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_reference_integrates_the_same_step(tmp_path):
    """benchmarks/c_ref/rk4_chamber.c reproduces the kernel on a 3-chamber treadle topology
    (so the benchmark's ratio compares the same computation); a 1 % different discharge
    coefficient in the C run moves it by kPa (the comparison can fail)."""
    spec = importlib.util.spec_from_file_location(
        "bench_vehicle_kernel", ROOT / "benchmarks" / "bench_vehicle_kernel.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    dll = bench.build_c_reference(tmp_path)
    case = bench.Case(3, 3000)
    pk = case.run_kernel()
    pc = case.run_c(dll)
    assert np.max(np.abs(pk - pc)) < 1.0  # Pa
    assert np.min(pk) > case.p0[0] + 400e3  # a real application happened
    from airbrake_diag.model import kernel
    case.model._prm[kernel.C_D] *= 0.99
    pc_off = case.run_c(dll)
    case.model._prm[kernel.C_D] /= 0.99
    assert np.max(np.abs(pk - pc_off)) > 100.0


# ------------------------------------------------------------------ other topologies
def test_a_relay_without_reservoir_a_secondary_pilot_and_a_low_supply():
    """Variants the shipped vehicles do not use: a relay fed straight from the supply input
    (reservoir_volume_m3 = 0) reaches the supply; a relay piloted by the secondary delivery
    holds the follower's pressure; at an 80 psig supply nothing exceeds 80 psig."""
    from dataclasses import replace
    topo = relay_topology(delay_s=0.017, reservoir=0.0)
    inputs = hold_series(topo, 120.0 * PSI_PA)  # more than the supply: a full application
    m = VehicleModel(topo, supply_pa=inputs.supply_pa[0])
    r = m.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    assert inputs.supply_pa[0] - r.chamber_pa[-1, 0] < 3.0 * KPA
    sec = relay_topology(delay_s=0.0)
    sec = replace(sec, relays=(replace(sec.relays[0], pilot="secondary"),))
    with pytest.raises(ConfigError, match="nothing on the treadle's primary delivery"):
        VehicleModel(sec)
    front = ChamberSpec(id="front", type=20, long_stroke=False, axle=1, side="left",
                        unit="tractor", feed="treadle", circuit="primary", hose_volume_m3=0.0)
    sec = replace(sec, chambers=(front,) + sec.chambers)
    held = hold_series(sec, 60.0 * PSI_PA)
    r2 = VehicleModel(sec, supply_pa=held.supply_pa[0]).run_series(
        held.t_s, held.pedal_force_n, held.plunger_m, held.supply_pa)
    assert r2.valve_names == ("treadle_primary", "treadle_secondary", "relay:r")
    # the secondary delivery (the relay's control line) follows the primary 4 psi lower
    line_psig = (r2.control_line_pa[-1, 0] - sec.model.flow.p_atm_pa) / PSI_PA
    front_psig = (r2.chamber_pa[-1, 0] - sec.model.flow.p_atm_pa) / PSI_PA
    assert 59.0 < front_psig < 61.0
    assert 3.0 < front_psig - line_psig < 5.0
    assert abs(r2.chamber_pa[-1, 1] - r2.control_line_pa[-1, 0]) < 3.0 * KPA
    trailer = load_topology(CONFIGS / "vehicle_tractor_trailer.toml")
    low = build_scenario("snap_100", trailer.model, rate_hz=1000.0)
    cap = trailer.model.flow.p_atm_pa + 80.0 * PSI_PA
    low = InputSeries(low.t_s, low.pedal_force_n, low.plunger_m, np.minimum(low.supply_pa, cap))
    r3 = VehicleModel(trailer, supply_pa=cap).run_series(low.t_s, low.pedal_force_n,
                                                         low.plunger_m, low.supply_pa)
    assert r3.chamber_pa.max() <= cap + 1.0
    # the steer chambers get the supply less the secondary's 4 psi offset
    assert r3.chamber_pa.max() > cap - 5.0 * PSI_PA


def test_chambers_sharing_the_treadle_delivery_fill_alike_and_advance_to_lands_on_time():
    """Two identical chambers on the treadle (a junction) stay equal; advancing frame by frame
    with odd time steps gives the compiled run_series result."""
    data = {"vehicle": {"name": "two", "model_config": "table1.toml"},
            "chambers": [{"id": "a", "type": "16"}, {"id": "b", "type": "16"}]}
    topo = topology_from_mapping(data, "<two>", CONFIGS)
    inputs = build_scenario("snap_100", topo.model, rate_hz=1000.0)
    r = VehicleModel(topo, supply_pa=inputs.supply_pa[0]).run_series(
        inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    assert np.max(np.abs(r.chamber_pa[:, 0] - r.chamber_pa[:, 1])) < 1.0
    assert (r.chamber_pa[:, 0].max() - topo.model.flow.p_atm_pa) / PSI_PA > 95.0
    m = VehicleModel(topo, supply_pa=inputs.supply_pa[0])
    for i in range(1, len(inputs)):
        m.set_inputs(inputs.pedal_force_n[i - 1], inputs.plunger_m[i - 1], inputs.supply_pa[i - 1])
        m.advance_to(inputs.t_s[i - 1] + 0.00037)  # a short remainder step inside each frame
        m.advance_to(inputs.t_s[i])
        if i in (150, 400, 1600):
            assert abs(m.chamber_pa("a") - r.chamber_pa[i, 0]) < 0.1 * KPA


def test_the_kernel_benchmark_runs_and_prints_its_table(capsys):
    """benchmarks/bench_vehicle_kernel.py end to end on a short case: the C reference builds,
    both integrators run, the table has a row per chamber count with matching end states
    (figures are printed, not asserted: no timing in tests)."""
    if shutil.which("cc") is None:
        pytest.skip("no C compiler")
    spec = importlib.util.spec_from_file_location(
        "bench_vehicle_kernel", ROOT / "benchmarks" / "bench_vehicle_kernel.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--chambers", "1,4", "--steps", "300", "--repeats", "1",
                       "--no-vehicles"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|") for line in out.splitlines()
            if line.strip()[:2] in ("1 ", "4 ") and line.count("|") == 5]
    assert [int(r[0]) for r in rows] == [1, 4]
    assert all(float(r[4]) < 1.0 for r in rows)  # kernel and C end states agree [Pa]
    assert "worst kernel/C ratio" in out


def test_a_control_lines_delay_is_time_not_steps_when_frames_fall_between_steps():
    """Frames between the model's dt grid (the pipeline integrates to every frame: 0.1, 0.11
    and 0.12 ms after each input sample) end on partial RK4 steps. The trailer relay's
    transport delay must still be its time: the trailer's chambers advanced through such
    frames follow those advanced in whole steps, the same inputs held. (Counted per step, the
    delay shrank by a sixth at 1 kHz and the trailer ran ahead of itself on the rise.)"""
    topo = load_topology(CONFIGS / "vehicle_tractor_trailer.toml")
    inp = build_scenario("snap_100", topo.model, rate_hz=1000.0)
    whole = VehicleModel(topo, t0_s=float(inp.t_s[0]), supply_pa=float(inp.supply_pa[0]))
    split = VehicleModel(topo, t0_s=float(inp.t_s[0]), supply_pa=float(inp.supply_pa[0]))
    trailer = [c for c in whole.chamber_ids if c.startswith("trailer")]
    worst = 0.0
    for i in range(1, len(inp.t_s)):
        held = (inp.pedal_force_n[i - 1], inp.plunger_m[i - 1], inp.supply_pa[i - 1])
        t0, t1 = float(inp.t_s[i - 1]), float(inp.t_s[i])
        for m in (whole, split):
            m.set_inputs(*held)
        whole.advance_to(t1)
        for frac in (0.1, 0.11, 0.12, 1.0):     # frames inside the period, then the sample
            split.advance_to(t0 + frac * (t1 - t0))
        worst = max(worst, max(abs(whole.chamber_pa(c) - split.chamber_pa(c)) for c in trailer))
    assert worst < 1e3, worst      # [Pa]: RK4 over other step lengths, not another delay
