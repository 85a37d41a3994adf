"""An independent plant: a truck whose brake is NOT the thesis model's structure.

The detection benchmark's first plant is the thesis model itself (``kernel.py``) with Table I
perturbed: it shows consistency, not diagnosis. This module is a second plant with its own
compiled code and a different structure, for the "structurally different trucks" benchmark
(issue 9 item 6) and the ``truck_*`` logs in ``replay_logs/``:

* **treadle valve**: the primary circuit's force balances (4.15) (apply/hold) and (4.17)
  (exhaust) of the thesis, with the lift bound and the effective flow-area factor of the
  ports as truck parameters (``valve_lift_max_m``, ``valve_area_factor``); no relay circuit.
  The valve's delivery is the hose, not the chamber.
* **hose**: its own volume ``hose_volume_m3`` between valve and chamber, connected to the
  chamber through its own orifice (``hose_orifice_area_m2`` times ``orifice_area_scale``, the
  restriction fault). Two volumes where the thesis lumps one V_o1.
* **transport delay** ``delay_s`` (a delay line on the valve's delivery): the air the valve
  delivers (or takes back on exhaust) reaches the hose's chamber end ``delay_s`` later. Until
  then it is "in transit" near the valve: the valve's balance sees the pressure of the hose
  air plus the air in transit (its own delivery port), the orifice to the chamber sees the
  hose air only. Every feedback loop stays undelayed (a delayed pressure in the valve's or
  the orifice's loop would oscillate), and mass is conserved exactly: hose + transit +
  chamber change by what crosses the ports.
* **chamber**: dead volume ``chamber_dead_volume_m3`` (the chamber's own share of V_o1) plus
  A_b x_b; return spring preload and rate of the truck; diaphragm/push-rod **Coulomb
  friction**: the push rod moves out only when (P_b - P_atm) A_b exceeds F_kbi + k x_b + F_f
  and back only below F_kbi + k x_b - F_f (quasi-static, inertia neglected as in (4.58); a
  play operator), with a breakaway force F_f drawn per application (``friction_min_n`` ..
  ``friction_max_n``): the push-out plateau moves by F_f / A_b from one application to the
  next (13 N is 1 kPa on a Type-20). Shoe contact at ``pushrod_contact_stroke_m`` (the
  push-rod fault). A leak orifice ``leak_area_m2`` from the chamber to atmosphere.
* **supply**: a regulated supply (the input's P_s) or a reservoir with an optional
  compressor and governor, as :class:`airbrake_diag.model.params.Supply` describes.

Thermodynamics as the thesis closes it: isentropic temperature (4.44) in every volume from
the stagnation state of the valve's phase (supply while it applies or holds, atmosphere while
it exhausts), the state held as pressures between steps, the air masses (scaled by the
phase's R T_o / P_o^((gamma-1)/gamma)) integrated by RK4 within a step so that a step moves
mass exactly. Port flows by (4.66) with the other side's pressure as P_o; within 0.2 % of
equal pressures the flow is linear in the difference (the square root of (4.66) has an
infinite slope there, which makes two coupled volumes chatter): a sub-kPa detail.

The bench's hose: the thesis lumps chamber and hose into V_o1 = 163.9 cm^3 and gives no
split. We take the chamber's own dead volume as a 5 mm clearance over the Type-20 diaphragm
(0.0129 m^2 x 5 mm = 64.5 cm^3) and the rest, 99.4 cm^3 (61 % of V_o1), as the bench hose: a
1.4 m hose of 3/8 in (9.5 mm) bore holds 99 cm^3. ``BENCH_HOSE_FRACTION`` is that split.

Pure: no clock, no I/O; randomness only from the seeds and generators passed in. SI units
inside (Pa absolute, m, m^2, m^3, N, kg, s); the bus carries kPa gauge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numba
import numpy as np

from airbrake_diag.canbus.codec import FrameCodec
from airbrake_diag.errors import ScenarioError
from airbrake_diag.model.params import Flow, ModelParams, PrimaryCircuit, Supply
from airbrake_diag.sim.frames import FrameSchedule, SimulatedBus, encode_frames
from airbrake_diag.sim.scenarios import InputSeries
from airbrake_diag.sim.sensors import SensorSpec
from airbrake_diag.units import PSI_PA
from airbrake_diag.vehicle import VehicleConfig

#: Share of the thesis V_o1 that is the bench's delivery hose (module docstring).
BENCH_HOSE_FRACTION = 1.0 - 0.0129 * 0.005 / 0.0001639
#: Hose-to-chamber fitting of a healthy truck, as a multiple of the valve's largest effective
#: inlet area (2 pi r_pv lift factor): a fitting that restricts little when healthy (the
#: bench truck then follows the thesis model within ~6 kPa over a snap application, measured
#: in tests/test_truck_plant.py; at 2.5x it was 20 kPa off in the release). Its restriction
#: acts in series with the valve: a scale of 0.3 leaves 0.87 of the bench's flow, 0.1 0.51.
ORIFICE_TO_VALVE_AREA = 6.0
#: A healthy fitting still passes a little less than none: the bench truck's valve flow-area
#: factor is the thesis' line factor times this, calibrated so that its snap application
#: follows the thesis model's (the incompressible series rule 1/A^2 = 1/A_valve^2 +
#: 1/A_orifice^2 gives 1.014; the valve is choked most of the apply, so a little less).
SERIES_COMPENSATION = 1.01
#: Pressure ratio within which a port's flow is taken linear in the difference.
LINEAR_BAND = 2e-3
#: The frame schedule of :func:`simulate_truck_frames` unless one is given.
DEFAULT_SCHEDULE = FrameSchedule()
#: Per-application breakaway forces drawn per run (cycled if a run holds more applications).
N_FRICTION_DRAWS = 256


@dataclass(frozen=True)
class TruckSpec:
    """Every structural parameter of one simulated truck brake (SI, units in the names).

    ``valve`` and ``flow`` carry the thesis' valve force-balance constants and gas constants
    (Table I); the rest is this plant's own structure (module docstring). Validated on
    construction: a :class:`~airbrake_diag.errors.ScenarioError` names a bad field.
    """

    valve: PrimaryCircuit
    flow: Flow
    supply: Supply
    valve_lift_max_m: float
    valve_area_factor: float
    hose_volume_m3: float
    hose_orifice_area_m2: float
    delay_s: float
    chamber_dead_volume_m3: float
    diaphragm_area_m2: float
    return_spring_preload_n: float
    return_spring_rate_n_per_m: float
    friction_min_n: float
    friction_max_n: float
    pushrod_contact_stroke_m: float
    leak_area_m2: float = 0.0
    orifice_area_scale: float = 1.0
    dt_s: float = 1e-4

    def __post_init__(self) -> None:
        positive = ("valve_lift_max_m", "valve_area_factor", "hose_volume_m3",
                    "hose_orifice_area_m2", "chamber_dead_volume_m3", "diaphragm_area_m2",
                    "return_spring_rate_n_per_m", "pushrod_contact_stroke_m", "dt_s")
        non_negative = ("delay_s", "return_spring_preload_n", "friction_min_n",
                        "friction_max_n", "leak_area_m2")
        for name in positive + non_negative + ("orifice_area_scale",):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, int | float | np.floating)
                    or not math.isfinite(float(value))):
                raise ScenarioError(f"truck {name} must be a finite number, got {value!r}")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ScenarioError(f"truck {name} must be > 0, got {getattr(self, name)}")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise ScenarioError(f"truck {name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.orifice_area_scale <= 1.0:
            raise ScenarioError("truck orifice_area_scale must be in (0, 1] (a restriction), "
                                f"got {self.orifice_area_scale}")
        if self.friction_max_n < self.friction_min_n:
            raise ScenarioError(f"truck friction_max_n ({self.friction_max_n}) is below "
                                f"friction_min_n ({self.friction_min_n})")
        if self.delay_s > 0.2:
            raise ScenarioError(f"truck delay_s must be <= 0.2 s, got {self.delay_s}")
        if self.supply.mode not in ("regulated", "reservoir"):
            raise ScenarioError(f"truck supply mode must be 'regulated' or 'reservoir', got "
                                f"{self.supply.mode!r}")

    @property
    def delay_steps(self) -> int:
        """The transport delay in integration steps."""
        return int(round(self.delay_s / self.dt_s))

    @property
    def dead_volume_m3(self) -> float:
        """Hose + chamber volume before push-out [m^3]: what the thesis calls V_o1."""
        return self.hose_volume_m3 + self.chamber_dead_volume_m3

    def pushout_gauge_pa(self) -> float:
        """Push-out pressure without friction, F_kbi / A_b [Pa gauge]."""
        return self.return_spring_preload_n / self.diaphragm_area_m2

    def with_faults(self, *, pushrod_contact_stroke_m: float | None = None,
                    leak_psi_per_min: float | None = None,
                    orifice_area_scale: float | None = None) -> TruckSpec:
        """A copy with the faults under test: a push-rod stroke at shoe contact [m], a leak
        given as its applied-leakage rate [psi/min at 90 psig] (:func:`leak_area_for_rate_m2`)
        and a restriction of the hose orifice (flow-area scale in (0, 1])."""
        out = self
        if pushrod_contact_stroke_m is not None:
            out = replace(out, pushrod_contact_stroke_m=float(pushrod_contact_stroke_m))
        if orifice_area_scale is not None:
            out = replace(out, orifice_area_scale=float(orifice_area_scale))
        if leak_psi_per_min is not None:
            out = replace(out, leak_area_m2=leak_area_for_rate_m2(out, leak_psi_per_min))
        return out

    def describe(self) -> str:
        """One line: the structure and faults, e.g. for a log's metadata."""
        return (f"hose {self.hose_volume_m3 * 1e6:.0f} cm^3 (bench x"
                f"{self.hose_volume_m3 / bench_hose_volume_m3():.2f}), delay "
                f"{self.delay_s * 1e3:.0f} ms, preload {self.return_spring_preload_n:.0f} N, "
                f"spring {self.return_spring_rate_n_per_m:.0f} N/m, lift "
                f"{self.valve_lift_max_m * 1e3:.2f} mm, valve area factor "
                f"{self.valve_area_factor:.4f}, friction {self.friction_min_n:.0f}-"
                f"{self.friction_max_n:.0f} N, contact {self.pushrod_contact_stroke_m * 1e3:.1f} "
                f"mm, leak {self.leak_area_m2 * 1e6:.3g} mm^2, orifice x"
                f"{self.orifice_area_scale:.2f}, supply {self.supply.mode}")


