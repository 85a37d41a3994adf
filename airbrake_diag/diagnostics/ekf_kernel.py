"""Compiled propagation of the estimator state through the thesis model, with its Jacobian.

The estimator state of one chamber is

====  ==========================================================  =============
idx   quantity                                                    unit
====  ==========================================================  =============
0     chamber air content mu = P_b^(1/gamma) V_b(P_b) / mu_ref    - (scaled)
1     leak, as the applied-leakage rate it causes at 90 psig      psi/min
2     push-rod stroke at shoe contact x_bmax                      mm
3     flow-area scale of the valve and line                       -
====  ==========================================================  =============

mu is the kernel's own integration variable (the chamber air mass (4.52) times
R T_o / P_o^((gamma-1)/gamma), see :func:`kernel.rk4_step`). Unlike the pressure, it carries the
push-rod stroke into the measurement: at a given air content, a longer stroke means a larger
chamber after shoe contact and a lower pressure, P_b = (mu / V_o2)^gamma in volume phase 3 of
(4.55), so the fill delay of an out-of-adjustment push rod shows up as an innovation with a
non-zero sensitivity to x_bmax. The parameters are random walks.

Propagation integrates the model over the frame interval for the nominal state and for each
perturbed component (forward finite differences), all in one compiled call.
"""

from __future__ import annotations

from airbrake_diag.model import kernel

N_X = 4
X_MU, X_LEAK, X_STROKE, X_FLOW = range(N_X)

_jit = kernel._jit


@_jit
def apply_estimate(prm_base, prm, x, area_per_rate_m2):
    """Write the parameters of estimate ``x`` into the parameter vector ``prm``."""
    for i in range(prm_base.shape[0]):
        prm[i] = prm_base[i]
    prm[kernel.LEAK_A] = max(x[X_LEAK], 0.0) * area_per_rate_m2
    prm[kernel.X_BMAX] = max(x[X_STROKE], 1.0) * 1e-3
    prm[kernel.FLOW_SCALE] = max(x[X_FLOW], 0.02)
    kernel.fill_derived(prm)


@_jit
def pressure_of(x, mu_ref, prm_base, prm, area_per_rate_m2):
    """Chamber pressure [Pa abs] of estimate ``x``: the measurement function h(x)."""
    apply_estimate(prm_base, prm, x, area_per_rate_m2)
    return kernel._pressure_from_scaled_mass(x[X_MU] * mu_ref, prm)


@_jit
def mu_of_pressure(p_b, x, mu_ref, prm_base, prm, area_per_rate_m2):
    """Scaled air content mu of pressure ``p_b`` [Pa abs] under the parameters of ``x``."""
    apply_estimate(prm_base, prm, x, area_per_rate_m2)
    return kernel._scaled_mass(p_b, prm) / mu_ref


@_jit
def measurement_jacobian(x, mu_ref, prm_base, prm, area_per_rate_m2, eps, h_row):
    """h(x) [kPa gauge] and its row of partial derivatives (forward differences)."""
    p_atm = prm_base[kernel.P_ATM]
    h0 = (pressure_of(x, mu_ref, prm_base, prm, area_per_rate_m2) - p_atm) * 1e-3
    xx = x.copy()
    for j in range(N_X):
        xx[j] = x[j] + eps[j]
        hj = (pressure_of(xx, mu_ref, prm_base, prm, area_per_rate_m2) - p_atm) * 1e-3
        h_row[j] = (hj - h0) / eps[j]
        xx[j] = x[j]
    return h0


@_jit
def propagate(model_state, x, seg_t, seg_in, n_seg, held, t0, t1, dt, prm_base,
              area_per_rate_m2, mu_ref, eps, n_jac, x_out, f_out, work_prm, work_state, diag,
              mass):
    """Integrate estimate ``x`` from ``t0`` to ``t1`` [s] through the input schedule.

    ``model_state`` (the kernel state: valve reference, phases) is advanced with the nominal
    estimate. ``x_out`` receives f(x), ``f_out`` the Jacobian df/dx. Parameters are random
    walks: their rows of the Jacobian are the identity. Only the first ``n_jac`` columns of
    the air-content row are differentiated (one extra integration each); the others are set
    to zero, which makes those parameters "consider" states that the pressure samples do not
    update (the estimator feeds them from per-application measurements instead).
    """
    nominal_state = model_state.copy()
    for j in range(N_X):
        f_out[X_MU, j] = 0.0
    for j in range(-1, n_jac):
        xx = x.copy()
        if j >= 0:
            xx[j] += eps[j]
        apply_estimate(prm_base, work_prm, xx, area_per_rate_m2)
        for i in range(model_state.shape[0]):
            work_state[i] = model_state[i]
        work_state[kernel.S_PB] = kernel._pressure_from_scaled_mass(xx[X_MU] * mu_ref,
                                                                    work_prm)
        h = held.copy()
        kernel.advance_schedule(work_state, seg_t, seg_in, n_seg, h, t0, t1, dt, work_prm,
                                diag, mass)
        mu1 = kernel._scaled_mass(work_state[kernel.S_PB], work_prm) / mu_ref
        if j < 0:
            x_out[X_MU] = mu1
            for k in range(1, N_X):
                x_out[k] = x[k]
            for i in range(model_state.shape[0]):
                nominal_state[i] = work_state[i]
        else:
            f_out[X_MU, j] = (mu1 - x_out[X_MU]) / eps[j]
    for k in range(1, N_X):
        for j in range(N_X):
            f_out[k, j] = 1.0 if k == j else 0.0
    for i in range(model_state.shape[0]):
        model_state[i] = nominal_state[i]
    held[0] = seg_in[n_seg - 1, 0] if n_seg > 0 else held[0]
    held[1] = seg_in[n_seg - 1, 1] if n_seg > 0 else held[1]
    held[2] = seg_in[n_seg - 1, 2] if n_seg > 0 else held[2]
