"""A writable numba cache, or the tool would die at import (shell code: files, environment).

The compiled kernels use ``numba.njit(cache=True)``. numba caches next to the source
(``__pycache__``), else in ``$NUMBA_CACHE_DIR``, else in the user's cache directory, and raises
``RuntimeError: cannot cache function ...`` at import when none is writable (a read-only
install run by a user without a home, such as systemd's ``DynamicUser``). :func:`ensure` runs
before numba is imported (from ``airbrake_diag/__init__.py``): when no place numba would use
is writable it points ``NUMBA_CACHE_DIR`` at a directory in the temporary directory and says
so once on stderr. The Docker image and the systemd unit set ``NUMBA_CACHE_DIR`` themselves.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import MutableMapping
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def _writable_dir(path: Path) -> bool:
    """``path`` exists or can be made, and a file can be created in it (as numba checks)."""
    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except (OSError, ValueError):
        return False
    return True


def _in_tree_dirs(package: Path) -> list[Path]:
    """The ``__pycache__`` of the package and of each subpackage (where numba caches first)."""
    out = [package / "__pycache__"]
    try:
        for entry in os.scandir(package):
            if entry.is_dir() and (Path(entry.path) / "__init__.py").exists():
                out.append(Path(entry.path) / "__pycache__")
    except OSError:
        pass
    return out


def ensure(environ: MutableMapping[str, str] = os.environ, package: Path = _PACKAGE,
           stderr=None) -> str | None:
    """Make sure numba has somewhere to cache; returns the fallback directory chosen, or None
    when numba's own places will do."""
    given = environ.get("NUMBA_CACHE_DIR")
    if given and _writable_dir(Path(given)):
        return None
    if all(_writable_dir(d) for d in _in_tree_dirs(package)):
        return None
    if not given:
        base = environ.get("XDG_CACHE_HOME") or os.path.join(
            environ.get("HOME") or os.path.expanduser("~"), ".cache")
        if _writable_dir(Path(base) / "numba"):
            return None
    fallback = Path(tempfile.gettempdir()) / f"airbrake-diag-numba-{os.getuid()}"
    if not _writable_dir(fallback):
        return None  # nowhere at all: numba will say so
    environ["NUMBA_CACHE_DIR"] = str(fallback)
    if "numba" in sys.modules:  # too late for numba to read the environment itself
        from numba.core import config

        config.reload_config()
    what = f"NUMBA_CACHE_DIR={given} is not writable" if given else \
        "no writable numba cache (package directory and user cache are read-only)"
    try:
        print(f"airbrake-diag: note: {what}; caching compiled code in {fallback} (set "
              f"NUMBA_CACHE_DIR to a writable directory to keep it)",
              file=stderr or sys.stderr, flush=True)
    except (OSError, ValueError):
        pass
    return str(fallback)
