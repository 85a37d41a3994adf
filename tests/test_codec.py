"""The CAN contract: J1939 identifiers, the DBC, decoding and encoding."""

from __future__ import annotations

import random

import cantools
import pytest

from airbrake_diag.canbus import j1939
from airbrake_diag.canbus.codec import DecodeProblem, FrameCodec
from airbrake_diag.records import PressureSample, RawFrame, TreadleSample
from airbrake_diag.vehicle import load_vehicle


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def codec(vehicle):
    return FrameCodec(vehicle)


def test_j1939_identifier_fields():
    # EEC1-like PDU2 id with priority 3 from source 0x00
    ident = j1939.parse_id(0x0CF00400)
    assert (ident.priority, ident.pgn, ident.source_address) == (3, 0xF004, 0x00)
    assert ident.destination_address is None
    # a PDU1 (TP.CM to global): the PS byte is a destination, not part of the PGN
    ident = j1939.parse_id(0x1CECFF11)
    assert (ident.pgn, ident.destination_address, ident.source_address) == (0xEC00, 0xFF, 0x11)
    assert j1939.pgn_of(0x1CECFF11) == 0xEC00
    for pgn in (j1939.PGN_TREADLE, j1939.PGN_AIR1, j1939.PGN_DM1, j1939.PGN_TP_CM):
        for sa in (0x00, 0x21, 0xFE):
            for prio in (0, 3, 6, 7):
                arb = j1939.make_id(pgn, sa, prio)
                back = j1939.parse_id(arb)
                assert (back.pgn, back.source_address, back.priority) == (pgn, sa, prio)


def test_not_available_values():
    assert j1939.not_available(0xFF, 8) and j1939.not_available(0xFE, 8)
    assert j1939.not_available(0xFB, 8) and not j1939.not_available(0xFA, 8)
    assert j1939.not_available(0xFB00, 16) and not j1939.not_available(0xFAFF, 16)
    assert j1939.not_available(0xFB000000, 32) and not j1939.not_available(0xFAFFFFFF, 32)
    assert not j1939.not_available(0xFF, 4)
    # the packed contract's 14-bit fields: the 16-bit ranges scaled to 14 bits
    assert j1939.not_available(0x3EC0, 14) and not j1939.not_available(0x3EBF, 14)
    assert j1939.not_available(0x3FFF, 14)


def test_dbc_contract_resolution_and_ids(vehicle):
    db = vehicle.dbc
    chamber = db.get_message_by_name("ABD_Chamber").get_signal_by_name("ChamberPressure")
    treadle = db.get_message_by_name("ABD_Treadle")
    assert chamber.scale <= 0.1 and chamber.unit == "kPa"
    assert treadle.get_signal_by_name("PedalForce").scale <= 1.0
    assert treadle.get_signal_by_name("PlungerDisplacement").scale <= 0.01
    for m in db.messages:
        assert m.is_extended_frame
    assert j1939.pgn_of(db.get_message_by_name("AIR1").frame_id) == 65198


@pytest.mark.parametrize("priority", [3, 6, 7])
def test_decode_matches_by_pgn_whatever_the_priority(codec, priority):
    arb, data = codec.encode_chamber(551.6, 5, 0x21, priority=priority)
    s = codec.decode(RawFrame(10, arb, data))
    assert isinstance(s, PressureSample)
    assert (s.kind, s.chamber_id, s.counter) == ("chamber", "front_left", 5)
    assert s.pressure_kpa == pytest.approx(551.6, abs=0.05)


def test_round_trip_resolution(codec):
    arb, data = codec.encode_treadle(1234.4, 5.678, 7)
    s = codec.decode(RawFrame(1, arb, data))
    assert isinstance(s, TreadleSample)
    assert s.pedal_force_n == pytest.approx(1234.4, abs=0.5)
    assert s.plunger_mm == pytest.approx(5.678, abs=0.005)
    # negative gauge readings (sensor noise around zero) survive the -100 kPa offset
    arb, data = codec.encode_supply(-3.2, 1)
    assert codec.decode(RawFrame(1, arb, data)).pressure_kpa == pytest.approx(-3.2, abs=0.05)


