"""Fault injection: the faults do to the simulated plant what the brief and the domain say.

Most tests compare a faulty run with the fault-free run of the same scenario and check the
change against a physical argument, not against numbers copied from a run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from airbrake_diag.errors import ScenarioError
from airbrake_diag.model import BrakeModel, hold_pressure_pa
from airbrake_diag.model.params import TABLE_I_FIELDS
from airbrake_diag.sim.faults import (
    FaultSpec,
    apply_to_inputs,
    apply_to_params,
    describe,
    leak_area_for_rate_m2,
    leak_rate_for_area_psi_per_min,
)
from airbrake_diag.sim.scenarios import (
    PLUNGER_TRAVEL_FULL_M,
    build_scenario,
    force_for_gauge_n,
    full_force_n,
)
from airbrake_diag.units import PSI_PA, abs_pa_to_psig, psig_to_abs_pa

HOLD_PSIG = 90.0


# ----------------------------------------------------------------------------- helpers
def run(params, scenario, spec=None):
    """Fault ``spec`` applied to params and inputs; the scenario's chamber pressure [psig]."""
    spec = FaultSpec() if spec is None else spec
    faulty = apply_to_params(params, spec)
    inputs = apply_to_inputs(build_scenario(scenario, faulty), faulty, spec)
    model = BrakeModel(faulty, t0_s=inputs.t_s[0])
    res = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    return res, abs_pa_to_psig(res.chamber_pa, faulty.flow.p_atm_pa)


def crossing_s(t, y, level, after_s=0.0, rising=True):
    """First time [s] after ``after_s`` at which ``y`` crosses ``level`` (linear interp.)."""
    sel = t >= after_s
    t, y = t[sel], y[sel]
    hits = np.nonzero(y >= level if rising else y <= level)[0]
    assert hits.size and hits[0] > 0, f"never crosses {level}"
    i = hits[0]
    return t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1])


def reservoir_params(params):
    """Reservoir supply at ~110 psig, compressor off: the applied-leakage test set-up."""
    return params.replace_section(
        "supply", mode="reservoir", compressor_enabled=False,
        reservoir_initial_pa=psig_to_abs_pa(110.0, params.flow.p_atm_pa))


def hold_test(plant, window_s=(5.0, 45.0), step_s=0.5):
    """Apply to ~90 psig, hold, and sample reservoir and chamber over ``window_s``.

    The pedal force for 90 psig is set for the reservoir pressure at the time (it shifts the
    (4.15) balance), reset after the fill has drawn the reservoir down, then held.
    Returns (t [s], reservoir [Pa abs], chamber [Pa abs], pedal force [N], plunger [m]).
    """
    model = BrakeModel(plant)

    def set_pedal():
        ps = model.supply_pa
        force = force_for_gauge_n(plant, HOLD_PSIG * PSI_PA, ps)
        plunger = PLUNGER_TRAVEL_FULL_M * force / full_force_n(plant, ps)
        model.set_inputs(force, plunger)
        return force, plunger

    set_pedal()
    model.advance_to(2.0)
    force, plunger = set_pedal()
    t = np.arange(window_s[0], window_s[1] + 0.5 * step_s, step_s)
    res, chamber = np.empty_like(t), np.empty_like(t)
    for i, ti in enumerate(t):
        model.advance_to(ti)
        res[i], chamber[i] = model.supply_pa, model.chamber_pa
    return t, res, chamber, force, plunger


def slope_psi_per_min(t, p_pa):
    return np.polyfit(t, p_pa, 1)[0] * 60.0 / PSI_PA


# ---------------------------------------------------------------------- leak conversion
@pytest.mark.parametrize("rate", [0.0, 0.5, 3.0, 6.0, 40.0])
@pytest.mark.parametrize("chamber_psig", [30.0, 90.0, 120.0])
def test_leak_rate_and_area_are_inverses(params, rate, chamber_psig):
    area = leak_area_for_rate_m2(params, rate, chamber_psig)
    assert area >= 0.0
    assert leak_rate_for_area_psi_per_min(params, area, chamber_psig) == pytest.approx(
        rate, rel=1e-12, abs=1e-15)
    reservoir = reservoir_params(params)
    assert leak_area_for_rate_m2(reservoir, rate, chamber_psig) == pytest.approx(area)