def bench_hose_volume_m3() -> float:
    """The bench's hose volume [m^3]: ``BENCH_HOSE_FRACTION`` of Table I's V_o1."""
    return BENCH_HOSE_FRACTION * 0.0001639


def bench_truck(params: ModelParams, **overrides: float) -> TruckSpec:
    """The truck that is the bench: Table I's valve and chamber, V_o1 split into the bench
    hose and the chamber's dead volume, a healthy fitting, no delay, no friction.

    ``overrides`` replace fields (e.g. ``hose_volume_m3``, ``delay_s``). The supply follows
    ``params.supply``.
    """
    ch = params.chamber
    hose = BENCH_HOSE_FRACTION * ch.v_o1_m3
    pr = params.primary
    valve_area = 2.0 * math.pi * pr.r_pv_m * pr.inlet_lift_max_m * params.flow.line_area_factor
    spec = TruckSpec(
        valve=pr, flow=params.flow, supply=params.supply,
        valve_lift_max_m=pr.inlet_lift_max_m,
        valve_area_factor=params.flow.line_area_factor * SERIES_COMPENSATION,
        hose_volume_m3=hose, hose_orifice_area_m2=ORIFICE_TO_VALVE_AREA * valve_area,
        delay_s=0.0, chamber_dead_volume_m3=ch.v_o1_m3 - hose, diaphragm_area_m2=ch.a_b_m2,
        return_spring_preload_n=ch.f_kbi_n, return_spring_rate_n_per_m=ch.k_b_n_per_m,
        friction_min_n=0.0, friction_max_n=0.0, pushrod_contact_stroke_m=ch.x_bmax_m,
        dt_s=params.numerics.dt_s)
    return replace(spec, **overrides) if overrides else spec


