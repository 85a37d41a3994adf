"""airbrake-diag: model-based diagnostics for S-cam air brakes (Subramanian 2003 thesis model)."""

__version__ = "0.1.0"

from airbrake_diag import _numba_cache  # noqa: E402 - before numba is imported

_numba_cache.ensure()  # no writable numba cache must not kill the tool at import