def test_leak_rate_scales_with_area_and_inverse_reservoir_volume(params):
    # mdot is proportional to the area, the pressure drop rate to 1 / V_res (ideal gas)
    r1 = leak_rate_for_area_psi_per_min(params, 1e-8)
    assert leak_rate_for_area_psi_per_min(params, 3e-8) == pytest.approx(3.0 * r1, rel=1e-12)
    big = params.replace_section("supply",
                                 reservoir_volume_m3=2.0 * params.supply.reservoir_volume_m3)
    assert leak_rate_for_area_psi_per_min(big, 1e-8) == pytest.approx(0.5 * r1, rel=1e-12)
    # a higher chamber pressure pushes more air through the same hole
    assert (leak_rate_for_area_psi_per_min(params, 1e-8, 60.0) < r1
            < leak_rate_for_area_psi_per_min(params, 1e-8, 120.0))


def test_leak_rate_spec_gives_that_reservoir_drop_in_an_applied_hold(params):
    """The CDL applied-leakage test on the simulated plant reads the rate we asked for.

    Tolerances: the treadle valve holds the chamber at the (4.15) balance, whose -P_s A_pv1
    term raises the hold pressure by A_pv1 / (A_pp - A_pv) ~ 0.2 psi per psi of reservoir
    lost; over the window the chamber drifts ~0.4 psi above 90 psig and the leak grows with
    it (about 1 %/psi: the flow is nearly proportional to the absolute chamber pressure).
    The leak flow at the chamber pressures actually reached brackets the measured slope;
    the chamber's own air gain as its pressure rises adds < 1 % (chamber volume / reservoir
    volume x 0.2). Against the requested 3 psi/min, whose conversion assumes exactly
    90 psig, 2 % covers the drift.
    """
    requested = 3.0
    plant = apply_to_params(reservoir_params(params), FaultSpec(leak_rate_psi_per_min=requested))
    t, res_pa, chamber_pa, force, plunger = hold_test(plant)
    measured = -slope_psi_per_min(t, res_pa)
    chamber_psig = abs_pa_to_psig(chamber_pa, plant.flow.p_atm_pa)
    assert np.all(np.abs(chamber_psig - HOLD_PSIG) < 1.0), "not a ~90 psig hold"
    # the valve follows the (4.15) hold balance as the reservoir falls
    expected_hold = [abs_pa_to_psig(hold_pressure_pa(plant, force, plunger, p),
                                    plant.flow.p_atm_pa) for p in (res_pa[0], res_pa[-1])]
    assert chamber_psig[-1] - chamber_psig[0] == pytest.approx(
        expected_hold[1] - expected_hold[0], rel=0.1)
    area = plant.faults.leak_area_m2
    lo = leak_rate_for_area_psi_per_min(plant, area, chamber_psig.min())
    hi = leak_rate_for_area_psi_per_min(plant, area, chamber_psig.max())
    assert 0.999 * lo <= measured <= 1.01 * hi
    assert measured == pytest.approx(requested, rel=0.02)


def test_fault_free_hold_loses_no_reservoir_pressure(params):
    t, res_pa, chamber_pa, _, _ = hold_test(reservoir_params(params), window_s=(5.0, 25.0))
    # < 0.1 % of the CDL single-vehicle limit (3 psi/min)
    assert abs(slope_psi_per_min(t, res_pa)) < 3e-3
    assert np.ptp(chamber_pa) < 0.01 * PSI_PA


def test_leak_keeps_full_application_below_supply(params):
    _, healthy = run(params, "apply_90")
    _, leaking = run(params, "apply_90", FaultSpec(leak_area_m2=1e-6))
    assert healthy[-1] == pytest.approx(90.0, abs=0.05)
    assert leaking[-1] < 90.0 - 0.5
    # steady: the inlet makes up the leak, the pressure no longer falls
    assert abs(leaking[-1] - leaking[-200]) < 0.05


