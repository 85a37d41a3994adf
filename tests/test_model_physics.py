"""Physics checks of the thesis model that would catch a wrong equation or a wrong integrator.

Each test compares the simulation with an independent statement of the physics: the (4.15)
balance solved by hand, the push-out pressure F_kbi/A_b, a textbook nozzle formula, the ideal
gas mass (4.52), or the RK4 convergence order.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from airbrake_diag.model import BrakeModel, ValvePhase, hold_pressure_pa, kernel
from airbrake_diag.sim.scenarios import (
    PLUNGER_TRAVEL_FULL_M,
    build_scenario,
    force_for_gauge_n,
    full_force_n,
)
from airbrake_diag.units import PSI_PA


def run_inputs(params, inputs, **kw):
    model = BrakeModel(params, supply_pa=inputs.supply_pa[0], **kw)
    return model, model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m,
                                   inputs.supply_pa)


def ramp_and_hold(params, force_n, plunger_m, supply_pa, ramp_s=0.3, total_s=2.0):
    """A model driven by a linear pedal ramp to ``force_n`` then held until ``total_s``."""
    model = BrakeModel(params, supply_pa=supply_pa)
    t = np.arange(0.0, total_s + 1e-9, 1e-3)
    frac = np.clip(t / ramp_s, 0.0, 1.0)
    result = model.run_series(t, force_n * frac, plunger_m * frac, np.full_like(t, supply_pa))
    return model, result


@pytest.mark.parametrize("supply_psig", [60, 70, 80, 90])
@pytest.mark.parametrize("fraction", [0.25, 0.5, 0.85])
def test_hold_pressure_is_the_4_15_force_balance(params, psig, supply_psig, fraction):
    """At hold (x_pp = x_pt, valve closed) the chamber sits at the (4.15) balance."""
    ps = psig(supply_psig)
    plunger = 0.006
    pr = params.primary
    # Pedal force whose balance is `fraction` of supply gauge, solved here from (4.15) by hand.
    target = params.flow.p_atm_pa + fraction * supply_psig * PSI_PA
    force = (target * (pr.a_pp_m2 - pr.a_pv_m2) - pr.k_ss_n_per_m * plunger - pr.f_1_n
             + ps * pr.a_pv1_m2 - params.flow.p_atm_pa * pr.a_pp_m2
             + pr.k_2_n_per_m * pr.x_pt_m)
    model, result = ramp_and_hold(params, force, plunger, ps)
    assert model.valve_phase == ValvePhase.HOLD
    assert model.chamber_pa == pytest.approx(target, abs=5.0)  # 5 Pa of ~600 kPa
    assert hold_pressure_pa(params, force, plunger, ps) == pytest.approx(target, rel=1e-12)
    # Once held, it stays there: the last 0.5 s moves by less than 1 Pa.
    tail = result.chamber_pa[result.t_s > 1.5]
    assert np.ptp(tail) < 1.0


@pytest.mark.parametrize("supply_psig", [60, 90, 100])
def test_full_application_reaches_supply_and_never_exceeds_it(params, psig, supply_psig):
    inputs = build_scenario(f"apply_{90 if supply_psig == 100 else supply_psig}", params)
    ps = psig(supply_psig)
    inputs = type(inputs)(inputs.t_s, inputs.pedal_force_n * (1.5 if supply_psig == 100 else 1),
                          inputs.plunger_m, np.full_like(inputs.t_s, ps))
    model, result = run_inputs(params, inputs)
    assert result.chamber_pa.max() <= ps  # never above supply, not even by one RK4 stage
    assert model.chamber_pa == pytest.approx(ps, abs=10.0)
    assert np.all(np.diff(result.chamber_pa) >= -1e-6)  # a fill never goes backwards


def test_release_returns_to_atmospheric(params, p_atm):
    model, result = run_inputs(params, build_scenario("apply_exhaust_90", params))
    assert result.chamber_pa.max() > p_atm + 80 * PSI_PA
    assert model.chamber_pa == pytest.approx(p_atm, abs=1.0)
    assert result.chamber_pa.min() >= p_atm  # never below atmosphere
    assert model.pushrod_m == 0.0
    assert model.valve_phase == ValvePhase.EXHAUST  # at rest the exhaust stays open


def test_pushout_plateau(params, psig, p_atm):
    """The diaphragm starts at P_t = P_atm + F_kbi/A_b (about 4.0 psig) and strokes to x_bmax
    over a narrow pressure band while the chamber swallows A_b x_bmax of air (4.55)."""
    chamber = params.chamber
    p_t = p_atm + chamber.f_kbi_n / chamber.a_b_m2
    assert (p_t - p_atm) / PSI_PA == pytest.approx(4.0, abs=0.01)
    ps = psig(90)
    model = BrakeModel(params, supply_pa=ps)
    model.set_inputs(force_for_gauge_n(params, 50 * PSI_PA, ps), 0.006, ps)
    t, p, x, ph = [], [], [], []
    while model.t_s < 0.4:
        model.advance_to(model.t_s + 1e-4)
        t.append(model.t_s)
        p.append(model.chamber_pa)
        x.append(model.pushrod_m)
        ph.append(model.chamber_phase)
    t, p, x, ph = map(np.asarray, (t, p, x, ph))
    stroking = ph == 2
    # the stroke starts in the step in which the pressure crosses P_t
    first = np.argmax(x > 0)
    assert p[first - 1] <= p_t < p[first]
    assert np.all(x[p < p_t] == 0.0)
    # it ends at x_bmax, at the contact pressure of (4.58)
    p_contact = chamber.contact_pressure_pa(p_atm)
    assert x[-1] == pytest.approx(chamber.x_bmax_m)
    assert np.all(p[stroking] <= p_contact + 1e-6)
    # a plateau: the pressure climbs less than 0.5 psi while the stroke goes 0 -> x_bmax, and
    # that takes longer than the rise from atmosphere to P_t (the volume grows 3x there).
    t_plateau = t[stroking][-1] - t[stroking][0]
    t_to_pt = t[first]
    assert (p_contact - p_t) / PSI_PA < 0.5
    assert t_plateau > 3 * t_to_pt
    assert np.all(np.diff(x) >= 0.0)


def _textbook_nozzle_flow(p_b, p_o, t_o, area, c_d, gamma, r_gas):
    """Mass flow from (4.48) and (4.50) directly: u from the energy equation, rho isentropic."""
    ratio = max(p_b / p_o, (2 / (gamma + 1)) ** (gamma / (gamma - 1)))
    rho_o = p_o / (r_gas * t_o)
    u = math.sqrt(2 * gamma / (gamma - 1) * r_gas * t_o * (1 - ratio ** ((gamma - 1) / gamma)))
    return c_d * area * rho_o * ratio ** (1 / gamma) * u


def test_flow_function_matches_textbook_and_is_continuous_at_critical_ratio(params):
    fl = params.flow
    g, r, cd = fl.gamma, fl.r_j_per_kg_k, fl.c_d
    p_o, t_o, area = 700e3, 298.0, 1e-5
    crit = (2 / (g + 1)) ** (g / (g - 1))
    assert crit == pytest.approx(0.5283, abs=1e-4)  # (4.63) for gamma = 1.4
    for ratio in (0.1, 0.3, crit, 0.6, 0.8, 0.95, 0.999):
        ours = kernel.nozzle_mass_flow(ratio * p_o, p_o, t_o, area, cd, g, r)
        assert ours == pytest.approx(_textbook_nozzle_flow(ratio * p_o, p_o, t_o, area, cd, g, r),
                                     rel=1e-12)
    below = kernel.nozzle_mass_flow(crit * p_o * (1 - 1e-9), p_o, t_o, area, cd, g, r)
    above = kernel.nozzle_mass_flow(crit * p_o * (1 + 1e-9), p_o, t_o, area, cd, g, r)
    assert below == pytest.approx(above, rel=1e-9)
    # choked flow is the maximum and does not depend on the downstream pressure
    assert kernel.nozzle_mass_flow(0.2 * p_o, p_o, t_o, area, cd, g, r) == pytest.approx(below)
    choked = cd * area * p_o * math.sqrt(g / (r * t_o)) * (2 / (g + 1)) ** ((g + 1) / (2 * (g - 1)))
    assert below == pytest.approx(choked, rel=1e-12)
    # direction by the signum (4.61): reverses when the chamber is above P_o
    assert kernel.nozzle_mass_flow(1.2 * p_o, p_o, t_o, area, cd, g, r) < 0.0
    assert kernel.nozzle_mass_flow(p_o, p_o, t_o, area, cd, g, r) == 0.0


@pytest.mark.parametrize("gauge_psig", [30.0, None])  # partial and full application
def test_mass_balance_inlet_flow_equals_chamber_mass_change(params, psig, p_atm, gauge_psig):
    """The integral of the inlet mass flow equals the change of m_b = P_b V_b / (R T_b) (4.52)."""
    ps = psig(90)
    if gauge_psig is None:
        force = full_force_n(params, ps)
        plunger = PLUNGER_TRAVEL_FULL_M
    else:
        force, plunger = force_for_gauge_n(params, gauge_psig * PSI_PA, ps), 0.006
    model = BrakeModel(params, supply_pa=ps)
    model.set_inputs(force, plunger, ps)
    prm = params.kernel_vector()
    m0 = kernel.chamber_air_mass(p_atm, ps, params.flow.t_o_k, prm)
    model.advance_to(1e-4)
    assert model.valve_phase == ValvePhase.APPLY  # so the first step used the supply T_b
    model.advance_to(1.0)
    m1 = kernel.chamber_air_mass(model.chamber_pa, ps, params.flow.t_o_k, prm)
    admitted = model.port_mass_kg[0]
    assert admitted > 0.0
    assert admitted == pytest.approx(m1 - m0, rel=0.005)
    assert model.port_mass_kg[1] == 0.0  # the exhaust stayed shut


def test_mass_balance_with_a_leak(params, psig, p_atm):
    """Inlet minus leak equals the chamber's gain; the leak keeps drawing while held."""
    from airbrake_diag.model.params import Faults

    leaky = params.with_faults(Faults(leak_area_m2=2e-7))
    ps = psig(90)
    model = BrakeModel(leaky, supply_pa=ps)
    model.set_inputs(force_for_gauge_n(leaky, 60 * PSI_PA, ps), 0.006, ps)
    prm = leaky.kernel_vector()
    m0 = kernel.chamber_air_mass(p_atm, ps, leaky.flow.t_o_k, prm)
    model.advance_to(2.0)
    m1 = kernel.chamber_air_mass(model.chamber_pa, ps, leaky.flow.t_o_k, prm)
    inlet, _, leak = model.port_mass_kg[:3]
    assert leak < 0.0
    assert inlet + leak == pytest.approx(m1 - m0, rel=0.005)
    # still applying to make the leak up, and below the leak-free hold pressure
    assert model.valve_phase == ValvePhase.APPLY
    assert model.chamber_pa < hold_pressure_pa(leaky, model._f_p, 0.006, ps)


