"""Model parameters as frozen dataclasses, loaded from ``configs/*.toml``.

Units are in every field name. The defaults live in ``configs/table1.toml`` (Table I of the
thesis, with the A_b correction and the labelled assumptions); nothing here hard-codes them.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from airbrake_diag.errors import ConfigError
from airbrake_diag.model import kernel


@dataclass(frozen=True)
class PrimaryCircuit:
    """Treadle (E-7) valve, primary circuit: (4.15), (4.17), (4.51); Table I."""

    a_pv_m2: float
    a_pv1_m2: float
    a_pp_m2: float
    k_ss_n_per_m: float
    f_1_n: float
    k_2_n_per_m: float
    l_1_n: float
    l_2_n_per_m: float
    x_pt_m: float
    r_pv_m: float
    r_pp_m: float
    inlet_lift_max_m: float
    exhaust_lift_max_m: float


@dataclass(frozen=True)
class Chamber:
    """Brake chamber: (4.55), (4.58), (4.59), (4.67); Table I (A_b corrected to Type-20)."""

    a_b_m2: float
    k_b_n_per_m: float
    f_kbi_n: float
    v_o1_m3: float
    x_bmax_m: float

    def pushout_pressure_pa(self, p_atm_pa: float) -> float:
        """Push-out pressure P_t = P_atm + F_kbi / A_b [Pa abs], (4.55)/(4.58)."""
        return p_atm_pa + self.f_kbi_n / self.a_b_m2

    def contact_pressure_pa(self, p_atm_pa: float) -> float:
        """Pressure [Pa abs] at which the stroke reaches x_bmax (shoe contact), (4.58)."""
        return p_atm_pa + (self.f_kbi_n + self.k_b_n_per_m * self.x_bmax_m) / self.a_b_m2

    @property
    def v_o2_m3(self) -> float:
        """Full-stroke volume V_o2 = V_o1 + A_b x_bmax [m^3], (4.55)."""
        return self.v_o1_m3 + self.a_b_m2 * self.x_bmax_m


@dataclass(frozen=True)
class Flow:
    """Isentropic nozzle flow, (4.60)-(4.66); Table I plus the line flow-area factor."""

    c_d: float
    gamma: float
    r_j_per_kg_k: float
    t_o_k: float
    t_atm_k: float
    p_atm_pa: float
    line_area_factor: float


@dataclass(frozen=True)
class Secondary:
    """Relay (secondary) circuit, (4.20), (4.35), (4.37). All but A_rp, A'_rp are ASSUMPTIONS."""

    enabled: bool
    a_rp_m2: float
    a_rp_prime_m2: float
    a_sv_m2: float
    k_rp_n_per_m: float
    k_4_n_per_m: float
    f_3_n: float
    f_krpie_n: float
    x_st_m: float
    x_contact_gap_m: float
    r_sv_m: float
    r_rp_m: float


@dataclass(frozen=True)
class Supply:
    """What feeds P_s: a regulated supply (thesis bench) or a reservoir with a compressor."""

    mode: str
    reservoir_volume_m3: float
    reservoir_initial_pa: float
    reservoir_t_k: float
    compressor_enabled: bool
    compressor_mass_flow_kg_s: float
    governor_cut_in_pa: float
    governor_cut_out_pa: float


@dataclass(frozen=True)
class Numerics:
    """Integration settings; chapter V uses RK4 at dt = 1e-4 s."""

    dt_s: float


@dataclass(frozen=True)
class Faults:
    """Faults injected into the simulated plant (the fault-free model has all defaults).

    ``leak_area_m2``: effective orifice [m^2] from the primary chamber/hose to atmosphere.
    ``flow_area_scale``: multiplies the inlet and exhaust flow areas (< 1: restricted valve or
    line). ``secondary_leak_area_m2``: the same leak for the secondary chamber. Push rod out of
    adjustment is a larger ``Chamber.x_bmax_m`` and low supply a lower supply input; see
    :mod:`airbrake_diag.sim.faults`.
    """

    leak_area_m2: float = 0.0
    flow_area_scale: float = 1.0
    secondary_leak_area_m2: float = 0.0


