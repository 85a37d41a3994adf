"""Vehicle configuration: which source address is which chamber, rates, limits, the bus.

Loaded from ``configs/vehicle_*.toml``. The loader is the only place here that reads files
(the TOML, the model TOML it names, the DBC); everything it returns is frozen data.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools

from airbrake_diag.canbus.j1939 import PGN_MASK
from airbrake_diag.errors import ConfigError
from airbrake_diag.model.params import ModelParams, load_params

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
PACKAGED_CONFIG_DIR = Path(__file__).resolve().parent / "_configs"
DEFAULT_VEHICLE = "vehicle_bench.toml"


def config_dir() -> Path:
    """The repository's ``configs/`` (source tree) or the copy packaged in the wheel."""
    return CONFIG_DIR if CONFIG_DIR.is_dir() else PACKAGED_CONFIG_DIR


@dataclass(frozen=True)
class ChamberConfig:
    """One brake chamber on the bus.

    ``area_m2`` is the chamber type's diaphragm area, ``stroke_limit_mm`` its push-rod
    readjustment limit (CVSA / 49 CFR 393.47(e)) for its standard or long stroke.
    """

    id: str
    source_address: int
    circuit: str
    type: str
    long_stroke: bool
    area_m2: float
    stroke_limit_mm: float


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    bitrate: int
    receive_queue_frames: int
    reconnect_initial_s: float
    reconnect_max_s: float


@dataclass(frozen=True)
class InputConfig:
    treadle_source_address: int
    supply: str
    supply_source_address: int
    air1_spn: int


@dataclass(frozen=True)
class DiagnosticsOutputConfig:
    """What the daemon does with its diagnoses on the vehicle bus (``[diagnostics]``).

    ``dm1_broadcast``: send active faults as J1939 DM1 at 1 Hz and on change (off by default:
    it transmits on the vehicle bus); ``dm1_source_address``: our J1939 address (default 0x0B,
    "brakes - system controller" in J1939-81's preferred addresses).
    """

    dm1_broadcast: bool = False
    dm1_source_address: int = 0x0B


@dataclass(frozen=True)
class TimingConfig:
    nominal_rate_hz: float
    air1_rate_hz: float
    timeout_periods: int
    out_of_range_kpa: tuple[float, float]
    max_pedal_force_n: float
    max_plunger_mm: float

    @property
    def timeout_s(self) -> float:
        """A 1 kHz signal is stale after ``timeout_periods`` missed periods [s]."""
        return self.timeout_periods / self.nominal_rate_hz

    @property
    def air1_timeout_s(self) -> float:
        return self.timeout_periods / self.air1_rate_hz


@dataclass(frozen=True)
class VehicleConfig:
    name: str
    path: str
    text: str
    model: ModelParams
    model_text: str
    dbc_path: str
    dbc: Any = field(repr=False, compare=False)
    bus: BusConfig = None  # type: ignore[assignment]
    inputs: InputConfig = None  # type: ignore[assignment]
    timing: TimingConfig = None  # type: ignore[assignment]
    chambers: tuple[ChamberConfig, ...] = ()
    diagnostics: DiagnosticsOutputConfig = DiagnosticsOutputConfig()

    def chamber_by_sa(self) -> dict[int, ChamberConfig]:
        return {c.source_address: c for c in self.chambers}

    def model_for(self, chamber: ChamberConfig) -> ModelParams:
        """Model parameters of one chamber: Table I with the chamber type's area (4.55)."""
        return self.model.replace_section("chamber", a_b_m2=chamber.area_m2)


def _require(table: dict, key: str, source: str, section: str) -> Any:
    if key not in table:
        raise ConfigError(f"{source}: [{section}] is missing {key!r}")
    return table[key]