#: The ranges of issue 9 item 6 that :func:`random_truck` draws from.
HOSE_SCALE_RANGE = (0.5, 3.0)
DELAY_RANGE_S = (0.0, 0.030)
SPRING_SCALE_RANGE = (0.7, 1.3)
VALVE_SCALE_RANGE = (0.7, 1.3)
#: Breakaway force range [N] per application: 0 .. 13-26 N, a push-out plateau that moves by
#: up to 1-2 kPa between applications on a Type-20.
FRICTION_MAX_RANGE_N = (13.0, 26.0)


def random_truck(rng: np.random.Generator, params: ModelParams, *,
                 hose_scale: tuple[float, float] = HOSE_SCALE_RANGE,
                 delay_s: tuple[float, float] = DELAY_RANGE_S,
                 spring_scale: tuple[float, float] = SPRING_SCALE_RANGE,
                 valve_scale: tuple[float, float] = VALVE_SCALE_RANGE,
                 friction_max_n: tuple[float, float] = FRICTION_MAX_RANGE_N) -> TruckSpec:
    """A healthy truck drawn from the ranges of issue 9 item 6 around the bench truck.

    Uniform draws: hose volume ``hose_scale`` x the bench hose (:func:`bench_hose_volume_m3`),
    transport delay in ``delay_s`` [s], return-spring preload and rate each x
    ``spring_scale``, valve lift bound and valve flow-area factor each x ``valve_scale``, a
    per-application breakaway friction 0 .. F_max with F_max in ``friction_max_n`` [N]. The
    stroke at shoe contact is the bench's (a healthy adjuster); faults go on with
    :meth:`TruckSpec.with_faults`.
    """
    base = bench_truck(params)
    u = rng.uniform
    return replace(
        base,
        hose_volume_m3=base.hose_volume_m3 * u(*hose_scale),
        delay_s=float(u(*delay_s)),
        return_spring_preload_n=base.return_spring_preload_n * u(*spring_scale),
        return_spring_rate_n_per_m=base.return_spring_rate_n_per_m * u(*spring_scale),
        valve_lift_max_m=base.valve_lift_max_m * u(*valve_scale),
        valve_area_factor=base.valve_area_factor * u(*valve_scale),
        friction_min_n=0.0, friction_max_n=float(u(*friction_max_n)))


def _nozzle_py(p_b: float, p_o: float, t_o: float, area: float, flow: Flow) -> float:
    return float(_nozzle(p_b, p_o, t_o, area, flow.c_d, flow.gamma, flow.r_j_per_kg_k))


