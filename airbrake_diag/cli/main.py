"""Entry point of the ``airbrake-diag`` command (``[project.scripts]`` in pyproject.toml).

Subcommands are the modules of :mod:`airbrake_diag.cli` that define ``add_subparser``; they are
found here, so a new subcommand needs no change to this file. Errors the package raises on
purpose (:class:`~airbrake_diag.errors.AirbrakeDiagError`) become one line on stderr and exit
status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

import airbrake_diag.cli as cli_package
from airbrake_diag import __version__
from airbrake_diag.errors import AirbrakeDiagError

PROG = "airbrake-diag"
#: Exit status of a usage or input error (as argparse uses for usage errors).
EXIT_ERROR = 2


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
                    "gauge unless a flag says psig.")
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
    try:
        return int(args.func(args) or 0)
    except AirbrakeDiagError as exc:
        print(f"{PROG} {args.command}: error: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def _one_line(message: str) -> str:
    return " ".join(message.split())


if __name__ == "__main__":
    sys.exit(main())
