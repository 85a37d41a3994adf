"""SAE J1939 29-bit identifiers and not-available values.

A 29-bit identifier is priority (3 bits) | extended data page | data page | PDU format (8) |
PDU specific (8) | source address (8). For PDU2 formats (PF >= 240) the PGN includes the PDU
specific byte (group extension); for PDU1 (PF < 240) the PDU specific byte is a destination
address and not part of the PGN.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Mask of the identifier bits that carry a PDU2 PGN (EDP, DP, PF, PS).
PGN_MASK = 0x03FFFF00

# the bench contract (configs/airbrake.dbc): one signal kind per frame, nominal 1 kHz
PGN_TREADLE = 0xFF10
PGN_CHAMBER = 0xFF11
PGN_SUPPLY = 0xFF12
# the packed contract: treadle + supply in one frame, four chamber pressures per frame
PGN_TREADLE_SUPPLY = 0xFF13
PGN_CHAMBER_PACK = 0xFF14
# standard J1939 brake parameter groups (docs/can-contract.md)
PGN_AIR1 = 0xFEAE
PGN_BRAKES = 0xFEFA
PGN_EBC1 = 0xF001
PGN_EBC3 = 0xFEAD
PGN_BSA = 0xFD71
PGN_DM1 = 0xFECA
PGN_TP_CM = 0xEC00
PGN_TP_DT = 0xEB00


@dataclass(frozen=True, slots=True)
class J1939Id:
    priority: int
    pgn: int
    source_address: int
    destination_address: int | None


def parse_id(arbitration_id: int) -> J1939Id:
    """Split a 29-bit identifier into priority, PGN, source and destination address."""
    priority = (arbitration_id >> 26) & 0x7
    edp_dp = (arbitration_id >> 24) & 0x3
    pf = (arbitration_id >> 16) & 0xFF
    ps = (arbitration_id >> 8) & 0xFF
    sa = arbitration_id & 0xFF
    if pf < 240:
        return J1939Id(priority, (edp_dp << 16) | (pf << 8), sa, ps)
    return J1939Id(priority, (edp_dp << 16) | (pf << 8) | ps, sa, None)


def pgn_of(arbitration_id: int) -> int:
    """PGN of a 29-bit identifier (fast path of :func:`parse_id`)."""
    pf = (arbitration_id >> 16) & 0xFF
    if pf < 240:
        return (arbitration_id >> 8) & 0x3FF00
    return (arbitration_id >> 8) & 0x3FFFF


def make_id(pgn: int, source_address: int, priority: int = 6,
            destination_address: int | None = None) -> int:
    """Compose a 29-bit identifier; PDU1 PGNs need a destination address (0xFF = global)."""
    if not 0 <= source_address <= 0xFF:
        raise ValueError(f"source address {source_address} out of 0..255")
    if not 0 <= priority <= 7:
        raise ValueError(f"priority {priority} out of 0..7")
    pf = (pgn >> 8) & 0xFF
    if pf < 240:
        da = 0xFF if destination_address is None else destination_address
        pgn = (pgn & 0x3FF00) | da
    return (priority << 26) | ((pgn & 0x3FFFF) << 8) | source_address


def not_available_threshold(length_bits: int) -> int | None:
    """The smallest raw value of a ``length_bits`` parameter that is not a number (J1939
    not-available, error or reserved), or None for lengths that carry no such values.

    8-bit: 0xFB (0xFB-0xFD reserved, 0xFE error, 0xFF not available); 16-bit: 0xFB00;
    32-bit: 0xFB000000. Lengths of 8 bits and more that are not whole bytes (the packed
    contract's 14-bit pressures) take the same fraction of their range: ``0xFB << (n - 8)``,
    0x3EC0 for 14 bits, with the error range at ``0xFE << (n - 8)`` and not available at
    ``0xFF << (n - 8)`` and above. Shorter lengths (counters, lamp and state bits) carry no
    such values here.
    """
    if length_bits < 8:
        return None
    return 0xFB << (length_bits - 8)


def not_available(raw: int, length_bits: int) -> bool:
    """True for J1939 not-available, error and reserved raw values of a parameter
    (:func:`not_available_threshold`). Values flagged here are never to be scaled into
    numbers."""
    limit = not_available_threshold(length_bits)
    return limit is not None and raw >= limit
