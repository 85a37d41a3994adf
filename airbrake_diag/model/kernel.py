"""Compiled right-hand side and RK4 integrator of the thesis model.

Every function here is pure and compiled with numba: no clock, no I/O. Parameters arrive as a
flat float64 vector whose layout is :data:`PARAM_NAMES` (built by
:meth:`airbrake_diag.model.params.ModelParams.kernel_vector`), the state as a float64 vector
whose layout is :data:`STATE_NAMES`. Pressures are absolute [Pa], lengths [m], areas [m^2],
forces [N], masses [kg], times [s].

Equation numbers refer to chapter IV of S. C. Subramanian's thesis (``shared/thesis.txt``).

Modelling choices the thesis leaves open (also listed in ``docs/model.md``):

* (4.15) and (4.17) are algebraic (inertia neglected), so the valve openings are functions of
  the chamber pressure and the inputs. They are evaluated at every RK4 stage, which makes the
  right-hand side continuous through apply -> hold -> exhaust (the openings pass through zero)
  and lets a phase change fall inside a step without a special case.
* x_pe of (4.17), the plunger displacement "from its equilibrium position at the start of the
  exhaust phase", is measured from the plunger position at the last step that was not in the
  exhaust phase, taken positive when the plunger retracts. It is the only discrete valve state;
  it is updated between steps, never inside one.
* The valve travel is bounded by a physical lift (``inlet_lift_max_m``, ``exhaust_lift_max_m``)
  and the curtain areas of (4.51) are scaled by an effective line flow-area factor.
* The chamber temperature follows the isentropic relation (4.44) from the stagnation state of
  the current phase, exactly as (4.65) does: supply (P_s, T_o) while the inlet is open or the
  valve holds, atmosphere (P_atm, T_atm) while it exhausts. The reference is fixed over a step,
  from the valve phase at the start of the step.
* (4.65) is integrated in its conservative form dm_b/dt = f(P_b, A_p), with the chamber air
  mass as the RK4 variable and P_b recovered from it at every stage (see :func:`rk4_step`).
* Every RK4 stage is clamped to the physically reachable interval: a chamber is never below
  atmosphere nor above the higher of supply and its own pressure. The flow function has an
  infinite slope at P_b = P_o (the square root in (4.66)), so unclamped stages overshoot.
* Inputs (pedal force, plunger displacement, regulated supply) are held over a step.
"""

from __future__ import annotations

import math

import numba
import numpy as np

PARAM_NAMES = (
    # primary circuit, Table I
    "a_pv_m2", "a_pv1_m2", "a_pp_m2", "k_ss_n_per_m", "f_1_n", "k_2_n_per_m", "l_1_n",
    "l_2_n_per_m", "x_pt_m", "r_pv_m", "r_pp_m", "inlet_lift_max_m", "exhaust_lift_max_m",
    # chamber
    "a_b_m2", "k_b_n_per_m", "f_kbi_n", "v_o1_m3", "x_bmax_m",
    # flow
    "c_d", "gamma", "r_j_per_kg_k", "t_o_k", "t_atm_k", "p_atm_pa", "line_area_factor",
    # secondary circuit (assumptions)
    "secondary_enabled", "a_rp_m2", "a_rp_prime_m2", "a_sv_m2", "k_rp_n_per_m", "k_4_n_per_m",
    "f_3_n", "f_krpie_n", "x_st_m", "x_contact_gap_m", "r_sv_m", "r_rp_m",
    # supply
    "reservoir_mode", "reservoir_volume_m3", "reservoir_t_k", "compressor_enabled",
    "compressor_mass_flow_kg_s", "governor_cut_in_pa", "governor_cut_out_pa",
    # faults
    "leak_area_m2", "flow_area_scale", "secondary_leak_area_m2",
    # derived (filled by ModelParams.kernel_vector from the values above)
    "critical_ratio", "choked_factor", "pushout_pa", "contact_pa", "mu_pushout", "mu_contact",
)
#: Slots that :func:`fill_derived` computes from the others.
DERIVED_NAMES = ("critical_ratio", "choked_factor", "pushout_pa", "contact_pa", "mu_pushout",
                 "mu_contact")
N_PARAMS = len(PARAM_NAMES)

(A_PV, A_PV1, A_PP, K_SS, F_1, K_2, L_1, L_2, X_PT, R_PV, R_PP, LIFT_IN, LIFT_EX,
 A_B, K_B, F_KBI, V_O1, X_BMAX,
 C_D, GAMMA, R_GAS, T_O, T_ATM, P_ATM, LINE_FACTOR,
 SEC_ON, A_RP, A_RPP, A_SV, K_RP, K_4, F_3, F_KRPIE, X_ST, X_GAP, R_SV, R_RP,
 RES_MODE, V_RES, T_RES, COMP_ON, COMP_MDOT, GOV_IN, GOV_OUT,
 LEAK_A, FLOW_SCALE, LEAK2_A,
 CRIT, CHOKED, P_T, P_C, MU_T, MU_C) = range(N_PARAMS)

