"""``airbrake-diag simulate``: run the brake model on a CSV file or a built-in scenario.

Optionally injects faults into the simulated plant (:mod:`airbrake_diag.sim.faults`) and
samples the chamber pressure through a sensor model (:mod:`airbrake_diag.sim.sensors`).
Inputs are built and read with the nominal parameters (the driver and the supply are the same);
the model runs with the faulted ones (the plant differs).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace

import numpy as np

from airbrake_diag.cli import (
    add_model_arguments,
    finite_float,
    load_model_params,
    nonnegative_float,
    positive_float,
    probability,
    run_model,
    summary_lines,
)
from airbrake_diag.errors import AirbrakeDiagError
from airbrake_diag.io import (
    read_inputs_csv,
    write_inputs_csv,
    write_measured_csv,
    write_outputs_csv,
)
from airbrake_diag.sim import faults
from airbrake_diag.sim.scenarios import SCENARIOS, build_scenario
from airbrake_diag.units import KPA_PA

DEFAULT_RATE_HZ = 1000.0


@dataclass(frozen=True)
class _Flag:
    """One command-line flag that sets one field of a spec dataclass (value * scale)."""

    flag: str
    field: str
    type: object
    help: str
    metavar: str
    scale: float = 1.0

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


#: Flags of :class:`airbrake_diag.sim.faults.FaultSpec`.
FAULT_FLAGS = (
    _Flag("--leak-area-mm2", "leak_area_m2", nonnegative_float,
          "leak orifice from the primary chamber to atmosphere [mm^2]", "MM2", 1e-6),
    _Flag("--leak-psi-per-min", "leak_rate_psi_per_min", nonnegative_float,
          "leak sized by its applied-pressure loss [psi/min] (CDL test: <= 3 psi/min)",
          "PSI_MIN"),
    _Flag("--pushrod-contact-mm", "pushrod_contact_stroke_m", positive_float,
          "push-rod stroke at shoe contact [mm] (out of adjustment: > 44.5 mm on a Type 20; "
          "nominal 25.4)", "MM", 1e-3),
    _Flag("--flow-scale", "flow_area_scale", positive_float,
          "multiply the valve flow areas, in (0, 1] (< 1: restricted valve or line)", "K"),
    _Flag("--low-supply-psig", "low_supply_psig", nonnegative_float,
          "limit the supply pressure to this [psig]", "PSIG"),
    _Flag("--perturb-pct", "perturb_fraction", nonnegative_float,
          "scale every Table I value by a random factor within +/- this [%%]", "PCT", 1e-2),
    _Flag("--seed", "seed", int, "random seed of --perturb-pct and the sensor model", "N"),
)

#: Flags of :class:`airbrake_diag.sim.sensors.SensorSpec` (values in kPa gauge).
SENSOR_FLAGS = (
    _Flag("--sensor-rate-hz", "rate_hz", positive_float, "sample rate [Hz] (default 1000)", "HZ"),
    _Flag("--noise-kpa", "noise_std", nonnegative_float,
          "white noise standard deviation [kPa]", "KPA"),
    _Flag("--quantum-kpa", "quantum", nonnegative_float, "quantisation step [kPa]", "KPA"),
    _Flag("--lowpass-hz", "lowpass_hz", positive_float,
          "cut-off of the DAQ's 2nd-order Butterworth low-pass [Hz] (thesis: 20)", "HZ"),
    _Flag("--bias-kpa", "bias", finite_float, "constant offset [kPa]", "KPA"),
    _Flag("--stuck-from-s", "stuck_from_s", nonnegative_float,
          "the sensor sticks at its value from this time on [s]", "S"),
    _Flag("--dropout-prob", "dropout_prob", probability, "probability that a sample is lost", "P"),
)


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` subcommand."""
    parser = subparsers.add_parser(
        "simulate", help="run the brake model on a CSV file or a built-in scenario",
        description="Run the thesis brake model on inputs from a CSV file "
                    "(time_s,pedal_force_N,plunger_mm,supply_kPa; kPa gauge) or on a built-in "
                    "scenario, and write time_s,chamber_kPa,pushrod_mm,phase.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--inputs", metavar="IN.csv", help="input CSV file")
    source.add_argument("--scenario", metavar="NAME",
                        help="built-in scenario (see --list-scenarios)")
    source.add_argument("--list-scenarios", action="store_true",
                        help="list the built-in scenarios and exit")
    out = parser.add_argument_group("output")
    out.add_argument("--out", metavar="OUT.csv",
                     help="output CSV (required with --inputs)")
    out.add_argument("--extra-columns", action="store_true",
                     help="append chamber_phase,supply_kPa,mass_flow_g_s,secondary_kPa")
    out.add_argument("--export-inputs", metavar="FILE.csv",
                     help="also write the inputs the model ran on, in the --inputs format")
    out.add_argument("--plot", metavar="FILE.png", help="write a plot of the run")
    out.add_argument("--rate-hz", metavar="HZ", type=positive_float, default=None,
                     help=f"sample rate of a built-in scenario [Hz] (default "
                          f"{DEFAULT_RATE_HZ:g})")
    add_model_arguments(parser)
    fault = parser.add_argument_group("fault injection (the simulated plant)")
    for f in FAULT_FLAGS:
        fault.add_argument(f.flag, dest=f.dest, type=f.type, default=None, metavar=f.metavar,
                           help=f.help)
    sensor = parser.add_argument_group(
        "sensor model (measured chamber pressure; needs --measured or --plot)")
    sensor.add_argument("--measured", metavar="FILE.csv",
                        help="write measured chamber pressure as time_s,chamber_kPa")
    for f in SENSOR_FLAGS:
        sensor.add_argument(f.flag, dest=f.dest, type=f.type, default=None, metavar=f.metavar,
                           help=f.help)
    parser.set_defaults(func=run)


