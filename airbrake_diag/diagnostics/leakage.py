"""Applied leakage from the reservoir's fall during a held application.

The CDL applied-leakage test: brakes fully applied and held, compressor off, the reservoir
pressure must not fall faster than 3 psi/min (single vehicle). On a truck with a reservoir
supply the valve makes up what a chamber or hose leak loses (the chamber pressure stays at the
(4.15) balance within a few Pa: docs/estimation.md), so the leak shows in the supply
(reservoir) channel: with the compressor off, the reservoir falls at mdot_leak R T / V (4.42),
and mdot_leak is the (4.66) nozzle flow from the held chamber pressure to atmosphere.

:func:`hold_leakage` fits a straight line to the supply pressure over the settled part of one
held application and converts its slope to the rate at the test pressure (90 psig) by the
ratio of the (4.66) flows at the two chamber pressures; the reservoir's V and T cancel, so
they need not be known. Pure: arrays in, a :class:`LeakObservation` or None out.

Limits, stated rather than hidden: with a regulated (bench) supply the supply pressure does not
fall and the leak is not observable (:func:`supply_is_reservoir` tells the two apart from the
fill step of the same application); while the compressor charges the reservoir rises and the
window is not used (a leak smaller than the compressor's delivery cannot be told from it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airbrake_diag.model import kernel
from airbrake_diag.model.params import ModelParams
from airbrake_diag.units import PSI_PA

#: The applied-leakage test pressure [psig] the rate is quoted at.
TEST_PSIG = 90.0
_PSI_KPA = PSI_PA / 1000.0


@dataclass(frozen=True)
class LeakObservation:
    """One held application's leak evidence.

    rate_psi_min : applied-leakage rate at 90 psig [psi/min] (>= 0 not enforced: noise).
    sigma_psi_min : its 1-sigma from the line fit [psi/min].
    slope_kpa_s : fitted supply slope [kPa/s]; hold_s : window length [s];
    hold_kpa : mean chamber pressure in the window [kPa gauge].
    """

    rate_psi_min: float
    sigma_psi_min: float
    slope_kpa_s: float
    hold_s: float
    hold_kpa: float


def _flow_per_area(params: ModelParams, chamber_kpa: float) -> float:
    fl = params.flow
    p_b = fl.p_atm_pa + chamber_kpa * 1e3
    return abs(float(kernel.nozzle_mass_flow(p_b, fl.p_atm_pa, fl.t_atm_k, 1.0, fl.c_d,
                                             fl.gamma, fl.r_j_per_kg_k)))


def supply_is_reservoir(pre_kpa: np.ndarray, hold_kpa: np.ndarray,
                        min_drop_kpa: float = 2.0) -> bool:
    """True if the supply fell by at least ``min_drop_kpa`` [kPa] from before the application
    (``pre_kpa``) to its hold (``hold_kpa``): a reservoir that gave the chamber its air. A
    regulated supply recovers and shows no lasting step."""
    if len(pre_kpa) == 0 or len(hold_kpa) == 0:
        return False
    return float(np.median(pre_kpa)) - float(np.median(hold_kpa)) >= min_drop_kpa


def leak_from_slope(params: ModelParams, slope_kpa_s: float, slope_sigma_kpa_s: float,
                    hold_s: float, hold_kpa: float, min_hold_s: float = 0.8,
                    charging_slope_kpa_s: float = 0.3) -> LeakObservation | None:
    """The leak rate from a fitted supply slope over a held application.

    Parameters
    ----------
    params : the chamber's model parameters (flow constants for the 90-psig conversion).
    slope_kpa_s, slope_sigma_kpa_s : the supply's fitted slope and its 1-sigma [kPa/s].
    hold_s : length of the window [s]; shorter than ``min_hold_s`` gives None.
    hold_kpa : mean chamber pressure in the window [kPa gauge]; below 5 psig gives None.
    charging_slope_kpa_s : a slope above this [kPa/s] (and above 3 sigma) means the compressor
        is charging: None.
    """
    if hold_s < min_hold_s or hold_kpa <= 5.0 * _PSI_KPA:
        return None
    if slope_kpa_s > charging_slope_kpa_s and slope_kpa_s > 3.0 * slope_sigma_kpa_s:
        return None
    ratio = _flow_per_area(params, TEST_PSIG * _PSI_KPA) / _flow_per_area(params, hold_kpa)
    to_rate = 60.0 / _PSI_KPA * ratio          # kPa/s at hold -> psi/min at 90 psig
    return LeakObservation(rate_psi_min=-slope_kpa_s * to_rate,
                           sigma_psi_min=slope_sigma_kpa_s * to_rate, slope_kpa_s=slope_kpa_s,
                           hold_s=hold_s, hold_kpa=hold_kpa)


def line_fit(t_s: np.ndarray, values: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of ``values`` over ``t_s`` and its 1-sigma (units of values per s).
    The residual variance never goes below that of 0.1 kPa quantisation (a constant supply
    would otherwise claim a perfect fit)."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(values, dtype=np.float64)
    tc = t - t.mean()
    sxx = float(tc @ tc)
    slope = float(tc @ (p - p.mean())) / sxx
    resid = p - p.mean() - slope * tc
    s2 = max(float(resid @ resid) / max(len(t) - 2, 1), QUANTUM_VARIANCE_KPA2)
    return slope, float(np.sqrt(s2 / sxx))


#: Variance of the DBC's 0.1 kPa quantisation [kPa^2].
QUANTUM_VARIANCE_KPA2 = 0.1 ** 2 / 12.0


def hold_leakage(params: ModelParams, t_s: np.ndarray, supply_kpa: np.ndarray,
                 chamber_kpa: np.ndarray, min_hold_s: float = 0.8,
                 charging_slope_kpa_s: float = 0.3) -> LeakObservation | None:
    """The leak rate from the supply samples of one settled hold window: sample times [s],
    supply and chamber pressures [kPa gauge]; see :func:`leak_from_slope`."""
    t = np.asarray(t_s, dtype=np.float64)
    if len(t) < 20:
        return None
    slope, sigma = line_fit(t, supply_kpa)
    return leak_from_slope(params, slope, sigma, float(t[-1] - t[0]),
                           float(np.mean(chamber_kpa)), min_hold_s, charging_slope_kpa_s)