def test_unknown_sources_and_foreign_traffic(codec):
    arb, data = codec.encode_chamber(100.0, 1, 0x55)
    problem = codec.decode(RawFrame(1, arb, data))
    assert isinstance(problem, DecodeProblem) and problem.kind == "unknown_source"
    # it names the message and the sender (the pipeline counts unconfigured sources by them)
    assert (problem.message, problem.source_address) == ("ABD_Chamber", 0x55)
    assert codec.decode_all(RawFrame(1, arb, data)) == [problem]
    assert codec.decode_all(RawFrame(1, 0x0CF00400, bytes(8))) == []
    # a frame of another PGN (EEC1) is not ours: ignored, not an error
    assert codec.decode(RawFrame(1, 0x0CF00400, bytes(8))) is None
    # standard 11-bit frames and error frames are not decoded
    assert codec.decode(RawFrame(1, 0x123, bytes(8), is_extended=False)) is None
    assert codec.decode(RawFrame(1, 0x40, bytes(8), is_error=True)) is None


def test_not_available_never_becomes_a_number(codec):
    arb, data = codec.encode_chamber(300.0, 2, 0x21)
    for raw in (0xFFFF, 0xFE00, 0xFB00):
        na = raw.to_bytes(2, "little") + data[2:]
        problem = codec.decode(RawFrame(1, arb, na))
        assert isinstance(problem, DecodeProblem) and problem.kind == "not_available"
    arb, data = codec.encode_treadle(100.0, 1.0, 3)
    problem = codec.decode(RawFrame(1, arb, data[:2] + b"\xff\xff" + data[4:]))
    assert isinstance(problem, DecodeProblem) and problem.kind == "not_available"


def test_short_frame_is_a_problem_not_a_crash(codec):
    arb, data = codec.encode_chamber(300.0, 2, 0x21)
    problem = codec.decode(RawFrame(1, arb, data[:3]))
    assert isinstance(problem, DecodeProblem) and problem.kind == "short_frame"


def test_fast_decode_equals_cantools_on_random_payloads(codec, vehicle):
    """The payload-integer fast path agrees with cantools' own decode of the DBC."""
    rng = random.Random(1)
    db = vehicle.dbc
    for name, pgn in (("ABD_Treadle", j1939.PGN_TREADLE), ("ABD_Chamber", j1939.PGN_CHAMBER),
                      ("ABD_Supply", j1939.PGN_SUPPLY), ("AIR1", j1939.PGN_AIR1)):
        msg = db.get_message_by_name(name)
        for _ in range(500):
            data = bytes(rng.randrange(256) for _ in range(8))
            assert codec.decode_raw(pgn, data) == msg.decode(data, scaling=False,
                                                             decode_choices=False)


def test_air1_supply_source(tmp_path, vehicle):
    text = vehicle.text.replace('supply = "proprietary"', 'supply = "air1"')
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text(text)
    for f in ("table1.toml", "airbrake.dbc", "chamber_types.toml"):
        (tmp_path / f).write_text((vehicle_dir() / f).read_text())
    v = load_vehicle(cfg)
    codec = FrameCodec(v)
    arb, data = codec.encode_air1(circuit1_kpa=616.0, circuit2_kpa=600.0)
    s = codec.decode(RawFrame(1, arb, data))
    assert isinstance(s, PressureSample) and s.kind == "supply"
    assert s.pressure_kpa == 616.0  # SPN 1087, 8 kPa/bit
    # the proprietary supply message is ignored in AIR1 mode
    arb, data = codec.encode_supply(500.0, 1)
    assert codec.decode(RawFrame(1, arb, data)) is None
    # SPN 1087 not available
    arb, data = codec.encode_air1(circuit1_kpa=616.0)
    na = data[:2] + b"\xff" + data[3:]
    assert isinstance(codec.decode(RawFrame(1, arb, na)), DecodeProblem)


def vehicle_dir():
    from airbrake_diag.vehicle import config_dir

    return config_dir()


def test_dbc_loads_with_cantools_strict(vehicle):
    db = cantools.database.load_file(vehicle.dbc_path, strict=True)
    assert {m.name for m in db.messages} >= {"ABD_Treadle", "ABD_Chamber", "ABD_Supply", "AIR1"}