STATE_NAMES = (
    "p_b_pa",            # primary chamber pressure, absolute
    "p_sd_pa",           # secondary chamber pressure, absolute
    "p_res_pa",          # reservoir pressure, absolute (reservoir mode)
    "x_pe_ref_m",        # plunger position at the start of the exhaust phase, (4.17)
    "compressor_on",     # governor state, 0 or 1
    "valve_phase",       # primary valve phase of the last step: 0 hold, 1 apply, 2 exhaust
    "sec_valve_phase",   # secondary valve phase of the last step
)
N_STATE = len(STATE_NAMES)
S_PB, S_PSD, S_PRES, S_XPE, S_COMP, S_PHASE, S_PHASE2 = range(N_STATE)

DIAG_NAMES = (
    "mdot_inlet_kg_s",        # primary inlet mass flow into the chamber, (4.66)
    "mdot_exhaust_kg_s",      # primary exhaust mass flow, negative out of the chamber
    "mdot_leak_kg_s",         # leak mass flow, negative out of the chamber
    "inlet_opening_m",        # x_pv after the lift bound, (4.8)
    "exhaust_opening_m",      # x_ppe after the lift bound, (4.17)
    "mdot_sec_inlet_kg_s",
    "mdot_sec_exhaust_kg_s",
    "mdot_sec_leak_kg_s",
    "relay_contact_n",        # F_reacn^p2, (4.15)/(4.20)
    "mdot_reservoir_kg_s",    # net mass flow into the reservoir
    "pushrod_m",              # push-rod stroke at the end of the step, (4.58)
    "chamber_phase",          # volume phase at the end of the step, (4.55)
)
N_DIAG = len(DIAG_NAMES)
(D_MIN, D_MEX, D_MLEAK, D_XIN, D_XEX, D_MIN2, D_MEX2, D_MLEAK2, D_FR, D_MRES, D_XB,
 D_CPHASE) = range(N_DIAG)

PHASE_HOLD, PHASE_APPLY, PHASE_EXHAUST = 0, 1, 2

_jit = numba.njit(cache=True, fastmath=False, nogil=True)


@_jit
def nozzle_mass_flow(p_b, p_o, t_o, area, c_d, gamma, r_gas):
    """Mass flow [kg/s] through an isentropic nozzle into a volume at ``p_b``, (4.66).

    ``p_o`` [Pa] and ``t_o`` [K] are the stagnation pressure and temperature the thesis uses
    for the current phase (supply for apply, atmosphere for exhaust), ``area`` [m^2] the valve
    opening A_p of (4.51). Positive into the chamber (P_o > P_b), negative out, by the signum
    of (4.61). Below the critical pressure ratio (4.63) the flow is choked.
    """
    crit, choked = _nozzle_constants(gamma)
    return _nozzle(p_b, p_o, t_o, area, c_d, gamma, r_gas, crit, choked)


@_jit
def fill_derived(prm):
    """Fill the derived slots of a parameter vector in place (constants of the hot path)."""
    crit, choked = _nozzle_constants(prm[GAMMA])
    prm[CRIT] = crit
    prm[CHOKED] = choked
    prm[P_T] = prm[P_ATM] + prm[F_KBI] / prm[A_B]
    prm[P_C] = prm[P_T] + prm[K_B] * prm[X_BMAX] / prm[A_B]
    prm[MU_T] = prm[P_T] ** (1.0 / prm[GAMMA]) * prm[V_O1]
    prm[MU_C] = prm[P_C] ** (1.0 / prm[GAMMA]) * (prm[V_O1] + prm[A_B] * prm[X_BMAX])
    return prm


@_jit
def _nozzle_constants(gamma):
    """Critical pressure ratio (4.63) and the choked-flow factor of (4.66) for ``gamma``."""
    crit = (2.0 / (gamma + 1.0)) ** (gamma / (gamma - 1.0))
    choked = 2.0 * gamma / (gamma + 1.0) * (2.0 / (gamma + 1.0)) ** (2.0 / (gamma - 1.0))
    return crit, choked


