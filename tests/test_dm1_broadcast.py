"""When DM1 goes out and what it says (Dm1Broadcaster), decoded back independently.

J1939-73: DM1 is broadcast once a second and at once when the active faults change; lamps
follow the severities of the active faults; two or more DTCs need the J1939-21 transport
protocol (BAM). The frames are decoded by the can-j1939 package's stack where it is installed
(as in tests/test_dm1.py) and by the project's decode_dm1_payload.
"""

from __future__ import annotations

import dataclasses
import itertools

import pytest

from airbrake_diag.canbus import j1939
from airbrake_diag.canbus.dm1 import Dtc, decode_dm1_payload
from airbrake_diag.diagnostics.dm1_broadcast import Dm1Broadcaster
from airbrake_diag.diagnostics.faults import ActiveFault, FaultManager, load_catalogue
from airbrake_diag.vehicle import config_dir

S = 1_000_000_000
T0 = 1_700_000_000 * S
SA = 0x0B

PUSHROD = ActiveFault("PUSHROD_OUT_OF_ADJUSTMENT", "front_left", "red", 520193, 7, 1, T0)
STALE = ActiveFault("SENSOR_STALE", "front_left", "amber", 520197, 9, 1, T0)
LOW = ActiveFault("LOW_SUPPLY_PRESSURE", None, "amber", 46, 18, 2, T0)


def reassemble(frames: list[tuple[int, bytes]]) -> tuple[int, bytes]:
    """(source address, DM1 payload) of one broadcast, by the project's reading of J1939-21."""
    first = j1939.parse_id(frames[0][0])
    if first.pgn == j1939.PGN_DM1:
        assert len(frames) == 1
        return first.source_address, frames[0][1]
    assert first.pgn == j1939.PGN_TP_CM
    cm = frames[0][1]
    assert cm[0] == 32                                    # BAM
    size, packets = cm[1] | cm[2] << 8, cm[3]
    assert cm[5] | cm[6] << 8 | cm[7] << 16 == j1939.PGN_DM1
    assert len(frames) == 1 + packets
    data = b""
    for k, (arb, d) in enumerate(frames[1:]):
        ident = j1939.parse_id(arb)
        assert ident.pgn == j1939.PGN_TP_DT and ident.source_address == first.source_address
        assert d[0] == k + 1
        data += d[1:]
    return first.source_address, data[:size]


