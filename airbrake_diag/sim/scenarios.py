"""Input series and the built-in scenarios after the thesis figures.

An :class:`InputSeries` is what the thesis model is driven by: pedal (plunger) force F_p [N],
plunger displacement x_p [m] and supply pressure P_s [Pa abs], sampled at times t [s] and held
between samples. Scenario builders are pure functions of the model parameters (they size the
pedal force from the (4.15) balance so that a "full" application really saturates at supply).

Pedal kinematics are an ASSUMPTION (the thesis measures x_p and F_p, it gives no relation): the
plunger travels in proportion to the force, ``PLUNGER_TRAVEL_FULL_M`` at the force of a full
application, as through the E-7's rubber stem spring.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from airbrake_diag.errors import ScenarioError
from airbrake_diag.model.params import ModelParams, pedal_force_for_pressure_n
from airbrake_diag.units import PSI_PA

#: Plunger travel [m] at the force of a full application (assumption, see module docstring).
PLUNGER_TRAVEL_FULL_M = 0.012
#: A full application asks for this multiple of the force that balances supply pressure in
#: the primary circuit alone. With the secondary circuit on, the primary piston must also push
#: the relay piston open against secondary pressure on A'_rp (~0.7 kN at 90 psig), which a
#: margin of 1.6 covers, so that a full application saturates both circuits as an E-7 does.
#: 1.6 x ~1.8 kN at 100 psig is ~2.9 kN at the plunger, ~0.7 kN at the foot with a 4:1 pedal.
FULL_FORCE_MARGIN = 1.6


@dataclass(frozen=True)
class InputSeries:
    """Sampled model inputs; held constant from each sample to the next.

    Attributes
    ----------
    t_s : time [s], strictly increasing.
    pedal_force_n : plunger force F_p [N].
    plunger_m : plunger displacement x_p [m].
    supply_pa : supply pressure P_s [Pa abs].
    name : a label for plots and logs.
    """

    t_s: np.ndarray
    pedal_force_n: np.ndarray
    plunger_m: np.ndarray
    supply_pa: np.ndarray
    name: str = "inputs"

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for field in ("pedal_force_n", "plunger_m", "supply_pa"):
            if len(getattr(self, field)) != n:
                raise ScenarioError(f"{self.name}: {field} has {len(getattr(self, field))} "
                                    f"samples, t_s has {n}")

    def __len__(self) -> int:
        return len(self.t_s)


def full_force_n(params: ModelParams, supply_pa: float) -> float:
    """Pedal force [N] of a full application at ``supply_pa`` [Pa abs]: the (4.15) hold
    balance at supply pressure, times ``FULL_FORCE_MARGIN``."""
    return FULL_FORCE_MARGIN * pedal_force_for_pressure_n(
        params, supply_pa, PLUNGER_TRAVEL_FULL_M, supply_pa)


def force_for_gauge_n(params: ModelParams, gauge_pa: float, supply_pa: float) -> float:
    """Pedal force [N] that holds ``gauge_pa`` [Pa gauge] in the chamber by (4.15)."""
    f_full = full_force_n(params, supply_pa)
    # x_p depends on F_p through the assumed kinematics: two fixed-point passes converge
    # (K_ss x_p is ~2 % of F_p).
    f = pedal_force_for_pressure_n(params, params.flow.p_atm_pa + gauge_pa, 0.0, supply_pa)
    for _ in range(3):
        x_p = PLUNGER_TRAVEL_FULL_M * f / f_full
        f = pedal_force_for_pressure_n(params, params.flow.p_atm_pa + gauge_pa, x_p, supply_pa)
    return f


def _pedal_series(params: ModelParams, supply_pa: float, knots_t: list[float],
                  knots_f: list[float], duration_s: float, rate_hz: float,
                  name: str) -> InputSeries:
    """Piecewise-linear force profile through (knots_t, knots_f), sampled at ``rate_hz``."""
    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n, dtype=np.float64) / rate_hz
    force = np.interp(t, knots_t, knots_f)
    f_full = full_force_n(params, supply_pa)
    plunger = PLUNGER_TRAVEL_FULL_M * np.clip(force / f_full, 0.0, None)
    supply = np.full(n, float(supply_pa))
    return InputSeries(t, force, plunger, supply, name)


def _psig(params: ModelParams, psig: float) -> float:
    return params.flow.p_atm_pa + psig * PSI_PA


def apply_full(params: ModelParams, supply_psig: float, rate_hz: float = 1000.0,
               name: str = "") -> InputSeries:
    """Apply phase (Figs. 9-11): the actuator ramps the plunger to a full application in
    0.2 s and holds it."""
    ps = _psig(params, supply_psig)
    f = full_force_n(params, ps)
    return _pedal_series(params, ps, [0.0, 0.1, 0.3, 3.0], [0.0, 0.0, f, f], 3.0, rate_hz,
                         name or f"apply_{supply_psig:g}")


def apply_exhaust(params: ModelParams, supply_psig: float, rate_hz: float = 1000.0,
                  name: str = "") -> InputSeries:
    """Apply and exhaust (Figs. 12-14): full application, held 1.5 s, released over 0.1 s."""
    ps = _psig(params, supply_psig)
    f = full_force_n(params, ps)
    return _pedal_series(params, ps, [0.0, 0.1, 0.3, 1.8, 1.9, 3.0],
                         [0.0, 0.0, f, f, 0.0, 0.0], 3.0, rate_hz,
                         name or f"apply_exhaust_{supply_psig:g}")


def periodic(params: ModelParams, supply_psig: float, rate_hz: float = 1000.0,
             period_s: float = 1.0, cycles: int = 5, name: str = "") -> InputSeries:
    """Periodic application (Fig. 15): full apply and release repeated every ``period_s``."""
    ps = _psig(params, supply_psig)
    f = full_force_n(params, ps)
    t_k, f_k = [0.0], [0.0]
    for c in range(cycles):
        t0 = 0.1 + c * period_s
        t_k += [t0, t0 + 0.15, t0 + 0.5 * period_s, t0 + 0.5 * period_s + 0.1]
        f_k += [0.0, f, f, 0.0]
    duration = 0.1 + cycles * period_s + 0.4
    t_k.append(duration)
    f_k.append(0.0)
    return _pedal_series(params, ps, t_k, f_k, duration, rate_hz,
                         name or f"periodic_{supply_psig:g}")


def partial(params: ModelParams, supply_psig: float, rate_hz: float = 1000.0,
            levels_psig: tuple[float, ...] = (20.0, 40.0, 60.0), name: str = "") -> InputSeries:
    """Partial applications: a staircase of hold pressures (by (4.15)), then a release."""
    ps = _psig(params, supply_psig)
    t_k, f_k = [0.0, 0.1], [0.0, 0.0]
    t = 0.1
    for level in levels_psig:
        f = force_for_gauge_n(params, level * PSI_PA, ps)
        t_k += [t + 0.2, t + 1.5]
        f_k += [f, f]
        t += 1.5
    t_k += [t + 0.1, t + 1.0]
    f_k += [0.0, 0.0]
    return _pedal_series(params, ps, t_k, f_k, t + 1.0, rate_hz,
                         name or f"partial_{supply_psig:g}")


def snap(params: ModelParams, supply_psig: float, rate_hz: float = 1000.0,
         name: str = "") -> InputSeries:
    """FMVSS 121 style snap application: full force in one sample at 0.1 s, held 1.4 s,
    released in one sample (the timing tests' first movement of the control)."""
    ps = _psig(params, supply_psig)
    f = full_force_n(params, ps)
    eps = 0.5 / rate_hz
    return _pedal_series(params, ps, [0.0, 0.1 - eps, 0.1, 1.5 - eps, 1.5, 3.0],
                         [0.0, 0.0, f, f, 0.0, 0.0], 3.0, rate_hz,
                         name or f"snap_{supply_psig:g}")


def snap_cycles(params: ModelParams, supply_psig: float, rate_hz: float = 1000.0,
                cycles: int = 3, hold_s: float = 2.0, rest_s: float = 2.0,
                name: str = "") -> InputSeries:
    """Repeated snap full applications (an inspection sequence): each applied in one sample,
    held ``hold_s`` (long enough to read the reservoir's applied leakage), released in one
    sample, then ``rest_s`` released so that the chamber is back at atmosphere."""
    if cycles < 1 or hold_s <= 0 or rest_s <= 0:
        raise ScenarioError("snap_cycles needs cycles >= 1 and positive hold and rest times")
    ps = _psig(params, supply_psig)
    f = full_force_n(params, ps)
    eps = 0.5 / rate_hz
    t_k, f_k = [0.0], [0.0]
    t = 0.1
    for _ in range(cycles):
        t_k += [t - eps, t, t + hold_s - eps, t + hold_s]
        f_k += [0.0, f, f, 0.0]
        t += hold_s + rest_s
    duration = t - rest_s + 1.0
    t_k.append(duration)
    f_k.append(0.0)
    return _pedal_series(params, ps, t_k, f_k, duration, rate_hz,
                         name or f"snap_cycles_{supply_psig:g}")


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    description: str
    build: Callable[[ModelParams, float], InputSeries]


def _spec(name: str, description: str, fn: Callable[..., InputSeries],
          psig: float) -> ScenarioSpec:
    return ScenarioSpec(name, description,
                        lambda params, rate_hz: fn(params, psig, rate_hz, name=name))


#: Built-in scenarios by name.
SCENARIOS: dict[str, ScenarioSpec] = {
    s.name: s for s in [
        _spec("apply_60", "full application at 60 psig supply (thesis Fig. 9)", apply_full, 60),
        _spec("apply_80", "full application at 80 psig supply (thesis Fig. 10)", apply_full, 80),
        _spec("apply_90", "full application at 90 psig supply (thesis Fig. 11)", apply_full, 90),
        _spec("apply_exhaust_70", "apply and exhaust at 70 psig (thesis Fig. 12)",
              apply_exhaust, 70),
        _spec("apply_exhaust_80", "apply and exhaust at 80 psig (thesis Fig. 13)",
              apply_exhaust, 80),
        _spec("apply_exhaust_90", "apply and exhaust at 90 psig (thesis Fig. 14)",
              apply_exhaust, 90),
        _spec("periodic_70", "periodic application at 70 psig (thesis Fig. 15)", periodic, 70),
        _spec("partial_90", "partial applications 20/40/60 psig at 90 psig supply",
              partial, 90),
        _spec("snap_100", "snap full application from 100 psig (FMVSS 121 timing)", snap, 100),
        _spec("snap_cycles_100", "three snap full applications from 100 psig, held 2 s, 2 s "
              "apart (an inspection sequence: stroke, timing and applied leakage)",
              snap_cycles, 100),
        _spec("snap_cycles_80", "three snap full applications from 80 psig, held 2 s",
              snap_cycles, 80),
    ]
}


def build_scenario(name: str, params: ModelParams, rate_hz: float = 1000.0) -> InputSeries:
    """Inputs of the built-in scenario ``name`` sampled at ``rate_hz`` [Hz]."""
    try:
        spec = SCENARIOS[name]
    except KeyError:
        known = ", ".join(sorted(SCENARIOS))
        raise ScenarioError(f"unknown scenario {name!r}; known: {known}") from None
    if not rate_hz > 0:
        raise ScenarioError(f"sample rate must be > 0 Hz, got {rate_hz}")
    return spec.build(params, rate_hz)
