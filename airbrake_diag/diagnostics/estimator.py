"""Per-chamber extended Kalman filter around the thesis model (filterpy 2.0).

State (see :mod:`airbrake_diag.diagnostics.ekf_kernel`): chamber air content, leak [psi/min
at 90 psig], push-rod stroke at shoe contact [mm], flow-area scale [-]; the last three are
random walks that explain the faults.

Two measurement channels feed the same filter:

* every chamber-pressure sample [kPa gauge] (:meth:`ChamberEstimator.update`): ``predict_x``
  is overridden to integrate the model over the frame interval with the inputs that held
  during it, and sets ``F`` to the finite-difference Jacobian of that integration before
  filterpy propagates the covariance. By default only the air content is differentiated
  (``pressure_jac_states = 1``): the parameters are *consider* states of the sample updates,
  used by the prediction but not corrected by single samples. Reason, measured
  (docs/estimation.md): sample by sample, the fill delay of a long push rod is explained by a
  lower flow scale, and the filter drove a 50.8 mm stroke to its lower bound;
* per-application measurements of the parameters (:meth:`ChamberEstimator.observe`): the
  batch fit of (stroke, flow scale) to the apply transient
  (:mod:`airbrake_diag.diagnostics.transient_fit`) and the applied-leakage rate from the
  reservoir's fall during a held application (:mod:`airbrake_diag.diagnostics.leakage`), each
  with its covariance, through filterpy's ``update`` with their own ``H`` and ``R``.

NIS is computed from ``y`` and ``SI`` (not from ``log_likelihood``, which costs ~70 us). Pure:
time is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from airbrake_diag.diagnostics import ekf_kernel as ek
from airbrake_diag.model import kernel
from airbrake_diag.model.params import ModelParams
from airbrake_diag.sim.faults import leak_area_for_rate_m2


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise model and priors ([estimator] of ``configs/diagnostics.toml``)."""

    measurement_sigma_kpa: float = 0.5
    #: model error of the pressure samples as a fraction of the measured gauge pressure: a
    #: valve whose Table I values differ by 5 % holds a partial application up to ~7 % away
    #: from the model's (4.15) balance (measured, docs/estimation.md); 0 = sensor noise only
    model_error_rel: float = 0.0
    air_content_q_rel_per_sqrt_s: float = 0.05
    air_content_q_floor: float = 0.002
    leak_q_psi_min_per_sqrt_s: float = 0.02
    stroke_q_mm_per_sqrt_s: float = 0.02
    flow_q_per_sqrt_s: float = 0.002
    leak_prior_sigma_psi_min: float = 2.0
    stroke_prior_sigma_mm: float = 8.0
    flow_prior_sigma: float = 0.15
    stroke_prior_mm: float | None = None     # default: the model's x_bmax
    stroke_min_mm: float = 15.0              # a push rod at contact is never shorter
    stroke_max_mm: float = 80.0              # Type-30 long stroke rated 3 in, plus margin
    flow_min: float = 0.05
    flow_max: float = 1.2                    # a valve does not flow much more than new
    leak_max_psi_min: float = 200.0
    pressure_jac_states: int = 1             # 1: parameters are consider states of samples
    dt_s: float | None = 5e-4                # RK4 step of the prediction; None: the model's


@dataclass(frozen=True)
class Estimate:
    """One EKF update. Estimates with their 1-sigma; innovation and NIS of the update."""

    t_ns: int
    chamber_id: str
    pressure_kpa: float
    leak_psi_min: float
    leak_sigma: float
    stroke_mm: float
    stroke_sigma: float
    flow_scale: float
    flow_sigma: float
    innovation_kpa: float
    innovation_var_kpa2: float
    nis: float


