"""Fault injection for the simulated plant.

A :class:`FaultSpec` names the defects of one simulated brake in the units a technician uses
(a leak in psi/min of reservoir pressure, a push-rod stroke in mm, a supply in psig).
:func:`apply_to_params` turns it into model parameters (:class:`~airbrake_diag.model.params.
Faults` and a :class:`~airbrake_diag.model.params.Chamber` override) and
:func:`apply_to_inputs` into model inputs (the low-supply cap). Everything here is pure.

The faults and the signatures they leave (``shared/domain-facts.md``):

* leak in the primary chamber or its hose: an orifice to atmosphere, flow by (4.66) as the
  kernel computes it; slower rise, full-application pressure below supply, reservoir loss
  while the brake is held;
* push rod out of adjustment: a longer stroke at shoe contact, ``Chamber.x_bmax_m`` of
  (4.55)/(4.58); larger volume at contact, slower rise;
* restricted valve or line: inlet and exhaust flow areas of (4.51) scaled down; slower rise
  and fall, no steady-state offset;
* low supply pressure: the regulated supply capped, or the reservoir starting low;
* a plant that differs from the bench unit: every Table I value perturbed.

The applied-leakage rate
------------------------
The CDL "applied air leakage" test holds the brakes applied with the engine (compressor) off
and reads the fall of the reservoir gauge. In the model the treadle valve holds the chamber at
its (4.15) balance and makes up through its inlet whatever the chamber leaks, so the reservoir
(isothermal ideal gas, (4.42)) loses pressure at

    dP_res/dt = -mdot_leak R T_res / V_res,

with mdot_leak = |f(P_b, A_leak)| the kernel's leak flow: (4.66) with the exhaust stagnation
state P_o = P_atm, T_o = T_atm. That flow is proportional to A_leak, so the conversion between
an area and a rate is a single factor, evaluated at the chamber pressure of the test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from airbrake_diag.errors import ScenarioError
from airbrake_diag.model import kernel
from airbrake_diag.model.params import Faults, ModelParams
from airbrake_diag.sim.scenarios import InputSeries
from airbrake_diag.units import PSI_PA, psig_to_abs_pa

#: Chamber pressure [psig] at which a leak rate is defined by default (a firm application).
DEFAULT_LEAK_TEST_PSIG = 90.0


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.floating | np.integer) and not isinstance(
        value, bool)


def _check_finite(name: str, value: object) -> float:
    if not _is_number(value) or not math.isfinite(float(value)):  # type: ignore[arg-type]
        raise ScenarioError(f"{name} must be a finite number, got {value!r}")
    return float(value)  # type: ignore[arg-type]


@dataclass(frozen=True)
class FaultSpec:
    """Faults of one simulated brake; the defaults are a fault-free plant.

    Attributes
    ----------
    leak_area_m2 : float or None
        Effective orifice [m^2] from the primary chamber/hose to atmosphere.
    leak_rate_psi_per_min : float or None
        The same leak given by the applied-leakage rate [psi/min] it causes (see the module
        docstring and :func:`leak_area_for_rate_m2`); give at most one of the two leak forms.
    pushrod_contact_stroke_m : float or None
        Push-rod stroke at shoe contact [m], overriding ``Chamber.x_bmax_m`` of (4.55)/(4.58)
        (healthy Table I value 0.0254 m; CVSA readjustment limit of a Type-20, 44.5 mm).
    flow_area_scale : float
        Factor in (0, 1] on the inlet and exhaust flow areas of (4.51): a restricted valve or
        line below 1.
    low_supply_psig : float or None
        Low supply [psig]: the regulated supply input is capped at this value
        (:func:`apply_to_inputs`); in reservoir mode the reservoir starts at it
        (:func:`apply_to_params`).
    perturb_fraction : float
        Every Table I value is scaled by an independent factor from U(1-f, 1+f), 0 <= f < 1
        (:meth:`ModelParams.perturbed`).
    seed : int
        Seed of the perturbation's random generator (``numpy.random.default_rng``).

    Raises
    ------
    ScenarioError
        On a negative or non-finite size, both leak forms given, a flow scale outside (0, 1],
        a push-rod stroke <= 0, a supply below 0 psig, a fraction outside [0, 1) or a negative
        or non-integer seed.
    """

    leak_area_m2: float | None = None
    leak_rate_psi_per_min: float | None = None
    pushrod_contact_stroke_m: float | None = None
    flow_area_scale: float = 1.0
    low_supply_psig: float | None = None
    perturb_fraction: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.leak_area_m2 is not None and self.leak_rate_psi_per_min is not None:
            raise ScenarioError("give the leak either as leak_area_m2 or as "
                                "leak_rate_psi_per_min, not both")
        if self.leak_area_m2 is not None:
            if _check_finite("leak_area_m2", self.leak_area_m2) < 0.0:
                raise ScenarioError(f"leak_area_m2 must be >= 0 m^2, got {self.leak_area_m2}")
        if self.leak_rate_psi_per_min is not None:
            if _check_finite("leak_rate_psi_per_min", self.leak_rate_psi_per_min) < 0.0:
                raise ScenarioError("leak_rate_psi_per_min must be >= 0 psi/min, got "
                                    f"{self.leak_rate_psi_per_min}")
        if self.pushrod_contact_stroke_m is not None:
            if _check_finite("pushrod_contact_stroke_m", self.pushrod_contact_stroke_m) <= 0.0:
                raise ScenarioError("pushrod_contact_stroke_m must be > 0 m, got "
                                    f"{self.pushrod_contact_stroke_m}")
        scale = _check_finite("flow_area_scale", self.flow_area_scale)
        if not 0.0 < scale <= 1.0:
            raise ScenarioError(f"flow_area_scale must be in (0, 1] (a restriction), got "
                                f"{self.flow_area_scale}")
        if self.low_supply_psig is not None:
            if _check_finite("low_supply_psig", self.low_supply_psig) < 0.0:
                raise ScenarioError(f"low_supply_psig must be >= 0 psig, got "
                                    f"{self.low_supply_psig}")
        fraction = _check_finite("perturb_fraction", self.perturb_fraction)
        if not 0.0 <= fraction < 1.0:
            raise ScenarioError(f"perturb_fraction must be in [0, 1), got "
                                f"{self.perturb_fraction}")
        if (not isinstance(self.seed, int | np.integer) or isinstance(self.seed, bool)
                or self.seed < 0):
            raise ScenarioError(f"seed must be a non-negative integer, got {self.seed!r}")


def _leak_rate_per_area(params: ModelParams, chamber_psig: float) -> float:
    """Applied-leakage rate [psi/min] per m^2 of leak area at ``chamber_psig`` [psig].

    |(4.66)| at P_b = chamber pressure, P_o = P_atm, T_o = T_atm, A = 1 m^2, times
    R T_res / V_res (isothermal reservoir, (4.42)), in psi/min.
    """
    psig = _check_finite("chamber_psig", chamber_psig)
    if psig <= 0.0:
        raise ScenarioError(f"chamber_psig must be > 0 psig (no leak flow at atmosphere), "
                            f"got {chamber_psig}")
    fl = params.flow
    p_b_pa = psig_to_abs_pa(psig, fl.p_atm_pa)
    mdot_per_m2 = abs(kernel.nozzle_mass_flow(p_b_pa, fl.p_atm_pa, fl.t_atm_k, 1.0, fl.c_d,
                                              fl.gamma, fl.r_j_per_kg_k))
    sup = params.supply
    pa_per_s_per_m2 = mdot_per_m2 * fl.r_j_per_kg_k * sup.reservoir_t_k / sup.reservoir_volume_m3
    return pa_per_s_per_m2 * 60.0 / PSI_PA


def leak_rate_for_area_psi_per_min(params: ModelParams, area_m2: float,
                                   chamber_psig: float = DEFAULT_LEAK_TEST_PSIG) -> float:
    """Applied-leakage rate [psi/min] that a leak of ``area_m2`` causes.

    The reservoir pressure falls at mdot_leak R T_res / V_res while the brake is held at
    ``chamber_psig`` with the compressor off; mdot_leak is the kernel's leak flow, (4.66) with
    P_o = P_atm, T_o = T_atm (module docstring).

    Parameters
    ----------
    params : ModelParams
        Plant parameters: flow constants, P_atm, T_atm and the reservoir's V_res, T_res.
    area_m2 : float
        Effective leak area [m^2], >= 0.
    chamber_psig : float
        Chamber pressure of the test [psig], > 0.

    Returns
    -------
    float
        Reservoir pressure drop rate [psi/min], >= 0.

    Raises
    ------
    ScenarioError
        On a negative area or a chamber pressure <= 0 psig.
    """
    area = _check_finite("area_m2", area_m2)
    if area < 0.0:
        raise ScenarioError(f"leak area must be >= 0 m^2, got {area_m2}")
    return area * _leak_rate_per_area(params, chamber_psig)


def leak_area_for_rate_m2(params: ModelParams, rate_psi_per_min: float,
                          chamber_psig: float = DEFAULT_LEAK_TEST_PSIG) -> float:
    """Leak area [m^2] that makes the reservoir fall at ``rate_psi_per_min`` in the test.

    Exact inverse of :func:`leak_rate_for_area_psi_per_min` (the leak flow is proportional to
    the area). For the default Table I plant and a 0.03 m^3 reservoir, 3 psi/min (the CDL
    limit of a single vehicle) is about 4.6e-8 m^2, a hole of about 0.24 mm diameter.

    Parameters
    ----------
    params : ModelParams
        Plant parameters (see :func:`leak_rate_for_area_psi_per_min`).
    rate_psi_per_min : float
        Reservoir pressure drop rate [psi/min], >= 0.
    chamber_psig : float
        Chamber pressure of the test [psig], > 0.

    Returns
    -------
    float
        Effective leak area [m^2].

    Raises
    ------
    ScenarioError
        On a negative rate or a chamber pressure <= 0 psig.
    """
    rate = _check_finite("rate_psi_per_min", rate_psi_per_min)
    if rate < 0.0:
        raise ScenarioError(f"leak rate must be >= 0 psi/min, got {rate_psi_per_min}")
    return rate / _leak_rate_per_area(params, chamber_psig)


def apply_to_params(params: ModelParams, spec: FaultSpec) -> ModelParams:
    """Model parameters of the faulty plant.

    In this order: the Table I perturbation (seeded), the push-rod override of
    ``Chamber.x_bmax_m``, the low reservoir start (reservoir mode only), then the faults. A
    leak given as a rate is converted with the perturbed plant's parameters at
    :data:`DEFAULT_LEAK_TEST_PSIG`, so the plant really leaks at that rate.

    The spec's primary leak and flow-area scale replace those already in ``params.faults``;
    its secondary leak is kept.

    Parameters
    ----------
    params : ModelParams
        The healthy plant.
    spec : FaultSpec
        The faults.

    Returns
    -------
    ModelParams
        The faulty plant.
    """
    out = params
    if spec.perturb_fraction > 0.0:
        out = out.perturbed(spec.perturb_fraction, np.random.default_rng(spec.seed))
    if spec.pushrod_contact_stroke_m is not None:
        out = out.replace_section("chamber", x_bmax_m=float(spec.pushrod_contact_stroke_m))
    if spec.low_supply_psig is not None and out.supply.mode == "reservoir":
        out = out.replace_section("supply", reservoir_initial_pa=psig_to_abs_pa(
            float(spec.low_supply_psig), out.flow.p_atm_pa))
    if spec.leak_area_m2 is not None:
        leak_m2 = float(spec.leak_area_m2)
    elif spec.leak_rate_psi_per_min is not None:
        leak_m2 = leak_area_for_rate_m2(out, spec.leak_rate_psi_per_min)
    else:
        leak_m2 = 0.0
    faults: Faults = replace(params.faults, leak_area_m2=leak_m2,
                             flow_area_scale=float(spec.flow_area_scale))
    return out.with_faults(faults)


def apply_to_inputs(inputs: InputSeries, params: ModelParams, spec: FaultSpec) -> InputSeries:
    """Inputs with the low-supply fault: supply pressure capped at ``spec.low_supply_psig``.

    In reservoir mode the model ignores the supply input (the reservoir is the supply) and the
    fault acts through :func:`apply_to_params`; the cap is applied anyway and is harmless.

    Parameters
    ----------
    inputs : InputSeries
        Model inputs; ``supply_pa`` [Pa abs].
    params : ModelParams
        The plant whose P_atm is the gauge reference.
    spec : FaultSpec
        The faults; only ``low_supply_psig`` acts here.

    Returns
    -------
    InputSeries
        ``inputs`` itself without a low-supply fault, else a copy with
        supply_pa = min(supply_pa, P_atm + low_supply_psig) [Pa abs].
    """
    if spec.low_supply_psig is None:
        return inputs
    cap_pa = psig_to_abs_pa(float(spec.low_supply_psig), params.flow.p_atm_pa)
    supply = np.minimum(np.asarray(inputs.supply_pa, dtype=np.float64), cap_pa)
    return replace(inputs, supply_pa=supply)


def describe(spec: FaultSpec) -> str:
    """One line for logs and plot titles, e.g. ``"leak 3.0 psi/min, push rod 51 mm at contact"``.

    ``"fault-free"`` when the spec changes nothing.
    """
    parts: list[str] = []
    if spec.leak_rate_psi_per_min is not None and spec.leak_rate_psi_per_min > 0.0:
        parts.append(f"leak {spec.leak_rate_psi_per_min:.1f} psi/min")
    if spec.leak_area_m2 is not None and spec.leak_area_m2 > 0.0:
        parts.append(f"leak {spec.leak_area_m2 * 1e6:.3g} mm^2")
    if spec.pushrod_contact_stroke_m is not None:
        parts.append(f"push rod {spec.pushrod_contact_stroke_m * 1e3:.3g} mm at contact")
    if spec.flow_area_scale != 1.0:
        parts.append(f"flow area x{spec.flow_area_scale:.3g}")
    if spec.low_supply_psig is not None:
        parts.append(f"supply {spec.low_supply_psig:.3g} psig")
    if spec.perturb_fraction > 0.0:
        parts.append(f"Table I +/-{spec.perturb_fraction * 100:.3g} % (seed {spec.seed})")
    return ", ".join(parts) if parts else "fault-free"


__all__ = [
    "DEFAULT_LEAK_TEST_PSIG", "FaultSpec", "apply_to_inputs", "apply_to_params", "describe",
    "leak_area_for_rate_m2", "leak_rate_for_area_psi_per_min",
]
