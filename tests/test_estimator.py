"""The per-chamber EKF: consistency on a healthy brake, flow-scale identification from the
samples when the flow scale is differentiated, and the per-application observation channel.

Sample-wise push-rod stroke is not identifiable (docs/estimation.md); the stroke comes from the
transient fit (tests/test_transient_fit.py, tests/test_diagnostics.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from airbrake_diag.diagnostics.estimator import ChamberEstimator, EstimatorConfig
from airbrake_diag.model import BrakeModel
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.sim.scenarios import build_scenario


def run_filter(params, spec=None, scenario="periodic_70", noise_kpa=0.3, seed=0,
               config=None):
    inputs = build_scenario(scenario, params)
    plant = apply_to_params(params, spec) if spec else params
    model = BrakeModel(plant, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    p_atm = params.flow.p_atm_pa
    rng = np.random.default_rng(seed)
    measured = np.round((r.chamber_pa - p_atm) / 1e3 + rng.normal(0, noise_kpa, len(r.t_s)), 1)
    est = ChamberEstimator("c", params, config or EstimatorConfig(), inputs.t_s[0], p_atm)
    est.set_inputs_at(inputs.t_s[0], inputs.pedal_force_n[0], inputs.plunger_m[0],
                      inputs.supply_pa[0])
    out = []
    for i in range(1, len(inputs.t_s)):
        out.append(est.update(int(round(inputs.t_s[i] * 1e9)), measured[i]))
        est.set_inputs_at(inputs.t_s[i], inputs.pedal_force_n[i], inputs.plunger_m[i],
                          inputs.supply_pa[i])
    return out, (r.chamber_pa - p_atm) / 1e3


def test_healthy_brake_keeps_nominal_parameters_and_tracks_pressure(params):
    out, truth = run_filter(params)
    last = out[-1]
    assert last.flow_scale == pytest.approx(1.0, abs=0.02)
    assert last.leak_psi_min < 1.0
    tracked = np.array([e.pressure_kpa for e in out])
    assert np.sqrt(np.mean((tracked - truth[1:]) ** 2)) < 0.5
    # innovations are consistent with their predicted variance: mean NIS below the
    # chi-square(1) 99 % bound of a mean over thousands of samples (~1.1), and not zero
    nis = np.array([e.nis for e in out])
    assert 0.01 < nis.mean() < 1.1


@pytest.mark.parametrize("scale", [0.4, 0.6, 0.8])
def test_restricted_flow_is_identified(params, scale):
    # the flow scale differentiated as well (pressure_jac_states 4: every state)
    out, _ = run_filter(params, FaultSpec(flow_area_scale=scale),
                        config=EstimatorConfig(pressure_jac_states=4))
    last = out[-1]
    assert last.flow_scale == pytest.approx(scale, rel=0.03)
    assert last.flow_sigma < 0.02


def test_parameter_observation_fuses_with_the_prior(params):
    """observe() is a Kalman update of the chosen components: two equal-variance measurements
    of the stroke give their mean with sigma / sqrt(2) (prior much wider), and the projection
    keeps the stroke in its physical box."""
    cfg = EstimatorConfig(stroke_prior_sigma_mm=1e3)
    est = ChamberEstimator("c", params, cfg, 0.0, params.flow.p_atm_pa)
    est.observe((2,), np.array([50.0]), np.array([[4.0]]))
    est.observe((2,), np.array([52.0]), np.array([[4.0]]))
    p = est.parameters()
    assert p["stroke_mm"] == pytest.approx(51.0, abs=0.05)
    assert p["stroke_sigma"] == pytest.approx(2.0 / np.sqrt(2.0), rel=0.01)
    est.observe((2,), np.array([500.0]), np.array([[1e-6]]))
    assert est.parameters()["stroke_mm"] == cfg.stroke_max_mm
