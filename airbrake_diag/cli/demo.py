"""``airbrake-diag demo``: the main job on the embedded default, no hardware needed.

Until the diagnostics daemon exists, the demo runs the simulator on built-in scenarios (the
thesis figures and an FMVSS 121 snap application, healthy and with the two defects the
diagnostics must find), writes inputs, outputs and a plot of each run into ``--out-dir`` and
prints the FMVSS-style timings it sees.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from airbrake_diag.cli import add_model_arguments, load_model_params, run_model, summary_lines
from airbrake_diag.errors import AirbrakeDiagError
from airbrake_diag.io import write_inputs_csv, write_outputs_csv
from airbrake_diag.sim import faults
from airbrake_diag.sim.scenarios import SCENARIOS, build_scenario

DEFAULT_OUT_DIR = "demo_out"
#: Sample rate of the demo's scenarios [Hz].
RATE_HZ = 1000.0


@dataclass(frozen=True)
class DemoRun:
    """One run of the demo: a built-in scenario on a plant with ``faults``."""

    label: str
    scenario: str
    faults: faults.FaultSpec = faults.FaultSpec()


#: The runs, in order. The faulty ones repeat the snap application so that the timings compare.
DEMO_RUNS = (
    DemoRun("apply_exhaust_90", "apply_exhaust_90"),
    DemoRun("periodic_70", "periodic_70"),
    DemoRun("snap_100", "snap_100"),
    # 2 in at shoe contact: past the 1 3/4 in readjustment limit of a Type-20 (CVSA).
    DemoRun("snap_100_pushrod_51mm", "snap_100",
            faults.FaultSpec(pushrod_contact_stroke_m=0.0508)),
    # 2 mm^2: a split hose, far worse than the CDL limit, so that 3 s show it.
    DemoRun("snap_100_leak_2mm2", "snap_100", faults.FaultSpec(leak_area_m2=2e-6)),
)


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``demo`` subcommand."""
    names = ", ".join(dict.fromkeys(r.scenario for r in DEMO_RUNS))
    parser = subparsers.add_parser(
        "demo", help="simulate the built-in scenarios, write CSVs and plots",
        description=f"Simulate built-in scenarios ({names}; the snap also with a push rod out "
                    "of adjustment and with a leak), write their inputs, outputs and plots "
                    "into a folder and print the FMVSS 121 style timings.")
    parser.add_argument("--out-dir", metavar="DIR", default=DEFAULT_OUT_DIR,
                        help=f"folder for the files, created if needed (default: "
                             f"{DEFAULT_OUT_DIR})")
    parser.add_argument("--no-plots", action="store_true", help="write the CSV files only")
    add_model_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``demo``; returns the exit status."""
    out_dir = Path(args.out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AirbrakeDiagError(f"cannot create {out_dir}: {exc.strerror or exc}") from exc
    nominal = load_model_params(args)
    if not args.no_plots:
        from airbrake_diag.plot import plot_run  # matplotlib only when plotting

    print(f"airbrake-diag demo: {len(DEMO_RUNS)} simulated runs at {RATE_HZ:g} Hz, "
          f"dt = {nominal.numerics.dt_s:g} s, supply {nominal.supply.mode}")
    written: list[Path] = []
    for run_spec in DEMO_RUNS:
        inputs = build_scenario(run_spec.scenario, nominal, RATE_HZ)
        plant = faults.apply_to_params(nominal, run_spec.faults)
        inputs = faults.apply_to_inputs(inputs, nominal, run_spec.faults)
        result = run_model(plant, inputs)
        description = SCENARIOS[run_spec.scenario].description
        fault_text = faults.describe(run_spec.faults)
        print()
        print(f"{run_spec.label}: {description}; {fault_text}")
        for line in summary_lines(run_spec.label, inputs, result, plant)[1:]:
            print(line)
        files = [out_dir / f"{run_spec.label}_inputs.csv", out_dir / f"{run_spec.label}.csv"]
        write_inputs_csv(files[0], inputs, nominal.flow.p_atm_pa)
        write_outputs_csv(files[1], result, plant.flow.p_atm_pa, extra_columns=True)
        if not args.no_plots:
            files.append(out_dir / f"{run_spec.label}.png")
            plot_run(files[2], inputs, result, plant,
                     f"{run_spec.label}: {description} ({fault_text})")
        written += files
        print("  files: " + ", ".join(f.name for f in files))
    print()
    print(f"wrote {len(written)} files into {out_dir.resolve()}")
    return 0