@_jit
def _nozzle(p_b, p_o, t_o, area, c_d, gamma, r_gas, crit, choked):
    """(4.66) with the gamma constants precomputed (the integrator's hot path)."""
    if area <= 0.0 or p_b == p_o:
        return 0.0
    ratio = p_b / p_o
    sign = 1.0 if p_o > p_b else -1.0
    if ratio <= crit:
        psi = choked / (r_gas * t_o)
    else:
        # (P_b/P_o)^(2/g) - (P_b/P_o)^((g+1)/g) with a single power
        r1 = ratio ** (1.0 / gamma)
        psi = 2.0 * gamma / (gamma - 1.0) / (r_gas * t_o) * abs(r1 * r1 - ratio * r1)
    return sign * area * c_d * p_o * math.sqrt(psi)


@_jit
def pushrod_stroke(p_b, p_atm, a_b, f_kbi, k_b, x_bmax):
    """Push-rod stroke x_b [m] at chamber pressure ``p_b`` [Pa abs], (4.58), within [0, x_bmax]."""
    x = ((p_b - p_atm) * a_b - f_kbi) / k_b
    if x < 0.0:
        return 0.0
    if x > x_bmax:
        return x_bmax
    return x


@_jit
def chamber_phase(p_b, p_atm, a_b, f_kbi, k_b, x_bmax):
    """Chamber volume phase of (4.55): 1 below push-out, 2 while stroking, 3 at shoe contact."""
    if (p_b - p_atm) * a_b < f_kbi:
        return 1
    if ((p_b - p_atm) * a_b - f_kbi) / k_b < x_bmax:
        return 2
    return 3


@_jit
def chamber_volume(p_b, p_atm, a_b, f_kbi, k_b, x_bmax, v_o1):
    """Chamber + hose volume V_b [m^3], (4.55) on apply and (4.67) on exhaust.

    With the diaphragm inertia neglected (4.58) the stroke is a function of pressure, so the
    volume is the same function of pressure on the way up (4.55) and down (4.67).
    """
    return v_o1 + a_b * pushrod_stroke(p_b, p_atm, a_b, f_kbi, k_b, x_bmax)


@_jit
def chamber_temperature(p_b, p_o, t_o, gamma):
    """Chamber temperature T_b [K] by the isentropic relation (4.44) from (p_o, t_o), as in (4.65)."""
    return t_o * (p_b / p_o) ** ((gamma - 1.0) / gamma)


@_jit
def chamber_capacitance(p_b, p_o, t_o, prm):
    """dm_b/dP_b [kg/Pa] of the chamber, (4.59) with T_b from (4.44): the right side of (4.65)."""
    gamma = prm[GAMMA]
    r_gas = prm[R_GAS]
    t_b = chamber_temperature(p_b, p_o, t_o, gamma)
    phase = chamber_phase(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B], prm[X_BMAX])
    v_b = chamber_volume(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B], prm[X_BMAX], prm[V_O1])
    cap = v_b / (gamma * r_gas * t_b)
    if phase == 2:
        cap += p_b * prm[A_B] * prm[A_B] / (r_gas * t_b * prm[K_B])
    return cap


@_jit
def chamber_air_mass(p_b, p_o, t_o, prm):
    """Air mass m_b [kg] in the chamber, (4.52) with T_b from (4.44)."""
    t_b = chamber_temperature(p_b, p_o, t_o, prm[GAMMA])
    v_b = chamber_volume(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B], prm[X_BMAX], prm[V_O1])
    return p_b * v_b / (prm[R_GAS] * t_b)


