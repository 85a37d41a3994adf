"""Commissioning: learn a truck's own healthy baseline from applications on a known-good brake.

After a brake job (chambers serviced, push rods adjusted and measured) the technician makes a
few full applications. Per chamber, :func:`fit_baseline` then fits what the thesis leaves
vehicle-specific (``docs/estimation.md``, "Commissioning"): the dead volume V_o1 of hose and
chamber (4.55), the flow-area scale of valve, line and ports (4.51)/(4.66), the return-spring
preload F_kbi (4.58) and the line's transport delay, with the push-rod stroke held at the stated
(measured) value, or at Table I's when the technician accepts the nominal. The stroke must be
given: the response alone tells only the ratios of volumes to flow area.

Refused, with a message that says why and what to do: logs with no usable application
(rapid full applications from release, peak >= 20 psig), logs in which a fault was raised
(a leak, a sensor fault, low supply, FMVSS timing: not a known-good brake), and fits whose
residual is many times the sensor noise measured in the same logs (the model does not describe
this brake: a wrong configuration, a relay valve not configured, a sensor on the wrong chamber).

Pure: frames or transients in, a :class:`~airbrake_diag.diagnostics.baseline.Baseline` out;
no clock (the creation time is an argument), no I/O. :class:`OnlineCommissioner` does the same
from a running diagnostics stage (``run --commission``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from airbrake_diag.diagnostics.baseline import Baseline, ChamberBaseline
from airbrake_diag.diagnostics.engine import Diagnostics, DiagnosticsConfig
from airbrake_diag.diagnostics.transient_fit import Transient, fit_baseline
from airbrake_diag.errors import CommissioningError
from airbrake_diag.records import RawFrame
from airbrake_diag.vehicle import VehicleConfig

#: Faults that do not make a log unfit for commissioning: they say the model does not fit
#: this truck yet, which is what commissioning is for (the fit's own residual is the gate).
COMMISSIONING_TOLERATED = ("MODEL_MISMATCH", "MODEL_DOES_NOT_FIT")


@dataclass(frozen=True)
class CommissioningConfig:
    """How much evidence a baseline needs and how well it must fit.

    min_applications : usable applications per chamber.
    max_applications : at most this many (the first ones) are fitted.
    gate_noise_multiple, gate_floor_kpa : refuse a chamber whose joint fit residual [kPa RMS]
        is above both this multiple of the measured sensor noise and the floor (the model
        error a healthy brake of another make still shows, measured: docs/detection.md).
    fit_dt_s : RK4 step of the fit [s] (5e-4: the same result as 1e-4 to 0.01 %).
    """

    min_applications: int = 3
    max_applications: int = 8
    gate_noise_multiple: float = 10.0
    gate_floor_kpa: float = 15.0
    fit_dt_s: float = 5e-4


def nominal_stroke_mm(vehicle: VehicleConfig, chamber) -> float:
    """The stroke accepted when none is stated [mm]: Table I's x_bmax (the bench's 1 in)."""
    return vehicle.model_for(chamber).chamber.x_bmax_m * 1e3


def diagnose_for_commissioning(vehicle: VehicleConfig, frames: Iterable[RawFrame],
                               diag_config: DiagnosticsConfig | None = None) -> Diagnostics:
    """Run the lockstep pipeline and an uncommissioned diagnostics stage over ``frames``,
    keeping every fitted application's transient."""
    from airbrake_diag.pipeline import Pipeline  # the pipeline imports the model: lazily

    pipeline = Pipeline(vehicle)
    diag = Diagnostics(vehicle, diag_config, baseline=None, capture_transients=True)
    last = None
    for frame in frames:
        records = pipeline.step(frame)
        if records:
            diag.consume(records)
        last = frame.t_ns
    diag.finish(last)
    return diag


def commission_frames(vehicle: VehicleConfig, frames: Iterable[RawFrame],
                      stated_stroke_mm: dict[str, float] | None = None,
                      diag_config: DiagnosticsConfig | None = None,
                      config: CommissioningConfig = CommissioningConfig(), *,
                      created_at: str = "", software_version: str = "",
                      sources: tuple[dict, ...] = ()) -> Baseline:
    """Commission every configured chamber from the frames of known-good applications.

    ``stated_stroke_mm``: the measured push-rod stroke at shoe contact per chamber id [mm];
    chambers not in it get :func:`nominal_stroke_mm`. Raises CommissioningError on refusal.
    """
    diag = diagnose_for_commissioning(vehicle, frames, diag_config)
    return commission_from_diagnostics(vehicle, diag, stated_stroke_mm, config,
                                       created_at=created_at,
                                       software_version=software_version, sources=sources)


def refusal_faults(diag: Diagnostics) -> list[str]:
    """The faults raised in the commissioning logs that make them unfit, as text."""
    t0 = diag.t0_ns or 0
    return [f"{e.code}{' on ' + e.chamber_id if e.chamber_id else ''} at "
            f"{(e.t_ns - t0) * 1e-9:.1f} s ({e.detail})"
            for e in diag.edges if e.raised and e.code not in COMMISSIONING_TOLERATED]


def check_known_good(diag: Diagnostics) -> None:
    """CommissioningError if a fault was raised in the commissioning logs."""
    bad = refusal_faults(diag)
    if bad:
        raise CommissioningError(
            "the logs show faults, so the brakes were not known-good: " + "; ".join(bad[:5])
            + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
            + ". Repair, then record new commissioning applications")


