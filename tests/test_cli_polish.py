"""CLI polish (issue 12, item 6): a fast parser, ``replay --fail-on`` / ``--summary -`` /
``--summary`` without ``--out``, wall-clock times and US units in ``alerts``, monotone log
times in the daemon's MCAP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT / "replay_logs"
#: What ``--help`` must not pay for: the model (numba, scipy), the plot, the DBC and config
#: libraries, the MCAP library, the Kalman filter.
HEAVY = ("numba", "scipy", "matplotlib", "cantools", "mcap", "pydantic", "filterpy")


def _modules_after(code: str) -> set[str]:
    """Top-level names of the modules imported by ``code`` in a fresh interpreter."""
    probe = (f"{code}\nimport sys\n"
             "print('\\n'.join(sorted({m.split('.')[0] for m in sys.modules})))")
    proc = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, check=True)
    return set(proc.stdout.split())


def test_building_the_parser_imports_no_heavy_library():
    loaded = _modules_after("import airbrake_diag.cli.main as m\n"
                            "m.build_parser().format_help()")
    assert "airbrake_diag" in loaded  # the probe did import the package
    assert not loaded & set(HEAVY), f"--help imports {sorted(loaded & set(HEAVY))}"


@pytest.mark.parametrize("command", ["replay", "run", "simulate", "report", "alerts"])
def test_subcommand_help_imports_no_heavy_library(command):
    loaded = _modules_after(
        "import contextlib, io\n"
        "from airbrake_diag.cli.main import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        f"    assert main([{command!r}, '--help']) == 0\n"
        f"assert {command!r} in out.getvalue()")
    assert not loaded & set(HEAVY), f"{command} --help imports {sorted(loaded & set(HEAVY))}"


def test_run_help_names_the_default_vehicle_config(capsys):
    from airbrake_diag.cli.main import main
    from airbrake_diag.vehicle import DEFAULT_VEHICLE

    assert main(["run", "--help"]) == 0
    assert f"configs/{DEFAULT_VEHICLE}" in " ".join(capsys.readouterr().out.split())
