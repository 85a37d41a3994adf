"""The whole-vehicle model as an object that advances to a requested time (like ``BrakeModel``).

A vehicle is one treadle valve, its primary and secondary deliveries, relay valves with their
own reservoirs and control lines, and one brake chamber per wheel position: all in one
compiled state vector (:mod:`airbrake_diag.model.vehicle_kernel`). Pure: no clock; the only
file reading is :func:`load_topology` (the vehicle TOML and the relay parameter files it
names), which returns frozen data.

The vehicle TOML schema (issue 10; the same names the config loader ``airbrake_diag.vehicle``
validates): ``[vehicle] model_config``, ``[[relay_valves]]`` (``id``, ``unit``, ``pilot`` =
"primary" | "secondary" | "trailer_control", ``control_line_volume_m3``,
``control_line_delay_s``, ``crack_pressure_kpa`` (27.6), ``params`` ("relay_valve.toml")) and
per ``[[chambers]]`` ``id``, ``type`` (9, 12, 16, 20, 24, 30, 36), ``long_stroke``, ``axle``,
``side``, ``unit``, ``feed`` ("treadle" or a relay id), ``circuit`` (for a chamber on the
treadle: "primary" or "secondary"), ``hose_volume_m3`` (0). Only what the model needs is read
here; unknown keys are left to the config loader.

Chamber types (ASSUMPTIONS, docs/model.md "The whole vehicle"): a Type-N chamber has N in^2 of
diaphragm area A_b (FMVSS 121 Table V) and Table I's Type-20 return-spring preload F_kbi, rate
K_b (so the same push-out pressure, 4.0 psi: no public source gives another) and dead volume
V_o1 scaled by N/20, plus the chamber's ``hose_volume_m3``. The healthy stroke at shoe contact
x_bmax is Table I's 25.4 mm up to Type 24 and 38.1 mm (1 1/2 in, the low end of the healthy
automatic-adjuster stroke of a Type 30 in the Peterbilt manual, vehicle-facts.md section 2)
for Types 30 and 36.
The model sees the service side of a spring-brake chamber; the parking side is held released
(its section charged), so it adds no force and no volume to the service side.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from airbrake_diag.errors import ConfigError
from airbrake_diag.model import kernel
from airbrake_diag.model import vehicle_kernel as vk
from airbrake_diag.model.params import ModelParams, load_params

#: Chamber types (Type-N = N in^2 effective area, FMVSS 121 Table V).
CHAMBER_TYPES = (9, 12, 16, 20, 24, 30, 36)
#: ASSUMPTION: healthy push-rod stroke at shoe contact [m] of the larger types (module
#: docstring); smaller types use Table I's x_bmax (25.4 mm).
LARGE_TYPE_CONTACT_STROKE_M = 0.0381
LARGE_TYPES = (30, 36)
#: Table I's chamber is a Type-20.
TABLE_I_TYPE = 20
#: One square inch [m^2]: a Type-N chamber has N in^2 of effective area.
SQUARE_INCH_M2 = 0.00064516
PILOTS = ("primary", "secondary", "trailer_control")
SIDES = ("left", "right")
UNITS = ("tractor", "trailer")
DEFAULT_RELAY_PARAMS = "relay_valve.toml"
DEFAULT_CRACK_KPA = 27.6


@dataclass(frozen=True)
class RelayParams:
    """A relay valve's parameters (``configs/relay_valve.toml`` ``[relay]``): all ASSUMPTIONS.

    The piston balance of :func:`vehicle_kernel.relay_piston` ((4.35)/(4.37) gauge form), the
    port geometry of (4.51), the per-output line factor, the reservoir and its charging orifice,
    and the flow-area scale of the control line's path out of the treadle valve.
    """

    piston_area_m2: float
    k_apply_n_per_m: float
    k_exhaust_n_per_m: float
    x_st_m: float
    f_offset_n: float
    inlet_radius_m: float
    exhaust_radius_m: float
    inlet_lift_max_m: float
    exhaust_lift_max_m: float
    line_area_factor: float
    reservoir_volume_m3: float
    charge_area_m2: float
    control_line_area_scale: float


@dataclass(frozen=True)
class FollowerParams:
    """The treadle's secondary circuit as a follower of the primary delivery
    (``[treadle_secondary]`` of ``configs/relay_valve.toml``): all ASSUMPTIONS."""

    piston_area_m2: float
    k_apply_n_per_m: float
    k_exhaust_n_per_m: float
    x_st_m: float
    offset_kpa: float
    inlet_radius_m: float
    exhaust_radius_m: float


@dataclass(frozen=True)
class RelayValveSpec:
    """One relay valve of the topology."""

    id: str
    unit: str
    pilot: str
    control_line_volume_m3: float
    control_line_delay_s: float
    crack_pressure_kpa: float
    params: RelayParams


@dataclass(frozen=True)
class ChamberSpec:
    """One brake chamber (wheel position) of the topology."""

    id: str
    type: int
    long_stroke: bool
    axle: int
    side: str
    unit: str
    feed: str
    circuit: str
    hose_volume_m3: float


@dataclass(frozen=True)
class VehicleTopology:
    """Treadle valve, relay valves and chambers, with the Table I model and the follower."""

    name: str
    source: str
    model: ModelParams
    follower: FollowerParams
    relays: tuple[RelayValveSpec, ...]
    chambers: tuple[ChamberSpec, ...]

    def chamber(self, chamber_id: str) -> ChamberSpec:
        for c in self.chambers:
            if c.id == chamber_id:
                return c
        raise ConfigError(f"{self.source}: no chamber {chamber_id!r}; chambers: "
                          f"{', '.join(c.id for c in self.chambers)}")

    def chamber_params(self, chamber_id: str) -> ModelParams:
        """Table I model parameters with this chamber's type-scaled section (module docstring):
        what a bench ``BrakeModel`` of this chamber alone would use."""
        return chamber_model_params(self.model, self.chamber(chamber_id))


def chamber_model_params(model: ModelParams, c: ChamberSpec) -> ModelParams:
    """``model`` with the chamber section of a Type ``c.type`` chamber (module docstring).

    A_b is N in^2 exactly (FMVSS 121 Table V, as ``configs/chamber_types.toml``), so a Type-20
    chamber without extra hose is what the bench pipeline uses (``VehicleConfig.model_for``);
    F_kbi, K_b and V_o1 are Table I's times N/20.
    """
    ch = model.chamber
    s = c.type / TABLE_I_TYPE
    x_bmax = LARGE_TYPE_CONTACT_STROKE_M if c.type in LARGE_TYPES else ch.x_bmax_m
    area = c.type * SQUARE_INCH_M2
    if c.type == TABLE_I_TYPE:
        return model.replace_section("chamber", a_b_m2=area,
                                     v_o1_m3=ch.v_o1_m3 + c.hose_volume_m3)
    return model.replace_section("chamber", a_b_m2=area, f_kbi_n=ch.f_kbi_n * s,
                                 k_b_n_per_m=ch.k_b_n_per_m * s,
                                 v_o1_m3=ch.v_o1_m3 * s + c.hose_volume_m3, x_bmax_m=x_bmax)


# ------------------------------------------------------------------------------ loading
def _number(table: dict, key: str, where: str, default: float | None = None,
            minimum: float | None = None, strict_min: bool = False) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where} is missing {key!r}")
        return float(default)
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where} {key} must be a finite number, got {value!r}")
    if minimum is not None and (value < minimum or (strict_min and value == minimum)):
        raise ConfigError(f"{where} {key} must be {'>' if strict_min else '>='} {minimum}, "
                          f"got {value!r}")
    return float(value)


def _section(cls: type, raw: Any, where: str) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} is missing")
    expected = [f.name for f in fields(cls)]
    unknown = sorted(set(raw) - set(expected))
    if unknown:
        raise ConfigError(f"{where} has unknown keys {unknown}")
    positive = {"piston_area_m2", "k_apply_n_per_m", "k_exhaust_n_per_m", "inlet_radius_m",
                "exhaust_radius_m", "inlet_lift_max_m", "exhaust_lift_max_m",
                "line_area_factor", "control_line_area_scale"}
    values = {name: _number(raw, name, where, minimum=0.0, strict_min=name in positive)
              for name in expected}
    return cls(**values)


def load_relay_file(path: Path) -> tuple[RelayParams, FollowerParams]:
    """``[relay]`` and ``[treadle_secondary]`` of a relay parameter file."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read relay parameters {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    relay = _section(RelayParams, data.get("relay"), f"{path}: [relay]")
    follower = _section(FollowerParams, data.get("treadle_secondary"),
                        f"{path}: [treadle_secondary]")
    return relay, follower


