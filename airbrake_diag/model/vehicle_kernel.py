"""Compiled whole-vehicle model: one treadle valve, relay valves, control lines, chambers.

The thesis model of :mod:`airbrake_diag.model.kernel` (one E-7 treadle valve filling one
chamber) generalised to a vehicle topology, in ONE state vector integrated with classical RK4
at dt = 1e-4 s (chapter V). Pure and compiled with numba: no clock, no I/O. Pressures are
absolute [Pa], lengths [m], areas [m^2], masses [kg], times [s]. Equation numbers refer to
chapter IV of S. C. Subramanian's thesis (``shared/thesis.txt``).

Elements
--------
* **Volumes** (rows of ``vp``, layout ``V_*``): brake chambers, (4.55)/(4.58) with their own
  type area, return spring, dead volume (+ hose) and contact stroke, and control lines
  (constant volume, ``V_KIND`` = 1). Each volume is an *output* of exactly one valve.
* **Valves** (rows of ``kp``, layout ``K_*``), evaluated in row order:

  - kind 0, the treadle valve's primary circuit: the force balances (4.15)/(4.17) of
    :func:`kernel.treadle_valve` (secondary circuit off in ``prm``), exactly as the bench;
  - kind 1, a *relay-type piston* piloted by the pressure of another valve's delivery with no
    delay: the treadle's secondary circuit, whose delivery follows the primary (the labelled
    ASSUMPTION of issue 10; its offset is Bendix BW1622's "No. 1 about 4 psi greater than
    No. 2");
  - kind 2, a relay valve piloted by a control line seen through a transport delay.

  The relay-type balance is the quasi-static form of the thesis relay piston (4.35) (apply,
  hold) and (4.37) (exhaust), written in gauge pressures like the secondary circuit of the
  bench kernel: control pressure on top of the piston, delivery underneath, inlet travel
  x_st (4.24)-(4.27), an offset preload, and for kind 2 a crack pressure below which the
  piston does not reach the inlet valve::

      K_app x_in = (P_c - P_d) A - F_off  - K_app x_st     (inlet opening, open if > 0)
      K_ex  x_ex = (P_d - P_c) A - F_ex                     (exhaust opening, open if > 0)

  Openings are bounded by a lift (as the treadle's) and give curtain areas 2 pi r x (4.51).
* **Supply of a valve**: the regulated supply input, or (``K_V_RES`` > 0) the valve's own
  reservoir, an isothermal ideal-gas tank (4.42) charged from the supply input through an
  orifice ``K_A_CHG`` by (4.66).

Flow into a volume ``o`` fed by valve ``v`` is (4.66) through the valve's opening times the
volume's own line factor: inlet f(P_o, A_in,v s_o) from the valve's supply, exhaust
f(P_o, A_ex,v s_o) to atmosphere, leak f(P_o, A_leak,o) to atmosphere, with
s_o = line factor of the valve x the volume's restriction. Each output has its own line (the
bench calibration shows the line, not the seat, limits the flow: the line factor is 0.065),
so a restricted hose slows its own chamber only. A valve with one output is exactly the
bench: one orifice from the supply, the seat's curtain area times the line factor (the bench
calibration lumps seat, port and line into it). A valve with several outputs fills a massless
delivery junction through its bare seat and each output through its own hose, the line's
area at full lift (2 pi r x_max times the line factor and the output's restriction); the
junction pressure balances the flows (:func:`junction_pressure`). So a larger or restricted
chamber fills through its own hose, and outputs at hold equalise through the junction. The
delivery pressure P_d in a valve's balance is the mean pressure of its outputs (for the
bench's single chamber, the chamber pressure itself).

Numerics (as in the bench kernel, see its docstring): (4.65) in conservative mass form with
the chamber air mass as the RK4 variable, the isentropic temperature reference of each volume
fixed over a step from its valve's phase at the start of the step, every stage clamped to the
physically reachable interval [min(P_atm, P), max(P_supply, P)], inputs held over a step.
A relay's control pressure is the control-line pressure ``K_DELAY`` dt earlier, constant over
a step: a transport delay kept on the dt grid of integrated time, so the remainder step that
lands on a requested time (a frame's) adds to the history only with the other remainders,
one entry per whole dt (:func:`rk4_step`); the delay is exact to within one dt.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from airbrake_diag.model.kernel import (
    C_D,
    CHOKED,
    CRIT,
    GAMMA,
    P_ATM,
    PHASE_EXHAUST,
    PHASE_HOLD,
    R_GAS,
    T_ATM,
    T_O,
    T_RES,
    _bounded,
    _clamp,
    _nozzle,
    _phase,
    treadle_valve,
)

#: Columns of the volume table ``vp`` (one row per chamber or control line).
VOLUME_COLUMNS = (
    "a_b_m2", "k_b_n_per_m", "f_kbi_n", "v_o1_m3", "x_bmax_m", "leak_area_m2",
    "flow_area_scale", "valve", "kind",
    # derived by fill_volume_derived
    "p_t_pa", "p_c_pa", "mu_t", "mu_c",
)
(V_AB, V_KB, V_FKBI, V_VO1, V_XBMAX, V_LEAK, V_SCALE, V_VALVE, V_KIND,
 V_PT, V_PC, V_MUT, V_MUC) = range(len(VOLUME_COLUMNS))
N_VCOL = len(VOLUME_COLUMNS)
VOLUME_CHAMBER, VOLUME_LINE = 0, 1

#: Columns of the valve table ``kp`` (row 0 is the treadle's primary circuit).
VALVE_COLUMNS = (
    "kind", "r_in_m", "r_ex_m", "lift_in_max_m", "lift_ex_max_m", "line_area_factor",
    "piston_area_m2", "k_apply_n_per_m", "k_exhaust_n_per_m", "x_st_m", "f_offset_n",
    "f_exhaust_n", "crack_pa", "control", "delay_steps", "reservoir_volume_m3",
    "charge_area_m2",
)
(K_KIND, K_RIN, K_REX, K_LIN, K_LEX, K_AFAC, K_APIST, K_KAPP, K_KEX, K_XST, K_FOFF, K_FEX,
 K_CRACK, K_CTRL, K_DELAY, K_VRES, K_ACHG) = range(len(VALVE_COLUMNS))
N_KCOL = len(VALVE_COLUMNS)
VALVE_TREADLE, VALVE_FOLLOWER, VALVE_RELAY = 0, 1, 2

#: Discrete state ``disc``: x_pe reference of (4.17) [m], history head, the time [s] integrated
#: since the history's last entry (partial steps add up to one), then one phase per valve,
#: then one junction pressure [Pa abs] per valve (the warm start of the next step's root).
D_XPE, D_HEAD, D_ACC, D_PHASE0 = 0, 1, 2, 3

#: Rows of the per-volume flow diagnostics ``vflow`` [kg/s], RK4-weighted step means.
F_IN, F_EX, F_LEAK = 0, 1, 2

_jit = numba.njit(cache=True, fastmath=False, nogil=True)
#: The per-stage functions are inlined into the step at numba's IR level: as calls, each
#: passes a dozen arrays whose reference counts numba raises and lowers (atomic operations)
#: on every call, which tripled the cost of a one-chamber step.
_jit_inline = numba.njit(cache=True, fastmath=False, nogil=True, inline="always")


@_jit
def fill_volume_derived(vp, p_atm, gamma):
    """Fill the derived columns of the volume table in place: push-out pressure P_t and
    contact pressure (4.55)/(4.58), and the scaled masses at both (see :func:`scaled_mass`)."""
    for o in range(vp.shape[0]):
        if vp[o, V_KIND] == VOLUME_LINE or vp[o, V_AB] <= 0.0:
            vp[o, V_PT] = np.inf
            vp[o, V_PC] = np.inf
            vp[o, V_MUT] = np.inf
            vp[o, V_MUC] = np.inf
            continue
        a_b = vp[o, V_AB]
        p_t = p_atm + vp[o, V_FKBI] / a_b
        p_c = p_t + vp[o, V_KB] * vp[o, V_XBMAX] / a_b
        vp[o, V_PT] = p_t
        vp[o, V_PC] = p_c
        vp[o, V_MUT] = p_t ** (1.0 / gamma) * vp[o, V_VO1]
        vp[o, V_MUC] = p_c ** (1.0 / gamma) * (vp[o, V_VO1] + a_b * vp[o, V_XBMAX])
    return vp


@_jit
def pushrod_stroke(p, vp, o, p_atm):
    """Push-rod stroke x_b [m] of volume ``o`` at pressure ``p`` [Pa abs], (4.58), bounded to
    [0, x_bmax]; 0 for a control line."""
    if vp[o, V_KIND] == VOLUME_LINE:
        return 0.0
    x = ((p - p_atm) * vp[o, V_AB] - vp[o, V_FKBI]) / vp[o, V_KB]
    if x < 0.0:
        return 0.0
    if x > vp[o, V_XBMAX]:
        return vp[o, V_XBMAX]
    return x


@_jit
def volume_m3(p, vp, o, p_atm):
    """Gas volume [m^3] of volume ``o`` at pressure ``p``: (4.55)/(4.67) for a chamber."""
    return vp[o, V_VO1] + vp[o, V_AB] * pushrod_stroke(p, vp, o, p_atm)


@_jit
def scaled_mass(p, vp, o, p_atm, gamma):
    """mu = P^(1/gamma) V(P): the air mass (4.52) times R T_o / P_o^((gamma-1)/gamma)."""
    return p ** (1.0 / gamma) * volume_m3(p, vp, o, p_atm)


@_jit
def pressure_from_scaled_mass(c, vp, o, gamma):
    """Inverse of :func:`scaled_mass` [Pa abs]: closed form in volume phases 1 and 3 of (4.55)
    (and for a line), safeguarded Newton in phase 2 (as
    :func:`kernel.chamber_pressure_from_mass`)."""
    if c <= 0.0:
        return 0.0
    v_o1 = vp[o, V_VO1]
    if c <= vp[o, V_MUT]:
        return (c / v_o1) ** gamma
    a_b = vp[o, V_AB]
    if c >= vp[o, V_MUC]:
        return (c / (v_o1 + a_b * vp[o, V_XBMAX])) ** gamma
    inv_g = 1.0 / gamma
    p_t = vp[o, V_PT]
    p_c = vp[o, V_PC]
    mu_t = vp[o, V_MUT]
    mu_c = vp[o, V_MUC]
    slope = a_b * a_b / vp[o, V_KB]
    lo = p_t
    hi = p_c
    p = p_t + (p_c - p_t) * (c - mu_t) / (mu_c - mu_t)
    for _ in range(50):
        pw = p ** inv_g
        v = v_o1 + slope * (p - p_t)
        h = pw * v - c
        if h == 0.0:
            return p
        if h > 0.0:
            hi = p
        else:
            lo = p
        p_new = p - h / (pw * v * inv_g / p + pw * slope)
        if abs(p_new - p) <= 1e-12 * p:
            return p_new
        if p_new <= lo or p_new >= hi:
            p_new = 0.5 * (lo + hi)
        p = p_new
    return p


@_jit_inline
def relay_piston(p_c, p_d, kp, v, p_atm):
    """Unbounded (inlet, exhaust) openings [m] of a relay-type piston, (4.35)/(4.37) gauge form.

    ``p_c`` control pressure above the piston, ``p_d`` delivery under it [Pa abs]. A relay
    valve (kind 2) below its crack pressure keeps the inlet shut (its piston does not reach the
    inlet valve); a negative opening is a closed port.
    """
    area = kp[v, K_APIST]
    x_in = ((p_c - p_d) * area - kp[v, K_FOFF]) / kp[v, K_KAPP] - kp[v, K_XST]
    if kp[v, K_KIND] == VALVE_RELAY and p_c - p_atm < kp[v, K_CRACK]:
        x_in = -1.0
    x_ex = ((p_d - p_c) * area - kp[v, K_FEX]) / kp[v, K_KEX]
    return x_in, x_ex


@_jit_inline
def _delivery_means(p, out_ptr, out_idx, pd):
    for v in range(pd.shape[0]):
        s = 0.0
        a = out_ptr[v]
        b = out_ptr[v + 1]
        for j in range(a, b):
            s += p[out_idx[j]]
        pd[v] = s / (b - a) if b > a else 0.0


@_jit_inline
def valve_openings(p, p_res, p_sup, f_p, x_p, x_pe_ref, ctrl, prm, kp, out_ptr, out_idx,
                   pd, ps, x_in, x_ex):
    """Delivery pressure (mean of outputs), supply and unbounded openings of every valve."""
    p_atm = prm[P_ATM]
    _delivery_means(p, out_ptr, out_idx, pd)
    for v in range(kp.shape[0]):
        ps[v] = p_res[v] if kp[v, K_VRES] > 0.0 else p_sup
        kind = kp[v, K_KIND]
        if kind == VALVE_TREADLE:
            a, b, _c, _d, _e = treadle_valve(pd[v], pd[v], ps[v], f_p, x_p, x_pe_ref, prm)
            x_in[v] = a
            x_ex[v] = b
        else:
            if kind == VALVE_FOLLOWER:
                p_c = pd[int(kp[v, K_CTRL])]
            else:
                p_c = ctrl[v]
            a, b = relay_piston(p_c, pd[v], kp, v, p_atm)
            x_in[v] = a
            x_ex[v] = b


@_jit_inline
def _junction_net(pj, p, a, b, out_idx, vp, hose_full, ps_v, area_in, area_ex, prm):
    """Net mass flow [kg/s] into a valve's (massless) delivery junction at pressure ``pj``:
    (4.66) in from the supply through the inlet seat and out through the exhaust seat, minus
    what the outputs' hoses take."""
    c_d = prm[C_D]
    gamma = prm[GAMMA]
    r_gas = prm[R_GAS]
    crit = prm[CRIT]
    choked = prm[CHOKED]
    t_o = prm[T_O]
    net = (_nozzle(pj, ps_v, t_o, area_in, c_d, gamma, r_gas, crit, choked)
           + _nozzle(pj, prm[P_ATM], prm[T_ATM], area_ex, c_d, gamma, r_gas, crit, choked))
    for j in range(a, b):
        o = out_idx[j]
        net -= _nozzle(p[o], pj, t_o, hose_full * vp[o, V_SCALE], c_d, gamma, r_gas, crit,
                       choked)
    return net


