"""Bus load of the CAN contract: frame bits with worst-case bit stuffing, frames/s, kbit/s.

Pure: a vehicle config in, numbers out. A classical CAN data frame of ``n`` data bytes with a
29-bit identifier is, including the 3-bit interframe space,

* ``67 + 8 n`` bits without stuffing (131 for n = 8; can-utils canframelen.c,
  CFL_NO_BITSTUFFING);
* ``8 n + 67 + floor((54 + 8 n - 1) / 4)`` bits with worst-case stuffing (160 for n = 8;
  Davis, Burns, Bril and Lukkien, "CAN schedulability analysis: refuted, revisited and
  revised", Real-Time Systems 35, 2007: the 54 bits of the 29-bit frame that are stuffed,
  plus the data, can carry one stuff bit per four after the first).

With 11-bit identifiers the same paper gives ``8 n + 47 + floor((34 + 8 n - 1) / 4)``.

The load is counted with worst-case stuffing (the figure to budget with) and also given
without stuffing (the lower bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from airbrake_diag.canbus import j1939
from airbrake_diag.canbus.codec import PACK_SLOTS, contract_of
from airbrake_diag.vehicle import VehicleConfig

#: The J1939 bit rates [bit/s] the load is given against (J1939-11/-15: 250k; -14: 500k).
BITRATES = (250_000, 500_000)
#: Default frame rate of the packed contract [Hz] when the config does not say.
PACKED_RATE_HZ = 100.0
#: Rate of the DM1 broadcast when it is on [Hz] (single-frame form; one DTC).
DM1_RATE_HZ = 1.0


def frame_bits(n_bytes: int, stuffing: bool = True, extended: bool = True) -> int:
    """Bits on the wire of one classical CAN data frame with ``n_bytes`` (0..8) data bytes,
    including the 3-bit interframe space; ``stuffing``: with worst-case bit stuffing."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"{n_bytes} data bytes: a classical CAN frame has 0..8")
    d = 8 * n_bytes
    if extended:
        return d + 67 + ((54 + d - 1) // 4 if stuffing else 0)
    return d + 47 + ((34 + d - 1) // 4 if stuffing else 0)


@dataclass(frozen=True)
class MessageLoad:
    """One message of the contract: ``senders`` source addresses each sending it at
    ``rate_hz`` [Hz] (None for a sender assumed, not configured), ``n_bytes`` data bytes
    per frame."""

    name: str
    pgn: int
    senders: tuple[int | None, ...]
    rate_hz: float
    n_bytes: int

    @property
    def frames_per_s(self) -> float:
        return self.rate_hz * len(self.senders)

    @property
    def bits_per_frame(self) -> int:
        """Worst-case stuffing [bit]."""
        return frame_bits(self.n_bytes)

    @property
    def kbit_s(self) -> float:
        """Worst-case stuffing [kbit/s]."""
        return self.frames_per_s * self.bits_per_frame * 1e-3

    @property
    def kbit_s_unstuffed(self) -> float:
        return self.frames_per_s * frame_bits(self.n_bytes, stuffing=False) * 1e-3

    def as_dict(self) -> dict:
        return {"message": self.name, "pgn": self.pgn,
                "source_addresses": list(self.senders), "rate_hz": self.rate_hz,
                "frames_per_s": self.frames_per_s, "bits_per_frame": self.bits_per_frame,
                "kbit_s": self.kbit_s, "kbit_s_no_stuffing": self.kbit_s_unstuffed}


@dataclass(frozen=True)
class BusLoad:
    """The load one contract puts on the bus for a vehicle's chambers."""

    contract: str
    rate_hz: float
    chambers: int
    messages: tuple[MessageLoad, ...] = field(default_factory=tuple)
    note: str = ""

    @property
    def frames_per_s(self) -> float:
        return sum(m.frames_per_s for m in self.messages)

    @property
    def kbit_s(self) -> float:
        """Worst-case stuffing [kbit/s]."""
        return sum(m.kbit_s for m in self.messages)

    @property
    def kbit_s_unstuffed(self) -> float:
        return sum(m.kbit_s_unstuffed for m in self.messages)

    def percent_of(self, bitrate: int) -> float:
        """Worst-case load as a percentage of a ``bitrate`` [bit/s] bus."""
        return 100.0 * self.kbit_s * 1e3 / bitrate

    def as_dict(self) -> dict:
        return {"contract": self.contract, "rate_hz": self.rate_hz, "chambers": self.chambers,
                "messages": [m.as_dict() for m in self.messages],
                "frames_per_s": self.frames_per_s, "kbit_s": self.kbit_s,
                "kbit_s_no_stuffing": self.kbit_s_unstuffed,
                "percent": {str(b): self.percent_of(b) for b in BITRATES},
                "note": self.note}


def _length(vehicle: VehicleConfig, name: str) -> int:
    try:
        return int(vehicle.dbc.get_message_by_name(name).length)
    except KeyError:
        return 8


def contract_load(vehicle: VehicleConfig, contract: str | None = None,
                  rate_hz: float | None = None) -> BusLoad:
    """The bus load of ``contract`` ("bench" or "packed"; default the vehicle's own) for the
    vehicle's chambers, every signal at ``rate_hz`` [Hz] (default: the config's
    ``nominal_rate_hz`` for bench, ``packed_rate_hz`` for packed). AIR1 (when the supply comes
    from it) is counted at ``air1_rate_hz``, DM1 (when broadcast) at 1 Hz.

    A packed load of a bench config assumes ``ceil(chambers / 4)`` pressure modules (the
    fewest that carry them), since the config names no slots."""
    contract = contract or contract_of(vehicle)
    timing = vehicle.timing
    inputs = vehicle.inputs
    air1 = inputs.supply == "air1"
    n = len(vehicle.chambers)
    note = ""
    if contract == "bench":
        rate = float(timing.nominal_rate_hz if rate_hz is None else rate_hz)
        chamber_sas = tuple(c.source_address for c in vehicle.chambers)
        msgs = [MessageLoad("ABD_Treadle", j1939.PGN_TREADLE, (inputs.treadle_source_address,),
                            rate, _length(vehicle, "ABD_Treadle"))]
        if not air1:
            msgs.append(MessageLoad("ABD_Supply", j1939.PGN_SUPPLY,
                                    (inputs.supply_source_address,), rate,
                                    _length(vehicle, "ABD_Supply")))
        msgs.append(MessageLoad("ABD_Chamber", j1939.PGN_CHAMBER, chamber_sas, rate,
                                _length(vehicle, "ABD_Chamber")))
    elif contract == "packed":
        default = getattr(timing, "packed_rate_hz", PACKED_RATE_HZ)
        rate = float(default if rate_hz is None else rate_hz)
        if contract_of(vehicle) == "packed":
            modules = tuple(dict.fromkeys(c.source_address for c in vehicle.chambers))
        # (the treadle module's frame carries the supply: inputs.supply_source_address is
        # only used for AIR1 under this contract)
        else:
            k = math.ceil(n / PACK_SLOTS)
            modules = (None,) * k
            note = (f"the config is bench: assumes {k} pressure module(s) of up to "
                    f"{PACK_SLOTS} chambers")
        msgs = [MessageLoad("ABD_TreadleSupply", j1939.PGN_TREADLE_SUPPLY,
                            (inputs.treadle_source_address,), rate,
                            _length(vehicle, "ABD_TreadleSupply")),
                MessageLoad("ABD_ChamberPack", j1939.PGN_CHAMBER_PACK, modules, rate,
                            _length(vehicle, "ABD_ChamberPack"))]
    else:
        raise ValueError(f"unknown contract {contract!r} (bench or packed)")
    if rate <= 0 or not math.isfinite(rate):
        raise ValueError(f"rate {rate} Hz: must be a positive number")
    if air1:
        msgs.append(MessageLoad("AIR1", j1939.PGN_AIR1, (inputs.supply_source_address,),
                                float(timing.air1_rate_hz), _length(vehicle, "AIR1")))
    if vehicle.diagnostics.dm1_broadcast:
        msgs.append(MessageLoad("DM1", j1939.PGN_DM1,
                                (vehicle.diagnostics.dm1_source_address,), DM1_RATE_HZ,
                                _length(vehicle, "DM1")))
    return BusLoad(contract, rate, n, tuple(msgs), note)