def _string(table: dict, key: str, where: str, choices: tuple[str, ...] | None = None,
            default: str | None = None) -> str:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where} is missing {key!r}")
        return default
    value = table[key]
    if not isinstance(value, str) or (choices is not None and value not in choices):
        want = f"one of {', '.join(repr(c) for c in choices)}" if choices else "a string"
        raise ConfigError(f"{where} {key} must be {want}, got {value!r}")
    return value


def topology_from_mapping(data: dict, source: str, base: Path,
                          model: ModelParams | None = None) -> VehicleTopology:
    """Build the topology from a parsed vehicle TOML (paths relative to ``base``)."""
    veh = data.get("vehicle")
    if not isinstance(veh, dict):
        raise ConfigError(f"{source}: missing section [vehicle]")
    if model is None:
        model = load_params(base / _string(veh, "model_config", f"{source}: [vehicle]"))
    relay_cache: dict[str, tuple[RelayParams, FollowerParams]] = {}

    def relay_file(name: str) -> tuple[RelayParams, FollowerParams]:
        if name not in relay_cache:
            path = base / name
            if not path.is_file():
                from airbrake_diag.vehicle import config_dir
                path = config_dir() / name
            relay_cache[name] = load_relay_file(path)
        return relay_cache[name]

    _relay_default, follower = relay_file(DEFAULT_RELAY_PARAMS)
    relays = []
    raw_relays = data.get("relay_valves", [])
    if not isinstance(raw_relays, list):
        raise ConfigError(f"{source}: relay_valves must be an array of tables [[relay_valves]]")
    for n, r in enumerate(raw_relays):
        where = f"{source}: [relay_valves[{n}]]"
        rid = _string(r, "id", where)
        if rid == "treadle":
            raise ConfigError(f"{where} id 'treadle' is reserved for the treadle valve")
        relays.append(RelayValveSpec(
            id=rid, unit=_string(r, "unit", where, UNITS),
            pilot=_string(r, "pilot", where, PILOTS),
            control_line_volume_m3=_number(r, "control_line_volume_m3", where, minimum=0.0,
                                           strict_min=True),
            control_line_delay_s=_number(r, "control_line_delay_s", where, minimum=0.0),
            crack_pressure_kpa=_number(r, "crack_pressure_kpa", where, DEFAULT_CRACK_KPA,
                                       minimum=0.0),
            params=relay_file(_string(r, "params", where, default=DEFAULT_RELAY_PARAMS))[0]))
    ids = [r.id for r in relays]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{source}: relay valve ids must be unique, got {ids}")
    chambers = []
    for n, c in enumerate(data.get("chambers", [])):
        where = f"{source}: [chambers[{n}]]"
        raw_type = c.get("type")
        try:
            ctype = int(str(raw_type))
        except ValueError:
            ctype = -1
        if ctype not in CHAMBER_TYPES:
            raise ConfigError(f"{where} type must be one of {list(CHAMBER_TYPES)}, "
                              f"got {raw_type!r}")
        feed = _string(c, "feed", where, default="treadle")
        if feed != "treadle" and feed not in ids:
            raise ConfigError(f"{where} feed {feed!r} is neither 'treadle' nor a relay valve "
                              f"id ({', '.join(ids) or 'none configured'})")
        axle = c.get("axle", 1)
        if isinstance(axle, bool) or not isinstance(axle, int) or axle < 1:
            raise ConfigError(f"{where} axle must be an integer >= 1, got {axle!r}")
        chambers.append(ChamberSpec(
            id=_string(c, "id", where), type=ctype, long_stroke=bool(c.get("long_stroke", False)),
            axle=axle, side=_string(c, "side", where, SIDES, default="left"),
            unit=_string(c, "unit", where, UNITS, default="tractor"), feed=feed,
            circuit=_string(c, "circuit", where, ("primary", "secondary"), default="primary"),
            hose_volume_m3=_number(c, "hose_volume_m3", where, 0.0, minimum=0.0)))
    if not chambers:
        raise ConfigError(f"{source}: no [[chambers]] configured")
    cids = [c.id for c in chambers]
    if len(set(cids)) != len(cids):
        raise ConfigError(f"{source}: chamber ids must be unique")
    for r in relays:
        if not any(c.feed == r.id for c in chambers):
            raise ConfigError(f"{source}: relay valve {r.id!r} feeds no chamber")
    topo = VehicleTopology(name=str(veh.get("name", Path(source).stem)), source=source,
                           model=model, follower=follower, relays=tuple(relays),
                           chambers=tuple(chambers))
    if not _outputs(topo)[0]:
        raise ConfigError(f"{source}: nothing on the treadle's primary delivery (a chamber "
                          "with feed = 'treadle', circuit = 'primary', or a relay piloted by "
                          "'primary' or 'trailer_control')")
    return topo