class _ModelEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the model integration as the state transition."""

    def __init__(self, owner: ChamberEstimator) -> None:
        super().__init__(dim_x=ek.N_X, dim_z=1)
        self._owner = owner

    def predict_x(self, u=0):  # noqa: ARG002 - filterpy signature
        o = self._owner
        x = np.ascontiguousarray(self.x[:, 0])
        ek.propagate(o.model_state, x, o._pend_t, o._pend_in, o._n_pend, o._held, o._t_s,
                     o._t_next, o._dt, o._prm_base, o._area_per_rate, o._mu_ref, o._eps,
                     o._n_jac, o._x_out, o._f_out, o._work_prm, o._work_state, o._diag, o._mass)
        self.F = o._f_out.copy()
        self.x = o._x_out.reshape(ek.N_X, 1).copy()


class ChamberEstimator:
    """EKF of one chamber, driven by the same frames as the lockstep model."""

    def __init__(self, chamber_id: str, params: ModelParams, config: EstimatorConfig,
                 t0_s: float, chamber_pa: float) -> None:
        self.chamber_id = chamber_id
        self.config = config
        self._prm_base = params.kernel_vector()
        self._p_atm = params.flow.p_atm_pa
        self._dt = config.dt_s if config.dt_s else params.numerics.dt_s
        self._area_per_rate = leak_area_for_rate_m2(params, 1.0)
        self._work_prm = self._prm_base.copy()
        self._mu_ref = float(self._prm_base[kernel.MU_C])
        self.model_state = np.zeros(kernel.N_STATE)
        self.model_state[kernel.S_PB] = chamber_pa
        self.model_state[kernel.S_PSD] = chamber_pa
        self._work_state = self.model_state.copy()
        self._diag = np.zeros(kernel.N_DIAG)
        self._mass = np.zeros(6)
        self._x_out = np.zeros(ek.N_X)
        self._f_out = np.zeros((ek.N_X, ek.N_X))
        self._held = np.zeros(3)
        self._pend_t = np.empty(256)
        self._pend_in = np.empty((256, 3))
        self._n_pend = 0
        self._t_s = float(t0_s)
        self._t_next = float(t0_s)
        stroke0 = (config.stroke_prior_mm if config.stroke_prior_mm is not None
                   else params.chamber.x_bmax_m * 1e3)
        x0 = np.array([0.0, 0.0, stroke0, 1.0])
        x0[ek.X_MU] = ek.mu_of_pressure(chamber_pa, x0, self._mu_ref, self._prm_base,
                                        self._work_prm, self._area_per_rate)
        self._eps = np.array([1e-6, 0.05, 0.05, 1e-3])
        self._n_jac = int(min(max(config.pressure_jac_states, 1), ek.N_X))
        f = _ModelEKF(self)
        f.x = x0.reshape(ek.N_X, 1)
        self._prior_var = np.array([1e-6, config.leak_prior_sigma_psi_min ** 2,
                                    config.stroke_prior_sigma_mm ** 2,
                                    config.flow_prior_sigma ** 2])
        f.P = np.diag(self._prior_var)
        f.R = np.array([[config.measurement_sigma_kpa ** 2]])
        self.ekf = f
        self._h_row = np.zeros(ek.N_X)

    # ------------------------------------------------------------------ inputs
    def set_inputs_at(self, t_s: float, pedal_force_n: float, plunger_m: float,
                      supply_pa: float) -> None:
        """Queue an input change at ``t_s`` [s] (integrated by the next update)."""
        if t_s <= self._t_s and self._n_pend == 0:
            self._held[:] = (pedal_force_n, plunger_m, supply_pa)
            return
        if self._n_pend == len(self._pend_t):
            grow = len(self._pend_t) * 2
            self._pend_t = np.resize(self._pend_t, grow)
            self._pend_in = np.resize(self._pend_in, (grow, 3))
        k = self._n_pend
        self._pend_t[k] = t_s
        self._pend_in[k, 0] = pedal_force_n
        self._pend_in[k, 1] = plunger_m
        self._pend_in[k, 2] = supply_pa
        self._n_pend = k + 1

    def resync(self, t_s: float, chamber_pa: float) -> None:
        """Restart the pressure from a measurement after a gap; parameters are kept."""
        if self._n_pend:
            self._held[:] = self._pend_in[self._n_pend - 1]
            self._n_pend = 0
        self._t_s = float(t_s)
        x = self.ekf.x[:, 0].copy()
        x[ek.X_MU] = ek.mu_of_pressure(chamber_pa, x, self._mu_ref, self._prm_base,
                                       self._work_prm, self._area_per_rate)
        self.ekf.x = x.reshape(ek.N_X, 1)
        self.ekf.P[ek.X_MU, :] = 0.0
        self.ekf.P[:, ek.X_MU] = 0.0
        self.ekf.P[ek.X_MU, ek.X_MU] = 1e-6

    # ------------------------------------------------------------------ update
    def update(self, t_ns: int, measured_kpa: float) -> Estimate:
        """Predict to ``t_ns`` through the queued inputs, then update with the measurement."""
        t_s = t_ns * 1e-9
        f = self.ekf
        span = max(t_s - self._t_s, 0.0)
        self._t_next = max(t_s, self._t_s)
        c = self.config
        mu = max(abs(float(f.x[ek.X_MU, 0])), c.air_content_q_floor)
        f.Q = np.diag([(c.air_content_q_rel_per_sqrt_s * mu) ** 2 * span,
                       c.leak_q_psi_min_per_sqrt_s ** 2 * span,
                       c.stroke_q_mm_per_sqrt_s ** 2 * span,
                       c.flow_q_per_sqrt_s ** 2 * span])
        # only the queued changes up to t belong to this interval
        n_use = int(np.searchsorted(self._pend_t[:self._n_pend], t_s, side="right"))
        n_all = self._n_pend
        self._n_pend = n_use
        f.predict()
        rest = n_all - n_use
        if rest:
            self._pend_t[:rest] = self._pend_t[n_use:n_all]
            self._pend_in[:rest] = self._pend_in[n_use:n_all]
        self._n_pend = rest
        self._t_s = self._t_next
        rel = c.model_error_rel * max(measured_kpa, 0.0)
        f.R[0, 0] = c.measurement_sigma_kpa ** 2 + rel * rel
        f.update(np.array([[measured_kpa]]), self._hjac, self._hx)
        self._project()
        x = f.x[:, 0]
        y = float(f.y[0, 0])
        s = float(f.S[0, 0])
        nis = y * y * float(f.SI[0, 0])
        sig = np.sqrt(np.maximum(np.diag(f.P), 0.0))
        return Estimate(
            t_ns=t_ns, chamber_id=self.chamber_id,
            pressure_kpa=(ek.pressure_of(x, self._mu_ref, self._prm_base, self._work_prm,
                                         self._area_per_rate) - self._p_atm) * 1e-3,
            leak_psi_min=float(x[ek.X_LEAK]), leak_sigma=float(sig[ek.X_LEAK]),
            stroke_mm=float(x[ek.X_STROKE]), stroke_sigma=float(sig[ek.X_STROKE]),
            flow_scale=float(x[ek.X_FLOW]), flow_sigma=float(sig[ek.X_FLOW]),
            innovation_kpa=y, innovation_var_kpa2=s, nis=nis)

    def observe(self, components: tuple[int, ...], z: np.ndarray, r: np.ndarray,
                reset_nis: float | None = None) -> tuple[float, bool]:
        """A direct measurement ``z`` of state ``components`` (indices of
        :mod:`ekf_kernel`, e.g. ``(X_STROKE, X_FLOW)``) with covariance ``r``, such as one
        application's transient fit. Units those of the state.

        Returns (NIS of the measurement against the prediction, whether the components were
        reset). With ``reset_nis``: a measurement further than that from the estimate (NIS)
        is taken as a change of the parameter rather than noise (a random walk's small steps
        cannot follow a jump, such as an adjuster that let go or a brake serviced): those
        components' covariance is set back to the prior before the update.
        """
        f = self.ekf
        idx = list(components)
        h = np.zeros((len(idx), ek.N_X))
        for row, k in enumerate(idx):
            h[row, k] = 1.0
        zc = np.asarray(z, dtype=np.float64).reshape(len(idx), 1)
        rm = np.asarray(r, dtype=np.float64)
        y0 = (zc - h @ f.x).reshape(len(idx))
        nis = float(y0 @ np.linalg.solve(h @ f.P @ h.T + rm, y0))
        reset = reset_nis is not None and nis > reset_nis
        if reset:
            for k in idx:
                f.P[k, :] = 0.0
                f.P[:, k] = 0.0
                f.P[k, k] = self._prior_var[k]
        f.update(zc, lambda _x: h, lambda x: h @ x, R=rm)
        self._project()
        return nis, reset

    def set_parameters(self, components: tuple[int, ...], values: np.ndarray,
                       variances: np.ndarray) -> None:
        """Set parameter states ``components`` (indices of :mod:`ekf_kernel`) to ``values``
        with ``variances`` (units of the state), uncorrelated with the rest: the robust
        combination of several applications' fits replaces what the filter held."""
        f = self.ekf
        x = f.x[:, 0].copy()
        for k, v, var in zip(components, values, variances, strict=True):
            x[k] = float(v)
            f.P[k, :] = 0.0
            f.P[:, k] = 0.0
            f.P[k, k] = float(var)
        f.x = x.reshape(ek.N_X, 1)
        self._project()

    def _project(self) -> None:
        """Keep the random walks in their physical ranges (projection onto the box)."""
        c = self.config
        x = self.ekf.x[:, 0]
        x[ek.X_LEAK] = min(max(x[ek.X_LEAK], 0.0), c.leak_max_psi_min)
        x[ek.X_STROKE] = min(max(x[ek.X_STROKE], c.stroke_min_mm), c.stroke_max_mm)
        x[ek.X_FLOW] = min(max(x[ek.X_FLOW], c.flow_min), c.flow_max)

    def parameters(self) -> dict[str, float]:
        """Current parameter estimates and their 1-sigma: leak [psi/min at 90 psig], stroke
        [mm], flow scale [-]."""
        x = self.ekf.x[:, 0]
        sig = np.sqrt(np.maximum(np.diag(self.ekf.P), 0.0))
        return {"leak_psi_min": float(x[ek.X_LEAK]), "leak_sigma": float(sig[ek.X_LEAK]),
                "stroke_mm": float(x[ek.X_STROKE]), "stroke_sigma": float(sig[ek.X_STROKE]),
                "flow_scale": float(x[ek.X_FLOW]), "flow_sigma": float(sig[ek.X_FLOW])}

    @property
    def leak_area_m2(self) -> float:
        """The leak estimate as an effective area [m^2]."""
        return max(float(self.ekf.x[ek.X_LEAK, 0]), 0.0) * self._area_per_rate

    def _hx(self, x):
        xv = np.ascontiguousarray(x[:, 0])
        return np.array([[(ek.pressure_of(xv, self._mu_ref, self._prm_base, self._work_prm,
                                          self._area_per_rate) - self._p_atm) * 1e-3]])

    def _hjac(self, x):
        xv = np.ascontiguousarray(x[:, 0])
        ek.measurement_jacobian(xv, self._mu_ref, self._prm_base, self._work_prm,
                                self._area_per_rate, self._eps, self._h_row)
        self._h_row[self._n_jac:] = 0.0
        return self._h_row.reshape(1, ek.N_X).copy()
