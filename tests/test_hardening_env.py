"""Issue 11, the environment: without a writable numba cache the tool still starts (a cache
in the temporary directory, said once), and terminal escape codes from config strings never
reach the terminal in what the commands print."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from airbrake_diag import _numba_cache
from airbrake_diag.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def test_the_tool_starts_without_a_writable_numba_cache(tmp_path):
    """A copy of the package where no ``__pycache__`` can be made (each is a file) and no home:
    numba had no place to cache and the import died with RuntimeError."""
    pkg = tmp_path / "airbrake_diag"
    shutil.copytree(ROOT / "airbrake_diag", pkg,
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for d in [pkg, *(p for p in pkg.rglob("*") if p.is_dir())]:
        (d / "__pycache__").write_text("not a directory")
    fallback = tmp_path / "tmp"
    fallback.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(HOME="/dev/null", XDG_CACHE_HOME="/dev/null/cache", TMPDIR=str(fallback),
               PYTHONPATH=str(tmp_path), PYTHONDONTWRITEBYTECODE="1")
    code = ("import sys; from airbrake_diag.cli.main import main; "
            "from airbrake_diag.model.kernel import nozzle_mass_flow; "
            "sys.exit(main(['--version']))")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "airbrake-diag" in proc.stdout
    assert "Traceback" not in proc.stderr
    assert "no writable numba cache" in proc.stderr and str(fallback) in proc.stderr
    assert any(fallback.iterdir())  # the cache went there


def test_numba_cache_is_left_alone_when_numba_can_cache(tmp_path):
    env = {"HOME": str(tmp_path)}
    assert _numba_cache.ensure(env, package=tmp_path) is None
    assert "NUMBA_CACHE_DIR" not in env


def test_an_unwritable_numba_cache_dir_falls_back(tmp_path, capsys):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__pycache__").write_text("a file")
    env = {"NUMBA_CACHE_DIR": "/dev/null/numba", "HOME": "/dev/null"}
    chosen = _numba_cache.ensure(env, package=pkg)
    assert chosen is not None and env["NUMBA_CACHE_DIR"] == chosen
    assert "NUMBA_CACHE_DIR=/dev/null/numba is not writable" in capsys.readouterr().err


def test_escape_codes_in_config_strings_never_reach_the_terminal(tmp_path, capsys):
    configs = tmp_path / "configs"
    shutil.copytree(ROOT / "configs", configs)
    vehicle = configs / "vehicle_bench.toml"
    text = vehicle.read_text()
    evil = r"left\u001b]0;pwned\u0007\u001b[2J\u001b[31mred\u009b31m"
    assert 'id = "front_left"' in text
    vehicle.write_text(text.replace('id = "front_left"', f'id = "{evil}"'))
    out = tmp_path / "out.mcap"
    code = main(["replay", str(ROOT / "replay_logs" / "fault_free_90.log"), "--out", str(out),
                 "--config", str(vehicle), "--no-progress"])
    printed = capsys.readouterr()
    for stream in (printed.out, printed.err):
        assert "\x1b" not in stream and "\x07" not in stream and "\x9b" not in stream
    if code == 0:  # the config loader accepted the chamber id: it is printed escaped
        assert "left\\x1b]0;pwned\\x07" in printed.out
    else:          # or refused it: the one error line is escaped too
        assert code == 2