#: Width [Pa] to which :func:`junction_pressure` brackets the junction pressure. The flows
#: are booked so that the junction passes on exactly what it receives whatever this width
#: (see :func:`stage_flows`): it bounds a pressure error, not a mass error.
JUNCTION_ATOL_PA = 0.5
#: First step [Pa] of the bracket search from the warm start (then x4 per step): about what
#: the junction moves in half an RK4 step of a fast application.
JUNCTION_STEP_PA = 20.0


@_jit_inline
def junction_pressure(p, a, b, out_idx, vp, hose_full, ps_v, area_in, area_ex, prm, x0):
    """Pressure [Pa abs] of a valve's delivery junction: the root of :func:`_junction_net`.

    The net inflow falls strictly as the junction pressure rises, so the root is unique and
    lies between the lowest and highest of the outputs' pressures, the supply (inlet open) and
    atmosphere (exhaust open). Searched from the warm start ``x0`` (the last stage's root)
    with a growing step until the sign changes, then narrowed by the Illinois variant of
    regula falsi (safe against the square-root slope of (4.66) at equal pressures) to
    :data:`JUNCTION_ATOL_PA`.
    """
    lo = p[out_idx[a]]
    hi = lo
    for j in range(a, b):
        lo = min(lo, p[out_idx[j]])
        hi = max(hi, p[out_idx[j]])
    if area_in > 0.0:
        lo = min(lo, ps_v)
        hi = max(hi, ps_v)
    if area_ex > 0.0:
        lo = min(lo, prm[P_ATM])
        hi = max(hi, prm[P_ATM])
    if hi - lo <= JUNCTION_ATOL_PA:
        return 0.5 * (lo + hi)
    x = min(max(x0, lo), hi)
    gx = _junction_net(x, p, a, b, out_idx, vp, hose_full, ps_v, area_in, area_ex, prm)
    if gx == 0.0:
        return x
    step = JUNCTION_STEP_PA
    # grow a bracket from the warm start towards the root (up while the net inflow is > 0)
    while True:
        if gx > 0.0:
            y = min(x + step, hi)
        else:
            y = max(x - step, lo)
        gy = _junction_net(y, p, a, b, out_idx, vp, hose_full, ps_v, area_in, area_ex, prm)
        if gy == 0.0:
            return y
        if (gy > 0.0) != (gx > 0.0):
            break
        if y == hi or y == lo:
            return y  # the root is at the bound (to round-off)
        x = y
        gx = gy
        step *= 4.0
    if x < y:
        lo, g_lo, hi, g_hi = x, gx, y, gy
    else:
        lo, g_lo, hi, g_hi = y, gy, x, gx
    side = 0
    z = 0.5 * (lo + hi)
    for _ in range(100):
        if hi - lo <= JUNCTION_ATOL_PA:
            break
        z = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        if not lo < z < hi:
            z = 0.5 * (lo + hi)
        gz = _junction_net(z, p, a, b, out_idx, vp, hose_full, ps_v, area_in, area_ex, prm)
        if gz == 0.0:
            return z
        if gz > 0.0:
            lo = z
            g_lo = gz
            if side == 1:
                g_hi *= 0.5
            side = 1
        else:
            hi = z
            g_hi = gz
            if side == -1:
                g_lo *= 0.5
            side = -1
    return z