# ------------------------------------------------------------------------------ push rod
def test_pushrod_out_of_adjustment_slows_the_apply(params):
    stroke_m = 0.051  # 2 in: past the 44.45 mm (1 3/4 in) Type-20 readjustment limit
    healthy_res, healthy = run(params, "snap_100")
    faulty_res, faulty = run(params, "snap_100", FaultSpec(pushrod_contact_stroke_m=stroke_m))
    # the stroke at shoe contact is the override (and the healthy Table I value without it)
    assert faulty_res.pushrod_m.max() == pytest.approx(stroke_m, rel=1e-12)
    assert healthy_res.pushrod_m.max() == pytest.approx(params.chamber.x_bmax_m, rel=1e-12)
    assert np.max(faulty_res.chamber_phase) == 3
    # time to 60 psig from the first movement of the control (0.1 s in snap_100)
    t_h = crossing_s(healthy_res.t_s, healthy, 60.0) - 0.1
    t_f = crossing_s(faulty_res.t_s, faulty, 60.0) - 0.1
    # The inlet runs at full lift and is choked up to ~0.53 P_s (~46 psig), so the flow is the
    # same constant in both runs for most of the fill: the times scale with the air mass the
    # chamber takes in, m = P V / (R T_b) by (4.52), T_b isentropic from supply (4.44).
    c, fl = params.chamber, params.flow
    p_s = psig_to_abs_pa(100.0, fl.p_atm_pa)
    p_60 = psig_to_abs_pa(60.0, fl.p_atm_pa)

    def mass_kg(p, volume):
        return p * volume / (fl.r_j_per_kg_k * fl.t_o_k
                             * (p / p_s) ** ((fl.gamma - 1.0) / fl.gamma))

    def delivered_kg(x_bmax):
        return mass_kg(p_60, c.v_o1_m3 + c.a_b_m2 * x_bmax) - mass_kg(fl.p_atm_pa, c.v_o1_m3)

    mass_ratio = delivered_kg(stroke_m) / delivered_kg(c.x_bmax_m)
    assert t_f / t_h == pytest.approx(mass_ratio, rel=0.03)
    assert t_f > t_h + 0.1


# ---------------------------------------------------------------------------- restriction
def test_restriction_slows_apply_and_release_without_offset(params):
    healthy_res, healthy = run(params, "snap_100")
    slow_res, slow = run(params, "snap_100", FaultSpec(flow_area_scale=0.5))
    # The inlet and the exhaust stay at full lift through the snap apply and release, so the
    # flow at every chamber pressure is halved and dP/dt = f(P) A / C(P) takes twice as long
    # over the same pressure interval.
    apply_h = crossing_s(healthy_res.t_s, healthy, 60.0) - 0.1
    apply_s = crossing_s(slow_res.t_s, slow, 60.0) - 0.1
    assert apply_s / apply_h == pytest.approx(2.0, rel=0.01)

    def release_s(res, gauge):
        return (crossing_s(res.t_s, gauge, 5.0, after_s=1.5, rising=False)
                - crossing_s(res.t_s, gauge, 95.0, after_s=1.5, rising=False))

    assert release_s(slow_res, slow) / release_s(healthy_res, healthy) == pytest.approx(
        2.0, rel=0.01)
    # no steady-state offset: the held full application still reaches supply
    at_hold = slow[slow_res.t_s <= 1.5][-1]
    assert at_hold == pytest.approx(100.0, abs=0.05)


# ---------------------------------------------------------------------------- low supply
def test_low_supply_caps_the_full_application(params):
    spec = FaultSpec(low_supply_psig=70.0)
    inputs = apply_to_inputs(build_scenario("snap_100", params), params, spec)
    assert abs_pa_to_psig(inputs.supply_pa.max(), params.flow.p_atm_pa) == pytest.approx(70.0)
    res, gauge = run(params, "snap_100", spec)
    _, healthy = run(params, "snap_100")
    at_hold = res.t_s <= 1.5
    assert gauge[at_hold][-1] == pytest.approx(70.0, abs=0.05)
    assert gauge.max() <= 70.0 + 1e-9
    assert healthy[at_hold][-1] == pytest.approx(100.0, abs=0.05)


def test_low_supply_sets_the_reservoir_start(params):
    plant = apply_to_params(reservoir_params(params), FaultSpec(low_supply_psig=70.0))
    assert abs_pa_to_psig(plant.supply.reservoir_initial_pa, plant.flow.p_atm_pa) == (
        pytest.approx(70.0))
    assert BrakeModel(plant).supply_pa == plant.supply.reservoir_initial_pa
    # regulated mode: the parameters keep their reservoir value, the inputs carry the fault
    assert apply_to_params(params, FaultSpec(low_supply_psig=70.0)).supply == params.supply