def load_topology(vehicle: Any) -> VehicleTopology:
    """The topology of a vehicle TOML path, or of a loaded ``VehicleConfig`` (its text and
    path; its model parameters are used as they are)."""
    if isinstance(vehicle, str | Path):
        p = Path(vehicle)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read vehicle config {p}: {exc.strerror}") from exc
        model = None
    else:
        p = Path(vehicle.path)
        text = vehicle.text
        model = vehicle.model
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from exc
    return topology_from_mapping(data, str(p), p.parent, model)


# ---------------------------------------------------------------------------- the model
def _outputs(topo: VehicleTopology) -> tuple[list, list, dict[str, list]]:
    """Outputs (("chamber", index) or ("line", relay index)) of the treadle's primary and
    secondary deliveries and of each relay."""
    prim: list[tuple[str, int]] = []
    sec: list[tuple[str, int]] = []
    per_relay: dict[str, list[tuple[str, int]]] = {r.id: [] for r in topo.relays}
    for i, c in enumerate(topo.chambers):
        if c.feed == "treadle":
            (prim if c.circuit == "primary" else sec).append(("chamber", i))
        else:
            per_relay[c.feed].append(("chamber", i))
    for j, r in enumerate(topo.relays):
        # ASSUMPTION: the trailer control line is fed through the tractor protection valve from
        # the primary delivery (its double check passes the higher circuit: the primary, which
        # the follower's offset keeps 4 psi above the secondary).
        (sec if r.pilot == "secondary" else prim).append(("line", j))
    return prim, sec, per_relay


@dataclass(frozen=True)
class VehicleSeries:
    """Vehicle outputs over a sampled run, one row per input sample. Pressures [Pa abs].

    ``chamber_pa`` / ``pushrod_m``: (n, n_chambers) in ``chamber_ids`` order;
    ``control_line_pa`` / ``relay_supply_pa``: (n, n_relays) in ``relay_ids`` order;
    ``valve_phase``: (n, n_valves) in ``valve_names`` order (0 hold, 1 apply, 2 exhaust).
    """

    t_s: np.ndarray
    chamber_ids: tuple[str, ...]
    relay_ids: tuple[str, ...]
    valve_names: tuple[str, ...]
    chamber_pa: np.ndarray
    pushrod_m: np.ndarray
    control_line_pa: np.ndarray
    relay_supply_pa: np.ndarray
    valve_phase: np.ndarray

    def chamber(self, chamber_id: str) -> np.ndarray:
        return self.chamber_pa[:, self.chamber_ids.index(chamber_id)]


