"""File formats at the edge of the package (the only place, with :mod:`airbrake_diag.cli`,
that reads or writes files). External files use kPa gauge and mm; inside is SI, Pa absolute."""

from airbrake_diag.io.csvio import (
    EXTRA_OUTPUT_COLUMNS,
    INPUT_COLUMNS,
    MEASURED_COLUMNS,
    OUTPUT_COLUMNS,
    read_inputs_csv,
    write_inputs_csv,
    write_measured_csv,
    write_outputs_csv,
)

__all__ = [
    "EXTRA_OUTPUT_COLUMNS", "INPUT_COLUMNS", "MEASURED_COLUMNS", "OUTPUT_COLUMNS",
    "read_inputs_csv", "write_inputs_csv", "write_measured_csv", "write_outputs_csv",
]
