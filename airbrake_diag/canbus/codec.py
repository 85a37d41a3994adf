"""Decoding and encoding frames of the CAN contract (``configs/airbrake.dbc``) with cantools.

Pure: the DBC arrives already loaded (``VehicleConfig.dbc``). Messages are matched by PGN
whatever the priority and source address; chambers are told apart by source address. Raw
J1939 not-available and error values are filtered before scaling and never become numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cantools

from airbrake_diag.canbus import j1939
from airbrake_diag.records import PressureSample, RawFrame, TreadleSample
from airbrake_diag.vehicle import VehicleConfig


@dataclass(frozen=True, slots=True)
class DecodeProblem:
    """A frame of ours that could not be used. ``kind``: short_frame, not_available,
    unknown_source, decode_error."""

    t_ns: int
    kind: str
    source: str
    detail: str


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


Decoded = TreadleSample | PressureSample | DecodeProblem | None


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
    for raw in (0xFB, 0xFB00, 0xFB000000):
        if raw <= field.mask and j1939.not_available(raw, field.length) and \
                not j1939.not_available(raw - 1, field.length):
            return raw
    return field.mask + 1


class FrameCodec:
    """Decode our frames into samples and encode samples into frames.

    ``decode`` returns a sample, a :class:`DecodeProblem`, or ``None`` for a frame that is not
    part of the contract (other traffic on a truck bus is normal and only counted).
    """

    def __init__(self, vehicle: VehicleConfig) -> None:
        db = vehicle.dbc
        self.vehicle = vehicle
        self._msg = {
            j1939.PGN_TREADLE: db.get_message_by_name("ABD_Treadle"),
            j1939.PGN_CHAMBER: db.get_message_by_name("ABD_Chamber"),
            j1939.PGN_SUPPLY: db.get_message_by_name("ABD_Supply"),
            j1939.PGN_AIR1: db.get_message_by_name("AIR1"),
        }
        sig = {m.name: {s.name: _Field(s) for s in m.signals} for m in self._msg.values()}
        self._force = sig["ABD_Treadle"]["PedalForce"]
        self._plunger = sig["ABD_Treadle"]["PlungerDisplacement"]
        self._chamber = sig["ABD_Chamber"]["ChamberPressure"]
        self._supply = sig["ABD_Supply"]["SupplyPressure"]
        air1_signal = {46: "PneumaticSupplyPressure", 1087: "ServiceBrakeCircuit1Pressure",
                       1088: "ServiceBrakeCircuit2Pressure"}[vehicle.inputs.air1_spn]
        self._air1 = sig["AIR1"][air1_signal]
        self._air1_all = sig["AIR1"]
        self._chambers = vehicle.chamber_by_sa()
        self._treadle_sa = vehicle.inputs.treadle_source_address
        self._supply_sa = vehicle.inputs.supply_source_address
        self._use_air1 = vehicle.inputs.supply == "air1"
        self._fast = {pgn: all(f.fast for f in sig[m.name].values())
                      for pgn, m in self._msg.items()}
        self._fields = {pgn: tuple(sig[m.name].values()) for pgn, m in self._msg.items()}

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
        inlined decoding (then :meth:`decode` is the only way)."""
        pgn = j1939.pgn_of(arbitration_id)
        msg = self._msg.get(pgn)
        if msg is None or msg.length > 8 or not self._fast[pgn]:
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
                                 f"{len(frame.data)} bytes, {msg.name} needs {msg.length}")
        try:
            raw = self.decode_raw(pgn, frame.data)
        except cantools.database.DecodeError as exc:  # pragma: no cover - fixed 8-byte layouts
            return DecodeProblem(frame.t_ns, "decode_error", f"{msg.name}@0x{sa:02X}", str(exc))
        if pgn == j1939.PGN_CHAMBER:
            chamber = self._chambers.get(sa)
            if chamber is None:
                return DecodeProblem(frame.t_ns, "unknown_source", f"ABD_Chamber@0x{sa:02X}",
                                     "no chamber configured at this source address")
            value = self._chamber.physical(raw["ChamberPressure"])
            if value is None:
                return DecodeProblem(frame.t_ns, "not_available", chamber.id,
                                     "ChamberPressure not available")
            return PressureSample(frame.t_ns, sa, "chamber", chamber.id, value,
                                  raw["ChamberCounter"])
        if pgn == j1939.PGN_TREADLE:
            if sa != self._treadle_sa:
                return DecodeProblem(frame.t_ns, "unknown_source", f"ABD_Treadle@0x{sa:02X}",
                                     "treadle frames from an unconfigured source address")
            force = self._force.physical(raw["PedalForce"])
            plunger = self._plunger.physical(raw["PlungerDisplacement"])
            if force is None or plunger is None:
                return DecodeProblem(frame.t_ns, "not_available", "treadle",
                                     "PedalForce or PlungerDisplacement not available")
            return TreadleSample(frame.t_ns, sa, force, plunger, raw["TreadleCounter"])
        if pgn == j1939.PGN_SUPPLY:
            if self._use_air1:
                return None
            if sa != self._supply_sa:
                return DecodeProblem(frame.t_ns, "unknown_source", f"ABD_Supply@0x{sa:02X}",
                                     "supply frames from an unconfigured source address")
            value = self._supply.physical(raw["SupplyPressure"])
            if value is None:
                return DecodeProblem(frame.t_ns, "not_available", "supply",
                                     "SupplyPressure not available")
            return PressureSample(frame.t_ns, sa, "supply", None, value, raw["SupplyCounter"])
        # AIR1
        if not self._use_air1:
            return None
        value = self._air1.physical(raw[self._air1.name])
        if value is None:
            return DecodeProblem(frame.t_ns, "not_available", "supply",
                                 f"AIR1 {self._air1.name} not available")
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