@dataclass(frozen=True)
class ChamberFaults:
    """Plant faults of one chamber: leak orifice [m^2], flow-area scale of its line (0, 1],
    push-rod stroke at shoe contact [m] (None: the healthy type default)."""

    leak_area_m2: float = 0.0
    flow_area_scale: float = 1.0
    contact_stroke_m: float | None = None


@dataclass(frozen=True)
class FeedRecord:
    """Every valve's feed over an integrated span, sampled finer than the frames:
    ``t_s`` (n,) [s]; ``feed_pa``, ``supply_pa`` (n, n_valves) [Pa abs], the valve's delivery
    junction pressure (its chamber's pressure for a valve with one output) and supply;
    ``phase`` (n, n_valves) 0 hold, 1 apply, 2 exhaust; ``lift_in``/``lift_ex`` (n, n_valves)
    the step's mean bounded lifts [m]; ``ctrl_pa`` (n, n_valves) the pressure piloting each
    valve (nan for the treadle); ``p_pa`` (n, n_volumes) every volume's pressure.
    Columns: :meth:`VehicleModel.valve_index`, volumes as :meth:`VehicleModel.feed_context`.
    """

    t_s: np.ndarray
    feed_pa: np.ndarray
    supply_pa: np.ndarray
    phase: np.ndarray
    lift_in: np.ndarray
    lift_ex: np.ndarray
    ctrl_pa: np.ndarray
    p_pa: np.ndarray


@dataclass(frozen=True)
class FeedContext:
    """What a chamber's own fit needs of its valve besides the records
    (``vehicle_kernel.simulate_feed``): ``outputs`` the volume rows of the valve's outputs
    (their indices in the records' ``p_pa``), ``k`` this chamber's position among them,
    ``vp_out`` their volume rows (a copy), ``kp_v`` the valve's row (1, N_KCOL) and the
    hoses' full area [m^2] at flow scale 1 (2 pi r x_max times the line factor, (4.51))."""

    valve: int
    outputs: np.ndarray
    k: int
    vp_out: np.ndarray
    kp_v: np.ndarray
    hose_full_m2: float
    #: the chamber id of each output (None for a control line)
    output_ids: tuple


@dataclass(frozen=True)
class ChamberOverride:
    """A diagnosis model's own values for one chamber (a commissioned baseline's), each
    replacing the type default when not None: dead volume V_o1 [m^3] (4.55), preload F_kbi [N]
    (4.58), contact stroke x_bmax [m], and the hose's flow-area scale [-] (any positive value:
    1.0 is the type default, a baseline may find more)."""

    v_o1_m3: float | None = None
    f_kbi_n: float | None = None
    x_bmax_m: float | None = None
    flow_scale: float | None = None