def decode_with_can_j1939(frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
    """Every DM1 the can-j1939 stack delivers for ``frames`` (50 ms apart)."""
    j1939_pkg = pytest.importorskip("j1939")
    got = []
    ecu = j1939_pkg.ElectronicControlUnit()

    def on_message(priority, pgn, sa, timestamp, data):
        if pgn == j1939.PGN_DM1:
            got.append((sa, bytes(data)))

    ecu.subscribe(on_message)
    for k, (arb, data) in enumerate(frames):
        ecu.notify(arb, bytearray(data), 1000.0 + 0.05 * k)
    return got


# ------------------------------------------------------------------ schedule
def test_first_call_broadcasts_even_with_no_fault():
    b = Dm1Broadcaster(SA)
    msg = b.due(T0, [])
    assert msg is not None and msg.frames
    sa, payload = reassemble(msg.frames)
    lamps, dtcs = decode_dm1_payload(payload)
    assert sa == SA and dtcs == [] and lamps["amber"] == lamps["red"] == 0
    assert not msg.amber and not msg.red


def test_1_hz_when_nothing_changes():
    b = Dm1Broadcaster(SA)
    sent = [t for t in range(0, 5 * S + 1, S // 100) if b.due(T0 + t, [PUSHROD])]
    # at 0, 1, 2, 3, 4, 5 s: once a second, no more and no less
    assert sent == [0, S, 2 * S, 3 * S, 4 * S, 5 * S]


def test_a_change_goes_out_at_once_and_restarts_the_period():
    b = Dm1Broadcaster(SA)
    assert b.due(T0, []) is not None
    assert b.due(T0 + S // 10, []) is None
    msg = b.due(T0 + 3 * S // 10, [PUSHROD])        # raised 0.3 s in: sent now
    assert msg is not None and msg.changed and msg.t_ns == T0 + 3 * S // 10
    assert b.due(T0 + S, [PUSHROD]) is None          # 0.7 s after the change: not yet
    again = b.due(T0 + 13 * S // 10, [PUSHROD])
    assert again is not None and not again.changed
    cleared = b.due(T0 + 14 * S // 10, [])           # and the clear at once, too
    assert cleared is not None and cleared.changed
    _, payload = reassemble(cleared.frames)
    assert decode_dm1_payload(payload)[1] == []


def test_a_new_occurrence_of_the_same_fault_is_a_change():
    b = Dm1Broadcaster(SA)
    b.due(T0, [PUSHROD])
    second = dataclasses.replace(PUSHROD, occurrences=2, raised_ns=T0 + S // 2)
    msg = b.due(T0 + S // 2, [second])
    assert msg is not None and msg.changed
    _, payload = reassemble(msg.frames)
    assert decode_dm1_payload(payload)[1] == [Dtc(520193, 7, 2)]


def test_a_clock_that_jumps_far_back_does_not_silence_the_broadcast():
    b = Dm1Broadcaster(SA)
    b.due(T0 + 100 * S, [PUSHROD])
    assert b.due(T0, [PUSHROD]) is not None     # a log restarted 100 s earlier


def test_a_clock_that_jumps_back_a_few_seconds_keeps_broadcasting_every_second():
    b = Dm1Broadcaster(SA)
    assert b.due(T0 + 5 * S, [PUSHROD]) is not None
    # the frame clock goes back 5 s (a replayed log restarted) and runs on
    sent = [t for t in range(0, 5 * S, S // 10) if b.due(T0 + t, [PUSHROD])]
    assert len(sent) >= 4 and max(y - x for x, y in itertools.pairwise(sent)) <= S


def test_period_and_address_are_checked():
    with pytest.raises(ValueError):
        Dm1Broadcaster(254)
    b = Dm1Broadcaster(SA, period_s=0.5)
    sent = [t for t in range(0, 2 * S + 1, S // 100) if b.due(T0 + t, [])]
    assert sent == [0, S // 2, S, 3 * S // 2, 2 * S]


# ------------------------------------------------------------------ content
@pytest.mark.parametrize("active, amber, red", [
    ([STALE], True, False),
    ([PUSHROD], False, True),
    ([PUSHROD, STALE], True, True),
    ([LOW, STALE], True, False),
])
def test_lamps_follow_the_severities(active, amber, red):
    msg = Dm1Broadcaster(SA).due(T0, active)
    assert (msg.amber, msg.red) == (amber, red)
    _, payload = reassemble(msg.frames)
    lamps, dtcs = decode_dm1_payload(payload)
    assert (lamps["amber"], lamps["red"]) == (int(amber), int(red))
    assert lamps["mil"] == lamps["protect"] == 0
    assert dtcs == [Dtc(a.spn, a.fmi, a.occurrences) for a in active]


def test_one_dtc_is_one_dm1_frame_that_can_j1939_decodes():
    msg = Dm1Broadcaster(SA).due(T0, [PUSHROD])
    assert len(msg.frames) == 1
    arb, data = msg.frames[0]
    ident = j1939.parse_id(arb)
    assert (ident.pgn, ident.source_address, len(data)) == (65226, SA, 8)
    (got,) = decode_with_can_j1939(msg.frames)
    assert got[0] == SA
    lamps, dtcs = decode_dm1_payload(got[1])
    assert dtcs == [Dtc(520193, 7, 1)] and lamps["red"] == 1


@pytest.mark.parametrize("active", [[PUSHROD, STALE], [LOW, PUSHROD, STALE]])
def test_two_or_more_dtcs_go_by_bam_that_can_j1939_reassembles(active):
    msg = Dm1Broadcaster(SA).due(T0, active)
    cm_id, cm = msg.frames[0]
    assert j1939.parse_id(cm_id).pgn == j1939.PGN_TP_CM and cm[0] == 32
    size = 2 + 4 * len(active)
    assert cm[1] | cm[2] << 8 == size and cm[3] == (size + 6) // 7 == len(msg.frames) - 1
    # a BAM goes to the global address (TP.CM and TP.DT are PDU1: the PS is the destination)
    assert all(j1939.parse_id(a).destination_address == 0xFF for a, _ in msg.frames)
    (got,) = decode_with_can_j1939(msg.frames)
    assert got[0] == SA
    assert got[1] == reassemble(msg.frames)[1]
    lamps, dtcs = decode_dm1_payload(got[1])
    assert dtcs == [Dtc(a.spn, a.fmi, a.occurrences) for a in active]
    assert lamps["amber"] == 1 and lamps["red"] == int(any(a.severity == "red"
                                                           for a in active))


def test_the_fault_managers_active_list_goes_out_as_its_dtcs():
    """From debounced edges to the bytes: what FaultManager.active() reports is broadcast."""
    cat = load_catalogue(config_dir() / "faults.toml")
    fm = FaultManager(cat, ("front_left", "front_right"))
    for k in range(cat["PUSHROD_OUT_OF_ADJUSTMENT"].raise_n):
        fm.observe_application(T0 + k * S, "PUSHROD_OUT_OF_ADJUSTMENT", "front_right", True)
    fm.observe_time(T0, "LOW_SUPPLY_PRESSURE", None, True)
    fm.observe_time(T0 + 3 * S, "LOW_SUPPLY_PRESSURE", None, True)
    active = fm.active()
    assert {a.code for a in active} == {"PUSHROD_OUT_OF_ADJUSTMENT", "LOW_SUPPLY_PRESSURE"}
    msg = Dm1Broadcaster(SA).due(T0 + 3 * S, active)
    (got,) = decode_with_can_j1939(msg.frames)
    lamps, dtcs = decode_dm1_payload(got[1])
    assert sorted((d.spn, d.fmi) for d in dtcs) == [(46, 18), (520193 + 16, 7)]
    assert lamps == {"mil": 0, "red": 1, "amber": 1, "protect": 0}