@_jit
def treadle_valve(p_pd, p_sd, p_ps, f_p, x_p, x_pe_ref, prm):
    """Openings of the E-7 valve at primary delivery ``p_pd`` [Pa abs] and supply ``p_ps``.

    Returns ``(x_pv, x_ppe, x_sv, x_rpe, f_r)`` [m, m, m, m, N]: the primary inlet opening
    x_pv = x_pp - x_pt of (4.8) with x_pp from the force balance (4.15), the primary exhaust
    opening x_ppe of (4.17), the secondary inlet x_sv = x_rp - x_st of (4.27) with x_rp from
    (4.35), the secondary exhaust x_rpe of (4.37) and the relay contact force F_reacn^p2.
    Openings are not yet bounded; a negative opening is a closed port.

    The relay piston is pushed by the primary piston once the latter has travelled
    ``x_contact_gap_m`` further than the relay piston's own pneumatic balance, and the contact
    force F_reacn^p2 then follows from solving (4.15) and (4.35) together; it is zero when the
    contact is broken (text after (4.15)) or the secondary circuit is off. The secondary
    equations are written with gauge pressures (their constants F_3, F_krpie are assumptions).
    """
    p_atm = prm[P_ATM]
    h = (prm[K_SS] * x_p + f_p + prm[F_1] - p_pd * (prm[A_PP] - prm[A_PV])
         - p_ps * prm[A_PV1] + p_atm * prm[A_PP])
    x_pp = h / prm[K_2]
    f_r = 0.0
    x_sv = -1.0
    x_rpe = -1.0
    if prm[SEC_ON] > 0.5:
        g = ((p_pd - p_atm) * prm[A_RP] - (p_sd - p_atm) * (prm[A_RPP] - prm[A_SV])
             - (p_ps - p_atm) * prm[A_SV] + prm[F_3])
        x_rp = g / prm[K_4]
        if x_pp - prm[X_GAP] > x_rp:
            x_pp = (h + prm[K_4] * prm[X_GAP] + g) / (prm[K_2] + prm[K_4])
            x_rp = x_pp - prm[X_GAP]
            f_r = prm[K_4] * x_rp - g
        x_sv = x_rp - prm[X_ST]
        x_rpe = ((p_sd - p_atm) * prm[A_RPP] + prm[F_KRPIE] - (p_pd - p_atm) * prm[A_RP]
                 - f_r) / prm[K_RP]
    x_pv = x_pp - prm[X_PT]
    x_pe = x_pe_ref - x_p
    x_ppe = (prm[K_SS] * x_pe - f_p + prm[L_1] + (p_pd - p_atm) * prm[A_PP]) / prm[L_2]
    return x_pv, x_ppe, x_sv, x_rpe, f_r


@_jit
def _bounded(x, x_max):
    if x <= 0.0:
        return 0.0
    if x > x_max:
        return x_max
    return x


@_jit
def chamber_pressure_from_mass(m_b, p_o, t_o, prm):
    """Chamber pressure P_b [Pa abs] holding air mass ``m_b`` [kg]: (4.52) inverted.

    With T_b = T_o (P_b/P_o)^((gamma-1)/gamma) (4.44), m_b = P_b^(1/gamma) P_o^((gamma-1)/gamma)
    V_b(P_b) / (R T_o). In volume phases 1 and 3 of (4.55) V_b is constant and the inverse is
    closed form; in phase 2, V_b = V_o1 + A_b^2 (P_b - P_t) / K_b by (4.58), and a safeguarded
    Newton iteration solves it to 1e-12 relative. m_b is strictly increasing in P_b, so the
    inverse is unique.
    """
    gamma = prm[GAMMA]
    return _pressure_from_scaled_mass(m_b * prm[R_GAS] * t_o / p_o ** ((gamma - 1.0) / gamma),
                                      prm)


@_jit
def _scaled_mass(p_b, prm):
    """mu = P_b^(1/gamma) V_b(P_b) [Pa^(1/gamma) m^3]: the chamber mass of (4.52) times
    R T_o / P_o^((gamma-1)/gamma), a constant over a step. The integrator's variable."""
    v_b = chamber_volume(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B], prm[X_BMAX], prm[V_O1])
    return p_b ** (1.0 / prm[GAMMA]) * v_b


@_jit
def _pressure_from_scaled_mass(c, prm):
    """Inverse of :func:`_scaled_mass`: P_b [Pa abs] with P_b^(1/gamma) V_b(P_b) = ``c``."""
    if c <= 0.0:
        return 0.0
    gamma = prm[GAMMA]
    inv_g = 1.0 / gamma
    a_b = prm[A_B]
    v_o1 = prm[V_O1]
    p_t = prm[P_T]
    p_c = prm[P_C]
    if c <= prm[MU_T]:
        return (c / v_o1) ** gamma
    v_o2 = v_o1 + a_b * prm[X_BMAX]
    if c >= prm[MU_C]:
        return (c / v_o2) ** gamma
    slope = a_b * a_b / prm[K_B]
    lo = p_t
    hi = p_c
    p = p_t + (p_c - p_t) * (c - prm[MU_T]) / (prm[MU_C] - prm[MU_T])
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
        # converged? (tested before the bracket safeguard, which would otherwise bisect away
        # from a root that the Newton step has already reached)
        if abs(p_new - p) <= 1e-12 * p:
            return p_new
        if p_new <= lo or p_new >= hi:
            p_new = 0.5 * (lo + hi)
        p = p_new
    return p


