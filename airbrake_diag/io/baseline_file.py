"""Baseline files: read, write, and the baseline a vehicle config names.

A baseline (:mod:`airbrake_diag.diagnostics.baseline`) is a small versioned JSON file made by
``airbrake-diag commission`` (or ``run --commission``). The vehicle config names it with
``[vehicle] baseline = "file.json"`` (relative to the config), or ``baseline = "table1"`` for a
vehicle whose own values Table I holds (the TAMU bench); ``run``, ``replay``, ``report`` take
``--baseline FILE`` to override either.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from airbrake_diag.diagnostics.baseline import TABLE1, Baseline, table1_baseline
from airbrake_diag.errors import CommissioningError, ConfigError


def created_now() -> str:
    """The time a baseline is made: ISO 8601 UTC, to the second (the shell's clock)."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def load_baseline(path: str | Path) -> Baseline:
    """Read a baseline file; CommissioningError with the file's name if it is unusable."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CommissioningError(f"cannot read baseline {p}: {exc.strerror or exc}") from exc
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CommissioningError(f"{p}: not a baseline file (invalid JSON: {exc})") from exc
    return Baseline.from_dict(data, origin=str(p))


def baseline_json(baseline: Baseline) -> str:
    """The file's text: indented JSON, keys in a stable order, NaN written as null."""
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(baseline.to_dict()), indent=2) + "\n"


def save_baseline(baseline: Baseline, path: str | Path) -> None:
    """Write atomically (a temporary file beside it, then renamed over the target)."""
    p = Path(path)
    if p.exists() and not p.is_file():
        raise CommissioningError(f"{p}: not a regular file; give a file name for the baseline")
    directory = p.parent if str(p.parent) else Path(".")
    if not directory.is_dir():
        raise CommissioningError(f"{p}: directory {directory} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=directory)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(baseline_json(baseline))
        os.replace(tmp, p)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise CommissioningError(f"cannot write baseline {p}: {exc.strerror or exc}") from exc


def baseline_for_vehicle(vehicle, override: str | Path | None = None) -> Baseline | None:
    """The baseline to diagnose ``vehicle`` with: ``override`` (a file or "table1"), else
    the one its config names, else None (uncommissioned). Chambers of the baseline must be
    the vehicle's; a chamber the baseline lacks is diagnosed uncommissioned."""
    ref = str(override) if override is not None else vehicle.baseline_path
    if ref is None:
        return None
    b = table1_baseline(vehicle) if ref == TABLE1 else load_baseline(ref)
    configured = {c.id for c in vehicle.chambers}
    unknown = set(b.chambers) - configured
    if unknown:
        raise ConfigError(f"{b.origin}: baseline for chambers {sorted(unknown)} that the "
                          f"vehicle config {vehicle.path} does not have "
                          f"(configured: {sorted(configured)})")
    return b


def baseline_from_json(text: str, origin: str) -> Baseline:
    """A baseline from its JSON text (e.g. embedded in an MCAP log's metadata)."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CommissioningError(f"{origin}: not a baseline (invalid JSON: {exc})") from exc
    return Baseline.from_dict(data, origin=origin)
