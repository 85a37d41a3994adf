"""The per-chamber EKF: consistency on a healthy brake and flow-scale identification.

Push-rod stroke is not tested here because the EKF does not identify it yet: in the
air-content coordinates, the fill delay of a long stroke is explained by a lower flow scale and
a shorter stroke (measured; see docs/estimation.md). Stroke estimation is open work.
"""

from __future__ import annotations

import numpy as np
import pytest

from airbrake_diag.diagnostics.estimator import ChamberEstimator, EstimatorConfig
from airbrake_diag.model import BrakeModel
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.sim.scenarios import build_scenario


def run_filter(params, spec=None, scenario="periodic_70", noise_kpa=0.3, seed=0):
    inputs = build_scenario(scenario, params)
    plant = apply_to_params(params, spec) if spec else params
    model = BrakeModel(plant, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    p_atm = params.flow.p_atm_pa
    rng = np.random.default_rng(seed)
    measured = np.round((r.chamber_pa - p_atm) / 1e3 + rng.normal(0, noise_kpa, len(r.t_s)), 1)
    est = ChamberEstimator("c", params, EstimatorConfig(), inputs.t_s[0], p_atm)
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
    out, _ = run_filter(params, FaultSpec(flow_area_scale=scale))
    last = out[-1]
    assert last.flow_scale == pytest.approx(scale, rel=0.03)
    assert last.flow_sigma < 0.02