def leak_rate_psi_per_min(truck: TruckSpec, area_m2: float, chamber_psig: float = 90.0) -> float:
    """Applied-leakage rate [psi/min] of a chamber leak of ``area_m2`` held at
    ``chamber_psig``: the leak's (4.66) flow to atmosphere times R T_res / V_res."""
    fl = truck.flow
    p_b = fl.p_atm_pa + chamber_psig * PSI_PA
    mdot = abs(_nozzle_py(p_b, fl.p_atm_pa, fl.t_atm_k, float(area_m2), fl))
    sup = truck.supply
    return mdot * fl.r_j_per_kg_k * sup.reservoir_t_k / sup.reservoir_volume_m3 * 60.0 / PSI_PA


def leak_area_for_rate_m2(truck: TruckSpec, rate_psi_per_min: float,
                          chamber_psig: float = 90.0) -> float:
    """Leak area [m^2] whose applied leakage at ``chamber_psig`` is ``rate_psi_per_min``."""
    if not math.isfinite(rate_psi_per_min) or rate_psi_per_min < 0.0:
        raise ScenarioError(f"leak rate must be >= 0 psi/min, got {rate_psi_per_min}")
    return rate_psi_per_min / leak_rate_psi_per_min(truck, 1.0, chamber_psig)


# ------------------------------------------------------------------ compiled plant
_jit = numba.njit(cache=True, fastmath=False, nogil=True)

(P_APV, P_APV1, P_APP, P_KSS, P_F1, P_K2, P_L1, P_L2, P_XPT, P_RPV, P_RPP, P_LIFT, P_AFAC,
 P_VH, P_AOR, P_NDEL, P_VC0, P_AB, P_F0, P_KB, P_XC, P_ALEAK,
 P_CD, P_GAMMA, P_R, P_TO, P_TATM, P_PATM,
 P_RES, P_VRES, P_TRES, P_COMP, P_MCOMP, P_GOVIN, P_GOVOUT, P_DT, N_P) = range(37)

#: Persistent state between steps.
(S_PH, S_PB, S_XB, S_PRES, S_TRANSIT, S_XPE, S_COMPON, S_REST, S_APP, S_BUFI, S_FRIC,
 S_MIN, S_MEX, S_MLEAK, N_S) = range(15)
# S_PH hose (chamber end) pressure [Pa abs]; S_PB chamber pressure; S_XB push-rod stroke [m];
# S_PRES reservoir pressure; S_TRANSIT air in transit [kg]; S_XPE (4.17) exhaust reference
# [m]; S_COMPON governor; S_REST push rod at rest since the last application (1/0); S_APP
# applications begun; S_BUFI delay ring index; S_FRIC current breakaway force [N]; S_MIN,
# S_MEX, S_MLEAK accumulated inlet, exhaust (out, positive) and leak (out) masses [kg].


def _vector(t: TruckSpec) -> np.ndarray:
    v = t.valve
    prm = np.zeros(N_P)
    prm[[P_APV, P_APV1, P_APP, P_KSS, P_F1, P_K2, P_L1, P_L2, P_XPT, P_RPV, P_RPP]] = [
        v.a_pv_m2, v.a_pv1_m2, v.a_pp_m2, v.k_ss_n_per_m, v.f_1_n, v.k_2_n_per_m, v.l_1_n,
        v.l_2_n_per_m, v.x_pt_m, v.r_pv_m, v.r_pp_m]
    prm[P_LIFT] = t.valve_lift_max_m
    prm[P_AFAC] = t.valve_area_factor
    prm[P_VH] = t.hose_volume_m3
    prm[P_AOR] = t.hose_orifice_area_m2 * t.orifice_area_scale
    prm[P_NDEL] = t.delay_steps
    prm[P_VC0] = t.chamber_dead_volume_m3
    prm[P_AB] = t.diaphragm_area_m2
    prm[P_F0] = t.return_spring_preload_n
    prm[P_KB] = t.return_spring_rate_n_per_m
    prm[P_XC] = t.pushrod_contact_stroke_m
    prm[P_ALEAK] = t.leak_area_m2
    f = t.flow
    prm[[P_CD, P_GAMMA, P_R, P_TO, P_TATM, P_PATM]] = [f.c_d, f.gamma, f.r_j_per_kg_k,
                                                      f.t_o_k, f.t_atm_k, f.p_atm_pa]
    s = t.supply
    prm[P_RES] = 1.0 if s.mode == "reservoir" else 0.0
    prm[[P_VRES, P_TRES, P_MCOMP, P_GOVIN, P_GOVOUT]] = [
        s.reservoir_volume_m3, s.reservoir_t_k, s.compressor_mass_flow_kg_s,
        s.governor_cut_in_pa, s.governor_cut_out_pa]
    prm[P_COMP] = 1.0 if s.compressor_enabled else 0.0
    prm[P_DT] = t.dt_s
    return prm