_SECTIONS: dict[str, type] = {
    "primary": PrimaryCircuit,
    "chamber": Chamber,
    "flow": Flow,
    "secondary": Secondary,
    "supply": Supply,
    "numerics": Numerics,
}


@dataclass(frozen=True)
class ModelParams:
    """All parameters of one brake model (one treadle valve and its chambers)."""

    primary: PrimaryCircuit
    chamber: Chamber
    flow: Flow
    secondary: Secondary
    supply: Supply
    numerics: Numerics
    faults: Faults = Faults()

    def with_faults(self, faults: Faults) -> ModelParams:
        return replace(self, faults=faults)

    def replace_section(self, section: str, **values: Any) -> ModelParams:
        """Return a copy with fields of one section replaced, e.g. ``("chamber", x_bmax_m=0.05)``."""
        return replace(self, **{section: replace(getattr(self, section), **values)})

    def kernel_vector(self) -> np.ndarray:
        """Flat float64 parameter vector in :data:`kernel.PARAM_NAMES` order."""
        flat: dict[str, float] = {}
        for section in (self.primary, self.chamber, self.flow, self.secondary, self.supply):
            for f in fields(section):
                flat[f.name] = getattr(section, f.name)
        flat["secondary_enabled"] = 1.0 if self.secondary.enabled else 0.0
        flat["reservoir_mode"] = 1.0 if self.supply.mode == "reservoir" else 0.0
        flat["compressor_enabled"] = 1.0 if self.supply.compressor_enabled else 0.0
        flat["leak_area_m2"] = self.faults.leak_area_m2
        flat["flow_area_scale"] = self.faults.flow_area_scale
        flat["secondary_leak_area_m2"] = self.faults.secondary_leak_area_m2
        flat.update(dict.fromkeys(kernel.DERIVED_NAMES, 0.0))
        vec = np.array([float(flat[name]) for name in kernel.PARAM_NAMES], dtype=np.float64)
        return kernel.fill_derived(vec)

    def perturbed(self, fraction: float, rng: np.random.Generator) -> ModelParams:
        """Every measured Table I value of the valve and chamber scaled by an independent
        uniform factor in [1-f, 1+f] (:data:`TABLE_I_FIELDS`).

        Not perturbed: gamma, R, the surroundings (P_atm, T_o), the assumptions and the
        numerics. It models a real valve and chamber that differ from the bench unit.
        """
        out = self
        for section, names in TABLE_I_FIELDS.items():
            current = getattr(out, section)
            values = {n: getattr(current, n) * (1.0 + rng.uniform(-fraction, fraction))
                      for n in names}
            out = out.replace_section(section, **values)
        return out


#: The fields that carry Table I's measured values (perturbed in robustness runs).
TABLE_I_FIELDS: dict[str, tuple[str, ...]] = {
    "primary": ("a_pv_m2", "a_pv1_m2", "a_pp_m2", "k_ss_n_per_m", "f_1_n", "k_2_n_per_m",
                "l_1_n", "l_2_n_per_m", "x_pt_m", "r_pv_m", "r_pp_m"),
    "chamber": ("a_b_m2", "k_b_n_per_m", "f_kbi_n", "v_o1_m3", "x_bmax_m"),
    "flow": ("c_d",),
}
# P_atm and T_o are in Table I too, but they describe the surroundings, not the valve or
# chamber; perturbing P_atm would also shift the gauge zero of every pressure.


def _default_config_text() -> str:
    """The packaged ``configs/table1.toml`` (wheel) or the repository copy (source tree)."""
    repo_copy = Path(__file__).resolve().parents[2] / "configs" / "table1.toml"
    if repo_copy.is_file():
        return repo_copy.read_text()
    return resources.files("airbrake_diag").joinpath("_configs/table1.toml").read_text()