def test_rk4_error_falls_16x_when_dt_halves(params, psig):
    """Fourth order: on a smooth stretch (apply, unchoked, stroke at contact, valve at full
    lift, no phase switch) halving dt divides the error by ~2^4. The bare line (factor 1)
    makes the truncation error large enough to stand clear of round-off (the reference at
    dt = 1e-5 s agrees with dt = 5e-6 s to ~1e-7 Pa)."""
    ps = psig(90)

    def final_pressure(dt):
        p = params.replace_section("numerics", dt_s=dt).replace_section(
            "flow", line_area_factor=1.0)
        model = BrakeModel(p, chamber_pa=psig(50), supply_pa=ps)
        model.set_inputs(full_force_n(p, ps), PLUNGER_TRAVEL_FULL_M, ps)
        model.advance_to(0.002)
        assert model.chamber_phase == 3 and model.valve_phase == ValvePhase.APPLY
        return model.chamber_pa

    reference = final_pressure(1e-5)
    errors = [abs(final_pressure(dt) - reference) for dt in (4e-4, 2e-4, 1e-4)]
    for coarse, fine in zip(errors, errors[1:], strict=False):
        assert 13.0 < coarse / fine < 19.0, errors


def test_flow_direction_in_apply_and_exhaust(params, psig):
    ps = psig(80)
    model = BrakeModel(params, supply_pa=ps)
    model.set_inputs(full_force_n(params, ps), PLUNGER_TRAVEL_FULL_M, ps)
    model.advance_to(0.05)
    assert model.valve_phase == ValvePhase.APPLY
    assert model.mass_flow_kg_s > 0.0 and model.inlet_opening_m > 0.0
    assert model.exhaust_opening_m == 0.0
    model.advance_to(1.0)
    model.set_inputs(0.0, 0.0, ps)
    model.advance_to(1.02)
    assert model.valve_phase == ValvePhase.EXHAUST
    assert model.mass_flow_kg_s < 0.0 and model.exhaust_opening_m > 0.0
    assert model.inlet_opening_m == 0.0