@_jit
def _nozzle(p_b, p_o, t_o, area, c_d, gamma, r_gas):
    """(4.66): mass flow [kg/s] into a volume at ``p_b`` from the other side at ``p_o``
    (stagnation temperature ``t_o``), positive into the volume; linear in the pressure
    difference within ``LINEAR_BAND`` of equal pressures."""
    if area <= 0.0 or p_b == p_o:
        return 0.0
    ratio = p_b / p_o
    sign = 1.0 if p_o > p_b else -1.0
    scale = 1.0
    if abs(1.0 - ratio) < LINEAR_BAND:
        scale = abs(1.0 - ratio) / LINEAR_BAND
        ratio = 1.0 - LINEAR_BAND if ratio < 1.0 else 1.0 + LINEAR_BAND
    crit = (2.0 / (gamma + 1.0)) ** (gamma / (gamma - 1.0))
    if ratio <= crit:
        psi = (2.0 * gamma / (gamma + 1.0) * (2.0 / (gamma + 1.0)) ** (2.0 / (gamma - 1.0))
               / (r_gas * t_o))
    else:
        r1 = ratio ** (1.0 / gamma)
        psi = 2.0 * gamma / (gamma - 1.0) / (r_gas * t_o) * abs(r1 * r1 - ratio * r1)
    return sign * scale * area * c_d * p_o * math.sqrt(psi)


@_jit
def _valve_openings(p_v, p_s, f_p, x_p, x_pe_ref, prm):
    """Primary inlet opening (4.8)/(4.15) and exhaust opening (4.17) [m], unbounded, at
    valve delivery pressure ``p_v`` and supply ``p_s`` [Pa abs]."""
    p_atm = prm[P_PATM]
    h = (prm[P_KSS] * x_p + f_p + prm[P_F1] - p_v * (prm[P_APP] - prm[P_APV])
         - p_s * prm[P_APV1] + p_atm * prm[P_APP])
    x_pv = h / prm[P_K2] - prm[P_XPT]
    x_ppe = (prm[P_KSS] * (x_pe_ref - x_p) - f_p + prm[P_L1]
             + (p_v - p_atm) * prm[P_APP]) / prm[P_L2]
    return x_pv, x_ppe


@_jit
def _chamber_solve(mu, x0, f_f, prm, gamma):
    """Chamber pressure [Pa abs] and stroke [m] holding scaled mass ``mu`` = P^(1/gamma) V
    with the push rod at ``x0`` before: the Coulomb play operator of the module docstring."""
    if mu <= 0.0:
        return 0.0, x0
    a_b = prm[P_AB]
    k = prm[P_KB]
    f0 = prm[P_F0]
    p_atm = prm[P_PATM]
    v0 = prm[P_VC0]
    xc = prm[P_XC]
    inv_g = 1.0 / gamma
    p = (mu / (v0 + a_b * x0)) ** gamma
    x_out = ((p - p_atm) * a_b - f0 - f_f) / k
    x_in = ((p - p_atm) * a_b - f0 + f_f) / k
    if x_out > x0 and x0 < xc:
        band = f0 + f_f
        p_c = (mu / (v0 + a_b * xc)) ** gamma
        if ((p_c - p_atm) * a_b - band) / k >= xc:
            return p_c, xc
        lo = p_atm + (band + k * x0) / a_b
        hi = p_atm + (band + k * xc) / a_b
    elif x_in < x0 and x0 > 0.0:
        band = f0 - f_f
        p_0 = (mu / v0) ** gamma
        if ((p_0 - p_atm) * a_b - band) / k <= 0.0:
            return p_0, 0.0
        lo = p_atm + band / a_b
        hi = p_atm + (band + k * x0) / a_b
    else:
        return p, x0
    # sliding: P^(1/g) (v0 + A (P - p_atm - band/A) A/k) = mu, increasing in P on [lo, hi]
    slope = a_b * a_b / k
    p = 0.5 * (lo + hi)
    for _ in range(60):
        pw = p ** inv_g
        v = v0 + slope * (p - p_atm) - a_b * band / k
        h = pw * v - mu
        if h > 0.0:
            hi = p
        else:
            lo = p
        p_new = p - h / (pw * v * inv_g / p + pw * slope)
        if abs(p_new - p) <= 1e-12 * p:
            p = p_new
            break
        if p_new <= lo or p_new >= hi:
            p_new = 0.5 * (lo + hi)
        p = p_new
    x = ((p - p_atm) * a_b - band) / k
    x = min(max(x, 0.0), xc)
    return p, x