@_jit_inline
def stage_flows(p, p_res, p_sup, f_p, x_p, x_pe_ref, ctrl, prm, vp, kp, out_ptr, out_idx,
                wk, kv, kr, vflow, kflow):
    """Net mass flows [kg/s] into every volume (``kv``) and reservoir (``kr``) at one stage.

    ``vflow[F_IN/F_EX/F_LEAK, o]`` receive the port flows of each volume (positive into it),
    ``kflow[0, v]`` a valve's charge flow into its reservoir, ``kflow[1, v]`` its bounded inlet
    lift, ``kflow[2, v]`` its bounded exhaust lift and ``kflow[3, v]`` the flow its inlet takes
    from its supply. ``wk`` is a work array (5, n_valve); ``wk[4]`` ends holding each valve's
    junction pressure (its mean output pressure for a single-output valve).

    A valve with one output feeds it as the bench kernel does: one orifice, the seat's curtain
    area times the line factor (4.51). A valve with several outputs fills a massless delivery
    junction through the bare seat (2 pi r x, (4.51)) and each output through its own hose
    (the line's area at full lift, 2 pi r x_max times the line factor and the output's
    restriction): the junction pressure balances the flows (:func:`junction_pressure`).
    """
    pd = wk[0]
    ps = wk[1]
    x_in = wk[2]
    x_ex = wk[3]
    pj = wk[4]
    valve_openings(p, p_res, p_sup, f_p, x_p, x_pe_ref, ctrl, prm, kp, out_ptr, out_idx,
                   pd, ps, x_in, x_ex)
    c_d = prm[C_D]
    gamma = prm[GAMMA]
    r_gas = prm[R_GAS]
    crit = prm[CRIT]
    choked = prm[CHOKED]
    p_atm = prm[P_ATM]
    t_o = prm[T_O]
    t_atm = prm[T_ATM]
    two_pi = 2.0 * math.pi
    for v in range(kp.shape[0]):
        lift_in = _bounded(x_in[v], kp[v, K_LIN])
        lift_ex = 0.0 if lift_in > 0.0 else _bounded(x_ex[v], kp[v, K_LEX])
        kflow[1, v] = lift_in
        kflow[2, v] = lift_ex
        kr[v] = 0.0
        kflow[0, v] = 0.0
        if kp[v, K_VRES] > 0.0:
            m_chg = _nozzle(p_res[v], p_sup, t_o, kp[v, K_ACHG], c_d, gamma, r_gas, crit,
                            choked)
            kflow[0, v] = m_chg
            kr[v] = m_chg
        a = out_ptr[v]
        b = out_ptr[v + 1]
        m_valve = 0.0
        if b - a == 1:
            o = out_idx[a]
            area_scale = two_pi * kp[v, K_AFAC] * vp[o, V_SCALE]
            m_in = _nozzle(p[o], ps[v], t_o, area_scale * kp[v, K_RIN] * lift_in, c_d, gamma,
                           r_gas, crit, choked)
            m_ex = _nozzle(p[o], p_atm, t_atm, area_scale * kp[v, K_REX] * lift_ex, c_d,
                           gamma, r_gas, crit, choked)
            vflow[F_IN, o] = m_in
            vflow[F_EX, o] = m_ex
            kv[o] = m_in + m_ex
            m_valve = m_in
            pj[v] = p[o]
        elif b - a > 1:
            area_in = two_pi * kp[v, K_RIN] * lift_in
            area_ex = two_pi * kp[v, K_REX] * lift_ex
            hose_full = two_pi * kp[v, K_AFAC] * kp[v, K_RIN] * kp[v, K_LIN]
            x = junction_pressure(p, a, b, out_idx, vp, hose_full, ps[v], area_in, area_ex,
                                  prm, pj[v])
            pj[v] = x
            total = 0.0
            a_sum = 0.0
            for j in range(a, b):
                o = out_idx[j]
                m = _nozzle(p[o], x, t_o, hose_full * vp[o, V_SCALE], c_d, gamma, r_gas,
                            crit, choked)
                kv[o] = m
                total += m
                a_sum += vp[o, V_SCALE]
            # book the seats so that the junction passes on exactly what it receives: the open
            # seat carries the hoses' total; at hold the residual of the root goes back to the
            # hoses in proportion to their areas
            if lift_in > 0.0:
                m_valve = total
            elif lift_ex <= 0.0:
                for j in range(a, b):
                    o = out_idx[j]
                    kv[o] -= total * vp[o, V_SCALE] / a_sum
            for j in range(a, b):
                o = out_idx[j]
                m = kv[o]
                vflow[F_IN, o] = m if m > 0.0 else 0.0
                vflow[F_EX, o] = m if m < 0.0 else 0.0
        kflow[3, v] = m_valve
        if kp[v, K_VRES] > 0.0:
            kr[v] -= m_valve
    for o in range(vp.shape[0]):
        m_leak = _nozzle(p[o], p_atm, t_atm, vp[o, V_LEAK], c_d, gamma, r_gas, crit, choked)
        vflow[F_LEAK, o] = m_leak
        kv[o] += m_leak