@_jit
def _chamber_flows(p_b, p_s, x_in, x_ex, r_in, r_ex, leak_area, prm):
    """Inlet, exhaust and leak mass flows [kg/s] of one chamber and the bounded lifts [m]."""
    area_scale = 2.0 * math.pi * prm[LINE_FACTOR] * prm[FLOW_SCALE]
    lift_in = _bounded(x_in, prm[LIFT_IN])
    lift_ex = 0.0 if lift_in > 0.0 else _bounded(x_ex, prm[LIFT_EX])
    c_d = prm[C_D]
    gamma = prm[GAMMA]
    r_gas = prm[R_GAS]
    crit = prm[CRIT]
    choked = prm[CHOKED]
    m_in = _nozzle(p_b, p_s, prm[T_O], area_scale * r_in * lift_in, c_d, gamma, r_gas,
                   crit, choked)
    m_ex = _nozzle(p_b, prm[P_ATM], prm[T_ATM], area_scale * r_ex * lift_ex, c_d, gamma, r_gas,
                   crit, choked)
    m_leak = _nozzle(p_b, prm[P_ATM], prm[T_ATM], leak_area, c_d, gamma, r_gas, crit, choked)
    return m_in, m_ex, m_leak, lift_in, lift_ex


@_jit
def mass_flows(p_b, p_sd, p_res, f_p, x_p, p_supply_in, x_pe_ref, comp_on, prm, diag):
    """Net mass flows [kg/s] into (primary chamber, secondary chamber, reservoir).

    Each chamber's flow is f(P_b, A_p) of (4.66), the left side of (4.65), through the bounded
    openings of (4.51): inlet from supply, exhaust and leak to atmosphere. The reservoir
    (reservoir mode) gives what the inlets take and receives the compressor's flow while the
    governor has it on. ``diag`` receives the flows and openings (layout :data:`DIAG_NAMES`).
    """
    if prm[RES_MODE] > 0.5:
        p_s = p_res
    else:
        p_s = p_supply_in
    x_pv, x_ppe, x_sv, x_rpe, f_r = treadle_valve(p_b, p_sd, p_s, f_p, x_p, x_pe_ref, prm)
    m_in, m_ex, m_leak, lift_in, lift_ex = _chamber_flows(
        p_b, p_s, x_pv, x_ppe, prm[R_PV], prm[R_PP], prm[LEAK_A], prm)
    m_in2 = 0.0
    m_ex2 = 0.0
    m_leak2 = 0.0
    if prm[SEC_ON] > 0.5:
        m_in2, m_ex2, m_leak2, _l2, _e2 = _chamber_flows(
            p_sd, p_s, x_sv, x_rpe, prm[R_SV], prm[R_RP], prm[LEAK2_A], prm)
    m_res = -(m_in + m_in2)
    if prm[COMP_ON] > 0.5 and comp_on > 0.5:
        m_res += prm[COMP_MDOT]
    diag[D_MIN] = m_in
    diag[D_MEX] = m_ex
    diag[D_MLEAK] = m_leak
    diag[D_XIN] = lift_in
    diag[D_XEX] = lift_ex
    diag[D_MIN2] = m_in2
    diag[D_MEX2] = m_ex2
    diag[D_MLEAK2] = m_leak2
    diag[D_FR] = f_r
    diag[D_MRES] = m_res
    return m_in + m_ex + m_leak, m_in2 + m_ex2 + m_leak2, m_res


@_jit
def _clamp(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@_jit
def end_of_step_readouts(p_b, prm, diag):
    """Push-rod stroke (4.58) and volume phase (4.55) at pressure ``p_b`` into ``diag``."""
    diag[D_XB] = pushrod_stroke(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B], prm[X_BMAX])
    diag[D_CPHASE] = chamber_phase(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B],
                                   prm[X_BMAX])


@_jit
def _thermo_reference(exhausting, p_s, prm):
    """Stagnation state (P_o, T_o) of (4.65) for the phase: atmosphere while exhausting."""
    if exhausting:
        return prm[P_ATM], prm[T_ATM]
    return p_s, prm[T_O]


