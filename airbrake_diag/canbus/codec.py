"""Decoding and encoding frames of the CAN contract (``configs/airbrake.dbc``) with cantools.

Pure: the DBC arrives already loaded (``VehicleConfig.dbc``). Messages are matched by PGN
whatever the priority and source address. Raw J1939 not-available and error values are
filtered before scaling and never become numbers.

Two contracts (docs/can-contract.md), chosen by the vehicle config's ``contract``:

* ``bench``: ABD_Treadle, ABD_Chamber, ABD_Supply, one signal kind per frame at 1 kHz;
  chambers are told apart by source address;
* ``packed``: ABD_TreadleSupply (treadle and supply in one frame) and ABD_ChamberPack (four
  14-bit chamber pressures per frame), at ``packed_rate_hz`` (100 Hz default); chambers are
  told apart by source address and slot (0..3), a not-available slot marks that chamber's
  value missing and leaves the other slots alone.

A frame of the other contract's PGNs, or of ours from a source address that is not
configured, decodes to an ``unknown_source`` :class:`DecodeProblem` naming the source address
and the message. AIR1 may supply the supply pressure under either contract.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cantools

from airbrake_diag.canbus import j1939
from airbrake_diag.errors import ConfigError
from airbrake_diag.records import PressureSample, RawFrame, TreadleSample
from airbrake_diag.vehicle import VehicleConfig


@dataclass(frozen=True, slots=True)
class DecodeProblem:
    """A frame of ours that could not be used. ``kind``: short_frame, not_available,
    unknown_source, decode_error. ``message`` and ``source_address``: the DBC message and
    the sender of the frame."""

    t_ns: int
    kind: str
    source: str
    detail: str
    message: str | None = None
    source_address: int | None = None


class _Field:
    """One signal's raw-to-physical conversion, taken from the DBC.

    ``extract`` reads the raw value from the frame payload as a little-endian integer; it is
    only used for little-endian unsigned signals (all of the contract's), where it equals
    cantools' decode (tests/test_codec.py checks it against cantools on random payloads) at a
    tenth of the cost. Anything else goes through cantools.
    """

    __slots__ = ("name", "length", "scale", "offset", "minimum", "maximum", "start", "mask",
                 "fast")

    def __init__(self, signal: cantools.database.can.Signal) -> None:
        self.name = signal.name
        self.length = signal.length
        self.scale = float(signal.scale)
        self.offset = float(signal.offset)
        self.minimum = signal.minimum
        self.maximum = signal.maximum
        self.start = signal.start
        self.mask = (1 << signal.length) - 1
        self.fast = signal.byte_order == "little_endian" and not signal.is_signed

    def extract(self, payload: int) -> int:
        return (payload >> self.start) & self.mask

    def physical(self, raw: int) -> float | None:
        if j1939.not_available(raw, self.length):
            return None
        return raw * self.scale + self.offset

    def raw(self, value: float) -> int:
        lo = self.minimum if self.minimum is not None else self.offset
        hi = self.maximum if self.maximum is not None else value
        value = min(max(value, lo), hi)
        return int(round((value - self.offset) / self.scale))


Sample = TreadleSample | PressureSample | DecodeProblem
#: What :meth:`FrameCodec.decode` returns: one item, a tuple of items for a packed frame
#: (one per configured slot, or treadle then supply), or None for a frame not of ours.
Decoded = Sample | tuple[Sample, ...] | None

#: Chamber-pressure fields per ABD_ChamberPack frame (slots 0..3).
PACK_SLOTS = 4


@dataclass(frozen=True, slots=True)
class FastLayout:
    """How :meth:`FrameCodec.decode` decodes an 8-byte frame of one arbitration id, for
    callers that inline it (the pipeline's steady-state path).

    Only for one of our messages from its configured source whose signals are all
    little-endian unsigned (:meth:`FrameCodec.fast_layout`). With ``payload`` the 8 data bytes
    as a little-endian integer, value ``k`` is ``raw = (payload >> start) & mask``, not
    available if ``raw >= na_limit``, else ``raw * scale + offset``; the counter is
    ``(payload >> start) & mask``.

    Attributes
    ----------
    kind : "treadle" (values: pedal force [N], plunger [mm]), "chamber" or "supply" (value:
        pressure [kPa gauge]).
    source_address : the sender.
    chamber_id : the configured chamber (None unless ``kind == "chamber"``).
    values : ``(start, mask, na_limit, scale, offset)`` per value signal, in that order.
    counter : ``(start, mask)`` of the message counter.
    """

    kind: str
    source_address: int
    chamber_id: str | None
    values: tuple[tuple[int, int, int, float, float], ...]
    counter: tuple[int, int]


def _na_limit(field: _Field) -> int:
    """The smallest raw value :func:`j1939.not_available` flags (``mask + 1``: none)."""
    limit = j1939.not_available_threshold(field.length)
    return field.mask + 1 if limit is None else limit


def contract_of(vehicle: VehicleConfig) -> str:
    """The vehicle's CAN contract, "bench" or "packed" (configs written before the packed
    contract existed have no ``contract`` and are bench)."""
    return getattr(vehicle, "contract", "bench")


def slot_of(chamber) -> int:
    """The chamber's field (0..3) in its module's ABD_ChamberPack frame (packed contract)."""
    slot = getattr(chamber, "slot", None)
    return 0 if slot is None else int(slot)


class FrameCodec:
    """Decode our frames into samples and encode samples into frames.

    ``decode`` returns a sample, a :class:`DecodeProblem`, a tuple of them for a packed frame,
    or ``None`` for a frame that is not part of the contract (other traffic on a truck bus is
    normal and only counted); ``decode_all`` returns the same as a list.
    """

    def __init__(self, vehicle: VehicleConfig) -> None:
        db = vehicle.dbc
        self.vehicle = vehicle
        self.contract = contract_of(vehicle)
        if self.contract not in ("bench", "packed"):
            raise ConfigError(f"{vehicle.path}: unknown CAN contract {self.contract!r} "
                              "(bench or packed)")
        self._msg = {
            j1939.PGN_TREADLE: db.get_message_by_name("ABD_Treadle"),
            j1939.PGN_CHAMBER: db.get_message_by_name("ABD_Chamber"),
            j1939.PGN_SUPPLY: db.get_message_by_name("ABD_Supply"),
            j1939.PGN_AIR1: db.get_message_by_name("AIR1"),
        }
        # the packed messages are optional in a DBC (an older log's embedded DBC lacks them)
        names = {m.name for m in db.messages}
        for pgn, name in ((j1939.PGN_TREADLE_SUPPLY, "ABD_TreadleSupply"),
                          (j1939.PGN_CHAMBER_PACK, "ABD_ChamberPack")):
            if name in names:
                self._msg[pgn] = db.get_message_by_name(name)
            elif self.contract == "packed":
                raise ConfigError(f"{vehicle.dbc_path}: the packed contract needs {name}")
        sig = {m.name: {s.name: _Field(s) for s in m.signals} for m in self._msg.values()}
        self._force = sig["ABD_Treadle"]["PedalForce"]
        self._plunger = sig["ABD_Treadle"]["PlungerDisplacement"]
        self._chamber = sig["ABD_Chamber"]["ChamberPressure"]
        self._supply = sig["ABD_Supply"]["SupplyPressure"]
        air1_signal = {46: "PneumaticSupplyPressure", 1087: "ServiceBrakeCircuit1Pressure",
                       1088: "ServiceBrakeCircuit2Pressure"}[vehicle.inputs.air1_spn]
        self._air1 = sig["AIR1"][air1_signal]
        self._air1_all = sig["AIR1"]
        if j1939.PGN_CHAMBER_PACK in self._msg:
            ts = sig["ABD_TreadleSupply"]
            self._p_force = ts["PackedPedalForce"]
            self._p_plunger = ts["PackedPlungerDisplacement"]
            self._p_supply = ts["PackedSupplyPressure"]
            self._p_chamber = tuple(sig["ABD_ChamberPack"][f"PackedChamberPressure{k}"]
                                    for k in range(PACK_SLOTS))
        self._treadle_sa = vehicle.inputs.treadle_source_address
        self._supply_sa = vehicle.inputs.supply_source_address
        self._use_air1 = vehicle.inputs.supply == "air1"
        # source address -> chamber (bench), or -> ((slot, chamber), ...) (packed)
        self._chambers = {}
        self._pack: dict[int, tuple] = {}
        if self.contract == "bench":
            self._chambers = vehicle.chamber_by_sa()
        else:
            modules: dict[int, list] = {}
            for c in vehicle.chambers:
                slot = slot_of(c)
                if not 0 <= slot < PACK_SLOTS:
                    raise ConfigError(f"{vehicle.path}: chamber {c.id}: slot {slot} is not "
                                      f"0..{PACK_SLOTS - 1}")
                modules.setdefault(c.source_address, []).append((slot, c))
            for sa, slots in modules.items():
                if len({s for s, _ in slots}) != len(slots):
                    raise ConfigError(f"{vehicle.path}: two chambers at source address "
                                      f"0x{sa:02X} share a slot")
                self._pack[sa] = tuple(sorted(slots, key=lambda sc: sc[0]))
        ours = ((j1939.PGN_TREADLE, j1939.PGN_CHAMBER, j1939.PGN_SUPPLY)
                if self.contract == "bench"
                else (j1939.PGN_TREADLE_SUPPLY, j1939.PGN_CHAMBER_PACK))
        self._ours = frozenset(ours)
        self._fast = {pgn: all(f.fast for f in sig[m.name].values())
                      for pgn, m in self._msg.items()}
        self._fields = {pgn: tuple(sig[m.name].values()) for pgn, m in self._msg.items()}

    @property
    def pack_modules(self) -> dict[int, tuple[str | None, ...]]:
        """Packed contract: per pressure-module source address, the chamber id of each slot
        (None for an unused slot)."""
        out = {}
        for sa, slots in self._pack.items():
            ids: list[str | None] = [None] * PACK_SLOTS
            for slot, c in slots:
                ids[slot] = c.id
            out[sa] = tuple(ids)
        return out

    def message_name(self, pgn: int) -> str | None:
        """The DBC name of one of the contract messages (either contract, AIR1)."""
        msg = self._msg.get(pgn)
        return msg.name if msg is not None else None

    def decode_raw(self, pgn: int, data: bytes) -> dict[str, int]:
        """Raw (unscaled) signal values of one of our messages."""
        if self._fast[pgn]:
            payload = int.from_bytes(data[:8], "little")
            return {f.name: (payload >> f.start) & f.mask for f in self._fields[pgn]}
        return self._msg[pgn].decode(data, scaling=False, decode_choices=False)

    # ----------------------------------------------------------------- decode
    def fast_layout(self, arbitration_id: int) -> FastLayout | None:
        """The :class:`FastLayout` of the extended ``arbitration_id``, or None when its
        frames are not one of our messages from a configured source, or not fit for the
        inlined decoding (then :meth:`decode` is the only way). Packed frames, which carry
        several samples, have none."""
        pgn = j1939.pgn_of(arbitration_id)
        msg = self._msg.get(pgn)
        if (msg is None or msg.length > 8 or not self._fast[pgn] or self.contract != "bench"):
            return None
        sa = arbitration_id & 0xFF

        def spec(f: _Field) -> tuple[int, int, int, float, float]:
            return (f.start, f.mask, _na_limit(f), f.scale, f.offset)

        def counter(name: str) -> tuple[int, int]:
            f = next(f for f in self._fields[pgn] if f.name == name)
            return (f.start, f.mask)

        if pgn == j1939.PGN_TREADLE and sa == self._treadle_sa:
            return FastLayout("treadle", sa, None, (spec(self._force), spec(self._plunger)),
                              counter("TreadleCounter"))
        if pgn == j1939.PGN_CHAMBER and sa in self._chambers:
            return FastLayout("chamber", sa, self._chambers[sa].id, (spec(self._chamber),),
                              counter("ChamberCounter"))
        if pgn == j1939.PGN_SUPPLY and not self._use_air1 and sa == self._supply_sa:
            return FastLayout("supply", sa, None, (spec(self._supply),),
                              counter("SupplyCounter"))
        return None

    def decode_all(self, frame: RawFrame) -> list[Sample]:
        """:meth:`decode` as a list: empty for a frame not of ours, one item for a frame of
        one sample, the items of a packed frame."""
        d = self.decode(frame)
        if d is None:
            return []
        if isinstance(d, tuple):
            return list(d)
        return [d]

    def _unknown(self, t_ns: int, name: str, sa: int, detail: str) -> DecodeProblem:
        return DecodeProblem(t_ns, "unknown_source", f"{name}@0x{sa:02X}", detail, name, sa)

    def decode(self, frame: RawFrame) -> Decoded:
        if frame.is_error or frame.is_remote or not frame.is_extended:
            return None
        arb = frame.arbitration_id
        pgn = j1939.pgn_of(arb)
        msg = self._msg.get(pgn)
        if msg is None:
            return None
        sa = arb & 0xFF
        if len(frame.data) < msg.length:
            return DecodeProblem(frame.t_ns, "short_frame", f"{msg.name}@0x{sa:02X}",
                                 f"{len(frame.data)} bytes, {msg.name} needs {msg.length}",
                                 msg.name, sa)
        if pgn != j1939.PGN_AIR1 and pgn not in self._ours:
            return self._unknown(frame.t_ns, msg.name, sa,
                                 f"{msg.name} is not part of the {self.contract} contract "
                                 "this vehicle is configured for")
        try:
            raw = self.decode_raw(pgn, frame.data)
        except cantools.database.DecodeError as exc:  # pragma: no cover - fixed 8-byte layouts
            return DecodeProblem(frame.t_ns, "decode_error", f"{msg.name}@0x{sa:02X}", str(exc),
                                 msg.name, sa)
        if pgn == j1939.PGN_CHAMBER:
            chamber = self._chambers.get(sa)
            if chamber is None:
                return self._unknown(frame.t_ns, "ABD_Chamber", sa,
                                     "no chamber configured at this source address")
            value = self._chamber.physical(raw["ChamberPressure"])
            if value is None:
                return DecodeProblem(frame.t_ns, "not_available", chamber.id,
                                     "ChamberPressure not available", msg.name, sa)
            return PressureSample(frame.t_ns, sa, "chamber", chamber.id, value,
                                  raw["ChamberCounter"])
        if pgn == j1939.PGN_CHAMBER_PACK:
            slots = self._pack.get(sa)
            if slots is None:
                return self._unknown(frame.t_ns, "ABD_ChamberPack", sa,
                                     "no pressure module configured at this source address")
            counter = raw["ChamberPackCounter"]
            items: list[Sample] = []
            for slot, chamber in slots:
                f = self._p_chamber[slot]
                value = f.physical(raw[f.name])
                items.append(
                    DecodeProblem(frame.t_ns, "not_available", chamber.id,
                                  f"{f.name} not available", msg.name, sa) if value is None
                    else PressureSample(frame.t_ns, sa, "chamber", chamber.id, value, counter))
            return tuple(items)
        if pgn == j1939.PGN_TREADLE_SUPPLY:
            if sa != self._treadle_sa:
                return self._unknown(frame.t_ns, "ABD_TreadleSupply", sa,
                                     "treadle frames from an unconfigured source address")
            counter = raw["TreadleSupplyCounter"]
            force = self._p_force.physical(raw["PackedPedalForce"])
            plunger = self._p_plunger.physical(raw["PackedPlungerDisplacement"])
            treadle: Sample = (
                DecodeProblem(frame.t_ns, "not_available", "treadle",
                              "PackedPedalForce or PackedPlungerDisplacement not available",
                              msg.name, sa)
                if force is None or plunger is None
                else TreadleSample(frame.t_ns, sa, force, plunger, counter))
            if self._use_air1:
                return (treadle,)
            value = self._p_supply.physical(raw["PackedSupplyPressure"])
            supply: Sample = (
                DecodeProblem(frame.t_ns, "not_available", "supply",
                              "PackedSupplyPressure not available", msg.name, sa)
                if value is None else PressureSample(frame.t_ns, sa, "supply", None, value,
                                                     counter))
            return (treadle, supply)
        if pgn == j1939.PGN_TREADLE:
            if sa != self._treadle_sa:
                return self._unknown(frame.t_ns, "ABD_Treadle", sa,
                                     "treadle frames from an unconfigured source address")
            force = self._force.physical(raw["PedalForce"])
            plunger = self._plunger.physical(raw["PlungerDisplacement"])
            if force is None or plunger is None:
                return DecodeProblem(frame.t_ns, "not_available", "treadle",
                                     "PedalForce or PlungerDisplacement not available",
                                     msg.name, sa)
            return TreadleSample(frame.t_ns, sa, force, plunger, raw["TreadleCounter"])
        if pgn == j1939.PGN_SUPPLY:
            if self._use_air1:
                return None
            if sa != self._supply_sa:
                return self._unknown(frame.t_ns, "ABD_Supply", sa,
                                     "supply frames from an unconfigured source address")
            value = self._supply.physical(raw["SupplyPressure"])
            if value is None:
                return DecodeProblem(frame.t_ns, "not_available", "supply",
                                     "SupplyPressure not available", msg.name, sa)
            return PressureSample(frame.t_ns, sa, "supply", None, value, raw["SupplyCounter"])
        # AIR1
        if not self._use_air1:
            return None
        value = self._air1.physical(raw[self._air1.name])
        if value is None:
            return DecodeProblem(frame.t_ns, "not_available", "supply",
                                 f"AIR1 {self._air1.name} not available", msg.name, sa)
        return PressureSample(frame.t_ns, sa, "supply", None, value, None)

    # ----------------------------------------------------------------- encode
    def encode_treadle(self, pedal_force_n: float, plunger_mm: float, counter: int,
                       source_address: int | None = None, priority: int = 6) -> tuple[int, bytes]:
        sa = self._treadle_sa if source_address is None else source_address
        msg = self._msg[j1939.PGN_TREADLE]
        data = msg.encode({"PedalForce": self._force.raw(pedal_force_n),
                           "PlungerDisplacement": self._plunger.raw(plunger_mm),
                           "TreadleCounter": counter % 251},
                          scaling=False, padding=True, strict=False)
        return j1939.make_id(j1939.PGN_TREADLE, sa, priority), bytes(data)

    def encode_chamber(self, pressure_kpa: float, counter: int, source_address: int,
                       priority: int = 6) -> tuple[int, bytes]:
        msg = self._msg[j1939.PGN_CHAMBER]
        data = msg.encode({"ChamberPressure": self._chamber.raw(pressure_kpa),
                           "ChamberCounter": counter % 251},
                          scaling=False, padding=True, strict=False)
        return j1939.make_id(j1939.PGN_CHAMBER, source_address, priority), bytes(data)

    def encode_supply(self, pressure_kpa: float, counter: int, source_address: int | None = None,
                      priority: int = 6) -> tuple[int, bytes]:
        sa = self._supply_sa if source_address is None else source_address
        msg = self._msg[j1939.PGN_SUPPLY]
        data = msg.encode({"SupplyPressure": self._supply.raw(pressure_kpa),
                           "SupplyCounter": counter % 251},
                          scaling=False, padding=True, strict=False)
        return j1939.make_id(j1939.PGN_SUPPLY, sa, priority), bytes(data)

    def encode_air1(self, circuit1_kpa: float, circuit2_kpa: float | None = None,
                    supply_kpa: float | None = None, source_address: int | None = None,
                    priority: int = 6) -> tuple[int, bytes]:
        """AIR1 with SPN 1087/1088 (and 46); absent values are sent as not available."""
        sa = self._supply_sa if source_address is None else source_address
        f = self._air1_all
        values = {
            "PneumaticSupplyPressure": 0xFF if supply_kpa is None
            else f["PneumaticSupplyPressure"].raw(supply_kpa),
            "ParkingBrakeActuatorPressure": 0xFF,
            "ServiceBrakeCircuit1Pressure": f["ServiceBrakeCircuit1Pressure"].raw(circuit1_kpa),
            "ServiceBrakeCircuit2Pressure": 0xFF if circuit2_kpa is None
            else f["ServiceBrakeCircuit2Pressure"].raw(circuit2_kpa),
        }
        data = self._msg[j1939.PGN_AIR1].encode(values, scaling=False, padding=True,
                                                strict=False)
        return j1939.make_id(j1939.PGN_AIR1, sa, priority), bytes(data)

    def encode_treadle_supply(self, pedal_force_n: float, plunger_mm: float,
                              supply_kpa: float | None, counter: int,
                              source_address: int | None = None,
                              priority: int = 6) -> tuple[int, bytes]:
        """ABD_TreadleSupply (packed contract): force [N], plunger [mm], supply [kPa gauge];
        ``supply_kpa=None`` is sent as not available."""
        sa = self._treadle_sa if source_address is None else source_address
        msg = self._msg[j1939.PGN_TREADLE_SUPPLY]
        data = msg.encode({"PackedPedalForce": self._p_force.raw(pedal_force_n),
                           "PackedPlungerDisplacement": self._p_plunger.raw(plunger_mm),
                           "PackedSupplyPressure": 0xFFFF if supply_kpa is None
                           else self._p_supply.raw(supply_kpa),
                           "TreadleSupplyCounter": counter % 251},
                          scaling=False, padding=True, strict=False)
        return j1939.make_id(j1939.PGN_TREADLE_SUPPLY, sa, priority), bytes(data)

    def encode_chamber_pack(self, pressures_kpa: Sequence[float | None], counter: int,
                            source_address: int, priority: int = 6) -> tuple[int, bytes]:
        """ABD_ChamberPack (packed contract): up to four pressures [kPa gauge] by slot;
        ``None`` and slots past the sequence are sent as not available (0x3FFF)."""
        if len(pressures_kpa) > PACK_SLOTS:
            raise ValueError(f"{len(pressures_kpa)} pressures, a frame has {PACK_SLOTS} slots")
        values = {}
        for k, f in enumerate(self._p_chamber):
            p = pressures_kpa[k] if k < len(pressures_kpa) else None
            values[f.name] = f.mask if p is None else f.raw(p)
        values["ChamberPackCounter"] = counter % 251
        data = self._msg[j1939.PGN_CHAMBER_PACK].encode(values, scaling=False, padding=True,
                                                        strict=False)
        return j1939.make_id(j1939.PGN_CHAMBER_PACK, source_address, priority), bytes(data)