#: Row count of the per-volume work array of :func:`rk4_step`.
N_WORK_V = 11
#: Row count of the per-valve work array of :func:`rk4_step`.
N_WORK_K = 14


@_jit_inline
def rk4_step(p, p_res, disc, hist, f_p, x_p, p_sup, dt, prm, vp, kp, out_ptr, out_idx,
             vflow, kflow, wv, wk, dt_grid):
    """Advance the vehicle in place by one classical RK4 step of ``dt`` [s], inputs held.

    The control lines' history takes an entry each time the integrated time completes a step
    of ``dt_grid`` [s] (the model's dt; ``dt`` <= it): a whole step adds one, partial steps
    (a frame between grid steps) add one when they sum to a whole, so a delay of ``K_DELAY``
    entries is that many dt of time whatever the frame times. (Counting every partial step as
    an entry shortened it: frames 0.1, 0.11 and 0.12 ms after each input sample, as the
    simulator's, made 12 entries per ms at 1 kHz, a 20 ms delay 16.7 ms.)

    ``p`` volume pressures, ``p_res`` valve reservoir pressures [Pa abs], ``disc`` discrete
    state (``D_*``), ``hist`` control-line history (n_valve, L). ``vflow`` (3, n_vol) and
    ``kflow`` (4, n_valve) end holding the RK4-weighted (1, 2, 2, 1)/6 means of the stage
    flows, so that a flow times ``dt`` is the mass that crossed the port in the step.
    ``wv`` (N_WORK_V, n_vol) and ``wk`` (N_WORK_K, n_valve) are work arrays.
    """
    n_vol = vp.shape[0]
    n_k = kp.shape[0]
    p_atm = prm[P_ATM]
    gamma = prm[GAMMA]
    kexp = (gamma - 1.0) / gamma
    r_gas = prm[R_GAS]
    p0 = wv[0]
    mu0 = wv[1]
    sc = wv[2]
    lo = wv[3]
    hi = wv[4]
    kv = wv[5]
    acc = wv[6]
    f_in_acc = wv[7]
    f_ex_acc = wv[8]
    f_lk_acc = wv[9]
    p_stage = wv[10]
    pr0 = wk[5]
    kr = wk[6]
    accr = wk[7]
    krk = wk[8]
    ctrl = wk[9]
    lin_acc = wk[10]
    lex_acc = wk[11]
    pr_stage = wk[12]
    vin_acc = wk[13]
    head = int(disc[D_HEAD])
    L = hist.shape[1]
    for v in range(n_k):
        d = int(kp[v, K_DELAY])
        ctrl[v] = hist[v, (head - d) % L] if kp[v, K_KIND] == VALVE_RELAY else 0.0
    x_pe = disc[D_XPE]
    for v in range(n_k):
        wk[4, v] = disc[D_PHASE0 + n_k + v]
    # step start: openings fix each volume's thermal reference and the clamps
    valve_openings(p, p_res, p_sup, f_p, x_p, x_pe, ctrl, prm, kp, out_ptr, out_idx,
                   wk[0], wk[1], wk[2], wk[3])
    for o in range(n_vol):
        v = int(vp[o, V_VALVE])
        ps_o = wk[1, v]
        exhausting = wk[2, v] <= 0.0 and wk[3, v] > 0.0
        if exhausting:
            po = p_atm
            to = prm[T_ATM]
        else:
            po = ps_o
            to = prm[T_O]
        sc[o] = r_gas * to / po ** kexp
        p0[o] = p[o]
        mu0[o] = scaled_mass(p[o], vp, o, p_atm, gamma)
        lo[o] = min(p_atm, p[o])
        hi[o] = max(ps_o, p[o])
        acc[o] = 0.0
        f_in_acc[o] = 0.0
        f_ex_acc[o] = 0.0
        f_lk_acc[o] = 0.0
    for v in range(n_k):
        pr0[v] = p_res[v]
        accr[v] = 0.0
        krk[v] = 0.0
        lin_acc[v] = 0.0
        lex_acc[v] = 0.0
        vin_acc[v] = 0.0
    for stage in range(4):
        if stage == 0:
            h = 0.0
            w = 1.0
        elif stage < 3:
            h = 0.5 * dt
            w = 2.0
        else:
            h = dt
            w = 1.0
        for o in range(n_vol):
            if stage == 0:
                p_stage[o] = p0[o]
            else:
                p_stage[o] = _clamp(pressure_from_scaled_mass(mu0[o] + h * sc[o] * kv[o],
                                                              vp, o, gamma), lo[o], hi[o])
        for v in range(n_k):
            if stage == 0 or kp[v, K_VRES] <= 0.0:
                pr_stage[v] = pr0[v]
            else:
                krr = r_gas * prm[T_RES] / kp[v, K_VRES]
                pr_stage[v] = _clamp(pr0[v] + h * krr * kr[v], min(p_atm, pr0[v]),
                                     max(p_sup, pr0[v]))
        stage_flows(p_stage, pr_stage, p_sup, f_p, x_p, x_pe, ctrl, prm, vp, kp, out_ptr,
                    out_idx, wk, kv, kr, vflow, kflow)
        for o in range(n_vol):
            acc[o] += w * kv[o]
            f_in_acc[o] += w * vflow[F_IN, o]
            f_ex_acc[o] += w * vflow[F_EX, o]
            f_lk_acc[o] += w * vflow[F_LEAK, o]
        for v in range(n_k):
            accr[v] += w * kr[v]
            krk[v] += w * kflow[0, v]
            lin_acc[v] += w * kflow[1, v]
            lex_acc[v] += w * kflow[2, v]
            vin_acc[v] += w * kflow[3, v]
    for o in range(n_vol):
        vflow[F_IN, o] = f_in_acc[o] / 6.0
        vflow[F_EX, o] = f_ex_acc[o] / 6.0
        vflow[F_LEAK, o] = f_lk_acc[o] / 6.0
        p[o] = _clamp(pressure_from_scaled_mass(mu0[o] + dt / 6.0 * sc[o] * acc[o], vp, o,
                                                gamma), lo[o], hi[o])
    for v in range(n_k):
        kflow[0, v] = krk[v] / 6.0
        kflow[1, v] = lin_acc[v] / 6.0
        kflow[2, v] = lex_acc[v] / 6.0
        kflow[3, v] = vin_acc[v] / 6.0
        if kp[v, K_VRES] > 0.0:
            krr = r_gas * prm[T_RES] / kp[v, K_VRES]
            p_res[v] = _clamp(pr0[v] + dt / 6.0 * krr * accr[v], min(p_atm, pr0[v]),
                              max(p_sup, pr0[v]))
    # discrete states from the end-of-step pressures
    valve_openings(p, p_res, p_sup, f_p, x_p, x_pe, ctrl, prm, kp, out_ptr, out_idx,
                   wk[0], wk[1], wk[2], wk[3])
    for v in range(n_k):
        ph = _phase(wk[2, v], wk[3, v])
        disc[D_PHASE0 + v] = ph
        if v == 0 and ph != PHASE_EXHAUST:
            disc[D_XPE] = x_p
    for v in range(n_k):
        disc[D_PHASE0 + n_k + v] = wk[4, v]
    acc_t = disc[D_ACC] + dt
    if acc_t >= dt_grid * (1.0 - 1e-9):
        disc[D_ACC] = acc_t - dt_grid
        head = (head + 1) % L
        disc[D_HEAD] = head
        for v in range(n_k):
            if kp[v, K_KIND] == VALVE_RELAY:
                hist[v, head] = p[int(kp[v, K_CTRL])]
    else:
        disc[D_ACC] = acc_t


