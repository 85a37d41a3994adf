"""``airbrake-diag busload``: what the CAN contract of a vehicle config costs on the bus.

Per message: senders, frames/s, bits per frame with worst-case bit stuffing and kbit/s; the
total as percent of a 250 and a 500 kbit/s J1939 bus; and, for comparison, the other
contract's load for the same chambers at its default rate (the bench contract's for a packed
vehicle; ``airbrake_diag.canbus.busload``).
"""

from __future__ import annotations

import argparse
import json
import sys

from airbrake_diag.cli import positive_float


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``busload`` subcommand."""
    parser = subparsers.add_parser(
        "busload", help="bus load of a vehicle's CAN contract (frames/s, kbit/s, percent)",
        description="Print the bus load the vehicle config's CAN contract puts on the bus: per "
                    "message frames/s and kbit/s with worst-case bit stuffing (29-bit "
                    "identifiers, 8-byte frames: 160 bits each), the total as percent of 250 "
                    "and 500 kbit/s, and the other contract's load for the same chambers "
                    "(the bench contract's, for a packed vehicle).")
    parser.add_argument("--config", metavar="VEHICLE.toml",
                        help="vehicle config (default: configs/vehicle_bench.toml)")
    parser.add_argument("--rate", metavar="HZ", type=positive_float,
                        help="frame rate of the config's contract [Hz] (default: the config's "
                             "packed_rate_hz, or nominal_rate_hz for the bench contract)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run)


def _senders(senders: tuple[int | None, ...]) -> str:
    if any(s is None for s in senders):
        return f"{len(senders)} assumed"
    text = " ".join(f"0x{s:02X}" for s in senders)
    return text if len(text) <= 24 else f"{len(senders)} addresses"


def _table(load, title: str) -> list[str]:
    from airbrake_diag.canbus.busload import BITRATES

    lines = [title,
             f"  {'message':<18} {'senders':<24} {'frames/s':>9} {'bits':>5} {'kbit/s':>8}"]
    for m in load.messages:
        lines.append(f"  {m.name:<18} {_senders(m.senders):<24} {m.frames_per_s:>9.1f} "
                     f"{m.bits_per_frame:>5d} {m.kbit_s:>8.1f}")
    pct = ", ".join(f"{load.percent_of(b):.1f} % of {b // 1000} kbit/s" for b in BITRATES)
    lines.append(f"  total {load.frames_per_s:.1f} frames/s, {load.kbit_s:.1f} kbit/s worst-case "
                 f"stuffing ({load.kbit_s_unstuffed:.1f} without): {pct}")
    if load.note:
        lines.append(f"  ({load.note})")
    return lines


def run(args: argparse.Namespace) -> int:
    """Run ``busload``; returns the exit status."""
    from airbrake_diag.canbus.busload import contract_load
    from airbrake_diag.canbus.codec import contract_of
    from airbrake_diag.vehicle import load_vehicle

    vehicle = load_vehicle(args.config)
    contract = contract_of(vehicle)
    own = contract_load(vehicle, rate_hz=args.rate)
    # the other contract at its own default rate: the bench contract for a packed vehicle
    other = contract_load(vehicle, "bench" if contract == "packed" else "packed")
    if args.json:
        json.dump({"vehicle": vehicle.name, "contract": contract, "load": own.as_dict(),
                   "comparison": other.as_dict()}, sys.stdout, indent=1)
        print()
        return 0
    n = len(vehicle.chambers)
    lines = _table(own, f"{vehicle.name}: {n} chamber(s), {contract} contract at "
                        f"{own.rate_hz:g} Hz")
    lines.append("")
    lines += _table(other, f"for comparison, the {other.contract} contract for the same "
                           f"{n} chamber(s) at {other.rate_hz:g} Hz")
    print("\n".join(lines))
    return 0