def _chamber_types(directory: Path) -> dict[str, dict]:
    path = directory / "chamber_types.toml"
    if not path.is_file():
        path = config_dir() / "chamber_types.toml"
    try:
        return tomllib.loads(path.read_text())["types"]
    except (OSError, KeyError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read chamber types from {path}: {exc}") from exc


def load_vehicle(path: str | Path | None = None) -> VehicleConfig:
    """Load a vehicle config; ``None`` loads the embedded bench default."""
    p = Path(path) if path is not None else config_dir() / DEFAULT_VEHICLE
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read vehicle config {p}: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from exc
    src = str(p)
    base = p.parent
    veh = _require(data, "vehicle", src, "top level")
    model_path = base / _require(veh, "model_config", src, "vehicle")
    model = load_params(model_path)
    model_text = model_path.read_text()
    dbc_path = base / _require(veh, "dbc", src, "vehicle")
    try:
        dbc = cantools.database.load_file(str(dbc_path), frame_id_mask=PGN_MASK, strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ConfigError(f"{src}: cannot load DBC {dbc_path}: {exc}") from exc

    b = _require(data, "bus", src, "top level")
    bus = BusConfig(
        interface=str(_require(b, "interface", src, "bus")),
        channel=str(_require(b, "channel", src, "bus")),
        bitrate=int(b.get("bitrate", 500000)),
        receive_queue_frames=int(b.get("receive_queue_frames", 20000)),
        reconnect_initial_s=float(b.get("reconnect_initial_s", 0.2)),
        reconnect_max_s=float(b.get("reconnect_max_s", 5.0)),
    )
    if bus.receive_queue_frames < 1:
        raise ConfigError(f"{src}: [bus] receive_queue_frames must be >= 1")

    i = _require(data, "inputs", src, "top level")
    inputs = InputConfig(
        treadle_source_address=int(_require(i, "treadle_source_address", src, "inputs")),
        supply=str(i.get("supply", "proprietary")),
        supply_source_address=int(i.get("supply_source_address", 0x12)),
        air1_spn=int(i.get("air1_spn", 1087)),
    )
    if inputs.supply not in ("proprietary", "air1"):
        raise ConfigError(f"{src}: [inputs] supply must be 'proprietary' or 'air1'")
    if inputs.air1_spn not in (46, 1087, 1088):
        raise ConfigError(f"{src}: [inputs] air1_spn must be 46, 1087 or 1088")

    t = _require(data, "timing", src, "top level")
    oor = t.get("out_of_range_kpa", [-50.0, 1500.0])
    timing = TimingConfig(
        nominal_rate_hz=float(t.get("nominal_rate_hz", 1000.0)),
        air1_rate_hz=float(t.get("air1_rate_hz", 10.0)),
        timeout_periods=int(t.get("timeout_periods", 10)),
        out_of_range_kpa=(float(oor[0]), float(oor[1])),
        max_pedal_force_n=float(t.get("max_pedal_force_n", 6000.0)),
        max_plunger_mm=float(t.get("max_plunger_mm", 80.0)),
    )
    if timing.nominal_rate_hz <= 0 or timing.timeout_periods < 1:
        raise ConfigError(f"{src}: [timing] needs nominal_rate_hz > 0 and timeout_periods >= 1")

    types = _chamber_types(base)
    chambers = []
    seen_sa: set[int] = set()
    for n, c in enumerate(data.get("chambers", [])):
        section = f"chambers[{n}]"
        ctype = str(_require(c, "type", src, section))
        if ctype not in types:
            raise ConfigError(f"{src}: [{section}] unknown chamber type {ctype!r}; "
                              f"known: {sorted(types)}")
        long_stroke = bool(c.get("long_stroke", False))
        limits = types[ctype]
        sa = int(_require(c, "source_address", src, section))
        if sa in seen_sa or sa in (inputs.treadle_source_address, inputs.supply_source_address):
            raise ConfigError(f"{src}: [{section}] source address 0x{sa:02X} is used twice")
        seen_sa.add(sa)
        circuit = str(c.get("circuit", "primary"))
        if circuit not in ("primary", "secondary"):
            raise ConfigError(f"{src}: [{section}] circuit must be 'primary' or 'secondary'")
        chambers.append(ChamberConfig(
            id=str(_require(c, "id", src, section)), source_address=sa, circuit=circuit,
            type=ctype, long_stroke=long_stroke, area_m2=float(limits["area_m2"]),
            stroke_limit_mm=float(limits["long_stroke_limit_mm" if long_stroke
                                         else "standard_limit_mm"])))
    if not chambers:
        raise ConfigError(f"{src}: no [[chambers]] configured")
    if len({c.id for c in chambers}) != len(chambers):
        raise ConfigError(f"{src}: chamber ids must be unique")
    dg = data.get("diagnostics", {})
    unknown = set(dg) - {"dm1_broadcast", "dm1_source_address"}
    if unknown:
        raise ConfigError(f"{src}: [diagnostics] has unknown keys {sorted(unknown)}")
    diag = DiagnosticsOutputConfig(
        dm1_broadcast=bool(dg.get("dm1_broadcast", False)),
        dm1_source_address=int(dg.get("dm1_source_address", 0x0B)))
    if not 0 <= diag.dm1_source_address <= 253:
        raise ConfigError(f"{src}: [diagnostics] dm1_source_address must be 0..253")
    if diag.dm1_source_address in seen_sa | {inputs.treadle_source_address,
                                             inputs.supply_source_address}:
        raise ConfigError(f"{src}: [diagnostics] dm1_source_address "
                          f"0x{diag.dm1_source_address:02X} is a sensor's address")
    return VehicleConfig(
        name=str(veh.get("name", p.stem)), path=src, text=text, model=model,
        model_text=model_text, dbc_path=str(dbc_path), dbc=dbc, bus=bus, inputs=inputs,
        timing=timing, chambers=tuple(chambers), diagnostics=diag)
