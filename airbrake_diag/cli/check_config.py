"""``airbrake-diag check-config``: load a vehicle config and print what was loaded.

Loads the vehicle TOML with the strict loader of :mod:`airbrake_diag.vehicle` (and the
chamber types, the model config and the DBC it names) and prints the vehicle, its CAN
contract, bus, inputs (source addresses in hex), every chamber and relay valve and the
baseline path; ``--json`` prints the same as one JSON object. A bad config prints every
problem, one line each (file and key path), and exits 2. Strings from the config are printed
with control characters escaped, so that a config cannot move the cursor or recolour the
terminal.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

#: Exit status of a bad config (the same as every other input error).
EXIT_BAD_CONFIG = 2


def printable(s: object) -> str:
    """``str(s)`` with C0 and C1 control characters (and other non-printable characters such
    as bidirectional overrides) escaped the way ``repr`` escapes them: ``\\x1b``, ``\\n``,
    ``\\u202e``. Everything printable, spaces included, is left as it is."""
    text = str(s)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() or c == " " else repr(c)[1:-1] for c in text)


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``check-config`` subcommand."""
    parser = subparsers.add_parser(
        "check-config", help="validate a vehicle config and print what it loads",
        description="Load a vehicle config (configs/vehicle_*.toml, every key in "
                    "docs/config.md) with the chamber types, model config and DBC it names, "
                    "and print what was loaded. A bad config prints each problem on one line "
                    "(file and key path) and exits 2.")
    parser.add_argument("config", metavar="FILE", nargs="?", default=None,
                        help="the vehicle config (default: the embedded bench vehicle)")
    parser.add_argument("--json", action="store_true",
                        help="print what was loaded as one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``check-config``; returns the exit status."""
    from airbrake_diag.vehicle import ConfigProblems, load_vehicle

    try:
        vehicle = load_vehicle(args.config)
    except ConfigProblems as exc:
        for line in exc.problems:
            print(f"airbrake-diag check-config: error: {printable(line)}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    summary = describe(vehicle)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print("\n".join(text_lines(summary)))
    return 0


def describe(vehicle) -> dict[str, Any]:
    """What a loaded vehicle config holds, as plain data (the ``--json`` output)."""
    b, i, t, d = vehicle.bus, vehicle.inputs, vehicle.timing, vehicle.diagnostics
    return {
        "vehicle": vehicle.name,
        "path": vehicle.path,
        "contract": vehicle.contract,
        "model_config": _model_path(vehicle),
        "dbc": vehicle.dbc_path,
        "dbc_messages": sorted(m.name for m in vehicle.dbc.messages),
        "bus": {"interface": b.interface, "channel": b.channel, "bitrate": b.bitrate,
                "receive_queue_frames": b.receive_queue_frames,
                "reconnect_initial_s": b.reconnect_initial_s,
                "reconnect_max_s": b.reconnect_max_s},
        "inputs": {"treadle_source_address": _hex(i.treadle_source_address),
                   "supply": i.supply,
                   "supply_source_address": _hex(i.supply_source_address),
                   "air1_spn": i.air1_spn},
        "timing": {"nominal_rate_hz": t.nominal_rate_hz, "air1_rate_hz": t.air1_rate_hz,
                   "packed_rate_hz": t.packed_rate_hz, "timeout_periods": t.timeout_periods,
                   "timeout_s": t.timeout_s, "out_of_range_kpa": list(t.out_of_range_kpa),
                   "max_pedal_force_n": t.max_pedal_force_n,
                   "max_plunger_mm": t.max_plunger_mm},
        "diagnostics": {"dm1_broadcast": d.dm1_broadcast,
                        "dm1_source_address": _hex(d.dm1_source_address)},
        "chambers": [{
            "id": c.id, "position": c.position, "axle": c.axle, "side": c.side,
            "unit": c.unit, "type": c.type, "long_stroke": c.long_stroke,
            "area_m2": c.area_m2, "stroke_limit_mm": c.stroke_limit_mm,
            "full_stroke_mm": list(c.full_stroke_mm) if c.full_stroke_mm else None,
            "rated_volume_m3": c.rated_volume_m3, "source_address": _hex(c.source_address),
            "slot": c.slot, "circuit": c.circuit, "feed": c.feed,
            "hose_volume_m3": c.hose_volume_m3} for c in vehicle.chambers],
        "relay_valves": [{
            "id": r.id, "unit": r.unit, "pilot": r.pilot,
            "control_line_volume_m3": r.control_line_volume_m3,
            "control_line_delay_s": r.control_line_delay_s,
            "crack_pressure_kpa": r.crack_pressure_kpa, "params": r.params_path}
            for r in vehicle.relay_valves],
        "baseline": vehicle.baseline_path,
    }


def _model_path(vehicle) -> str:
    """The model config the vehicle file names, as the loader found it (beside the file)."""
    import tomllib
    from pathlib import Path

    name = tomllib.loads(vehicle.text)["vehicle"]["model_config"]
    return str(Path(vehicle.path).parent / name)


def _hex(address: int) -> str:
    return f"0x{address:02X}"


def text_lines(s: dict[str, Any]) -> list[str]:
    """The human-readable form of :func:`describe`, every config string escaped."""
    p = printable
    b, i, t, d = s["bus"], s["inputs"], s["timing"], s["diagnostics"]
    supply = (f"AIR1 (PGN 65198) SPN {i['air1_spn']} from {i['supply_source_address']}"
              if i["supply"] == "air1" else f"proprietary from {i['supply_source_address']}")
    lo, hi = t["out_of_range_kpa"]
    lines = [
        f"vehicle: {p(s['vehicle'])}",
        f"file: {p(s['path'])}",
        f"contract: {s['contract']}"
        + (f" ({t['packed_rate_hz']:g} Hz)" if s["contract"] == "packed" else ""),
        f"model config: {p(s['model_config'])}",
        f"dbc: {p(s['dbc'])} ({len(s['dbc_messages'])} messages)",
        f"bus: {p(b['interface'])} {p(b['channel'])}, {b['bitrate']} bit/s, receive queue "
        f"{b['receive_queue_frames']} frames, reconnect backoff {b['reconnect_initial_s']:g} s "
        f"up to {b['reconnect_max_s']:g} s",
        f"inputs: treadle {i['treadle_source_address']}, supply {supply}",
        f"timing: nominal {t['nominal_rate_hz']:g} Hz (stale after {t['timeout_periods']} "
        f"periods = {t['timeout_s'] * 1e3:g} ms), AIR1 {t['air1_rate_hz']:g} Hz; out of range "
        f"outside [{lo:g}, {hi:g}] kPa gauge, pedal force > {t['max_pedal_force_n']:g} N, "
        f"plunger > {t['max_plunger_mm']:g} mm",
        f"diagnostics: DM1 broadcast {'on' if d['dm1_broadcast'] else 'off'}, source address "
        f"{d['dm1_source_address']}",
        f"chambers ({len(s['chambers'])}):",
    ]
    rows = [["id", "position", "unit", "type", "stroke", "area m^2", "limit mm", "address",
             "circuit", "feed"]]
    for c in s["chambers"]:
        address = c["source_address"] + (f" slot {c['slot']}" if c["slot"] is not None else "")
        rows.append([p(c["id"]), p(c["position"]), c["unit"], p(c["type"]),
                     "long" if c["long_stroke"] else "standard", f"{c['area_m2']:.5f}",
                     f"{c['stroke_limit_mm']:g}", address, c["circuit"], p(c["feed"])])
    lines += _table(rows)
    if s["relay_valves"]:
        lines.append(f"relay valves ({len(s['relay_valves'])}):")
        rows = [["id", "unit", "pilot", "control line L", "delay ms", "crack kPa", "params"]]
        for r in s["relay_valves"]:
            rows.append([p(r["id"]), r["unit"], r["pilot"],
                         f"{r['control_line_volume_m3'] * 1e3:g}",
                         f"{r['control_line_delay_s'] * 1e3:g}", f"{r['crack_pressure_kpa']:g}",
                         p(r["params"])])
        lines += _table(rows)
    else:
        lines.append("relay valves: none")
    lines.append(f"baseline: {p(s['baseline']) if s['baseline'] else 'none'}")
    return lines


def _table(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return ["  " + "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip()
            for r in rows]