@_jit
def advance(p, p_res, disc, hist, f_p, x_p, p_sup, t_span, dt, prm, vp, kp, out_ptr,
            out_idx, vflow, kflow, mass):
    """Advance by ``t_span`` [s] in RK4 steps of ``dt`` with inputs held, plus one shorter step
    for the remainder (as :func:`kernel.advance`). ``mass`` (4, n) accumulates the port masses
    [kg]: rows inlet, exhaust, leak per volume (n >= n_vol) and row 3 the reservoir charge per
    valve. Returns the number of steps. (:func:`advance_ramp` with the inputs held and no
    records.)"""
    none1 = np.empty(0)
    none2 = np.empty((0, 0))
    steps, _ = advance_ramp(p, p_res, disc, hist, f_p, f_p, x_p, x_p, p_sup, p_sup, t_span,
                            dt, prm, vp, kp, out_ptr, out_idx, vflow, kflow, mass, 0.0, 0,
                            none1, none2, none2, none2, none2, none2, none2)
    return steps


@_jit
def advance_ramp(p, p_res, disc, hist, f0, f1, x0, x1, ps0, ps1, t_span, dt, prm, vp, kp,
                 out_ptr, out_idx, vflow, kflow, mass, t_start, rec_every, rec_t, rec_pj,
                 rec_ps, rec_ph, rec_p, rec_lift, rec_ctrl):
    """As :func:`advance`, with the inputs linear over the span (first-order hold) instead of
    held: from (F_p, x_p, P_s) = (f0, x0, ps0) at the start to (f1, x1, ps1) at the end, each
    RK4 step seeing the inputs at its midpoint (second order, as the RK4 step itself). Inputs
    sampled at 100 Hz and held lag the truth by half a period on every ramp (a 5 ms lag is
    several kPa on a snap application); interpolated they do not. f1 = f0 etc. holds them.

    Every ``rec_every`` steps and after the last (``rec_every`` > 0), row k of the records
    receives the time [s] (from ``t_start``), and per valve its delivery junction pressure
    (its output's pressure for a valve with one output), supply [Pa abs] and phase, every
    volume's pressure (``rec_p``, n_vol columns) and per valve the step's mean bounded inlet
    and exhaust lifts [m] (``rec_lift``, 2 n_valve columns) and the pressure piloting it
    (``rec_ctrl``: a relay's delayed control-line pressure, a follower's pilot delivery
    mean; the treadle's: nan): what a chamber's own fit needs to see its feed finer than
    the frames (:func:`simulate_feed`). Rows available must be >= steps // rec_every + 1.
    Returns (steps, records written).
    """
    n_full = int(math.floor(t_span / dt + 1e-9))
    rem = t_span - n_full * dt
    n_vol = vp.shape[0]
    n_k = kp.shape[0]
    wv = np.empty((N_WORK_V, n_vol))
    wk = np.empty((N_WORK_K, n_k))
    steps = 0
    n_rec = 0
    tau = 0.0
    for i in range(n_full + 1):
        h = dt
        if i == n_full:
            if rem <= 1e-9 * dt:
                break
            h = rem
        w = (tau + 0.5 * h) / t_span
        rk4_step(p, p_res, disc, hist, f0 + w * (f1 - f0), x0 + w * (x1 - x0),
                 ps0 + w * (ps1 - ps0), h, prm, vp, kp, out_ptr, out_idx, vflow, kflow, wv, wk,
                 dt)
        tau += h
        for o in range(n_vol):
            mass[0, o] += vflow[F_IN, o] * h
            mass[1, o] += vflow[F_EX, o] * h
            mass[2, o] += vflow[F_LEAK, o] * h
        for v in range(n_k):
            mass[3, v] += kflow[0, v] * h
            mass[4, v] += kflow[3, v] * h
        steps += 1
        last = i == n_full or (i == n_full - 1 and rem <= 1e-9 * dt)
        if rec_every > 0 and (steps % rec_every == 0 or last):
            rec_t[n_rec] = t_start + tau
            for v in range(n_k):
                a = out_ptr[v]
                if out_ptr[v + 1] - a == 1:
                    rec_pj[n_rec, v] = p[out_idx[a]]
                else:
                    rec_pj[n_rec, v] = disc[D_PHASE0 + n_k + v]
                rec_ps[n_rec, v] = p_res[v] if kp[v, K_VRES] > 0.0 else ps0 + (ps1 - ps0) * (
                    tau / t_span)
                rec_ph[n_rec, v] = disc[D_PHASE0 + v]
                rec_lift[n_rec, v] = kflow[1, v]
                rec_lift[n_rec, n_k + v] = kflow[2, v]
                kind = kp[v, K_KIND]
                if kind == VALVE_RELAY:
                    L = hist.shape[1]
                    hd = int(disc[D_HEAD])
                    rec_ctrl[n_rec, v] = hist[v, (hd - int(kp[v, K_DELAY])) % L]
                elif kind == VALVE_FOLLOWER:
                    c = int(kp[v, K_CTRL])
                    sm = 0.0
                    for jj in range(out_ptr[c], out_ptr[c + 1]):
                        sm += p[out_idx[jj]]
                    rec_ctrl[n_rec, v] = sm / max(out_ptr[c + 1] - out_ptr[c], 1)
                else:
                    rec_ctrl[n_rec, v] = np.nan
            for o in range(n_vol):
                rec_p[n_rec, o] = p[o]
            n_rec += 1
    return steps, n_rec


