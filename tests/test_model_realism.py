"""Realism of the calibrated defaults against FMVSS 121 time scales, and of the supply and
secondary-circuit extensions against conservation laws."""

from __future__ import annotations

import numpy as np
import pytest

from airbrake_diag.model import BrakeModel, ValvePhase
from airbrake_diag.sim.scenarios import PLUNGER_TRAVEL_FULL_M, build_scenario, full_force_n
from airbrake_diag.units import PSI_PA


def first_crossing_s(t, p, level, rising=True):
    hit = p >= level if rising else p <= level
    idx = np.flatnonzero(hit)
    return float(t[idx[0]]) if idx.size else None


def test_snap_application_meets_the_fmvss_121_time_scale(params, p_atm):
    """A snap full application from a 100 psig supply reaches 60 psig in 0.15-0.4 s (FMVSS 121
    S5.3.3 allows 0.45 s) and a release falls from 95 to 5 psig within 0.55 s (S5.3.4)."""
    inputs = build_scenario("snap_100", params, rate_hz=10000.0)
    model = BrakeModel(params, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    gauge_psi = (r.chamber_pa - p_atm) / PSI_PA
    t_first_move = inputs.t_s[np.flatnonzero(inputs.pedal_force_n > 0)[0]]
    apply_s = first_crossing_s(r.t_s, gauge_psi, 60.0) - t_first_move
    assert 0.15 <= apply_s <= 0.40
    release = r.t_s > 1.5
    t95 = first_crossing_s(r.t_s[release], gauge_psi[release], 95.0, rising=False)
    t5 = first_crossing_s(r.t_s[release], gauge_psi[release], 5.0, rising=False)
    assert 0.05 <= t5 - t95 <= 0.55


def test_bare_thesis_line_fills_in_milliseconds(params, p_atm):
    """Why the line factor exists: with Table I alone (factor 1) the same snap application
    reaches 60 psig in under 20 ms, an order of magnitude faster than any truck."""
    bare = params.replace_section("flow", line_area_factor=1.0)
    inputs = build_scenario("snap_100", bare, rate_hz=10000.0)
    model = BrakeModel(bare, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    t60 = first_crossing_s(r.t_s, (r.chamber_pa - p_atm) / PSI_PA, 60.0) - 0.1
    assert t60 < 0.02


def reservoir_params(params, psig, **supply):
    values = dict(mode="reservoir", reservoir_initial_pa=psig(110), compressor_enabled=False)
    values.update(supply)
    return params.replace_section("supply", **values)


def test_reservoir_gives_the_air_the_chamber_takes(params, psig):
    """Isothermal tank: the reservoir's mass loss R T / V * dP equals what the inlet admitted."""
    p = reservoir_params(params, psig)
    model = BrakeModel(p)
    p0 = model.supply_pa
    model.set_inputs(full_force_n(p, p0), PLUNGER_TRAVEL_FULL_M)
    model.advance_to(1.5)
    sup = p.supply
    lost = (p0 - model.supply_pa) * sup.reservoir_volume_m3 / (
        p.flow.r_j_per_kg_k * sup.reservoir_t_k)
    assert lost == pytest.approx(model.port_mass_kg[0], rel=1e-6)
    # a full application equalises chamber and reservoir a little below the start pressure
    assert model.chamber_pa == pytest.approx(model.supply_pa, abs=50.0)
    assert model.supply_pa < p0


def test_compressor_governor_cycles_between_cut_in_and_cut_out(params, psig):
    p = reservoir_params(params, psig, reservoir_initial_pa=psig(95), compressor_enabled=True)
    leaky = p.replace_section("supply", compressor_mass_flow_kg_s=0.02)
    model = BrakeModel(leaky)
    model.set_inputs(0.0, 0.0)
    trace = []
    t = 0.0
    while t < 40.0:
        t += 0.05
        model.advance_to(t)
        trace.append(model.supply_pa)
    trace = np.asarray(trace)
    cut_out = leaky.supply.governor_cut_out_pa
    assert trace.max() == pytest.approx(cut_out, rel=0.01)  # it pumps up to cut-out
    assert trace[-1] == pytest.approx(trace.max(), rel=1e-3)  # and stops there (no use, no leak)


def test_secondary_circuit_off_by_default_and_plausible_when_on(params, psig, p_atm):
    inputs = build_scenario("apply_exhaust_90", params)
    model = BrakeModel(params, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    assert np.all(r.secondary_chamber_pa == p_atm)  # off: the primary runs alone

    on = params.replace_section("secondary", enabled=True)
    model = BrakeModel(on, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    ps = inputs.supply_pa[0]
    # a full application drives the relay piston open: the secondary reaches supply too
    held = (r.t_s > 1.2) & (r.t_s < 1.8)
    assert np.all(np.abs(r.secondary_chamber_pa[held] - ps) < 0.5 * PSI_PA)
    assert np.all(r.secondary_chamber_pa <= ps)
    # and the release vents it
    assert r.secondary_chamber_pa[-1] == pytest.approx(p_atm, abs=0.2 * PSI_PA)
    assert model.secondary_valve_phase == ValvePhase.EXHAUST


def test_secondary_follows_a_partial_application(params, psig, p_atm):
    """Driven by primary delivery pressure, the relay holds the secondary at a partial
    pressure too (its level is set by the assumed relay areas, not corroborated)."""
    on = params.replace_section("secondary", enabled=True)
    inputs = build_scenario("partial_90", on)
    model = BrakeModel(on, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    step3 = (r.t_s > 4.0) & (r.t_s < 4.6)
    primary = r.chamber_pa[step3] - p_atm
    secondary = r.secondary_chamber_pa[step3] - p_atm
    assert np.ptp(secondary) < 0.2 * PSI_PA  # it holds
    assert 0.3 * primary.mean() < secondary.mean() < 1.05 * primary.mean()
