"""DM1 layout: golden byte vectors and a BAM decoded back by an independent J1939 stack."""

from __future__ import annotations

import pytest

from airbrake_diag.canbus import j1939
from airbrake_diag.canbus.dm1 import Dtc, decode_dm1_payload, dm1_frames, dm1_payload


def test_no_active_faults_golden():
    # lamps off, flash "do not flash", SPN 0 / FMI 0 / OC 0, padded
    assert dm1_payload([]) == bytes.fromhex("00ff00000000ffff")


def test_single_dtc_golden():
    # a proprietary SPN (19 bits: 520192..524287), 520193 = 0x7F001
    d = Dtc(spn=0x7F001, fmi=7, occurrences=3)
    # 0x7F001: low byte 0x01, next 0xF0, top 3 bits 0b111 -> 0xE0 | FMI 7 = 0xE7, OC 3
    assert d.encode() == bytes.fromhex("01f0e703")
    assert dm1_payload([d], amber=True) == bytes.fromhex("04ff01f0e703ffff")
    assert dm1_payload([d], red=True)[0] == 0x10


def test_spn_46_fmi_18_golden():
    # SPN 46 (pneumatic supply pressure), FMI 18, occurrence 1
    assert Dtc(46, 18, 1).encode() == bytes.fromhex("2e001201")


def test_round_trip_and_limits():
    dtcs = [Dtc(46, 18, 1), Dtc(0x7F010, 7, 126), Dtc(1087, 1, 5)]
    lamps, back = decode_dm1_payload(dm1_payload(dtcs, amber=True, red=True))
    assert back == dtcs
    assert lamps == {"mil": 0, "red": 1, "amber": 1, "protect": 0}
    with pytest.raises(ValueError):
        Dtc(1 << 19, 1).encode()
    assert Dtc(46, 1, 500).encode()[3] == 126  # occurrence count saturates


def test_one_dtc_is_a_single_dm1_frame():
    frames = dm1_frames([Dtc(46, 18, 1)], source_address=0x33, amber=True)
    assert len(frames) == 1
    arb, data = frames[0]
    ident = j1939.parse_id(arb)
    assert (ident.pgn, ident.source_address) == (j1939.PGN_DM1, 0x33)
    assert len(data) == 8


def test_bam_is_decoded_by_can_j1939():
    """Three DTCs (14 bytes) go by BAM; the can-j1939 stack reassembles the same DM1."""
    j1939_pkg = pytest.importorskip("j1939")
    dtcs = [Dtc(46, 18, 1), Dtc(0x7F010, 7, 2), Dtc(0x7F021, 31, 4)]
    frames = dm1_frames(dtcs, source_address=0x33, amber=True, red=True)
    cm = frames[0][1]
    assert cm[0] == 32 and cm[1] | cm[2] << 8 == 14 and cm[3] == 2  # BAM, 14 bytes, 2 packets
    assert [f[1][0] for f in frames[1:]] == [1, 2]

    got = []
    ecu = j1939_pkg.ElectronicControlUnit()

    def on_message(priority, pgn, sa, timestamp, data):
        if pgn == j1939.PGN_DM1:
            got.append((sa, bytes(data)))

    ecu.subscribe(on_message)
    for k, (arb, data) in enumerate(frames):
        ecu.notify(arb, bytearray(data), 1000.0 + 0.05 * k)
    assert len(got) == 1
    sa, payload = got[0]
    assert sa == 0x33
    lamps, back = decode_dm1_payload(payload)
    assert back == dtcs and lamps["amber"] == 1 and lamps["red"] == 1