def test_valve_travel_is_bounded_by_the_physical_lift(params, psig):
    _, result = run_inputs(params, build_scenario("snap_100", params))
    assert result.inlet_opening_m.max() == pytest.approx(params.primary.inlet_lift_max_m)
    assert result.exhaust_opening_m.max() <= params.primary.exhaust_lift_max_m * (1 + 1e-12)


def test_stiff_bare_thesis_model_stays_physical(params, psig, p_atm):
    """Table I with no lift bound and no line restriction is stiff at dt = 1e-4 s (it fills in
    ~0.1 ms); clamped RK4 stages keep every sample within [P_atm, P_s]."""
    bare = params.replace_section("flow", line_area_factor=1.0).replace_section(
        "primary", inlet_lift_max_m=1.0, exhaust_lift_max_m=1.0)
    for name in ("snap_100", "periodic_70", "partial_90"):
        inputs = build_scenario(name, bare)
        _, result = run_inputs(bare, inputs)
        assert result.chamber_pa.min() >= p_atm
        assert np.all(result.chamber_pa <= inputs.supply_pa)
        assert np.all(np.isfinite(result.chamber_pa))


def test_slow_pedal_ramp_tracks_the_4_15_balance(params, psig, p_atm):
    """A 4 s ramp to 60 psig: the chamber follows the quasi-static (4.15) balance closely."""
    ps = psig(90)
    force = force_for_gauge_n(params, 60 * PSI_PA, ps)
    model, result = ramp_and_hold(params, force, 0.006, ps, ramp_s=4.0, total_s=4.0)
    t = result.t_s
    frac = np.clip(t / 4.0, 0.0, 1.0)
    balance = np.array([hold_pressure_pa(params, force * f, 0.006 * f, ps) for f in frac])
    pressurised = balance > p_atm + 10 * PSI_PA
    lag = np.abs(result.chamber_pa[pressurised] - balance[pressurised])
    assert lag.max() < 0.5 * PSI_PA


def test_advance_lands_exactly_and_is_deterministic(params, psig):
    ps = psig(90)
    a = BrakeModel(params, supply_pa=ps)
    b = BrakeModel(params, supply_pa=ps)
    for model in (a, b):
        model.set_inputs(1200.0, 0.006, ps)
        assert model.advance_to(0.00123) == 13  # 12 whole steps + one of 3e-5 s
        assert model.t_s == 0.00123
        assert model.advance_to(0.001) == 0  # backwards: nothing happens
        model.advance_to(0.5)
    assert a.chamber_pa == b.chamber_pa
