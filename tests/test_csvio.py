"""CSV input/output: round trips, unit conversions at the edge, and every malformed-file case."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from airbrake_diag.errors import AirbrakeDiagError, InputDataError
from airbrake_diag.io import (
    EXTRA_OUTPUT_COLUMNS,
    OUTPUT_COLUMNS,
    read_inputs_csv,
    write_inputs_csv,
    write_measured_csv,
    write_outputs_csv,
)
from airbrake_diag.model import BrakeModel, ValvePhase
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.sim.sensors import SensorSpec, measure
from airbrake_diag.units import KPA_PA, PSI_PA

HEADER = "time_s,pedal_force_N,plunger_mm,supply_kPa"


def _write(tmp_path, text: str, name: str = "in.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _read_rows(path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def snap_run(params):
    inputs = build_scenario("snap_100", params, rate_hz=200.0)
    result = BrakeModel(params).run_series(inputs.t_s, inputs.pedal_force_n, inputs.plunger_m,
                                           inputs.supply_pa)
    return inputs, result


# ------------------------------------------------------------------ round trips and units
def test_inputs_round_trip(tmp_path, params, p_atm):
    inputs = build_scenario("apply_exhaust_90", params, rate_hz=500.0)
    path = tmp_path / "inputs.csv"
    write_inputs_csv(path, inputs, p_atm)
    back = read_inputs_csv(path, p_atm)
    assert len(back) == len(inputs)
    assert back.name == "inputs"
    # written with 1 us, 0.1 mN, 1 nm, 0.1 Pa resolution
    np.testing.assert_allclose(back.t_s, inputs.t_s, atol=1e-6)
    np.testing.assert_allclose(back.pedal_force_n, inputs.pedal_force_n, atol=1e-4)
    np.testing.assert_allclose(back.plunger_m, inputs.plunger_m, atol=1e-9)
    np.testing.assert_allclose(back.supply_pa, inputs.supply_pa, atol=0.1)


def test_supply_row_of_100_psig_is_689_476_kpa_gauge(tmp_path, p_atm):
    path = _write(tmp_path, f"{HEADER}\n0.0,0.0,0.0,689.476\n0.001,10.0,2.5,689.476\n")
    inputs = read_inputs_csv(path, p_atm)
    assert (inputs.supply_pa - p_atm) / PSI_PA == pytest.approx(100.0, abs=1e-4)
    assert inputs.supply_pa[0] == pytest.approx(p_atm + 689476.0)  # gauge kPa -> Pa abs
    assert inputs.plunger_m[1] == pytest.approx(2.5e-3)  # mm -> m
    assert inputs.pedal_force_n[1] == pytest.approx(10.0)


def test_inputs_are_written_in_gauge_kpa_and_mm(tmp_path, params, p_atm):
    inputs = build_scenario("snap_100", params, rate_hz=100.0)
    path = tmp_path / "snap.csv"
    write_inputs_csv(path, inputs, p_atm)
    rows = _read_rows(path)
    assert ",".join(rows[0]) == HEADER
    assert float(rows[1][3]) == pytest.approx(689.476, abs=1e-3)  # 100 psig
    assert max(float(r[2]) for r in rows[1:]) == pytest.approx(12.0)  # full plunger travel


def test_column_order_is_free_and_extra_columns_ignored(tmp_path, p_atm):
    text = ("note,supply_kPa,plunger_mm,time_s,pedal_force_N\n"
            "a,100,1.0,0.0,5\n"
            "b,200,2.0,0.5,6\n")
    inputs = read_inputs_csv(_write(tmp_path, text), p_atm)
    np.testing.assert_allclose(inputs.t_s, [0.0, 0.5])
    np.testing.assert_allclose(inputs.pedal_force_n, [5.0, 6.0])
    np.testing.assert_allclose(inputs.plunger_m, [1e-3, 2e-3])
    np.testing.assert_allclose(inputs.supply_pa, [p_atm + 1e5, p_atm + 2e5])


def test_blank_lines_spaces_and_byte_order_mark_are_accepted(tmp_path, p_atm):
    text = f"\ufeff {HEADER.replace(',', ' , ')} \n\n0.0, 1.0 ,0.0,100\n\n0.1,2.0,0.0,100\n"
    inputs = read_inputs_csv(_write(tmp_path, text), p_atm)
    np.testing.assert_allclose(inputs.pedal_force_n, [1.0, 2.0])


def test_outputs_have_the_exact_columns_and_one_row_per_input(tmp_path, snap_run, p_atm):
    inputs, result = snap_run
    path = tmp_path / "out.csv"
    write_outputs_csv(path, result, p_atm)
    rows = _read_rows(path)
    assert rows[0] == ["time_s", "chamber_kPa", "pushrod_mm", "phase"]
    assert tuple(rows[0]) == OUTPUT_COLUMNS
    assert len(rows) - 1 == len(inputs)
    labels = {p.label for p in ValvePhase}
    assert {r[3] for r in rows[1:]} <= labels
    assert {r[3] for r in rows[1:]} >= {"apply", "exhaust"}
    kpa = np.array([float(r[1]) for r in rows[1:]])
    np.testing.assert_allclose(kpa, (result.chamber_pa - p_atm) / KPA_PA, atol=5e-4)
    mm = np.array([float(r[2]) for r in rows[1:]])
    np.testing.assert_allclose(mm, result.pushrod_m * 1e3, atol=5e-5)
    assert max(kpa) == pytest.approx(689.476, abs=0.01)  # 100 psig at full application
    # precision: time 6 decimals, kPa 3, mm 4; no negative zeros
    assert rows[2][0] == "0.005000"
    assert all(len(r[1].split(".")[1]) == 3 and len(r[2].split(".")[1]) == 4 for r in rows[1:])
    assert not any(r[1].startswith("-0.000") or r[2].startswith("-0.0000") for r in rows[1:])


def test_outputs_extra_columns(tmp_path, snap_run, p_atm):
    inputs, result = snap_run
    path = tmp_path / "out.csv"
    write_outputs_csv(path, result, p_atm, extra_columns=True)
    rows = _read_rows(path)
    assert tuple(rows[0]) == OUTPUT_COLUMNS + EXTRA_OUTPUT_COLUMNS
    assert len(rows) - 1 == len(inputs)
    cols = {name: k for k, name in enumerate(rows[0])}
    assert {r[cols["chamber_phase"]] for r in rows[1:]} == {"1", "2", "3"}
    supply = np.array([float(r[cols["supply_kPa"]]) for r in rows[1:]])
    np.testing.assert_allclose(supply, 689.476, atol=1e-3)
    flow = np.array([float(r[cols["mass_flow_g_s"]]) for r in rows[1:]])
    np.testing.assert_allclose(flow, result.mass_flow_kg_s * 1e3, atol=5e-5)
    assert flow.max() > 1.0 and flow.min() < -1.0  # g/s in on apply, out on release


def test_measured_csv(tmp_path, snap_run, p_atm):
    _, result = snap_run
    kpa = (result.chamber_pa - p_atm) / KPA_PA
    samples = measure(result.t_s, kpa, SensorSpec(rate_hz=50.0, dropout_prob=0.2),
                      np.random.default_rng(1))
    path = tmp_path / "measured.csv"
    write_measured_csv(path, samples)
    rows = _read_rows(path)
    assert rows[0] == ["time_s", "chamber_kPa"]
    assert len(rows) - 1 == samples.n_delivered < samples.n_scheduled
    np.testing.assert_allclose([float(r[1]) for r in rows[1:]], samples.values, atol=5e-4)


def test_write_to_a_missing_folder_is_a_readable_error(tmp_path, snap_run, p_atm):
    _, result = snap_run
    with pytest.raises(AirbrakeDiagError, match="cannot write .*nowhere"):
        write_outputs_csv(tmp_path / "nowhere" / "out.csv", result, p_atm)


# ------------------------------------------------------------------ malformed files
MALFORMED = [
    pytest.param("", ["empty file"], id="empty-file"),
    pytest.param("\n\n", ["empty file"], id="blank-lines-only"),
    pytest.param(f"{HEADER}\n", ["no data rows"], id="header-only"),
    pytest.param("time_s,pedal_force_N,supply_kPa\n0,0,100\n",
                 ["missing column", "'plunger_mm'"], id="missing-column"),
    pytest.param("time_s,Pedal_Force_N,plunger_mm\n0,0,0\n",
                 ["missing columns", "'pedal_force_N'", "'supply_kPa'"],
                 id="missing-two-columns"),
    pytest.param("0.0,0.0,0.0,100\n0.1,0.0,0.0,100\n", ["row 1", "not a header"],
                 id="no-header"),
    pytest.param(f"{HEADER},time_s\n0,0,0,100,0\n", ["'time_s'", "twice"],
                 id="duplicate-column"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,abc,0,100\n",
                 ["row 3", "column pedal_force_N", "'abc' is not a number"],
                 id="non-numeric"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,0,,100\n", ["row 3", "column plunger_mm", "empty"],
                 id="empty-cell"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,0,0,nan\n",
                 ["row 3", "column supply_kPa", "not a finite number"], id="nan"),
    pytest.param(f"{HEADER}\n0.0,inf,0,100\n", ["row 2", "column pedal_force_N", "finite"],
                 id="inf"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.2,0,0,100\n0.1,0,0,100\n",
                 ["row 4", "column time_s", "goes back", "strictly increase"],
                 id="time-goes-back"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,0,0,100\n0.1,0,0,100\n",
                 ["row 4", "time repeats", "row 3"], id="time-repeats"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,-5,0,100\n",
                 ["row 3", "column pedal_force_N", "negative"], id="negative-force"),
    pytest.param(f"{HEADER}\n0.0,0,-0.5,100\n", ["row 2", "column plunger_mm", "negative"],
                 id="negative-plunger"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,0,0,-1\n",
                 ["row 3", "column supply_kPa", "below atmospheric"], id="supply-below-0-gauge"),
    pytest.param(f"{HEADER}\n0.0,0,0,100\n0.1,0,0\n", ["row 3", "3 fields", "header", "4"],
                 id="short-row"),
    pytest.param(f"{HEADER}\n\n0.0,0,0,100\n\n0.1,x,0,100\n", ["row 5", "'x'"],
                 id="row-numbers-count-blank-lines"),
]


@pytest.mark.parametrize(("text", "expected"), MALFORMED)
def test_malformed_file_names_the_problem(tmp_path, p_atm, text, expected):
    path = _write(tmp_path, text, "bad.csv")
    with pytest.raises(InputDataError) as info:
        read_inputs_csv(path, p_atm)
    message = str(info.value)
    assert "bad.csv" in message
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"
    assert "\n" not in message


def test_missing_file_is_an_input_error_from_its_cause(tmp_path, p_atm):
    with pytest.raises(InputDataError, match="cannot read inputs .*absent.csv") as info:
        read_inputs_csv(tmp_path / "absent.csv", p_atm)
    assert isinstance(info.value.__cause__, OSError)


def test_a_folder_is_not_an_input_file(tmp_path, p_atm):
    with pytest.raises(InputDataError, match="cannot read inputs"):
        read_inputs_csv(tmp_path, p_atm)


def test_binary_file_is_an_input_error(tmp_path, p_atm):
    path = tmp_path / "binary.csv"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x00")
    with pytest.raises(InputDataError, match="binary.csv: not a text"):
        read_inputs_csv(path, p_atm)
