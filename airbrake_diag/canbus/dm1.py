"""SAE J1939-73 DM1 (active diagnostic trouble codes) and the J1939-21 BAM transport.

DM1, PGN 65226 (0xFECA), payload:

* byte 1: lamps, 2 bits each: MIL (bits 8-7), red stop (6-5), amber warning (4-3),
  protect (2-1); 00 off, 01 on;
* byte 2: the same lamps' flash codes; 11 = do not flash (unavailable);
* then per DTC 4 bytes: SPN bits 1-16 (little-endian, bytes 3-4), byte 5 = SPN bits 17-19 in
  its top 3 bits and the FMI in its low 5, byte 6 = conversion method (bit 8, 0) and
  occurrence count (bits 7-1, 1..126, 127 = not available).

With no active DTC the DTC field is SPN 0, FMI 0, OC 0 ("no active faults"), padded with
0xFF. One DTC fits an 8-byte frame; more than one goes by the broadcast announce message (BAM):
a TP.CM frame (PGN 0xEC00, control byte 32) announcing the size, then TP.DT frames (PGN 0xEB00)
with a sequence number and 7 data bytes, the last padded with 0xFF. Pure: returns bytes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from airbrake_diag.canbus import j1939

LAMP_OFF, LAMP_ON = 0b00, 0b01
FLASH_NONE = 0b11
TP_CM_BAM = 32


@dataclass(frozen=True)
class Dtc:
    spn: int
    fmi: int
    occurrences: int = 1

    def encode(self) -> bytes:
        if not 0 <= self.spn < (1 << 19):
            raise ValueError(f"SPN {self.spn} out of 19 bits")
        if not 0 <= self.fmi <= 31:
            raise ValueError(f"FMI {self.fmi} out of 0..31")
        oc = min(max(self.occurrences, 0), 126)
        return bytes([self.spn & 0xFF, (self.spn >> 8) & 0xFF,
                      ((self.spn >> 16) & 0x7) << 5 | self.fmi, oc & 0x7F])


def dm1_payload(dtcs: Iterable[Dtc], amber: bool = False, red: bool = False,
                mil: bool = False, protect: bool = False) -> bytes:
    """The DM1 data field for these active DTCs and lamp states."""
    lamps = ((LAMP_ON if mil else LAMP_OFF) << 6 | (LAMP_ON if red else LAMP_OFF) << 4
             | (LAMP_ON if amber else LAMP_OFF) << 2 | (LAMP_ON if protect else LAMP_OFF))
    flash = 0xFF  # FLASH_NONE in all four positions
    codes = list(dtcs)
    body = b"".join(d.encode() for d in codes) if codes else bytes([0, 0, 0, 0])
    payload = bytes([lamps, flash]) + body
    if len(payload) < 8:
        payload += b"\xff" * (8 - len(payload))
    return payload


def bam_frames(payload: bytes, pgn: int, source_address: int,
               priority: int = 7) -> list[tuple[int, bytes]]:
    """Split ``payload`` (9..1785 bytes) into a BAM: TP.CM then TP.DT frames (id, data)."""
    size = len(payload)
    if not 9 <= size <= 1785:
        raise ValueError(f"BAM carries 9..1785 bytes, got {size}")
    packets = (size + 6) // 7
    cm = bytes([TP_CM_BAM, size & 0xFF, size >> 8, packets, 0xFF,
                pgn & 0xFF, (pgn >> 8) & 0xFF, (pgn >> 16) & 0xFF])
    out = [(j1939.make_id(j1939.PGN_TP_CM, source_address, priority, 0xFF), cm)]
    for k in range(packets):
        chunk = payload[7 * k:7 * k + 7]
        chunk += b"\xff" * (7 - len(chunk))
        out.append((j1939.make_id(j1939.PGN_TP_DT, source_address, priority, 0xFF),
                    bytes([k + 1]) + chunk))
    return out


def dm1_frames(dtcs: Iterable[Dtc], source_address: int, amber: bool = False,
               red: bool = False, priority: int = 6) -> list[tuple[int, bytes]]:
    """The frames that broadcast one DM1: a single frame, or a BAM for two or more DTCs."""
    codes = list(dtcs)
    payload = dm1_payload(codes, amber=amber, red=red)
    if len(payload) <= 8:
        return [(j1939.make_id(j1939.PGN_DM1, source_address, priority), payload)]
    return bam_frames(payload, j1939.PGN_DM1, source_address)


def decode_dm1_payload(payload: bytes) -> tuple[dict[str, int], list[Dtc]]:
    """Lamps and DTCs of a DM1 payload (the inverse of :func:`dm1_payload`)."""
    if len(payload) < 6:
        raise ValueError("DM1 payload shorter than 6 bytes")
    b = payload[0]
    lamps = {"mil": b >> 6 & 3, "red": b >> 4 & 3, "amber": b >> 2 & 3, "protect": b & 3}
    dtcs = []
    for k in range(2, len(payload) - 3, 4):
        raw = payload[k:k + 4]
        if raw == b"\xff\xff\xff\xff":
            break
        spn = raw[0] | raw[1] << 8 | (raw[2] >> 5) << 16
        fmi = raw[2] & 0x1F
        if spn == 0 and fmi == 0:
            continue
        dtcs.append(Dtc(spn, fmi, raw[3] & 0x7F))
    return lamps, dtcs
