"""Entry point of the ``airbrake-diag`` command (``[project.scripts]`` in pyproject.toml).

Subcommands are the modules of :mod:`airbrake_diag.cli` that define ``add_subparser``; they are
found here, so a new subcommand needs no change to this file.

One error path (docs/reliability.md): errors the package raises on purpose
(:class:`~airbrake_diag.errors.AirbrakeDiagError`) and the ``OSError`` of a file become one
line on stderr naming the file and the fix, with the exit statuses of :data:`EXIT_STATUSES`;
an interrupt (Ctrl-C) exits 130. Anything else is a bug: it keeps its traceback, followed by
a line asking to report it, and exits 1.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import pkgutil
import sys
import traceback
from collections.abc import Sequence

import airbrake_diag.cli as cli_package
from airbrake_diag import __version__
from airbrake_diag.errors import AirbrakeDiagError, OutputError

PROG = "airbrake-diag"
#: Exit status of a bug (an unexpected exception: traceback and a request to report it), and
#: of ``run`` when the daemon stopped because it could not do its job.
EXIT_BUG = 1
#: Exit status of a usage, input or config error (as argparse uses for usage errors).
EXIT_ERROR = 2
#: Exit status of an output error: the output cannot be written (a directory, a missing or
#: read-only directory, a device node, no permission, a full disk).
EXIT_OUTPUT = 3
#: Exit status of ``replay --fail-on red|amber``: the log ends with a fault of that severity
#: (or worse) active; everything was written as without the flag.
EXIT_FAULT = 4
#: Exit status after an interrupt (SIGINT, Ctrl-C): 128 + 2, as the shells report it.
EXIT_INTERRUPTED = 130
#: Every exit status and what it means (the ``--help`` epilog and docs/reliability.md).
EXIT_STATUSES = {
    0: "success",
    EXIT_BUG: "a bug (traceback printed, please report it), or `run` stopped on a failure",
    EXIT_ERROR: "usage, input file or config error (one line names the file and the fix)",
    EXIT_OUTPUT: "output error: cannot write the output (directory, permission, device "
                 "node, disk full); a partial output is removed (`run`: kept for `recover`)",
    EXIT_FAULT: "`replay --fail-on red|amber`: a fault of that severity or worse is active "
                "at the end of the log",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C / SIGINT); a partial output is removed",
}
#: Where bugs are reported.
REPORT_URL = "the airbrake-diag issue tracker"
_OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS,
                            errno.EISDIR})


def subcommand_modules() -> list[str]:
    """Names of the subcommand modules in :mod:`airbrake_diag.cli`, sorted."""
    return sorted(info.name for info in pkgutil.iter_modules(cli_package.__path__)
                  if info.name != "main" and not info.name.startswith("_"))


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one subparser per subcommand module."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Model-based diagnostics for S-cam truck air brakes (Subramanian 2003 "
                    "thesis model). Pressures on the command line and in CSV files are kPa "
                    "gauge unless a flag says psig.",
        epilog="exit status: " + "; ".join(f"{k} {v}" for k, v in EXIT_STATUSES.items())
               + " (docs/reliability.md)")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(title="subcommands", dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in subcommand_modules():
        module = importlib.import_module(f"{cli_package.__name__}.{name}")
        module.add_subparser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors: argparse already printed
        return exc.code if isinstance(exc.code, int) else EXIT_ERROR
    where = f"{PROG} {args.command}"
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = EscapingStream(sys.stdout), EscapingStream(sys.stderr)
    try:
        return _run(args, where)
    finally:
        sys.stdout, sys.stderr = saved


def _run(args: argparse.Namespace, where: str) -> int:
    """``args.func(args)`` with the one error path of the module docstring."""
    try:
        return int(args.func(args) or 0)
    except OutputError as exc:
        _error_line(f"{where}: error: {_one_line(str(exc))}")
        return EXIT_OUTPUT
    except AirbrakeDiagError as exc:
        _error_line(f"{where}: error: {_one_line(str(exc))}")
        return EXIT_ERROR
    except KeyboardInterrupt:
        _error_line(f"{where}: interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `... | head`: the reader went away; nothing more to say
        _quiet_stdout()
        return EXIT_OUTPUT
    except OSError as exc:  # a file the command did not wrap: still one line, not a bug
        name = f"{exc.filename}: " if exc.filename else ""
        _error_line(f"{where}: error: {name}{_one_line(exc.strerror or str(exc))}")
        return EXIT_OUTPUT if exc.errno in _OUTPUT_ERRNOS else EXIT_ERROR
    except Exception:  # noqa: BLE001 - a bug: the traceback, and how to report it
        traceback.print_exc()
        _error_line(f"{where}: internal error (a bug in airbrake-diag {__version__}): please "
                    f"report it to {REPORT_URL} with the traceback above and the command line")
        return EXIT_BUG


def _one_line(message: str) -> str:
    """``message`` on one line, C0/C1 control characters escaped (a file name or a config
    string must not move the cursor or recolour the terminal)."""
    return escape_controls(" ".join(message.split()))


#: C0 controls but tab, newline and carriage return (the progress bar's), DEL and C1: what
#: could move the cursor, recolour or retitle a terminal (ESC [ ..., OSC, CSI 0x9B, BEL).
_CONTROLS = {c: f"\\x{c:02x}" for c in (*range(0x00, 0x20), *range(0x7F, 0xA0))
             if c not in (0x09, 0x0A, 0x0D)}


def escape_controls(text: str) -> str:
    """``text`` with C0 and C1 control characters (ESC, CSI, BEL, ...) as ``\\xNN`` escapes
    (tab, newline and carriage return are kept)."""
    return text.translate(_CONTROLS)


class EscapingStream:
    """A text stream that writes through to ``inner`` with :func:`escape_controls` applied:
    a vehicle name, chamber id or channel from a config file, or a file name, cannot put
    terminal escape codes on stdout or stderr, whichever line prints it."""

    def __init__(self, inner) -> None:
        self._inner = inner

    def write(self, text: str) -> int:
        return self._inner.write(text.translate(_CONTROLS))

    def writelines(self, lines) -> None:
        for line in lines:
            self.write(line)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


def _error_line(text: str) -> None:
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr closed: the exit status still says it
        pass


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that the interpreter's final flush
    does not print a second error."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