def commission_from_diagnostics(vehicle: VehicleConfig, diag: Diagnostics,
                                stated_stroke_mm: dict[str, float] | None = None,
                                config: CommissioningConfig = CommissioningConfig(), *,
                                created_at: str = "", software_version: str = "",
                                sources: tuple[dict, ...] = ()) -> Baseline:
    """The baseline from a diagnostics stage that captured transients (see
    :func:`diagnose_for_commissioning`)."""
    stated = dict(stated_stroke_mm or {})
    unknown = set(stated) - {c.id for c in vehicle.chambers}
    if unknown:
        raise CommissioningError(f"stated stroke for unknown chambers {sorted(unknown)}; "
                                 f"configured: {[c.id for c in vehicle.chambers]}")
    for cid, mm in stated.items():
        if not (isinstance(mm, (int, float)) and math.isfinite(mm) and 10.0 <= mm <= 90.0):
            raise CommissioningError(f"{cid}: stated stroke {mm!r} mm is not a push-rod "
                                     f"stroke (10-90 mm)")
    check_known_good(diag)
    transients = diag.transients
    chambers: dict[str, ChamberBaseline] = {}
    for c in vehicle.chambers:
        trs = transients.get(c.id, [])
        if len(trs) < config.min_applications:
            raise CommissioningError(
                f"{c.id}: {len(trs)} usable application(s) in the logs, commissioning needs "
                f"{config.min_applications}: make rapid full applications from released "
                f"brakes (peak >= 20 psig), each held >= 1 s")
        chambers[c.id] = commission_chamber(
            vehicle, c, trs[:config.max_applications], stated.get(c.id),
            diag.noise_kpa(c.id), config)
    return Baseline(vehicle_name=vehicle.name, created_at=created_at,
                    software_version=software_version, chambers=chambers,
                    sources=tuple(sources))


def commission_chamber(vehicle: VehicleConfig, chamber, transients: list[Transient],
                       stated_mm: float | None, noise_kpa: float | None,
                       config: CommissioningConfig = CommissioningConfig()) -> ChamberBaseline:
    """Fit one chamber's baseline and check the fit against the sensor noise."""
    params = vehicle.model_for(chamber)
    stroke = stated_mm if stated_mm is not None else nominal_stroke_mm(vehicle, chamber)
    fit = fit_baseline(params, transients, stroke, dt_s=config.fit_dt_s)
    noise = noise_kpa if noise_kpa is not None else float("nan")
    gate = config.gate_floor_kpa
    if math.isfinite(noise):
        gate = max(gate, config.gate_noise_multiple * noise)
    if fit.rms_kpa > gate:
        times = (f", {fit.rms_kpa / noise:.0f}x the {noise:.2f} kPa sensor noise"
                 if math.isfinite(noise) else "")
        raise CommissioningError(
            f"{chamber.id}: the best fit leaves {fit.rms_kpa:.1f} kPa RMS{times} (gate "
            f"{gate:.1f} kPa): the model does not describe this brake. Check the vehicle "
            f"config (chamber type, source address, a relay valve not configured) and the "
            f"sensor")
    a_b = params.chamber.a_b_m2
    return ChamberBaseline(
        chamber_id=chamber.id, v_o1_m3=fit.v_o1_m3, v_o1_sigma_m3=fit.sigma(0),
        flow_scale=fit.flow_scale, flow_sigma=fit.sigma(1), f_kbi_n=fit.f_kbi_n,
        f_kbi_sigma_n=fit.sigma(2), delay_s=fit.delay_s, delay_sigma_s=fit.sigma(3),
        stroke_mm=float(stroke), stroke_source="stated" if stated_mm is not None else "nominal",
        rms_kpa=fit.rms_kpa, noise_kpa=noise, applications=len(transients),
        pushout_kpa=fit.f_kbi_n / a_b * 1e-3,
        rms_per_application_kpa=fit.rms_per_application_kpa)


class OnlineCommissioner:
    """Commissioning in the running daemon (``run --commission``): the first
    ``config.min_applications`` usable applications of every chamber after a service.

    Feed it the diagnostics stage it watches (one built with ``capture_transients=True``)
    after every batch: :meth:`poll` returns the baseline once every chamber has its
    applications (and raises CommissioningError if the logs show faults or the fit is poor).
    """

    def __init__(self, vehicle: VehicleConfig, stated_stroke_mm: dict[str, float] | None = None,
                 config: CommissioningConfig = CommissioningConfig()) -> None:
        self.vehicle = vehicle
        self.stated = dict(stated_stroke_mm or {})
        self.config = config
        self.done = False

    def progress(self, diag: Diagnostics) -> dict[str, int]:
        """Usable applications captured so far per chamber."""
        return {cid: len(v) for cid, v in diag.transients.items()}

    def poll(self, diag: Diagnostics, *, created_at: str, software_version: str
             ) -> Baseline | None:
        if self.done:
            return None
        have = self.progress(diag)
        if any(have.get(c.id, 0) < self.config.min_applications for c in self.vehicle.chambers):
            try:
                check_known_good(diag)   # a fault before the applications are in: refuse now
            except CommissioningError:
                self.done = True
                raise
            return None
        self.done = True
        return commission_from_diagnostics(
            self.vehicle, diag, self.stated, self.config, created_at=created_at,
            software_version=software_version,
            sources=({"name": "online commissioning", "applications": min(have.values())},))
