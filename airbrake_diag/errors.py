"""The project's exception tree.

::

    AirbrakeDiagError            root: anything this package raises on purpose
     +-- ConfigError             a configuration file or value is unusable (fatal at start-up)
     +-- InputDataError          an input file (CSV, log) is malformed; says file, row, column
     |    +-- LogFormatError     a recorded log (MCAP, candump) is unreadable or truncated
     +-- ScenarioError           an unknown scenario or a fault specification that makes no sense
     +-- CommissioningError      logs that cannot commission a baseline (no usable application,
                                 active faults, a fit far above the sensor noise), or a bad
                                 baseline file

The command line turns any of these into a one-line message and exit status 2; anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations


class AirbrakeDiagError(Exception):
    """Root of every exception this package raises on purpose."""


class ConfigError(AirbrakeDiagError):
    """A configuration file or value cannot be used."""


class InputDataError(AirbrakeDiagError):
    """An input data file is malformed."""


class ScenarioError(AirbrakeDiagError):
    """An unknown scenario name or an impossible fault specification."""


class LogFormatError(InputDataError):
    """A recorded log (MCAP or candump) cannot be read: not the format, truncated or corrupt.

    Says which file and, where it can, the byte offset or line number."""


class CommissioningError(AirbrakeDiagError):
    """Commissioning refused: the logs hold no usable application, show active faults, or the
    fit explains them far worse than the sensor noise; or a baseline file is unusable."""


class OutputError(AirbrakeDiagError):
    """An output file cannot be written or completed: names the file and the fix.

    A partial output is removed (or, for the daemon's live log, left for ``recover``) before
    this is raised."""