def _spec(cls, flags: tuple[_Flag, ...], args: argparse.Namespace):
    """A ``cls`` instance from the flags given; the others keep the class's defaults."""
    values = {}
    for f in flags:
        value = getattr(args, f.dest)
        if value is not None:
            values[f.field] = value * f.scale if f.scale != 1.0 else value
    return cls(**values)


def run(args: argparse.Namespace) -> int:
    """Run ``simulate``; returns the exit status."""
    if args.list_scenarios:
        width = max(len(name) for name in SCENARIOS)
        for name, spec in SCENARIOS.items():
            print(f"{name:<{width}}  {spec.description}")
        return 0
    if args.inputs is not None and args.out is None:
        raise AirbrakeDiagError("--out OUT.csv is required with --inputs")
    if args.inputs is not None and args.rate_hz is not None:
        raise AirbrakeDiagError("--rate-hz applies to --scenario only (a CSV has its own times)")
    sensor_given = any(getattr(args, f.dest) is not None for f in SENSOR_FLAGS)
    if sensor_given and args.measured is None and args.plot is None:
        raise AirbrakeDiagError("sensor flags need --measured FILE.csv or --plot FILE.png")

    nominal = load_model_params(args)
    fault_spec = _spec(faults.FaultSpec, FAULT_FLAGS, args)
    faulty = replace(fault_spec, seed=0) != faults.FaultSpec()  # a seed alone is no fault
    if args.inputs is not None:
        inputs = read_inputs_csv(args.inputs, nominal.flow.p_atm_pa)
    else:
        inputs = build_scenario(args.scenario, nominal, args.rate_hz or DEFAULT_RATE_HZ)
    plant = nominal
    if faulty:
        plant = faults.apply_to_params(nominal, fault_spec)
        inputs = faults.apply_to_inputs(inputs, nominal, fault_spec)
    result = run_model(plant, inputs)
    p_atm = plant.flow.p_atm_pa

    measured = None
    if args.measured is not None or sensor_given:
        from airbrake_diag.sim import sensors  # scipy.signal takes ~1 s to import: only here

        sensor_spec = _spec(sensors.SensorSpec, SENSOR_FLAGS, args)
        rng = np.random.default_rng([fault_spec.seed, 1])  # a stream apart from the faults'
        measured = sensors.measure(result.t_s, (result.chamber_pa - p_atm) / KPA_PA,
                                   sensor_spec, rng)

    name = inputs.name
    for line in summary_lines(name, inputs, result, plant):
        print(line)
    if faulty:
        print(f"  faults: {faults.describe(fault_spec)}")
    written = []
    if args.out is not None:
        write_outputs_csv(args.out, result, p_atm, extra_columns=args.extra_columns)
        written.append(args.out)
    if args.export_inputs is not None:
        write_inputs_csv(args.export_inputs, inputs, nominal.flow.p_atm_pa)
        written.append(args.export_inputs)
    if args.measured is not None:
        write_measured_csv(args.measured, measured)
        written.append(args.measured)
    if args.plot is not None:
        from airbrake_diag.plot import plot_run  # matplotlib only when a plot is asked for

        title = name
        if args.scenario is not None:
            title += f": {SCENARIOS[args.scenario].description}"
        if faulty:
            title += f" ({faults.describe(fault_spec)})"
        plot_run(args.plot, inputs, result, plant, title, measured=measured)
        written.append(args.plot)
    if written:
        print("  wrote " + ", ".join(written))
    return 0
