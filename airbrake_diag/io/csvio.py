"""CSV files at the edge: model inputs in, model outputs and measured samples out.

External CSV files use gauge pressure in kPa and lengths in mm; inside the package everything is
SI with absolute pressures [Pa]. The conversions happen here and nowhere else, with the
atmospheric pressure of the model (``params.flow.p_atm_pa``) passed in explicitly.

Rows are numbered as in a spreadsheet: the header is row 1, the first data row is row 2.

Input file (:func:`read_inputs_csv`, written by :func:`write_inputs_csv`)::

    time_s,pedal_force_N,plunger_mm,supply_kPa
    0.000000,0.0000,0.000000,620.5000

Output file (:func:`write_outputs_csv`)::

    time_s,chamber_kPa,pushrod_mm,phase[,chamber_phase,supply_kPa,mass_flow_g_s,secondary_kPa]

Measured file (:func:`write_measured_csv`)::

    time_s,chamber_kPa
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from airbrake_diag.errors import AirbrakeDiagError, InputDataError
from airbrake_diag.model.brake import SeriesResult, ValvePhase
from airbrake_diag.sim.scenarios import InputSeries
from airbrake_diag.units import KPA_PA

#: Columns an input file must have (any order; other columns are ignored).
INPUT_COLUMNS = ("time_s", "pedal_force_N", "plunger_mm", "supply_kPa")
#: Columns of an output file, in order.
OUTPUT_COLUMNS = ("time_s", "chamber_kPa", "pushrod_mm", "phase")
#: Columns appended to an output file by ``extra_columns=True``, in order.
EXTRA_OUTPUT_COLUMNS = ("chamber_phase", "supply_kPa", "mass_flow_g_s", "secondary_kPa")
#: Columns of a measured-samples file, in order.
MEASURED_COLUMNS = ("time_s", "chamber_kPa")

_MM_M = 1e-3
#: Longest time span of an input file [s]: 24 h is 8.6e8 RK4 steps at dt = 1e-4 s (about an
#: hour of computing); a span beyond it is a wrong time column (ms for s, epoch times), not a
#: run anyone waits for.
MAX_INPUT_SPAN_S = 24 * 3600.0
_PHASE_LABELS = {int(p): p.label for p in ValvePhase}


# ---------------------------------------------------------------------------- reading
def read_inputs_csv(path: str | Path, p_atm_pa: float) -> InputSeries:
    """Read model inputs from a CSV file.

    Parameters
    ----------
    path : str or Path
        CSV file with a header row naming at least ``time_s`` [s], ``pedal_force_N`` [N],
        ``plunger_mm`` [mm] and ``supply_kPa`` [kPa gauge]. Column order is free; other
        columns are ignored; blank lines are skipped.
    p_atm_pa : float
        Atmospheric pressure [Pa abs] used to turn the gauge supply pressure into absolute.

    Returns
    -------
    InputSeries
        Time [s], pedal force F_p [N], plunger displacement x_p [m] and supply pressure P_s
        [Pa abs]; named after the file's stem.

    Raises
    ------
    InputDataError
        If the file cannot be read, has no header or no data rows, lacks a column, or a value
        is not a finite number, time does not strictly increase, force or plunger travel is
        negative, or the supply is below 0 kPa gauge. The message names the file, the row
        (header = row 1) and the column.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            columns = _parse_rows(path, csv.reader(f))
    except OSError as exc:
        raise InputDataError(f"cannot read inputs {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise InputDataError(f"{path}: not a text (UTF-8) CSV file: {exc.reason}") from exc
    except csv.Error as exc:
        raise InputDataError(f"{path}: malformed CSV: {exc}") from exc

    rows, t, force, plunger_mm, supply_kpa = columns
    _check_inputs(path, rows, t, force, plunger_mm, supply_kpa)
    return InputSeries(
        t_s=t,
        pedal_force_n=force,
        plunger_m=plunger_mm * _MM_M,
        supply_pa=supply_kpa * KPA_PA + p_atm_pa,
        name=path.stem,
    )


def _parse_rows(path: Path, reader: Iterable[list[str]]):
    """Header and numeric columns of an input file; returns (row numbers, 4 float arrays)."""
    header: list[str] | None = None
    header_row = 0
    index: dict[str, int] = {}
    rows: list[int] = []
    values: list[list[float]] = [[] for _ in INPUT_COLUMNS]
    for row_number, fields in enumerate(reader, start=1):
        if not fields or all(not cell.strip() for cell in fields):
            continue
        if header is None:
            header, header_row = [cell.strip() for cell in fields], row_number
            index = _header_index(path, header, row_number)
            continue
        if len(fields) != len(header):
            raise InputDataError(f"{path}: row {row_number} has {len(fields)} fields, the "
                                 f"header (row {header_row}) has {len(header)}")
        rows.append(row_number)
        for k, name in enumerate(INPUT_COLUMNS):
            values[k].append(_number(path, row_number, name, fields[index[name]]))
    if header is None:
        raise InputDataError(f"{path}: empty file (expected a header "
                             f"{','.join(INPUT_COLUMNS)} and data rows)")
    if not rows:
        raise InputDataError(f"{path}: no data rows after the header")
    return (np.array(rows), *(np.array(v, dtype=np.float64) for v in values))


def _header_index(path: Path, header: Sequence[str], row_number: int) -> dict[str, int]:
    if all(_is_number(cell) for cell in header if cell):
        raise InputDataError(f"{path}: row {row_number} is not a header (all numbers); the "
                             f"first row must name the columns {','.join(INPUT_COLUMNS)}")
    seen: dict[str, int] = {}
    for k, name in enumerate(header):
        if name in seen and name in INPUT_COLUMNS:
            raise InputDataError(f"{path}: column {name!r} appears twice in the header")
        seen.setdefault(name, k)
    missing = [name for name in INPUT_COLUMNS if name not in seen]
    if missing:
        names = ", ".join(repr(m) for m in missing)
        plural = "s" if len(missing) > 1 else ""
        raise InputDataError(f"{path}: missing column{plural} {names} (header has "
                             f"{','.join(header)}; column names are case-sensitive)")
    return {name: seen[name] for name in INPUT_COLUMNS}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _number(path: Path, row: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        shown = text.strip()
        what = "empty" if not shown else f"{shown!r} is not a number"
        raise InputDataError(f"{path}: row {row}, column {column}: {what}") from None
    if not math.isfinite(value):
        raise InputDataError(f"{path}: row {row}, column {column}: {text.strip()!r} is not a "
                             "finite number")
    return value


def _check_inputs(path: Path, rows: np.ndarray, t: np.ndarray, force: np.ndarray,
                  plunger_mm: np.ndarray, supply_kpa: np.ndarray) -> None:
    """Physical sanity of the parsed columns; names the first offending row."""
    if t.size and t[-1] - t[0] > MAX_INPUT_SPAN_S:
        k = int(np.flatnonzero(t - t[0] > MAX_INPUT_SPAN_S)[0])
        raise InputDataError(
            f"{path}: row {rows[k]}, column time_s: {t[k]:g} s is {t[k] - t[0]:.4g} s after "
            f"the first row ({t[0]:g} s); the model runs at most {MAX_INPUT_SPAN_S:g} s "
            f"({MAX_INPUT_SPAN_S / 3600:g} h) per file (RK4 at 1e-4 s): split the file or "
            f"fix the time column")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0.0)
    if bad.size:
        k = bad[0] + 1
        how = "repeats" if dt[bad[0]] == 0.0 else "goes back from"
        raise InputDataError(f"{path}: row {rows[k]}, column time_s: time {how} "
                             f"{t[k - 1]:g} s (row {rows[k - 1]}) to {t[k]:g} s; time must "
                             "strictly increase")
    for name, column in (("pedal_force_N", force), ("plunger_mm", plunger_mm)):
        bad = np.flatnonzero(column < 0.0)
        if bad.size:
            raise InputDataError(f"{path}: row {rows[bad[0]]}, column {name}: "
                                 f"{column[bad[0]]:g} is negative")
    bad = np.flatnonzero(supply_kpa < 0.0)
    if bad.size:
        raise InputDataError(f"{path}: row {rows[bad[0]]}, column supply_kPa: "
                             f"{supply_kpa[bad[0]]:g} kPa is below atmospheric (0 kPa gauge)")


# ---------------------------------------------------------------------------- writing
def write_inputs_csv(path: str | Path, inputs: InputSeries, p_atm_pa: float) -> None:
    """Write model inputs in the format :func:`read_inputs_csv` reads.

    Parameters
    ----------
    path : str or Path
        File to create (overwritten).
    inputs : InputSeries
        Time [s], force [N], plunger [m], supply [Pa abs].
    p_atm_pa : float
        Atmospheric pressure [Pa abs]; the supply is written in kPa gauge.

    Notes
    -----
    Precision: time 1 us, force 0.1 mN, plunger 1 nm, supply 0.1 Pa, so that a re-read file
    drives the model with the same inputs to well below the model's accuracy.
    """
    columns = [
        (inputs.t_s, "{:.6f}"),
        (inputs.pedal_force_n, "{:.4f}"),
        (np.asarray(inputs.plunger_m) / _MM_M, "{:.6f}"),
        ((np.asarray(inputs.supply_pa) - p_atm_pa) / KPA_PA, "{:.4f}"),
    ]
    _write_table(path, INPUT_COLUMNS, columns)


def write_outputs_csv(path: str | Path, result: SeriesResult, p_atm_pa: float,
                      extra_columns: bool = False) -> None:
    """Write model outputs, one row per input row.

    Parameters
    ----------
    path : str or Path
        File to create (overwritten).
    result : SeriesResult
        Outputs of :meth:`BrakeModel.run_series`; pressures [Pa abs], stroke [m].
    p_atm_pa : float
        Atmospheric pressure [Pa abs]; pressures are written in kPa gauge.
    extra_columns : bool
        Append ``chamber_phase`` (1 before push-out, 2 stroking, 3 at shoe contact, (4.55)),
        ``supply_kPa`` [kPa gauge], ``mass_flow_g_s`` (net flow into the primary chamber
        [g/s]) and ``secondary_kPa`` [kPa gauge].

    Notes
    -----
    Columns ``time_s`` [s, 6 decimals], ``chamber_kPa`` [kPa gauge, 3 decimals],
    ``pushrod_mm`` [mm, 4 decimals], ``phase`` (treadle valve phase: apply, hold, exhaust).
    """
    phase = [_PHASE_LABELS[int(v)] for v in result.valve_phase]
    columns: list[tuple[Sequence, str]] = [
        (result.t_s, "{:.6f}"),
        ((result.chamber_pa - p_atm_pa) / KPA_PA, "{:.3f}"),
        (result.pushrod_m / _MM_M, "{:.4f}"),
        (phase, "{}"),
    ]
    names = OUTPUT_COLUMNS
    if extra_columns:
        names = OUTPUT_COLUMNS + EXTRA_OUTPUT_COLUMNS
        columns += [
            (result.chamber_phase.astype(int), "{:d}"),
            ((result.supply_pa - p_atm_pa) / KPA_PA, "{:.3f}"),
            (result.mass_flow_kg_s * 1e3, "{:.4f}"),
            ((result.secondary_chamber_pa - p_atm_pa) / KPA_PA, "{:.3f}"),
        ]
    _write_table(path, names, columns)


def write_measured_csv(path: str | Path, samples, column: str = "chamber_kPa") -> None:
    """Write simulated sensor samples as ``time_s,chamber_kPa``.

    Parameters
    ----------
    path : str or Path
        File to create (overwritten).
    samples : SensorSamples
        ``t_s`` [s] and ``values`` as measured, already in the file's unit (kPa gauge for the
        chamber pressure: :func:`airbrake_diag.sim.sensors.measure` keeps the unit it is given).
    column : str
        Name of the value column.

    Notes
    -----
    A sample without a value (NaN, a dropout) is written as an empty field.
    """
    _write_table(path, ("time_s", column), [(samples.t_s, "{:.6f}"), (samples.values, "{:.3f}")])


def _write_table(path: str | Path, names: Sequence[str],
                 columns: Sequence[tuple[Sequence, str]]) -> None:
    formats = [fmt for _, fmt in columns]
    data = [col for col, _ in columns]
    lengths = {len(col) for col in data}
    if len(lengths) != 1:
        raise ValueError(f"columns of unequal length {sorted(lengths)}")
    lines = [",".join(names)]
    for row in zip(*data, strict=True):
        lines.append(",".join(_cell(fmt, v) for fmt, v in zip(formats, row, strict=True)))
    try:
        Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as exc:
        raise AirbrakeDiagError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _cell(fmt: str, value) -> str:
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            return ""
        text = fmt.format(value)
        # a tiny negative value rounds to "-0.000": write it as the zero it is
        return text[1:] if text.startswith("-") and not text.strip("-0.") else text
    return fmt.format(value)


__all__ = [
    "EXTRA_OUTPUT_COLUMNS", "INPUT_COLUMNS", "MEASURED_COLUMNS", "OUTPUT_COLUMNS",
    "read_inputs_csv", "write_inputs_csv", "write_measured_csv", "write_outputs_csv",
]