def test_no_low_supply_leaves_inputs_alone(params):
    inputs = build_scenario("snap_100", params)
    assert apply_to_inputs(inputs, params, FaultSpec(leak_rate_psi_per_min=3.0)) is inputs


# --------------------------------------------------------------------------- perturbation
def _flat(params):
    return {(s, k): v for s, sec in dataclasses.asdict(params).items() for k, v in sec.items()}


def test_perturbation_is_seeded_and_bounded(params):
    fraction = 0.05
    a = apply_to_params(params, FaultSpec(perturb_fraction=fraction, seed=7))
    b = apply_to_params(params, FaultSpec(perturb_fraction=fraction, seed=7))
    c = apply_to_params(params, FaultSpec(perturb_fraction=fraction, seed=8))
    assert a == b
    assert a != c
    base, pa = _flat(params), _flat(a)
    table_i = {(s, k) for s, names in TABLE_I_FIELDS.items() for k in names}
    changed = 0
    for key, value in base.items():
        if key in table_i:
            ratio = pa[key] / value
            assert 1.0 - fraction <= ratio <= 1.0 + fraction, key
            changed += ratio != 1.0
        else:
            assert pa[key] == value, f"{key} is not a Table I value but changed"
    assert changed == len(table_i)


def test_faults_apply_on_top_of_the_perturbed_plant(params):
    spec = FaultSpec(perturb_fraction=0.1, seed=3, pushrod_contact_stroke_m=0.05,
                     leak_rate_psi_per_min=3.0, flow_area_scale=0.7)
    plant = apply_to_params(params, spec)
    assert plant.chamber.x_bmax_m == 0.05  # the override is exact, not perturbed
    assert plant.flow.c_d != params.flow.c_d
    assert plant.faults.flow_area_scale == 0.7
    # the leak is sized for the plant it is in
    assert leak_rate_for_area_psi_per_min(plant, plant.faults.leak_area_m2) == (
        pytest.approx(3.0, rel=1e-12))


def test_fault_free_spec_changes_nothing(params):
    assert apply_to_params(params, FaultSpec()) == params


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs", [
    {"leak_area_m2": -1e-8},
    {"leak_rate_psi_per_min": -1.0},
    {"leak_area_m2": 1e-8, "leak_rate_psi_per_min": 3.0},
    {"leak_rate_psi_per_min": float("nan")},
    {"flow_area_scale": 0.0},
    {"flow_area_scale": -0.5},
    {"flow_area_scale": 1.5},
    {"pushrod_contact_stroke_m": 0.0},
    {"pushrod_contact_stroke_m": -0.01},
    {"low_supply_psig": -5.0},
    {"perturb_fraction": -0.1},
    {"perturb_fraction": 1.0},
    {"seed": -1},
])
def test_bad_fault_specs_are_rejected(kwargs):
    with pytest.raises(ScenarioError):
        FaultSpec(**kwargs)


@pytest.mark.parametrize("call", [
    lambda p: leak_area_for_rate_m2(p, -1.0),
    lambda p: leak_rate_for_area_psi_per_min(p, -1e-8),
    lambda p: leak_area_for_rate_m2(p, 3.0, chamber_psig=0.0),
    lambda p: leak_rate_for_area_psi_per_min(p, 1e-8, chamber_psig=-10.0),
])
def test_bad_conversion_arguments_are_rejected(params, call):
    with pytest.raises(ScenarioError):
        call(params)


def test_describe():
    assert describe(FaultSpec()) == "fault-free"
    text = describe(FaultSpec(leak_rate_psi_per_min=3.0, pushrod_contact_stroke_m=0.051))
    assert text == "leak 3.0 psi/min, push rod 51 mm at contact"
    text = describe(FaultSpec(flow_area_scale=0.5, low_supply_psig=70.0, perturb_fraction=0.05,
                              seed=2))
    assert "flow area x0.5" in text and "supply 70 psig" in text and "seed 2" in text
    assert "\n" not in text