@_jit
def _flows(p_v, p_h, p_b, p_s, f_p, x_p, x_pe, t_ref, p_ref, kexp, prm):
    """(valve flow into the delivery, exhaust flow out (>0), orifice flow hose -> chamber,
    leak flow out (>0)) [kg/s]."""
    c_d = prm[P_CD]
    gamma = prm[P_GAMMA]
    r_gas = prm[P_R]
    x_pv, x_ppe = _valve_openings(p_v, p_s, f_p, x_p, x_pe, prm)
    lift_in = min(max(x_pv, 0.0), prm[P_LIFT])
    lift_ex = 0.0
    if lift_in <= 0.0:
        lift_ex = min(max(x_ppe, 0.0), prm[P_LIFT])
    two_pi = 2.0 * math.pi * prm[P_AFAC]
    m_in = _nozzle(p_v, p_s, prm[P_TO], two_pi * prm[P_RPV] * lift_in, c_d, gamma, r_gas)
    m_ex = -_nozzle(p_v, prm[P_PATM], prm[P_TATM], two_pi * prm[P_RPP] * lift_ex, c_d, gamma,
                    r_gas)
    # the orifice: the other side's stagnation state is the upstream volume's (4.44)
    if p_h >= p_b:
        t_up = t_ref * (p_h / p_ref) ** kexp
        m_or = _nozzle(p_b, p_h, t_up, prm[P_AOR], c_d, gamma, r_gas)
    else:
        t_up = t_ref * (p_b / p_ref) ** kexp
        m_or = -_nozzle(p_h, p_b, t_up, prm[P_AOR], c_d, gamma, r_gas)
    m_leak = -_nozzle(p_b, prm[P_PATM], prm[P_TATM], prm[P_ALEAK], c_d, gamma, r_gas)
    return m_in, m_ex, m_or, m_leak


@_jit
def _step(st, buf, fric, f_p, x_p, p_in, dt, prm):
    """One RK4 step of ``dt`` [s] with the inputs held; updates ``st`` and the delay line."""
    gamma = prm[P_GAMMA]
    kexp = (gamma - 1.0) / gamma
    inv_g = 1.0 / gamma
    r_gas = prm[P_R]
    p_atm = prm[P_PATM]
    res = prm[P_RES] > 0.5
    v_h = prm[P_VH]
    n_del = int(prm[P_NDEL])
    p_h0 = st[S_PH]
    p_b0 = st[S_PB]
    p_r0 = st[S_PRES]
    x0 = st[S_XB]
    f_f = st[S_FRIC]
    x_pe = st[S_XPE]
    p_s0 = p_r0 if res else p_in
    # phase reference of (4.65)/(4.44), from the valve's phase at the start of the step
    sc0 = r_gas * prm[P_TO] / p_s0 ** kexp
    mu_h0 = p_h0 ** inv_g * v_h
    mu_tr0 = st[S_TRANSIT] * sc0
    p_v0 = ((mu_h0 + mu_tr0) / v_h) ** gamma if mu_h0 + mu_tr0 > 0.0 else 0.0
    x_pv, x_ppe = _valve_openings(p_v0, p_s0, f_p, x_p, x_pe, prm)
    if x_pv <= 0.0 and x_ppe > 0.0:
        p_ref = p_atm
        t_ref = prm[P_TATM]
    else:
        p_ref = p_s0
        t_ref = prm[P_TO]
    sc = r_gas * t_ref / p_ref ** kexp
    mu_tr0 = st[S_TRANSIT] * sc
    mu_b0 = p_b0 ** inv_g * (prm[P_VC0] + prm[P_AB] * x0)
    # air arriving at the hose's chamber end this step (delivered n_del steps ago) [kg/s]
    arrive = 0.0
    if n_del > 0:
        arrive = buf[int(st[S_BUFI])] / dt
    hi_p = max(p_s0, max(p_h0, p_b0))
    lo_p = min(p_atm, min(p_h0, p_b0))
    kr = r_gas * prm[P_TRES] / prm[P_VRES] if res else 0.0
    # RK4-weighted sums: d mu_h, d mu_tr, d mu_b, d p_r, m_in, m_ex, m_leak, m_v
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    a4 = 0.0
    a5 = 0.0
    a6 = 0.0
    a7 = 0.0
    k_h = 0.0
    k_tr = 0.0
    k_b = 0.0
    k_r = 0.0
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
        mu_h = mu_h0 + h * k_h
        mu_tr = mu_tr0 + h * k_tr
        mu_b = mu_b0 + h * k_b
        p_r = max(p_r0 + h * k_r, p_atm)
        p_h = min(max((max(mu_h, 0.0) / v_h) ** gamma, lo_p), hi_p)
        p_v = min(max((max(mu_h + mu_tr, 0.0) / v_h) ** gamma, lo_p), hi_p)
        p_b, _x = _chamber_solve(mu_b, x0, f_f, prm, gamma)
        p_b = min(max(p_b, lo_p), hi_p)
        p_s = p_r if res else p_in
        m_in, m_ex, m_or, m_leak = _flows(p_v, p_h, p_b, p_s, f_p, x_p, x_pe, t_ref, p_ref,
                                          kexp, prm)
        m_v = m_in - m_ex
        a = arrive if n_del > 0 else m_v
        k_h = sc * (a - m_or)
        k_tr = sc * (m_v - a)
        k_b = sc * (m_or - m_leak)
        k_r = -kr * m_in
        if res and prm[P_COMP] > 0.5 and st[S_COMPON] > 0.5:
            k_r += kr * prm[P_MCOMP]
        a0 += w * k_h
        a1 += w * k_tr
        a2 += w * k_b
        a3 += w * k_r
        a4 += w * m_in
        a5 += w * m_ex
        a6 += w * m_leak
        a7 += w * m_v
    mu_h = mu_h0 + dt / 6.0 * a0
    mu_tr = mu_tr0 + dt / 6.0 * a1
    mu_b = mu_b0 + dt / 6.0 * a2
    st[S_PH] = (max(mu_h, 0.0) / v_h) ** gamma
    st[S_TRANSIT] = mu_tr / sc
    p_b, x_b = _chamber_solve(mu_b, x0, f_f, prm, gamma)
    st[S_PB] = p_b
    st[S_XB] = x_b
    st[S_PRES] = max(p_r0 + dt / 6.0 * a3, p_atm)
    st[S_MIN] += dt / 6.0 * a4
    st[S_MEX] += dt / 6.0 * a5
    st[S_MLEAK] += dt / 6.0 * a6
    if n_del > 0:
        i = int(st[S_BUFI])
        buf[i] = dt / 6.0 * a7  # delivered now, arrives n_del steps later
        st[S_BUFI] = (i + 1) % n_del
    # discrete states after the step
    p_s = st[S_PRES] if res else p_in
    mu_v = (max(mu_h + mu_tr, 0.0))
    p_v = (mu_v / v_h) ** gamma
    x_pv, x_ppe = _valve_openings(p_v, p_s, f_p, x_p, x_pe, prm)
    if not (x_pv <= 1e-6 and x_ppe > 1e-6):
        st[S_XPE] = x_p
    if x_b <= 0.0 and st[S_REST] < 0.5:
        st[S_REST] = 1.0  # back at rest: the next application breaks away afresh
        st[S_APP] += 1.0
        st[S_FRIC] = fric[int(st[S_APP]) % fric.shape[0]]
    elif x_b > 0.0:
        st[S_REST] = 0.0
    if res and prm[P_COMP] > 0.5:
        if st[S_PRES] <= prm[P_GOVIN]:
            st[S_COMPON] = 1.0
        elif st[S_PRES] >= prm[P_GOVOUT]:
            st[S_COMPON] = 0.0