@_jit
def rk4_step(state, f_p, x_p, p_supply_in, dt, prm, diag, scratch):
    """Advance ``state`` in place by one classical RK4 step of ``dt`` [s] with inputs held.

    (4.65) is integrated in its conservative form dm_b/dt = f(P_b, A_p): the chamber air mass
    (scaled by R T_o / P_o^((gamma-1)/gamma), constant over the step) is the RK4 variable and
    each stage recovers P_b from it through (4.52)/(4.55)/(4.44). The two forms are the same
    equation wherever (4.65) is differentiable, but the pressure form's capacitance (4.59)
    jumps 157x at push-out and at shoe contact, and an RK4 step straddling such a jump in
    pressure form creates air (measured on a 30 psig application at dt = 1e-4 s: 25 % too much
    during the push-out plateau, 1.9 % at the end). In mass form the right-hand side is
    continuous and the mass that crosses the ports is the mass the chamber gains.

    The stagnation reference of T_b (supply, or atmosphere when exhausting) is fixed over a
    step, from the valve phase at its start. Stage pressures are clamped to
    [min(P_atm, P), max(P_s, P)] (module docstring). ``diag`` ends holding the RK4-weighted
    mean (1, 2, 2, 1)/6 of the stage flows and openings, so that a mass flow times ``dt`` is
    the mass that crossed that port in the step; ``scratch`` is a work array of N_DIAG.
    Discrete states (x_pe reference, governor, phases) are updated after the step.
    """
    p_atm = prm[P_ATM]
    gamma = prm[GAMMA]
    kexp = (gamma - 1.0) / gamma
    res = prm[RES_MODE] > 0.5
    sec = prm[SEC_ON] > 0.5
    p_b0 = state[S_PB]
    p_sd0 = state[S_PSD]
    p_r0 = state[S_PRES]
    p_s0 = p_r0 if res else p_supply_in
    x_pe = state[S_XPE]
    comp = state[S_COMP]
    x_pv, x_ppe, x_sv, x_rpe, _f_r = treadle_valve(p_b0, p_sd0, p_s0, f_p, x_p, x_pe, prm)
    po_b, to_b = _thermo_reference(x_pv <= 0.0 and x_ppe > 0.0, p_s0, prm)
    # d(mu)/dt = mdot * R T_o / P_o^((g-1)/g)
    sc_b = prm[R_GAS] * to_b / po_b ** kexp
    mu_b0 = _scaled_mass(p_b0, prm)
    lo_b = min(p_atm, p_b0)
    hi_b = max(p_s0, p_b0)
    sc_s = 0.0
    mu_s0 = 0.0
    lo_s = min(p_atm, p_sd0)
    hi_s = max(p_s0, p_sd0)
    if sec:
        po_s, to_s = _thermo_reference(x_sv <= 0.0 and x_rpe > 0.0, p_s0, prm)
        sc_s = prm[R_GAS] * to_s / po_s ** kexp
        mu_s0 = _scaled_mass(p_sd0, prm)
    # reservoir: isothermal ideal gas, P_res = m_res R T_res / V_res, so integrate P_res
    kr = prm[R_GAS] * prm[T_RES] / prm[V_RES] if res else 0.0
    lo_r = min(p_atm, p_r0)
    for i in range(N_DIAG):
        scratch[i] = 0.0
    sb = 0.0
    ss = 0.0
    sr = 0.0
    kb = 0.0
    ks = 0.0
    kres = 0.0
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
        p_b = p_b0
        p_sd = p_sd0
        p_r = p_r0
        if stage > 0:
            p_b = _clamp(_pressure_from_scaled_mass(mu_b0 + h * sc_b * kb, prm), lo_b, hi_b)
            if sec:
                p_sd = _clamp(_pressure_from_scaled_mass(mu_s0 + h * sc_s * ks, prm),
                              lo_s, hi_s)
            p_r = max(p_r0 + h * kr * kres, lo_r)
        kb, ks, kres = mass_flows(p_b, p_sd, p_r, f_p, x_p, p_supply_in, x_pe, comp, prm, diag)
        sb += w * kb
        ss += w * ks
        sr += w * kres
        for i in range(N_DIAG):
            scratch[i] += w * diag[i]
    for i in range(N_DIAG):
        diag[i] = scratch[i] / 6.0
    # the pressure clamps only remove the round-off of the mass -> pressure inversion
    p_b = _clamp(_pressure_from_scaled_mass(mu_b0 + dt / 6.0 * sc_b * sb, prm), lo_b, hi_b)
    p_sd = p_sd0
    if sec:
        p_sd = _clamp(_pressure_from_scaled_mass(mu_s0 + dt / 6.0 * sc_s * ss, prm), lo_s, hi_s)
    p_r = max(p_r0 + dt / 6.0 * kr * sr, lo_r)
    state[S_PB] = p_b
    state[S_PSD] = p_sd
    state[S_PRES] = p_r
    end_of_step_readouts(p_b, prm, diag)
    # discrete states, from the end-of-step pressures
    p_s = p_r if res else p_supply_in
    x_pv, x_ppe, x_sv, x_rpe, _f_r = treadle_valve(p_b, p_sd, p_s, f_p, x_p, x_pe, prm)
    phase = _phase(x_pv, x_ppe)
    if phase != PHASE_EXHAUST:
        state[S_XPE] = x_p
    state[S_PHASE] = phase
    state[S_PHASE2] = _phase(x_sv, x_rpe) if sec else PHASE_HOLD
    if res and prm[COMP_ON] > 0.5:
        if p_r <= prm[GOV_IN]:
            state[S_COMP] = 1.0
        elif p_r >= prm[GOV_OUT]:
            state[S_COMP] = 0.0


