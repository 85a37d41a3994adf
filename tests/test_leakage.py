"""Applied leakage from the reservoir's fall during a held application (leakage).

The plant is the thesis model in reservoir mode (30 L, compressor off) with a chamber leak
given as the applied-leakage rate it causes at 90 psig (sim.faults); the brake is applied to
a hold pressure and held. The supply channel is what the DBC carries: 0.1 kPa steps, with
0.3 kPa of white noise where stated.
"""

from __future__ import annotations

import numpy as np
import pytest

from airbrake_diag.diagnostics.leakage import (
    hold_leakage,
    leak_from_slope,
    line_fit,
    supply_is_reservoir,
)
from airbrake_diag.model import BrakeModel
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.sim.scenarios import _pedal_series, force_for_gauge_n, full_force_n
from airbrake_diag.units import PSI_PA

PSI_KPA = PSI_PA / 1000.0
SETTLE_S = 1.0     # the hold window starts this long after the start of the run
MARGIN = 0.2       # psi/min beyond 3 sigma: the 0.1 kPa staircase is not white noise


def run_hold(params, *, rate=0.0, hold_psig=90.0, reservoir=True, compressor=False,
             reservoir_psig=100.0, duration_s=4.0, noise_kpa=0.0, seed=0):
    """(t, supply [kPa g], chamber [kPa g], pre-application supply) of one held application."""
    p = params
    if reservoir:
        p = p.replace_section("supply", mode="reservoir", compressor_enabled=compressor,
                              reservoir_initial_pa=p.flow.p_atm_pa + reservoir_psig * PSI_PA)
    plant = apply_to_params(p, FaultSpec(leak_rate_psi_per_min=rate))
    ps = p.flow.p_atm_pa + reservoir_psig * PSI_PA
    f = (full_force_n(p, ps) if hold_psig >= reservoir_psig
         else force_for_gauge_n(p, hold_psig * PSI_PA, ps))
    inputs = _pedal_series(p, ps, [0.0, 0.1, 0.15, duration_s], [0.0, 0.0, f, f], duration_s,
                           1000.0, "hold")
    r = BrakeModel(plant, supply_pa=ps).run_series(inputs.t_s, inputs.pedal_force_n,
                                                   inputs.plunger_m, inputs.supply_pa)
    rng = np.random.default_rng(seed)
    p_atm = p.flow.p_atm_pa
    supply = np.round((r.supply_pa - p_atm) / 1e3 + rng.normal(0.0, noise_kpa, len(r.t_s))
                      if noise_kpa else (r.supply_pa - p_atm) / 1e3, 1)
    chamber = (r.chamber_pa - p_atm) / 1e3
    hold = inputs.t_s >= SETTLE_S
    pre = inputs.t_s < 0.1
    return inputs.t_s[hold], supply[hold], chamber[hold], supply[pre]


@pytest.mark.parametrize("hold_psig", [40.0, 60.0, 90.0])
@pytest.mark.parametrize("rate", [1.0, 3.0, 6.0, 20.0])
def test_the_leak_rate_comes_back_for_every_size_and_hold_pressure(params, rate, hold_psig):
    t, supply, chamber, _ = run_hold(params, rate=rate, hold_psig=hold_psig)
    assert np.mean(chamber) == pytest.approx(hold_psig * PSI_KPA, rel=0.02)
    obs = hold_leakage(params, t, supply, chamber)
    assert obs is not None
    # quoted at 90 psig whatever the hold pressure
    assert obs.rate_psi_min == pytest.approx(rate, abs=3.0 * obs.sigma_psi_min + MARGIN)
    assert 0.0 < obs.sigma_psi_min < 0.1
    assert obs.hold_s == pytest.approx(t[-1] - t[0])
    assert obs.hold_kpa == pytest.approx(np.mean(chamber))


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("rate", [3.0, 6.0])
def test_the_leak_rate_comes_back_through_sensor_noise(params, rate, seed):
    t, supply, chamber, _ = run_hold(params, rate=rate, hold_psig=60.0, noise_kpa=0.3,
                                     seed=seed)
    obs = hold_leakage(params, t, supply, chamber)
    assert obs is not None
    assert obs.rate_psi_min == pytest.approx(rate, abs=3.0 * obs.sigma_psi_min + MARGIN)
    # noise widens the sigma, honestly
    assert 0.03 < obs.sigma_psi_min < 0.3