@_jit
def simulate_series(p, p_res, disc, hist, t_s, f_p_n, x_p_m, p_sup_pa, dt, prm, vp, kp,
                    out_ptr, out_idx, vflow, kflow, mass, out_p, out_x, out_res, out_phase):
    """Run the vehicle over sampled inputs (zero-order hold between samples).

    Row i of the outputs is the vehicle at ``t_s[i]`` after the inputs of row i-1 were held
    over [t_s[i-1], t_s[i]]: ``out_p`` volume pressures [Pa abs], ``out_x`` push-rod strokes
    [m] (4.58), ``out_res`` valve supply pressures [Pa abs] (reservoir or the input),
    ``out_phase`` valve phases. Returns the number of RK4 steps.
    """
    n = t_s.shape[0]
    n_vol = vp.shape[0]
    n_k = kp.shape[0]
    p_atm = prm[P_ATM]
    steps = 0
    for i in range(n):
        if i > 0:
            steps += advance(p, p_res, disc, hist, f_p_n[i - 1], x_p_m[i - 1],
                             p_sup_pa[i - 1], t_s[i] - t_s[i - 1], dt, prm, vp, kp, out_ptr,
                             out_idx, vflow, kflow, mass)
        for o in range(n_vol):
            out_p[i, o] = p[o]
            out_x[i, o] = pushrod_stroke(p[o], vp, o, p_atm)
        for v in range(n_k):
            out_res[i, v] = p_res[v] if kp[v, K_VRES] > 0.0 else p_sup_pa[i]
            out_phase[i, v] = disc[D_PHASE0 + v]
    return steps