class VehicleModel:
    """The whole vehicle in one compiled state: treadle, relays, control lines, chambers.

    Parameters
    ----------
    topology : VehicleTopology
        From :func:`load_topology`.
    t0_s : float
        Initial time [s].
    supply_pa : float
        Initial supply pressure [Pa abs]; the relay reservoirs start charged to it.
    faults : dict, optional
        Chamber id -> :class:`ChamberFaults` of a faulty plant.
    overrides : dict, optional
        Chamber id -> :class:`ChamberOverride`: a diagnosis model's commissioned values.
    """

    def __init__(self, topology: VehicleTopology, t0_s: float = 0.0,
                 supply_pa: float | None = None,
                 faults: dict[str, ChamberFaults] | None = None,
                 overrides: dict[str, ChamberOverride] | None = None) -> None:
        self.topology = topology
        model = topology.model
        faults = dict(faults or {})
        overrides = dict(overrides or {})
        unknown = sorted((set(faults) | set(overrides)) - {c.id for c in topology.chambers})
        if unknown:
            raise ConfigError(f"faults or overrides for unknown chambers {unknown}")
        self._p_atm = model.flow.p_atm_pa
        self.dt_s = model.numerics.dt_s
        prm = model.kernel_vector()
        prm[kernel.SEC_ON] = 0.0  # the secondary circuit is the follower valve here
        prm[kernel.LEAK_A] = 0.0
        prm[kernel.FLOW_SCALE] = 1.0
        self._prm = prm
        prim, sec, per_relay = _outputs(topology)
        if not prim:
            raise ConfigError(f"{topology.source}: nothing on the treadle's primary delivery "
                              "(its (4.15) balance needs a delivery volume)")
        n_ch = len(topology.chambers)
        n_rel = len(topology.relays)
        self.chamber_ids = tuple(c.id for c in topology.chambers)
        self._index = {cid: k for k, cid in enumerate(self.chamber_ids)}
        self.relay_ids = tuple(r.id for r in topology.relays)
        # valves: 0 treadle primary, [secondary follower], relays
        valve_names = ["treadle_primary"] + (["treadle_secondary"] if sec else [])
        valve_names += [f"relay:{r.id}" for r in topology.relays]
        self.valve_names = tuple(valve_names)
        relay_valve = {r.id: valve_names.index(f"relay:{r.id}") for r in topology.relays}
        n_v = len(valve_names)
        n_vol = n_ch + n_rel
        vp = np.zeros((n_vol, vk.N_VCOL))
        kp = np.zeros((n_v, vk.N_KCOL))
        self._chamber_params = []
        for i, c in enumerate(topology.chambers):
            cp = chamber_model_params(model, c).chamber
            f = faults.get(c.id, ChamberFaults())
            if not 0.0 < f.flow_area_scale <= 1.0 or f.leak_area_m2 < 0.0:
                raise ConfigError(f"{c.id}: flow_area_scale must be in (0, 1] and the leak "
                                  "area >= 0")
            x_bmax = cp.x_bmax_m if f.contact_stroke_m is None else float(f.contact_stroke_m)
            ov = overrides.get(c.id, ChamberOverride())
            scale = f.flow_area_scale
            if ov.x_bmax_m is not None:
                x_bmax = float(ov.x_bmax_m)
            if ov.v_o1_m3 is not None or ov.f_kbi_n is not None:
                cp = replace(cp, v_o1_m3=cp.v_o1_m3 if ov.v_o1_m3 is None else ov.v_o1_m3,
                             f_kbi_n=cp.f_kbi_n if ov.f_kbi_n is None else ov.f_kbi_n)
            if ov.flow_scale is not None:
                scale = float(ov.flow_scale)
            if not (x_bmax > 0.0 and scale > 0.0 and cp.v_o1_m3 > 0.0 and cp.f_kbi_n >= 0.0):
                raise ConfigError(f"{c.id}: the contact stroke, flow scale and dead volume "
                                  "must be > 0 and the preload >= 0")
            self._chamber_params.append(replace(cp, x_bmax_m=x_bmax))
            vp[i, vk.V_AB] = cp.a_b_m2
            vp[i, vk.V_KB] = cp.k_b_n_per_m
            vp[i, vk.V_FKBI] = cp.f_kbi_n
            vp[i, vk.V_VO1] = cp.v_o1_m3
            vp[i, vk.V_XBMAX] = x_bmax
            vp[i, vk.V_LEAK] = f.leak_area_m2
            vp[i, vk.V_SCALE] = scale
            vp[i, vk.V_KIND] = vk.VOLUME_CHAMBER
        for j, r in enumerate(topology.relays):
            o = n_ch + j
            vp[o, vk.V_VO1] = r.control_line_volume_m3
            vp[o, vk.V_SCALE] = r.params.control_line_area_scale
            vp[o, vk.V_KIND] = vk.VOLUME_LINE
        groups: list[list[tuple[str, int]]] = [prim] + ([sec] if sec else [])
        groups += [per_relay[r.id] for r in topology.relays]

        def vol_index(item: tuple[str, int]) -> int:
            return item[1] if item[0] == "chamber" else n_ch + item[1]

        out_ptr = [0]
        out_idx: list[int] = []
        for v, group in enumerate(groups):
            for item in group:
                o = vol_index(item)
                vp[o, vk.V_VALVE] = v
                out_idx.append(o)
            out_ptr.append(len(out_idx))
        pr, fl = model.primary, model.flow
        kp[0, vk.K_KIND] = vk.VALVE_TREADLE
        kp[0, vk.K_RIN] = pr.r_pv_m
        kp[0, vk.K_REX] = pr.r_pp_m
        kp[0, vk.K_LIN] = pr.inlet_lift_max_m
        kp[0, vk.K_LEX] = pr.exhaust_lift_max_m
        kp[0, vk.K_AFAC] = fl.line_area_factor
        if sec:
            fw = topology.follower
            kp[1, vk.K_KIND] = vk.VALVE_FOLLOWER
            kp[1, vk.K_RIN] = fw.inlet_radius_m
            kp[1, vk.K_REX] = fw.exhaust_radius_m
            kp[1, vk.K_LIN] = pr.inlet_lift_max_m
            kp[1, vk.K_LEX] = pr.exhaust_lift_max_m
            kp[1, vk.K_AFAC] = fl.line_area_factor
            kp[1, vk.K_APIST] = fw.piston_area_m2
            kp[1, vk.K_KAPP] = fw.k_apply_n_per_m
            kp[1, vk.K_KEX] = fw.k_exhaust_n_per_m
            kp[1, vk.K_XST] = fw.x_st_m
            kp[1, vk.K_FOFF] = fw.offset_kpa * 1e3 * fw.piston_area_m2
            kp[1, vk.K_CTRL] = 0
        max_delay = 0
        for j, r in enumerate(topology.relays):
            v = relay_valve[r.id]
            rp = r.params
            delay = int(round(r.control_line_delay_s / self.dt_s))
            max_delay = max(max_delay, delay)
            kp[v, vk.K_KIND] = vk.VALVE_RELAY
            kp[v, vk.K_RIN] = rp.inlet_radius_m
            kp[v, vk.K_REX] = rp.exhaust_radius_m
            kp[v, vk.K_LIN] = rp.inlet_lift_max_m
            kp[v, vk.K_LEX] = rp.exhaust_lift_max_m
            kp[v, vk.K_AFAC] = rp.line_area_factor
            kp[v, vk.K_APIST] = rp.piston_area_m2
            kp[v, vk.K_KAPP] = rp.k_apply_n_per_m
            kp[v, vk.K_KEX] = rp.k_exhaust_n_per_m
            kp[v, vk.K_XST] = rp.x_st_m
            kp[v, vk.K_FOFF] = rp.f_offset_n
            kp[v, vk.K_CRACK] = r.crack_pressure_kpa * 1e3
            kp[v, vk.K_CTRL] = n_ch + j
            kp[v, vk.K_DELAY] = delay
            kp[v, vk.K_VRES] = rp.reservoir_volume_m3
            kp[v, vk.K_ACHG] = rp.charge_area_m2
        self._vp = vk.fill_volume_derived(vp, self._p_atm, fl.gamma)
        self._kp = kp
        self._out_ptr = np.asarray(out_ptr, dtype=np.int64)
        self._out_idx = np.asarray(out_idx, dtype=np.int64)
        self._relay_valve = relay_valve
        self.n_chambers = n_ch
        self.t_s = float(t0_s)
        self.steps = 0
        p0 = self._p_atm
        sup = self._p_atm if supply_pa is None else float(supply_pa)
        self._p = np.full(n_vol, p0)
        self._p_res = np.full(n_v, sup)
        self._disc = np.zeros(vk.D_PHASE0 + 2 * n_v)
        self._disc[vk.D_PHASE0 + n_v:] = p0
        self._hist = np.full((n_v, max_delay + 1), p0)
        self._vflow = np.zeros((3, n_vol))
        self._kflow = np.zeros((4, n_v))
        #: accumulated port masses [kg]: rows inlet, exhaust, leak per volume (chambers, then
        #: control lines; positive into the volume), row 3 the reservoir charge per valve, row 4
        #: what each valve's inlet took from its supply (valves in ``valve_names`` order)
        self.port_mass_kg = np.zeros((5, max(n_vol, n_v)))
        self._inputs = (0.0, 0.0, sup)

    # ------------------------------------------------------------------ inputs
    def set_inputs(self, pedal_force_n: float, plunger_m: float,
                   supply_pa: float | None = None) -> None:
        """Inputs held from now on: F_p [N], x_p [m], supply P_s [Pa abs] (kept if None)."""
        sup = self._inputs[2] if supply_pa is None else float(supply_pa)
        self._inputs = (float(pedal_force_n), float(plunger_m), sup)

    def advance_to(self, t_s: float) -> int:
        """Integrate to ``t_s`` [s] with the held inputs; an earlier time is a no-op (0)."""
        span = float(t_s) - self.t_s
        if span <= 0.0:
            return 0
        f, x, ps = self._inputs
        n = vk.advance(self._p, self._p_res, self._disc, self._hist, f, x, ps, span, self.dt_s,
                       self._prm, self._vp, self._kp, self._out_ptr, self._out_idx,
                       self._vflow, self._kflow, self.port_mass_kg)
        self.t_s = float(t_s)
        self.steps += n
        return n

    def advance_ramp_to(self, t_s: float, pedal_force_n: float, plunger_m: float,
                        supply_pa: float | None = None, record_every_s: float = 0.0,
                        ) -> FeedRecord | None:
        """Integrate to ``t_s`` [s] with the inputs linear from the held ones to these
        (first-order hold: the inputs of a new sample at ``t_s``), then hold these. An earlier
        time only sets the inputs. With ``record_every_s`` > 0, returns every valve's feed
        (junction pressure, supply, phase) about that often over the span, and at its end."""
        f0, x0, ps0 = self._inputs
        self.set_inputs(pedal_force_n, plunger_m, supply_pa)
        return self._advance(t_s, f0, x0, ps0, record_every_s)

    def advance_held_to(self, t_s: float, record_every_s: float = 0.0) -> FeedRecord | None:
        """:meth:`advance_to` with the feed records of :meth:`advance_ramp_to`."""
        f, x, ps = self._inputs
        return self._advance(t_s, f, x, ps, record_every_s)

    def _advance(self, t_s: float, f0: float, x0: float, ps0: float,
                 record_every_s: float) -> FeedRecord | None:
        span = float(t_s) - self.t_s
        if span <= 0.0:
            return None
        f1, x1, ps1 = self._inputs
        every = max(int(round(record_every_s / self.dt_s)), 1) if record_every_s > 0.0 else 0
        n_rows = int(span / self.dt_s + 2) // max(every, 1) + 2 if every else 1
        n_k = self._kp.shape[0]
        rec_t = np.empty(n_rows)
        rec_pj = np.empty((n_rows, n_k))
        rec_ps = np.empty((n_rows, n_k))
        rec_ph = np.empty((n_rows, n_k))
        rec_p = np.empty((n_rows, self._vp.shape[0]))
        rec_lift = np.empty((n_rows, 2 * n_k))
        rec_ctrl = np.empty((n_rows, n_k))
        n, k = vk.advance_ramp(self._p, self._p_res, self._disc, self._hist, f0, f1, x0, x1,
                               ps0, ps1, span, self.dt_s, self._prm, self._vp, self._kp,
                               self._out_ptr, self._out_idx, self._vflow, self._kflow,
                               self.port_mass_kg, self.t_s, every, rec_t, rec_pj, rec_ps,
                               rec_ph, rec_p, rec_lift, rec_ctrl)
        self.t_s = float(t_s)
        self.steps += n
        if not every:
            return None
        return FeedRecord(rec_t[:k], rec_pj[:k], rec_ps[:k], rec_ph[:k], rec_lift[:k, :n_k],
                          rec_lift[:k, n_k:], rec_ctrl[:k], rec_p[:k])

    def feed_context(self, chamber_id: str) -> FeedContext:
        """The static part of a chamber's feed (:class:`FeedContext`)."""
        v = self._valve_of(chamber_id)
        outs = self._out_idx[self._out_ptr[v]:self._out_ptr[v + 1]].copy()
        kp = self._kp
        return FeedContext(
            valve=v, outputs=outs,
            k=int(np.nonzero(outs == self._chamber_index(chamber_id))[0][0]),
            vp_out=self._vp[outs].copy(), kp_v=kp[v:v + 1].copy(),
            hose_full_m2=self.hose_area_m2(chamber_id),
            output_ids=tuple(self.chamber_ids[o] if o < self.n_chambers else None
                             for o in outs))

    def valve_index(self, chamber_id: str) -> int:
        """Column of the chamber's valve in a :class:`FeedRecord`."""
        return self._valve_of(chamber_id)

    def charge_reservoirs(self, supply_pa: float) -> None:
        """Set every valve reservoir to ``supply_pa`` [Pa abs]: a vehicle whose reservoirs
        are charged (the diagnosis starts its model so on the first live supply sample)."""
        self._p_res[:] = float(supply_pa)

    def resync_chamber(self, chamber_id: str, chamber_pa: float) -> None:
        """Set one chamber's pressure [Pa abs] to a measurement (after a gap in the inputs or
        a clock jump), the rest of the vehicle as it is."""
        self._p[self._chamber_index(chamber_id)] = float(chamber_pa)

    def run_series(self, t_s: np.ndarray, pedal_force_n: np.ndarray, plunger_m: np.ndarray,
                   supply_pa: np.ndarray) -> VehicleSeries:
        """Run over sampled inputs (held between samples) from the current state, in compiled
        code; ``t_s[0]`` must equal the model's time (as :meth:`BrakeModel.run_series`)."""
        t = np.ascontiguousarray(t_s, dtype=np.float64)
        if len(t) == 0:
            raise ValueError("empty input series")
        if abs(t[0] - self.t_s) > 1e-12:
            raise ValueError(f"series starts at {t[0]} s, model is at {self.t_s} s")
        f = np.ascontiguousarray(pedal_force_n, dtype=np.float64)
        x = np.ascontiguousarray(plunger_m, dtype=np.float64)
        ps = np.ascontiguousarray(supply_pa, dtype=np.float64)
        n = len(t)
        n_vol = self._vp.shape[0]
        out_p = np.empty((n, n_vol))
        out_x = np.empty((n, n_vol))
        out_res = np.empty((n, self._kp.shape[0]))
        out_phase = np.empty((n, self._kp.shape[0]))
        self.steps += vk.simulate_series(
            self._p, self._p_res, self._disc, self._hist, t, f, x, ps, self.dt_s, self._prm,
            self._vp, self._kp, self._out_ptr, self._out_idx, self._vflow, self._kflow,
            self.port_mass_kg, out_p, out_x, out_res, out_phase)
        self.t_s = float(t[-1])
        self.set_inputs(f[-1], x[-1], ps[-1])
        n_ch = self.n_chambers
        rel_cols = [self._relay_valve[r] for r in self.relay_ids]
        return VehicleSeries(
            t_s=t.copy(), chamber_ids=self.chamber_ids, relay_ids=self.relay_ids,
            valve_names=self.valve_names, chamber_pa=out_p[:, :n_ch].copy(),
            pushrod_m=out_x[:, :n_ch].copy(), control_line_pa=out_p[:, n_ch:].copy(),
            relay_supply_pa=out_res[:, rel_cols].copy(), valve_phase=out_phase)

    # -------------------------------------------------------------- read-outs
    def _chamber_index(self, chamber_id: str) -> int:
        try:
            return self._index[chamber_id]
        except KeyError:
            raise ConfigError(f"no chamber {chamber_id!r}; chambers: "
                              f"{', '.join(self.chamber_ids)}") from None

    def chamber_pa(self, chamber_id: str) -> float:
        """Chamber pressure [Pa abs]."""
        return float(self._p[self._chamber_index(chamber_id)])

    def pushrod_m(self, chamber_id: str) -> float:
        """Push-rod stroke [m], (4.58)."""
        o = self._chamber_index(chamber_id)
        return float(vk.pushrod_stroke(self._p[o], self._vp, o, self._p_atm))

    def control_line_pa(self, relay_id: str) -> float:
        """Pressure in a relay's control line [Pa abs] (what the relay sees after the delay)."""
        return float(self._p[self.n_chambers + self.relay_ids.index(relay_id)])

    def relay_supply_pa(self, relay_id: str) -> float:
        """A relay's supply [Pa abs]: its reservoir, or the supply input without one."""
        v = self._relay_valve[relay_id]
        return float(self._p_res[v] if self._kp[v, vk.K_VRES] > 0.0 else self._inputs[2])

    def _valve_of(self, chamber_id: str) -> int:
        return int(self._vp[self._chamber_index(chamber_id), vk.V_VALVE])

    def shares_valve(self, chamber_id: str) -> bool:
        """True when the chamber's valve feeds several outputs through a delivery junction
        (each through its own hose): its fill is then set by the junction pressure
        (:meth:`feed_pa`) and its own hose; False for a valve with this chamber alone (the
        thesis bench: the valve's seat and line feed the chamber directly)."""
        v = self._valve_of(chamber_id)
        return int(self._out_ptr[v + 1] - self._out_ptr[v]) > 1

    def hose_area_m2(self, chamber_id: str) -> float:
        """Unrestricted flow area [m^2] of the hose from the chamber's valve junction: the
        line's area at full lift, 2 pi r x_max times the line factor (4.51)."""
        v = self._valve_of(chamber_id)
        kp = self._kp
        return float(2.0 * math.pi * kp[v, vk.K_AFAC] * kp[v, vk.K_RIN] * kp[v, vk.K_LIN])

    def flow_scale(self, chamber_id: str) -> float:
        """The chamber's hose flow-area scale [-] in this model."""
        return float(self._vp[self._chamber_index(chamber_id), vk.V_SCALE])

    def feed_pa(self, chamber_id: str) -> float:
        """Pressure [Pa abs] feeding the chamber: its valve's delivery junction (the last
        step's root, see :func:`vehicle_kernel.junction_pressure`), or for a valve with this
        chamber alone the chamber pressure."""
        v = self._valve_of(chamber_id)
        if not self.shares_valve(chamber_id):
            return self.chamber_pa(chamber_id)
        return float(self._disc[vk.D_PHASE0 + self._kp.shape[0] + v])

    def valve_supply_pa(self, chamber_id: str) -> float:
        """Supply [Pa abs] of the chamber's valve: its reservoir, or the supply input."""
        v = self._valve_of(chamber_id)
        return float(self._p_res[v] if self._kp[v, vk.K_VRES] > 0.0 else self._inputs[2])

    def valve_phase(self, chamber_id: str) -> int:
        """Phase of the chamber's valve after the last step (0 hold, 1 apply, 2 exhaust)."""
        return int(self._disc[vk.D_PHASE0 + self._valve_of(chamber_id)])

    def chamber_params_of(self, chamber_id: str):
        """The chamber section (``ChamberParams``) this model integrates for the chamber:
        type-scaled (module docstring), with its faults' stroke and any override."""
        return self._chamber_params[self._chamber_index(chamber_id)]

    def chamber_contact_stroke_m(self, chamber_id: str) -> float:
        """The plant's push-rod stroke at shoe contact x_bmax [m] (faults included)."""
        return self._chamber_params[self._chamber_index(chamber_id)].x_bmax_m

    def volume_air_mass_kg(self, reference_pa: float, reference_k: float) -> np.ndarray:
        """Air mass [kg] in every volume (chambers, then control lines), (4.52) with T from
        (4.44) referred to the stagnation state (``reference_pa``, ``reference_k``)."""
        gamma = self.topology.model.flow.gamma
        r_gas = self.topology.model.flow.r_j_per_kg_k
        out = np.empty(self._vp.shape[0])
        for o in range(len(out)):
            mu = vk.scaled_mass(self._p[o], self._vp, o, self._p_atm, gamma)
            out[o] = mu * reference_pa ** ((gamma - 1.0) / gamma) / (r_gas * reference_k)
        return out

    def reservoir_air_mass_kg(self, relay_id: str) -> float:
        """Air mass [kg] in a relay's reservoir (isothermal ideal gas, (4.42))."""
        v = self._relay_valve[relay_id]
        sup = self.topology.model.supply
        return float(self._p_res[v] * self._kp[v, vk.K_VRES]
                     / (self.topology.model.flow.r_j_per_kg_k * sup.reservoir_t_k))

    def relay_port_mass_kg(self, relay_id: str) -> float:
        """Air [kg] that has entered a relay's reservoir through its charging orifice."""
        return float(self.port_mass_kg[3, self._relay_valve[relay_id]])

    def relay_inlet_mass_kg(self, relay_id: str) -> float:
        """Air [kg] a relay's inlet has taken from its supply (reservoir)."""
        return float(self.port_mass_kg[4, self._relay_valve[relay_id]])

    def outputs_of(self, relay_id: str) -> tuple[str, ...]:
        """Chamber ids a relay valve feeds."""
        return tuple(c.id for c in self.topology.chambers if c.feed == relay_id)


__all__ = [
    "CHAMBER_TYPES", "ChamberFaults", "ChamberOverride", "ChamberSpec", "FeedContext",
    "FeedRecord", "FollowerParams", "RelayParams",
    "RelayValveSpec", "VehicleModel", "VehicleSeries", "VehicleTopology",
    "chamber_model_params", "load_relay_file", "load_topology", "topology_from_mapping",
]
