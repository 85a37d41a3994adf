"""The per-application batch fit of push-rod stroke and flow-area scale (transient_fit).

The plant is the thesis model with a known stroke at shoe contact and flow-area scale, driven
by the FMVSS 121 snap application; its chamber pressure is measured with 0.3 kPa white noise
and the DBC's 0.1 kPa resolution, and the fit sees the same 0.4 s window after the first
control movement as the diagnostics stage.
"""

from __future__ import annotations

import numpy as np
import pytest

from airbrake_diag.diagnostics.transient_fit import fit_transient
from airbrake_diag.model import BrakeModel
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.sim.scenarios import build_scenario

WINDOW = (0.09, 0.50)   # 10 ms before the snap at 0.1 s, then the 0.4 s fit window
DT = 5e-4               # the engine's fit step (configs/diagnostics.toml fit_dt_s)


@pytest.fixture(scope="module")
def snap(params):
    return build_scenario("snap_100", params)


def measured_window(params, inputs, stroke_mm, flow, seed=1, noise_kpa=0.3):
    plant = apply_to_params(params, FaultSpec(pushrod_contact_stroke_m=stroke_mm * 1e-3,
                                              flow_area_scale=flow))
    model = BrakeModel(plant, supply_pa=inputs.supply_pa[0])
    r = model.run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m, inputs.supply_pa)
    rng = np.random.default_rng(seed)
    z = np.round((r.chamber_pa - params.flow.p_atm_pa) / 1e3
                 + rng.normal(0.0, noise_kpa, len(r.t_s)), 1)
    w = (inputs.t_s >= WINDOW[0]) & (inputs.t_s <= WINDOW[1])
    return (inputs.t_s[w], inputs.pedal_force_n[w], inputs.plunger_m[w], inputs.supply_pa[w],
            z[w])


@pytest.mark.parametrize("flow", [0.5, 0.8])
@pytest.mark.parametrize("stroke_mm", [25.4, 44.5, 50.8, 63.5])
def test_stroke_and_flow_scale_are_recovered_from_a_noisy_snap(params, snap, stroke_mm, flow):
    t, f, x, s, z = measured_window(params, snap, stroke_mm, flow)
    fit = fit_transient(params, t, f, x, s, z, (25.4, 1.0), dt_s=DT)
    # far inside the 3.8 mm SAE J1953 indicator tolerance, and the flow to 1 %
    assert fit.stroke_mm == pytest.approx(stroke_mm, abs=0.5)
    assert fit.flow_scale == pytest.approx(flow, abs=0.01)
    # the residual is the sensor noise (0.3 kPa + quantisation), not model error
    assert 0.2 < fit.rms_kpa < 0.4
    # an honest, small uncertainty: positive, below a millimetre, and covering the error
    assert 0.0 < fit.stroke_sigma_mm < 1.0 and 0.0 < fit.flow_sigma < 0.01
    assert abs(fit.stroke_mm - stroke_mm) < 4.0 * fit.stroke_sigma_mm + 0.1
    assert fit.n_samples == len(z) and fit.n_model_runs > 0
    assert fit.cov.shape == (2, 2)


@pytest.mark.parametrize("x0", [(60.0, 0.6), (15.0, 1.2)])
def test_the_fit_does_not_depend_on_where_it_starts(params, snap, x0):
    t, f, x, s, z = measured_window(params, snap, 44.5, 0.8, seed=3)
    fit = fit_transient(params, t, f, x, s, z, x0, dt_s=DT)
    assert fit.stroke_mm == pytest.approx(44.5, abs=0.5)
    assert fit.flow_scale == pytest.approx(0.8, abs=0.01)


def test_estimates_stay_inside_the_bounds(params, snap):
    # a 63.5 mm stroke fitted with the stroke bounded to 50 mm: the bound, never beyond
    t, f, x, s, z = measured_window(params, snap, 63.5, 1.0)
    fit = fit_transient(params, t, f, x, s, z, (25.4, 1.0), stroke_bounds_mm=(15.0, 50.0),
                        dt_s=DT)
    assert 15.0 <= fit.stroke_mm <= 50.0
    assert fit.stroke_mm == pytest.approx(50.0, abs=0.5)
    assert 0.05 <= fit.flow_scale <= 1.2


@pytest.mark.parametrize("n", [0, 1, 9])
def test_too_few_samples_is_a_clear_error(params, snap, n):
    t, f, x, s, z = measured_window(params, snap, 25.4, 1.0)
    with pytest.raises(ValueError, match="at least 10 samples"):
        fit_transient(params, t[:n], f[:n], x[:n], s[:n], z[:n], (25.4, 1.0), dt_s=DT)


def test_measurements_of_another_length_are_a_clear_error(params, snap):
    t, f, x, s, z = measured_window(params, snap, 25.4, 1.0)
    with pytest.raises(ValueError):
        fit_transient(params, t, f, x, s, z[:50], (25.4, 1.0), dt_s=DT)


@pytest.mark.parametrize("short", ["force", "plunger", "supply"])
def test_inputs_of_another_length_are_a_clear_error(params, snap, short):
    t, f, x, s, z = measured_window(params, snap, 25.4, 1.0)
    args = {"force": f, "plunger": x, "supply": s}
    args[short] = args[short][:50].copy()   # its own memory: nothing valid past the end
    with pytest.raises(ValueError, match="length"):
        fit_transient(params, t, args["force"], args["plunger"], args["supply"], z,
                      (25.4, 1.0), dt_s=DT)


def test_times_that_do_not_increase_are_a_clear_error(params, snap):
    t, f, x, s, z = measured_window(params, snap, 25.4, 1.0)
    with pytest.raises(ValueError, match="increasing"):
        fit_transient(params, t[::-1].copy(), f, x, s, z, (25.4, 1.0), dt_s=DT)


def test_non_finite_measurements_are_an_error(params, snap):
    t, f, x, s, z = measured_window(params, snap, 25.4, 1.0)
    z = z.copy()
    z[20] = np.nan
    with pytest.raises(ValueError):
        fit_transient(params, t, f, x, s, z, (25.4, 1.0), dt_s=DT)