@_jit
def simulate_feed(p_init, t_s, ps_pa, exhaust, lift_in, lift_ex, ctrl, p_out, p_sup, k,
                  vp_out, kp_v, hose_full, dt, prm, out_p):
    """One chamber of a valve with several outputs, the rest of the valve as recorded.

    Exactly the chamber's part of :func:`stage_flows` on a valve with several outputs:
    its hose flow (4.66) from the valve's delivery junction, its leak, its (4.52)-(4.59)
    chamber in the mass form of :func:`rk4_step`; the junction pressure solved at every
    stage by :func:`junction_pressure` from the valve's seat areas (2 pi r x, (4.51)), its
    supply and every output's pressure: this chamber's own and the others' as given (the
    caller passes the other wheels' measured pressures). A relay-type valve's openings come
    from its own piston balance (:func:`relay_piston`, (4.35)/(4.37)) on the recorded pilot
    pressure ``ctrl`` and the mean of the outputs, so a chamber that draws more air than the
    model's (a long stroke) keeps its relay open longer and lowers its junction as on the
    vehicle; the treadle's openings (``ctrl`` nan) are the recorded lifts. ``kp_v``: the
    valve's row of the valve table, as a (1, N_KCOL) array. A valve with its own reservoir
    (``K_VRES`` > 0, a relay's) has it integrated here too, (4.42) charged from the supply
    input ``p_sup`` [Pa abs] through its orifice (4.66) and drawn by the inlet, from the
    recorded ``ps_pa[0]``: a chamber that takes more air empties it further.

    Inputs per sample at ``t_s`` [s], linear between samples: ``ps_pa`` the valve's supply,
    ``exhaust`` 1/0 (the isentropic temperature reference of each step, as the kernel takes
    it from the valve's phase: supply while filling or holding, atmosphere while
    exhausting), ``lift_in``/``lift_ex`` the bounded lifts [m], ``p_out`` (n, n_out) the
    outputs' pressures [Pa abs]. ``k``: this chamber's row of ``vp_out`` (the outputs'
    volume rows, derived columns filled; its own with the parameters to simulate).
    ``out_p`` [Pa abs] receives the chamber pressure at every ``t_s`` from ``p_init``.
    Returns the RK4 steps.
    """
    n = t_s.shape[0]
    n_out = vp_out.shape[0]
    p_atm = prm[P_ATM]
    gamma = prm[GAMMA]
    kexp = (gamma - 1.0) / gamma
    r_gas = prm[R_GAS]
    c_d = prm[C_D]
    crit = prm[CRIT]
    choked = prm[CHOKED]
    t_o = prm[T_O]
    t_atm = prm[T_ATM]
    two_pi = 2.0 * math.pi
    r_in = kp_v[0, K_RIN]
    r_ex = kp_v[0, K_REX]
    piston = kp_v[0, K_KIND] != VALVE_TREADLE
    v_res = kp_v[0, K_VRES]
    krr = r_gas * prm[T_RES] / v_res if v_res > 0.0 else 0.0
    p_res = ps_pa[0]
    area = hose_full * vp_out[k, V_SCALE]
    leak = vp_out[k, V_LEAK]
    idx = np.arange(n_out)
    pv = np.empty(n_out)
    kv = np.empty(4)
    kr = np.zeros(4)
    p = p_init
    out_p[0] = p
    pj = p_init
    steps = 0
    for i in range(1, n):
        span = t_s[i] - t_s[i - 1]
        if v_res <= 0.0:
            p_res = ps_pa[i - 1]
        if exhaust[i - 1] != 0.0:
            po = p_atm
            to = t_atm
        else:
            po = p_res
            to = t_o
        sc = r_gas * to / po ** kexp
        n_full = int(math.floor(span / dt + 1e-9))
        rem = span - n_full * dt
        tau = 0.0
        for j in range(n_full + 1):
            h = dt
            if j == n_full:
                if rem <= 1e-9 * dt:
                    break
                h = rem
            lo = min(p_atm, p)
            hi = max(po, p, p_res, ps_pa[i - 1], ps_pa[i])
            mu0 = scaled_mass(p, vp_out, k, p_atm, gamma)
            pc = p
            pr0 = p_res
            pr = p_res
            for stage in range(4):
                if stage == 0:
                    hs = 0.0
                elif stage < 3:
                    hs = 0.5 * h
                else:
                    hs = h
                w = (tau + hs) / span
                sup_w = p_sup[i - 1] + w * (p_sup[i] - p_sup[i - 1])
                if stage > 0:
                    pc = _clamp(pressure_from_scaled_mass(mu0 + hs * sc * kv[stage - 1],
                                                          vp_out, k, gamma), lo, hi)
                    if v_res > 0.0:
                        pr = _clamp(pr0 + hs * krr * kr[stage - 1], min(p_atm, pr0),
                                    max(sup_w, pr0))
                for o in range(n_out):
                    pv[o] = p_out[i - 1, o] + w * (p_out[i, o] - p_out[i - 1, o])
                pv[k] = pc
                ps_w = pr if v_res > 0.0 else ps_pa[i - 1] + w * (ps_pa[i] - ps_pa[i - 1])
                if piston:
                    p_d = 0.0
                    for o in range(n_out):
                        p_d += pv[o]
                    p_d /= n_out
                    x_in, x_ex = relay_piston(ctrl[i - 1] + w * (ctrl[i] - ctrl[i - 1]), p_d,
                                              kp_v, 0, p_atm)
                    l_in = _bounded(x_in, kp_v[0, K_LIN])
                    l_ex = 0.0 if l_in > 0.0 else _bounded(x_ex, kp_v[0, K_LEX])
                else:
                    l_in = lift_in[i - 1] + w * (lift_in[i] - lift_in[i - 1])
                    l_ex = lift_ex[i - 1] + w * (lift_ex[i] - lift_ex[i - 1])
                a_in = two_pi * r_in * l_in
                a_ex = 0.0 if a_in > 0.0 else two_pi * r_ex * l_ex
                pj = junction_pressure(pv, 0, n_out, idx, vp_out, hose_full, ps_w, a_in, a_ex,
                                       prm, pj)
                kv[stage] = (_nozzle(pc, pj, t_o, area, c_d, gamma, r_gas, crit, choked)
                             + _nozzle(pc, p_atm, t_atm, leak, c_d, gamma, r_gas, crit,
                                       choked))
                if v_res > 0.0:
                    m_valve = 0.0
                    if a_in > 0.0:   # the open inlet carries what the hoses take
                        for o in range(n_out):
                            m_valve += _nozzle(pv[o], pj, t_o, hose_full * vp_out[o, V_SCALE],
                                               c_d, gamma, r_gas, crit, choked)
                    kr[stage] = (_nozzle(pr, sup_w, t_o, kp_v[0, K_ACHG], c_d, gamma, r_gas,
                                         crit, choked) - m_valve)
            p = _clamp(pressure_from_scaled_mass(
                mu0 + h / 6.0 * sc * (kv[0] + 2.0 * kv[1] + 2.0 * kv[2] + kv[3]), vp_out, k,
                gamma), lo, hi)
            if v_res > 0.0:
                p_res = _clamp(pr0 + h / 6.0 * krr * (kr[0] + 2.0 * kr[1] + 2.0 * kr[2]
                                                       + kr[3]),
                               min(p_atm, pr0), max(p_sup[i], pr0))
            tau += h
            steps += 1
        out_p[i] = p
    return steps


__all__ = [
    "D_ACC", "D_HEAD", "D_PHASE0", "D_XPE", "K_ACHG", "K_AFAC", "K_APIST", "K_CRACK", "K_CTRL",
    "K_DELAY", "K_FEX", "K_FOFF", "K_KAPP", "K_KEX", "K_KIND", "K_LEX", "K_LIN", "K_REX",
    "K_RIN", "K_VRES", "K_XST", "N_KCOL", "N_VCOL", "PHASE_HOLD", "VALVE_COLUMNS",
    "VALVE_FOLLOWER", "VALVE_RELAY", "VALVE_TREADLE", "VOLUME_CHAMBER", "VOLUME_COLUMNS",
    "VOLUME_LINE", "advance", "advance_ramp", "fill_volume_derived",
    "pressure_from_scaled_mass", "simulate_feed",
    "pushrod_stroke", "relay_piston", "rk4_step", "scaled_mass", "simulate_series",
    "stage_flows", "valve_openings", "volume_m3",
]
