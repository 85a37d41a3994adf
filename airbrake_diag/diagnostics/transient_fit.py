"""Per-application batch fit of push-rod stroke and flow-area scale to the apply transient.

Why a batch fit: in the EKF's sample-by-sample linearisation the fill delay of a long push-rod
stroke is explained, to first order, by a lower flow-area scale (both lengthen the push-out
plateau and the rise after shoe contact through V_o2 / flow scale, docs/estimation.md). Over a
whole apply transient the two separate: the phase-1 volume V_o1 (4.55) fills at a rate set by
the flow scale alone, the push-out plateau (4.56) lasts A_b x_bmax / flow, and the rise after
shoe contact (4.57)-(4.59) has the slope of V_o2 = V_o1 + A_b x_bmax. So the fit runs the
thesis model ((4.15)/(4.17) valve, (4.51)/(4.66) flow, (4.52)-(4.59) chamber, RK4 at the
model's dt) over the recorded inputs of one application from its first control movement, and
adjusts (x_bmax, flow scale) by nonlinear least squares (scipy ``least_squares``, trust region
reflective, bounded) to the measured chamber pressure.

Pure: arrays in, a :class:`TransientFit` out; no I/O and no clock. The covariance is the
Gauss-Newton one, (J^T J)^-1 s^2 with s^2 the residual variance; it describes the noise, not
the model error of a real valve that differs from Table I (the caller adds a floor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from airbrake_diag.model import kernel
from airbrake_diag.model.params import ModelParams


@dataclass(frozen=True)
class TransientFit:
    """Result of one fit.

    stroke_mm, flow_scale : estimates of x_bmax [mm] and the flow-area scale [-].
    cov : 2x2 covariance of (stroke_mm, flow_scale) from the Gauss-Newton normal equations.
    rms_kpa : RMS of the fitted residual [kPa]; n_samples : samples used; n_model_runs : model
    integrations spent (the cost).
    """

    stroke_mm: float
    flow_scale: float
    cov: np.ndarray
    rms_kpa: float
    n_samples: int
    n_model_runs: int

    @property
    def stroke_sigma_mm(self) -> float:
        return float(np.sqrt(max(self.cov[0, 0], 0.0)))

    @property
    def flow_sigma(self) -> float:
        return float(np.sqrt(max(self.cov[1, 1], 0.0)))


class TransientModel:
    """The thesis model over one sampled input series, with stroke and flow as arguments."""

    def __init__(self, params: ModelParams, leak_area_m2: float = 0.0,
                 dt_s: float | None = None) -> None:
        prm = params.kernel_vector()
        prm[kernel.RES_MODE] = 0.0   # the measured supply drives the valve
        prm[kernel.LEAK_A] = leak_area_m2
        self._base = prm
        self._prm = prm.copy()
        self._dt = dt_s if dt_s else params.numerics.dt_s
        self._p_atm = params.flow.p_atm_pa
        self.runs = 0

    def chamber_kpa(self, stroke_mm: float, flow_scale: float, t_s: np.ndarray,
                    force_n: np.ndarray, plunger_m: np.ndarray, supply_pa: np.ndarray,
                    chamber0_pa: float) -> np.ndarray:
        """Chamber pressure [kPa gauge] at ``t_s`` [s] for inputs held between samples
        (pedal force [N], plunger [m], supply [Pa abs]) from ``chamber0_pa`` [Pa abs]."""
        prm = self._prm
        prm[:] = self._base
        prm[kernel.X_BMAX] = stroke_mm * 1e-3
        prm[kernel.FLOW_SCALE] = flow_scale
        kernel.fill_derived(prm)
        state = np.zeros(kernel.N_STATE)
        state[kernel.S_PB] = chamber0_pa
        state[kernel.S_PSD] = chamber0_pa
        state[kernel.S_PRES] = self._p_atm
        out = np.empty((len(t_s), len(kernel.SERIES_COLUMNS)))
        kernel.simulate_series(state, t_s, force_n, plunger_m, supply_pa, self._dt, prm,
                               np.zeros(kernel.N_DIAG), np.zeros(6), out)
        self.runs += 1
        return (out[:, kernel.C_PB] - self._p_atm) * 1e-3


def fit_transient(params: ModelParams, t_s: np.ndarray, force_n: np.ndarray,
                  plunger_m: np.ndarray, supply_pa: np.ndarray, measured_kpa: np.ndarray,
                  x0: tuple[float, float], stroke_bounds_mm: tuple[float, float] = (15.0, 80.0),
                  flow_bounds: tuple[float, float] = (0.05, 1.2),
                  leak_area_m2: float = 0.0, dt_s: float | None = None) -> TransientFit:
    """Fit (x_bmax [mm], flow scale) to one apply transient.

    Parameters
    ----------
    params : the chamber's nominal model parameters (Table I and assumptions).
    t_s : sample times [s], strictly increasing, from just before the first control movement.
    force_n, plunger_m, supply_pa : the inputs at those times [N], [m], [Pa abs] (held).
    measured_kpa : measured chamber pressure at those times [kPa gauge].
    x0 : starting point (stroke [mm], flow scale), e.g. the filter's current estimate.
    leak_area_m2 : the current leak estimate as an area [m^2] (held fixed).
    dt_s : RK4 step [s]; None: the model's (1e-4 s). Measured on snap_100 fits: 5e-4 s gives
        the same stroke and flow scale as 1e-4 s to 0.001 mm / 1e-4, at a quarter of the cost.
    """
    t = np.ascontiguousarray(t_s, dtype=np.float64)
    f = np.ascontiguousarray(force_n, dtype=np.float64)
    x = np.ascontiguousarray(plunger_m, dtype=np.float64)
    ps = np.ascontiguousarray(supply_pa, dtype=np.float64)
    z = np.asarray(measured_kpa, dtype=np.float64)
    if len(t) < 10:
        raise ValueError(f"a transient fit needs at least 10 samples, got {len(t)}")
    lengths = {"t_s": len(t), "force_n": len(f), "plunger_m": len(x), "supply_pa": len(ps),
               "measured_kpa": len(z)}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"a transient fit needs inputs of one length, got {lengths}")
    if not np.all(np.diff(t) > 0.0):
        raise ValueError("a transient fit needs strictly increasing sample times")
    if not all(np.all(np.isfinite(a)) for a in (t, f, x, ps, z)):
        raise ValueError("a transient fit needs finite inputs (no NaN or inf)")
    model = TransientModel(params, leak_area_m2, dt_s)
    p0 = model._p_atm + max(float(z[0]), 0.0) * 1e3

    def residual(theta: np.ndarray) -> np.ndarray:
        return model.chamber_kpa(theta[0], theta[1], t, f, x, ps, p0) - z

    lo = np.array([stroke_bounds_mm[0], flow_bounds[0]])
    hi = np.array([stroke_bounds_mm[1], flow_bounds[1]])
    start = np.clip(np.asarray(x0, dtype=np.float64), lo + 1e-6, hi - 1e-6)
    r = least_squares(residual, x0=start, bounds=(lo, hi), x_scale=np.array([10.0, 0.2]),
                      diff_step=np.array([1e-3, 1e-3]), xtol=1e-6, ftol=1e-8)
    jac = r.jac
    dof = max(len(z) - 2, 1)
    s2 = float(np.sum(r.fun ** 2)) / dof
    cov = np.linalg.pinv(jac.T @ jac) * s2
    return TransientFit(stroke_mm=float(r.x[0]), flow_scale=float(r.x[1]), cov=cov,
                        rms_kpa=float(np.sqrt(np.mean(r.fun ** 2))), n_samples=len(z),
                        n_model_runs=model.runs)