@_jit
def _advance(st, buf, fric, f_p, x_p, p_in, span, prm):
    dt = prm[P_DT]
    n_full = int(math.floor(span / dt + 1e-9))
    for _ in range(n_full):
        _step(st, buf, fric, f_p, x_p, p_in, dt, prm)
    rem = span - n_full * dt
    if rem > 1e-9 * dt:
        _step(st, buf, fric, f_p, x_p, p_in, rem, prm)


@_jit
def _run(st, buf, fric, t_in, f_p, x_p, p_in, t_sample, prm, out):
    """Inputs row i hold over [t_in[i], t_in[i+1]); row i of ``out`` (chamber Pa abs, stroke
    m, supply Pa abs, hose Pa abs) is the plant at ``t_sample[i]`` (>= t_in[i])."""
    n = t_in.shape[0]
    t = t_in[0]
    res = prm[P_RES] > 0.5
    for i in range(n):
        if t_sample[i] > t:
            _advance(st, buf, fric, f_p[i], x_p[i], p_in[i], t_sample[i] - t, prm)
            t = t_sample[i]
        out[i, 0] = st[S_PB]
        out[i, 1] = st[S_XB]
        out[i, 2] = st[S_PRES] if res else p_in[i]
        out[i, 3] = st[S_PH]
        if i + 1 < n and t_in[i + 1] > t:
            _advance(st, buf, fric, f_p[i], x_p[i], p_in[i], t_in[i + 1] - t, prm)
            t = t_in[i + 1]


