"""Bus load of the CAN contracts: frame bits by hand, the bench and the packed contract, and
the ``busload`` command."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_packed_contract import _with, bench_vehicle, packed_vehicle

from airbrake_diag.canbus.busload import contract_load, frame_bits
from airbrake_diag.cli.main import main

ROOT = Path(__file__).resolve().parent.parent


def test_frame_bits_against_hand_computed_values():
    # 29-bit id, 8 bytes: SOF 1 + id 29 + SRR/IDE/RTR 3 + r1 r0 2 + DLC 4 + data 64 + CRC 15
    # + CRC delimiter, ACK, ACK delimiter 3 + EOF 7 + IFS 3 = 131; the 54 + 64 stuffable bits
    # carry at most floor(117 / 4) = 29 stuff bits
    assert frame_bits(8, stuffing=False) == 131
    assert frame_bits(8) == 160
    assert frame_bits(0, stuffing=False) == 67
    assert frame_bits(0) == 67 + 13
    assert frame_bits(4) == 32 + 67 + (54 + 31) // 4
    # 11-bit id, 8 bytes: 111 bits, 135 with worst-case stuffing (Davis et al. 2007)
    assert frame_bits(8, stuffing=False, extended=False) == 111
    assert frame_bits(8, extended=False) == 135
    with pytest.raises(ValueError):
        frame_bits(9)


def test_bench_contract_of_one_chamber_overruns_250k():
    load = contract_load(bench_vehicle(1))
    assert load.contract == "bench" and load.rate_hz == 1000.0
    assert [m.name for m in load.messages] == ["ABD_Treadle", "ABD_Supply", "ABD_Chamber"]
    assert load.frames_per_s == 3000.0
    assert load.kbit_s == pytest.approx(480.0)
    assert load.kbit_s_unstuffed == pytest.approx(393.0)  # the ~390 kbit/s of issue 10
    assert load.percent_of(250_000) == pytest.approx(192.0)
    assert load.percent_of(500_000) == pytest.approx(96.0)


def test_packed_tractor_trailer_at_100_hz_is_under_30_percent_of_250k():
    v = packed_vehicle(12)
    load = contract_load(v)
    assert load.contract == "packed" and load.rate_hz == 100.0
    pack = next(m for m in load.messages if m.name == "ABD_ChamberPack")
    assert pack.senders == (0x31, 0x32, 0x33)
    assert load.frames_per_s == 400.0  # 3 modules + the treadle/supply frame
    assert load.kbit_s == pytest.approx(64.0)
    assert load.percent_of(250_000) == pytest.approx(25.6)
    assert load.percent_of(250_000) < 30.0
    # the same 12 chambers on the bench contract at 1 kHz: 14 frames per ms
    bench = contract_load(v, "bench")
    assert bench.frames_per_s == 14_000.0
    assert bench.percent_of(500_000) == pytest.approx(448.0)
    # any rate: 50 Hz halves it; a bench config's packed load assumes ceil(n / 4) modules
    assert contract_load(v, rate_hz=50.0).kbit_s == pytest.approx(32.0)
    assumed = contract_load(bench_vehicle(6), "packed")
    assert assumed.frames_per_s == 300.0 and "assumes 2 pressure module" in assumed.note


def test_air1_and_dm1_are_counted():
    v = packed_vehicle(4, supply="air1")
    v = _with(v, diagnostics=_with(v.diagnostics, dm1_broadcast=True))
    load = contract_load(v)
    rates = {m.name: m.frames_per_s for m in load.messages}
    assert rates == {"ABD_TreadleSupply": 100.0, "ABD_ChamberPack": 100.0,
                     "AIR1": v.timing.air1_rate_hz, "DM1": 1.0}
    assert load.kbit_s == pytest.approx((201.0 + v.timing.air1_rate_hz) * 0.160)


def test_busload_command_prints_the_table_and_json(capsys):
    assert main(["busload"]) == 0
    out = capsys.readouterr().out
    assert "bench contract at 1000 Hz" in out
    assert "total 3000.0 frames/s, 480.0 kbit/s worst-case stuffing (393.0 without): " \
           "192.0 % of 250 kbit/s, 96.0 % of 500 kbit/s" in out
    assert "for comparison, the packed contract" in out
    assert main(["busload", "--json", "--rate", "500"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["contract"] == "bench"
    assert doc["load"]["frames_per_s"] == 1500.0
    assert doc["load"]["percent"]["250000"] == pytest.approx(96.0)
    assert doc["comparison"]["contract"] == "packed"
    assert doc["comparison"]["rate_hz"] == 100.0  # the other contract at its default rate


def test_busload_command_rejects_a_bad_rate(capsys):
    assert main(["busload", "--rate", "0"]) == 2
    assert "--rate" in capsys.readouterr().err


def test_busload_of_the_shipped_tractor_trailer(capsys):
    """The shipped 10-chamber tractor-trailer (three pressure modules) at its 100 Hz, and
    at 50 Hz; the bench contract for the same chambers as the comparison."""
    cfg = str(ROOT / "configs" / "vehicle_tractor_trailer.toml")
    assert main(["busload", "--config", cfg, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["contract"] == "packed"
    load = doc["load"]
    assert [(m["message"], m["source_addresses"]) for m in load["messages"]][:2] == [
        ("ABD_TreadleSupply", [0x11]), ("ABD_ChamberPack", [0x21, 0x22, 0x23])]
    assert load["frames_per_s"] == 400.0
    assert load["percent"]["250000"] == pytest.approx(25.6)
    assert doc["comparison"]["contract"] == "bench"
    assert doc["comparison"]["frames_per_s"] == 12_000.0
    assert main(["busload", "--config", cfg, "--rate", "50"]) == 0
    out = capsys.readouterr().out
    assert "packed contract at 50 Hz" in out
    assert "total 200.0 frames/s, 32.0 kbit/s" in out