#: Opening [m] below which a port counts as seated when the phase is named. The force balance
#: closes the valve exponentially, never exactly; 1 um of lift passes < 1e-5 of full flow.
PHASE_OPENING_TOLERANCE_M = 1e-6


@_jit
def _phase(x_in, x_ex):
    """Valve phase from the inlet and exhaust openings [m], (4.5)-(4.7)."""
    if x_in > PHASE_OPENING_TOLERANCE_M:
        return PHASE_APPLY
    if x_ex > PHASE_OPENING_TOLERANCE_M:
        return PHASE_EXHAUST
    return PHASE_HOLD


@_jit
def advance(state, f_p, x_p, p_supply_in, t_span, dt, prm, diag, mass_in):
    """Advance ``state`` by ``t_span`` [s] in RK4 steps of ``dt`` with inputs held.

    Whole steps of ``dt`` are taken, then one shorter step for the remainder (skipped when the
    remainder is below 1e-9 * dt), so the model lands exactly on the requested time. Returns the
    number of steps. ``mass_in`` [kg] accumulates (primary inlet, primary exhaust, primary
    leak, secondary inlet, secondary exhaust, secondary leak) mass for mass-balance checks.
    """
    n_full = int(math.floor(t_span / dt + 1e-9))
    rem = t_span - n_full * dt
    steps = 0
    scratch = np.empty(N_DIAG)
    for _ in range(n_full):
        rk4_step(state, f_p, x_p, p_supply_in, dt, prm, diag, scratch)
        _accumulate(mass_in, diag, dt)
        steps += 1
    if rem > 1e-9 * dt:
        rk4_step(state, f_p, x_p, p_supply_in, rem, prm, diag, scratch)
        _accumulate(mass_in, diag, rem)
        steps += 1
    return steps


@_jit
def advance_schedule(state, seg_t, seg_in, n_seg, held, t_now, t_end, dt, prm, diag, mass_in):
    """Advance from ``t_now`` to ``t_end`` [s] through queued input changes.

    Row k of ``seg_in`` (force [N], plunger [m], supply [Pa abs]) takes effect at
    ``seg_t[k]``; before the first change the inputs in ``held`` apply, and ``held`` ends
    holding the last row. Identical to alternating :func:`advance` and setting inputs in
    Python, with one call instead of one per change. Returns the number of RK4 steps.
    """
    steps = 0
    t = t_now
    for k in range(n_seg):
        tk = seg_t[k]
        if tk > t:
            steps += advance(state, held[0], held[1], held[2], tk - t, dt, prm, diag, mass_in)
            t = tk
        held[0] = seg_in[k, 0]
        held[1] = seg_in[k, 1]
        held[2] = seg_in[k, 2]
    if t_end > t:
        steps += advance(state, held[0], held[1], held[2], t_end - t, dt, prm, diag, mass_in)
    return steps


@_jit
def _accumulate(mass_in, diag, dt):
    mass_in[0] += diag[D_MIN] * dt
    mass_in[1] += diag[D_MEX] * dt
    mass_in[2] += diag[D_MLEAK] * dt
    mass_in[3] += diag[D_MIN2] * dt
    mass_in[4] += diag[D_MEX2] * dt
    mass_in[5] += diag[D_MLEAK2] * dt


#: Columns of the array :func:`simulate_series` fills, one row per input sample.
SERIES_COLUMNS = (
    "chamber_pa", "secondary_chamber_pa", "supply_pa", "pushrod_m", "valve_phase",
    "chamber_phase", "secondary_valve_phase", "mass_flow_kg_s", "inlet_opening_m",
    "exhaust_opening_m",
)
(C_PB, C_PSD, C_PS, C_XB, C_PHASE, C_CPHASE, C_PHASE2, C_MDOT, C_XIN, C_XEX) = range(
    len(SERIES_COLUMNS))


