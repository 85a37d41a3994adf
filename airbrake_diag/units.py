"""Unit conversions at the edges. Inside, everything is SI with absolute pressures [Pa]."""

from __future__ import annotations

#: One pound-force per square inch [Pa].
PSI_PA = 6894.757293168361
#: One kilopascal [Pa].
KPA_PA = 1000.0
#: One inch [m].
INCH_M = 0.0254


def gauge_kpa_to_abs_pa(kpa_gauge: float, p_atm_pa: float) -> float:
    """Gauge pressure [kPa] to absolute pressure [Pa]."""
    return kpa_gauge * KPA_PA + p_atm_pa


def abs_pa_to_gauge_kpa(pa_abs: float, p_atm_pa: float) -> float:
    """Absolute pressure [Pa] to gauge pressure [kPa]."""
    return (pa_abs - p_atm_pa) / KPA_PA


def psig_to_abs_pa(psig: float, p_atm_pa: float) -> float:
    """Gauge pressure [psi] to absolute pressure [Pa]."""
    return psig * PSI_PA + p_atm_pa


def abs_pa_to_psig(pa_abs: float, p_atm_pa: float) -> float:
    """Absolute pressure [Pa] to gauge pressure [psi]."""
    return (pa_abs - p_atm_pa) / PSI_PA