class TruckPlant:
    """One truck brake integrated over sampled inputs (the compiled plant of this module).

    Starts released: hose and chamber at atmosphere, push rod at rest, the reservoir at its
    initial pressure. ``friction_draws`` are the breakaway forces [N] of the applications in
    turn (cycled); ``None`` draws them from ``rng`` within the truck's friction band.
    """

    def __init__(self, truck: TruckSpec, rng: np.random.Generator | None = None,
                 friction_draws: np.ndarray | None = None) -> None:
        self.truck = truck
        self._prm = _vector(truck)
        if friction_draws is None:
            rng = rng if rng is not None else np.random.default_rng(0)
            friction_draws = rng.uniform(truck.friction_min_n, truck.friction_max_n,
                                         N_FRICTION_DRAWS)
        self.friction_draws = np.asarray(friction_draws, dtype=np.float64)
        if self.friction_draws.size == 0:
            raise ScenarioError("friction_draws must hold at least one force")
        p_atm = truck.flow.p_atm_pa
        st = np.zeros(N_S)
        st[S_PH] = p_atm
        st[S_PB] = p_atm
        st[S_PRES] = truck.supply.reservoir_initial_pa
        st[S_REST] = 1.0
        st[S_FRIC] = self.friction_draws[0]
        self._st = st
        self._buf = np.zeros(max(1, truck.delay_steps))

    @property
    def chamber_pa(self) -> float:
        """Chamber pressure [Pa abs]."""
        return float(self._st[S_PB])

    @property
    def hose_pa(self) -> float:
        """Pressure at the hose's chamber end [Pa abs]."""
        return float(self._st[S_PH])

    @property
    def pushrod_m(self) -> float:
        """Push-rod stroke [m]."""
        return float(self._st[S_XB])

    @property
    def applications(self) -> int:
        """Applications begun and ended (push rod back at rest) so far."""
        return int(self._st[S_APP])

    def air_mass_kg(self, supply_pa: float) -> float:
        """Air in hose, transit and chamber [kg] by (4.44) with the supply reference (valid
        while the valve applies or holds)."""
        t = self.truck
        g = t.flow.gamma
        sc = t.flow.r_j_per_kg_k * t.flow.t_o_k / supply_pa ** ((g - 1.0) / g)
        st = self._st
        mu = (st[S_PH] ** (1.0 / g) * t.hose_volume_m3
              + st[S_PB] ** (1.0 / g) * (t.chamber_dead_volume_m3
                                         + t.diaphragm_area_m2 * st[S_XB]))
        return float(mu / sc + st[S_TRANSIT])

    def port_masses_kg(self) -> tuple[float, float, float]:
        """(inlet in, exhaust out, leak out) [kg] accumulated so far."""
        return float(self._st[S_MIN]), float(self._st[S_MEX]), float(self._st[S_MLEAK])

    def run(self, inputs: InputSeries, t_sample_s: np.ndarray | None = None) -> np.ndarray:
        """Integrate over ``inputs`` (zero-order hold); one row per input row at
        ``t_sample_s`` (default: the input times): chamber [Pa abs], push-rod stroke [m],
        supply [Pa abs], hose [Pa abs]. Continues from the plant's current state, its time
        taken as ``inputs.t_s[0]``."""
        t_in = np.ascontiguousarray(inputs.t_s, dtype=np.float64)
        ts = t_in if t_sample_s is None else np.ascontiguousarray(t_sample_s, dtype=np.float64)
        if ts.shape != t_in.shape:
            raise ScenarioError("t_sample_s needs one time per input row")
        out = np.empty((len(t_in), 4))
        _run(self._st, self._buf, self.friction_draws, t_in,
             np.ascontiguousarray(inputs.pedal_force_n, dtype=np.float64),
             np.ascontiguousarray(inputs.plunger_m, dtype=np.float64),
             np.ascontiguousarray(inputs.supply_pa, dtype=np.float64), ts, self._prm, out)
        return out


def simulate_truck_frames(vehicle: VehicleConfig, inputs: InputSeries,
                          truck: TruckSpec | dict[str, TruckSpec] | None = None,
                          sensor: SensorSpec | None = None, seed: int = 0,
                          schedule: FrameSchedule = DEFAULT_SCHEDULE,
                          codec: FrameCodec | None = None) -> SimulatedBus:
    """Run truck plants on ``inputs`` and encode treadle, supply and chamber frames.

    The contract of :func:`airbrake_diag.sim.frames.simulate_frames` with this module's
    plant: ``truck`` is one :class:`TruckSpec` for every chamber or a map chamber id ->
    spec (chambers not in it get :func:`bench_truck` of the vehicle's model); each chamber
    has its own valve, hose and chamber. ``seed`` seeds the sensor noise and, independently,
    the per-application friction draws. Supply frames carry the first chamber's supply.
    """
    codec = codec or FrameCodec(vehicle)
    chambers = vehicle.chambers
    if isinstance(truck, TruckSpec):
        specs = {c.id: truck for c in chambers}
    else:
        specs = dict(truck or {})
    unknown = sorted(set(specs) - {c.id for c in chambers})
    if unknown:
        raise ScenarioError(f"truck given for unknown chambers {unknown}")
    n = len(inputs)
    truth_t, truth_p, truth_x = {}, {}, {}
    supply_kpa = np.empty(n)
    for k, c in enumerate(chambers):
        spec = specs.get(c.id) or bench_truck(vehicle.model_for(c))
        plant = TruckPlant(spec, np.random.default_rng([seed, 1, k]))
        ts = inputs.t_s + schedule.chamber_offset_s + k * schedule.chamber_spacing_s
        out = plant.run(inputs, ts)
        p_atm = spec.flow.p_atm_pa
        truth_t[c.id] = np.asarray(ts, dtype=np.float64)
        truth_p[c.id] = (out[:, 0] - p_atm) * 1e-3
        truth_x[c.id] = out[:, 1] * 1e3
        if k == 0:
            supply_kpa[:] = (out[:, 2] - p_atm) * 1e-3
    frames = encode_frames(vehicle, inputs, truth_t, truth_p, supply_kpa, sensor, seed,
                           schedule, codec)
    return SimulatedBus(frames, truth_t, truth_p, truth_x)


__all__ = [
    "BENCH_HOSE_FRACTION", "TruckPlant", "TruckSpec", "bench_hose_volume_m3", "bench_truck",
    "leak_area_for_rate_m2", "leak_rate_psi_per_min", "random_truck", "simulate_truck_frames",
]