def test_no_leak_gives_zero(params):
    t, supply, chamber, _ = run_hold(params, rate=0.0)
    obs = hold_leakage(params, t, supply, chamber)
    assert obs is not None and abs(obs.rate_psi_min) < MARGIN


def test_a_reservoir_is_recognised_by_its_fill_step_and_a_regulated_supply_is_not(params):
    _, supply, _, pre = run_hold(params, rate=6.0)
    assert supply_is_reservoir(pre, supply)
    # a regulated supply (the bench) holds its pressure: no lasting step, even with a leak
    _, supply, chamber, pre = run_hold(params, rate=6.0, reservoir=False)
    assert np.median(pre) == pytest.approx(np.median(supply), abs=0.1)
    assert not supply_is_reservoir(pre, supply)
    assert not supply_is_reservoir(np.array([]), supply)
    assert not supply_is_reservoir(pre, np.array([]))


def test_a_regulated_supply_shows_no_leak(params):
    # what the stage would read if it were asked anyway: a flat supply, no leak
    t, supply, chamber, _ = run_hold(params, rate=6.0, reservoir=False)
    obs = hold_leakage(params, t, supply, chamber)
    assert obs is None or abs(obs.rate_psi_min) < MARGIN


def test_a_charging_compressor_gives_none(params):
    # reservoir below the governor's cut-in, compressor on: the supply rises while held
    t, supply, chamber, _ = run_hold(params, rate=6.0, compressor=True, reservoir_psig=90.0,
                                     hold_psig=60.0)
    slope, sigma = line_fit(t, supply)
    assert slope > 0.3 and slope > 3 * sigma       # (the fixture really charges)
    assert hold_leakage(params, t, supply, chamber) is None


def test_a_slope_up_from_the_line_fit_gives_none(params):
    assert leak_from_slope(params, 0.5, 0.01, 2.0, 600.0) is None
    # a small rise within the noise is not charging: a (negative) rate, not None
    obs = leak_from_slope(params, 0.05, 0.05, 2.0, 600.0)
    assert obs is not None and obs.rate_psi_min < 0


@pytest.mark.parametrize("hold_s", [0.3, 0.79])
def test_short_holds_give_none(params, hold_s):
    t, supply, chamber, _ = run_hold(params, rate=20.0)
    n = int(hold_s * 1000) + 1
    assert t[n - 1] - t[0] < 0.8
    assert hold_leakage(params, t[:n], supply[:n], chamber[:n]) is None
    assert leak_from_slope(params, -0.1, 0.01, hold_s, 600.0) is None


def test_too_few_samples_give_none(params):
    t, supply, chamber, _ = run_hold(params, rate=20.0)
    # 19 samples spread over 1.8 s: long enough, but too few to fit a line
    k = np.linspace(0, len(t) - 1, 19).astype(int)
    assert hold_leakage(params, t[k], supply[k], chamber[k]) is None


def test_a_brake_that_is_not_applied_gives_none(params):
    # below 5 psig in the chamber there is no leak flow to measure
    assert leak_from_slope(params, -0.1, 0.01, 2.0, 4.0 * PSI_KPA) is None


def test_line_fit_never_claims_more_than_the_quantisation_allows(params):
    t = np.arange(1000) / 1000.0
    slope, sigma = line_fit(t, np.full(1000, 689.5))
    assert slope == 0.0 and sigma > 0.0