@_jit
def simulate_series(state, t_s, f_p_n, x_p_m, p_supply_pa, dt, prm, diag, mass, out):
    """Run the model over sampled inputs (zero-order hold between samples).

    Row i of ``out`` (columns :data:`SERIES_COLUMNS`) is the model at ``t_s[i]`` after the
    inputs of row i-1 were held over [t_s[i-1], t_s[i]]; row 0 is the state at ``t_s[0]``.
    Lets a whole scenario run in compiled code. Returns the number of RK4 steps.
    """
    n = t_s.shape[0]
    steps = 0
    res = prm[RES_MODE] > 0.5
    for i in range(n):
        if i > 0:
            steps += advance(state, f_p_n[i - 1], x_p_m[i - 1], p_supply_pa[i - 1],
                             t_s[i] - t_s[i - 1], dt, prm, diag, mass)
        p_b = state[S_PB]
        out[i, C_PB] = p_b
        out[i, C_PSD] = state[S_PSD]
        out[i, C_PS] = state[S_PRES] if res else p_supply_pa[i]
        out[i, C_XB] = pushrod_stroke(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B],
                                      prm[X_BMAX])
        out[i, C_PHASE] = state[S_PHASE]
        out[i, C_CPHASE] = chamber_phase(p_b, prm[P_ATM], prm[A_B], prm[F_KBI], prm[K_B],
                                         prm[X_BMAX])
        out[i, C_PHASE2] = state[S_PHASE2]
        out[i, C_MDOT] = diag[D_MIN] + diag[D_MEX] + diag[D_MLEAK]
        out[i, C_XIN] = diag[D_XIN]
        out[i, C_XEX] = diag[D_XEX]
    return steps


# ------------------------------------------------------------------ the lockstep work vector
#: Input changes a model can queue (:meth:`~airbrake_diag.model.brake.BrakeModel.set_inputs_at`)
#: before it integrates them.
QUEUE_LEN = 64
#: Layout of the work vector of :func:`advance_queued`. A ``BrakeModel`` keeps its whole
#: mutable state in one float64 vector (state, diagnostics, port masses, held inputs, time,
#: the input queue) so that advancing it is one compiled call with two arguments: numba's
#: dispatch costs ~0.1 us per argument, and the lockstep pipeline advances at every chamber
#: frame.
W_STATE = 0
W_DIAG = W_STATE + N_STATE
W_MASS = W_DIAG + N_DIAG         # port masses [kg], as ``mass_in`` of :func:`advance`
W_HELD = W_MASS + 6              # held inputs: F_p [N], x_p [m], regulated P_s [Pa abs]
W_T = W_HELD + 3                 # model time [s]
W_T_END = W_T + 1                # time to advance to [s]
W_DT = W_T_END + 1               # RK4 step [s]
W_N_PEND = W_DT + 1              # number of queued input changes
W_PEND_T = W_N_PEND + 1          # their times [s], non-decreasing
W_PEND_IN = W_PEND_T + QUEUE_LEN  # their inputs, 3 per change in the order of the held ones
W_SIZE = W_PEND_IN + 3 * QUEUE_LEN


@_jit
def advance_queued(w, prm):
    """Advance the model in work vector ``w`` (layout ``W_*``) to ``w[W_T_END]`` [s].

    The queued input changes due by then take effect at their times (as
    :func:`advance_schedule` does), the rest stay queued; with none due, the held inputs
    apply over the whole span (as :func:`advance`). A time before the model's own with
    nothing due is a no-op. Updates the model time, the held inputs and the queue in ``w``;
    returns the number of RK4 steps.
    """
    state = w[W_STATE:W_STATE + N_STATE]
    diag = w[W_DIAG:W_DIAG + N_DIAG]
    mass = w[W_MASS:W_MASS + 6]
    t_now = w[W_T]
    t_end = w[W_T_END]
    dt = w[W_DT]
    n_pend = int(w[W_N_PEND])
    n_use = 0
    while n_use < n_pend and w[W_PEND_T + n_use] <= t_end:
        n_use += 1
    if n_use == 0:
        span = t_end - t_now
        if span <= 0.0:
            return 0
        steps = advance(state, w[W_HELD], w[W_HELD + 1], w[W_HELD + 2], span, dt, prm, diag,
                        mass)
        w[W_T] = t_end
        return steps
    end = t_end if t_end >= t_now else t_now
    steps = 0
    t = t_now
    for k in range(n_use):
        tk = w[W_PEND_T + k]
        if tk > t:
            steps += advance(state, w[W_HELD], w[W_HELD + 1], w[W_HELD + 2], tk - t, dt, prm,
                             diag, mass)
            t = tk
        j = W_PEND_IN + 3 * k
        w[W_HELD] = w[j]
        w[W_HELD + 1] = w[j + 1]
        w[W_HELD + 2] = w[j + 2]
    if end > t:
        steps += advance(state, w[W_HELD], w[W_HELD + 1], w[W_HELD + 2], end - t, dt, prm,
                         diag, mass)
    rest = n_pend - n_use
    for k in range(rest):
        w[W_PEND_T + k] = w[W_PEND_T + n_use + k]
        j = W_PEND_IN + 3 * k
        i = W_PEND_IN + 3 * (n_use + k)
        w[j] = w[i]
        w[j + 1] = w[i + 1]
        w[j + 2] = w[i + 2]
    w[W_N_PEND] = rest
    w[W_T] = end
    return steps