def params_from_mapping(data: dict[str, Any], source: str = "<mapping>") -> ModelParams:
    """Build :class:`ModelParams` from a parsed TOML mapping, with readable errors."""
    sections = {}
    for name, cls in _SECTIONS.items():
        if name not in data:
            raise ConfigError(f"{source}: missing section [{name}]")
        raw = data[name]
        expected = {f.name: f for f in fields(cls)}
        unknown = sorted(set(raw) - set(expected))
        if unknown:
            raise ConfigError(f"{source}: [{name}] has unknown keys {unknown}")
        missing = sorted(set(expected) - set(raw))
        if missing:
            raise ConfigError(f"{source}: [{name}] is missing keys {missing}")
        values = {}
        for key, f in expected.items():
            value = raw[key]
            if f.type in ("float", float):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ConfigError(f"{source}: [{name}] {key} must be a number, got {value!r}")
                value = float(value)
            elif f.type in ("bool", bool) and not isinstance(value, bool):
                raise ConfigError(f"{source}: [{name}] {key} must be true or false")
            values[key] = value
        sections[name] = cls(**values)
    params = ModelParams(**sections)
    _validate(params, source)
    return params


def _validate(p: ModelParams, source: str) -> None:
    if p.supply.mode not in ("regulated", "reservoir"):
        raise ConfigError(f"{source}: [supply] mode must be 'regulated' or 'reservoir'")
    positive = [("numerics", "dt_s"), ("chamber", "a_b_m2"), ("chamber", "k_b_n_per_m"),
                ("chamber", "v_o1_m3"), ("chamber", "x_bmax_m"), ("primary", "k_2_n_per_m"),
                ("primary", "l_2_n_per_m"), ("flow", "p_atm_pa"), ("flow", "t_o_k"),
                ("flow", "line_area_factor"), ("supply", "reservoir_volume_m3")]
    for section, key in positive:
        if not getattr(getattr(p, section), key) > 0.0:
            raise ConfigError(f"{source}: [{section}] {key} must be > 0")
    if p.flow.gamma <= 1.0:
        raise ConfigError(f"{source}: [flow] gamma must be > 1")


def load_params(path: str | Path | None = None) -> ModelParams:
    """Load model parameters from a TOML file; ``None`` loads the embedded Table I default."""
    if path is None:
        text, source = _default_config_text(), "configs/table1.toml"
    else:
        try:
            text, source = Path(path).read_text(), str(path)
        except OSError as exc:
            raise ConfigError(f"cannot read config {path}: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from exc
    if "model" in data and isinstance(data["model"], dict):
        data = data["model"]
    return params_from_mapping(data, source)


def hold_pressure_pa(params: ModelParams, pedal_force_n: float, plunger_m: float,
                     supply_pa: float) -> float:
    """Primary delivery pressure [Pa abs] of the hold phase: (4.15) solved at x_pp = x_pt.

    With the secondary circuit off (F_reacn^p2 = 0), the balance
    K_2 x_pt = K_ss x_p + F_p + F_1 - P_pd (A_pp - A_pv) - P_ps A_pv1 + P_atm A_pp.
    """
    pr = params.primary
    num = (pr.k_ss_n_per_m * plunger_m + pedal_force_n + pr.f_1_n - supply_pa * pr.a_pv1_m2
           + params.flow.p_atm_pa * pr.a_pp_m2 - pr.k_2_n_per_m * pr.x_pt_m)
    return num / (pr.a_pp_m2 - pr.a_pv_m2)


def pedal_force_for_pressure_n(params: ModelParams, delivery_pa: float, plunger_m: float,
                               supply_pa: float) -> float:
    """Pedal force [N] whose (4.15) hold balance is ``delivery_pa`` [Pa abs]: inverse of
    :func:`hold_pressure_pa`."""
    pr = params.primary
    return (delivery_pa * (pr.a_pp_m2 - pr.a_pv_m2) - pr.k_ss_n_per_m * plunger_m - pr.f_1_n
            + supply_pa * pr.a_pv1_m2 - params.flow.p_atm_pa * pr.a_pp_m2
            + pr.k_2_n_per_m * pr.x_pt_m)


def as_dict(params: ModelParams) -> dict[str, Any]:
    """Nested plain dict of all parameters (for metadata and reports)."""
    return dataclasses.asdict(params)


__all__ = [
    "Chamber", "Faults", "Flow", "ModelParams", "Numerics", "PrimaryCircuit", "Secondary",
    "Supply", "TABLE_I_FIELDS", "as_dict", "hold_pressure_pa", "load_params",
    "pedal_force_for_pressure_n", "params_from_mapping",
]
