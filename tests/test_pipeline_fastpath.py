"""Pipeline.step (with its steady-state shortcut) against Pipeline.step_reference (the plain
rules): the same records, value for value and in the same order, on every replay log and on
adversarial input."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from adversarial import adversarial_sequence, drive
from test_packed_contract import twin_buses

from airbrake_diag.canbus.codec import FrameCodec
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.records import RawFrame
from airbrake_diag.replay import open_frames, vehicle_from_metadata
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import config_dir, load_vehicle

LOGS = sorted((Path(__file__).resolve().parent.parent / "replay_logs").glob("*.mcap")) + \
    sorted((Path(__file__).resolve().parent.parent / "replay_logs").glob("*.log"))


def _same(vehicle, items) -> None:
    fast = Pipeline(vehicle)
    ref = Pipeline(vehicle)
    got = drive(fast, items)
    want = drive(ref, items, ref.step_reference)
    assert len(got) == len(want)
    for i, (a, b) in enumerate(zip(got, want, strict=True)):
        assert a == b, f"item {i}: {items[i]!r}"
        assert [type(r) for r in a] == [type(r) for r in b]
        # equal and of the same types down to the numbers (float, not a numpy scalar)
        assert repr(a) == repr(b), f"item {i}"
    assert fast.counters == ref.counters
    assert fast.snapshot(0) == ref.snapshot(0)


@pytest.mark.parametrize("path", LOGS, ids=lambda p: p.name)
def test_step_equals_reference_on_every_replay_log(path):
    source = open_frames(path)
    embedded = vehicle_from_metadata(source.metadata, str(path))
    vehicle = embedded[0] if embedded else load_vehicle(None)
    frames = list(source.frames)
    _same(vehicle, frames)
    _same(vehicle, adversarial_sequence(vehicle, frames, seed=3))


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle(None)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_step_equals_reference_on_adversarial_input(vehicle, seed):
    bus = simulate_frames(vehicle, build_scenario("apply_exhaust_90", vehicle.model))
    _same(vehicle, adversarial_sequence(vehicle, bus.frames, seed=seed))


def _variant(tmp_path, extra: str, replace: dict[str, str] | None = None):
    base = load_vehicle(None)
    text = base.text
    for a, b in (replace or {}).items():
        assert a in text
        text = text.replace(a, b)
    for f in ("table1.toml", "airbrake.dbc", "chamber_types.toml"):
        (tmp_path / f).write_text((config_dir() / f).read_text())
    (tmp_path / "v.toml").write_text(text + extra)
    return load_vehicle(tmp_path / "v.toml")


def test_step_equals_reference_with_two_chambers_and_air1(tmp_path):
    two = _variant(tmp_path, '''
[[chambers]]
id = "front_right"
source_address = 0x22
circuit = "primary"
type = "20"
long_stroke = false
''')
    inputs = build_scenario("snap_100", two.model)
    bus = simulate_frames(two, inputs)
    _same(two, bus.frames)
    _same(two, adversarial_sequence(two, bus.frames, seed=5))
    air1 = _variant(tmp_path, "", {'supply = "proprietary"': 'supply = "air1"'})
    assert air1.inputs.supply == "air1"
    _same(air1, adversarial_sequence(air1, bus.frames, seed=6))


def test_fast_layout_decodes_as_decode(vehicle):
    """The inlined decoding of FastLayout gives what FrameCodec.decode gives, on random
    payloads of every routed identifier (not-available values included)."""
    codec = FrameCodec(vehicle)
    rng = random.Random(1)
    ids = [codec.encode_treadle(1.0, 0.0, 0)[0], codec.encode_supply(1.0, 0)[0],
           codec.encode_chamber(1.0, 0, vehicle.chambers[0].source_address)[0]]
    for arb in ids:
        layout = codec.fast_layout(arb)
        assert layout is not None
        for _ in range(3000):
            data = bytes(rng.choice((0x00, 0xFA, 0xFB, 0xFF, rng.randrange(256)))
                         for _ in range(8))
            payload = int.from_bytes(data, "little")
            raws = [(payload >> s) & m for s, m, _, _, _ in layout.values]
            want = codec.decode(RawFrame(0, arb, data))
            if any(r >= na for r, (_, _, na, _, _) in zip(raws, layout.values, strict=True)):
                assert want.kind == "not_available"
                continue
            values = [r * sc + off for r, (_, _, _, sc, off) in
                      zip(raws, layout.values, strict=True)]
            s, m = layout.counter
            got = (values, (payload >> s) & m)
            if layout.kind == "treadle":
                assert got == ([want.pedal_force_n, want.plunger_mm], want.counter)
            else:
                assert got == ([want.pressure_kpa], want.counter)
                assert want.chamber_id == layout.chamber_id
    assert codec.fast_layout(ids[0] & ~0xFF | 0x55) is None  # an unconfigured source


def test_step_equals_reference_on_packed_frames():
    """Packed frames take the reference path inside step() (no shortcut); with bench frames,
    foreign modules and every adversarial mutation mixed in, step() still gives the
    reference's records, and a bench vehicle gives them for packed frames it does not know."""
    bench, bench_frames, packed, packed_frames = twin_buses(6)
    _same(packed, packed_frames)
    _same(packed, adversarial_sequence(packed, packed_frames, seed=8))
    mixed = sorted(packed_frames + bench_frames[::7], key=lambda f: f.t_ns)
    _same(packed, mixed)
    _same(bench, adversarial_sequence(bench, mixed, seed=9))
    codec = FrameCodec(packed)
    assert all(codec.fast_layout(f.arbitration_id) is None for f in packed_frames)
