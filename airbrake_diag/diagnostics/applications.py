"""Brake applications and their FMVSS 121 timing, from the sample stream of one chamber.

Pure: samples arrive with their time. An application starts at the first movement of the
service control (pedal force or plunger travel above a threshold), holds while the control is
applied, and is released at the first movement of the control back (force falling a fraction
below its held peak). It ends when the chamber is back below the release pressure and the
control is at rest, or when a new application starts first.

Timing (49 CFR 571.121; NHTSA interpretation nht76-4.14 for low-pressure systems):

* apply time: from the first movement of the control until the chamber reaches 60 psi or 70 %
  of the application's maximum pressure, whichever is lower (S5.3.3: 0.45 s);
* release time: from the first movement of the control towards release until the chamber falls
  to 5 psi (S5.3.4: 0.55 s), for a release from 95 psi or from the maximum if that is lower.

A verdict (``pass``/``fail``) is given only for test-like applications: the control reached
90 % of its peak within ``rapid_s`` (apply) or went back to rest within ``rapid_s`` (release),
and the chamber reached ``min_peak_psig``. Other applications get ``n/a`` with their timing.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from airbrake_diag.units import PSI_PA

_PSI_KPA = PSI_PA / 1000.0


@dataclass(frozen=True)
class TimingCriteria:
    """FMVSS 121 limits and detection thresholds (``configs/fmvss121.toml``)."""

    apply_threshold_psig: float = 60.0
    apply_limit_s: float = 0.45
    low_pressure_fraction: float = 0.70
    release_from_psig: float = 95.0
    release_to_psig: float = 5.0
    release_limit_s: float = 0.55
    control_on_n: float = 40.0
    control_on_mm: float = 0.3
    release_drop_fraction: float = 0.10
    rapid_s: float = 0.20
    min_peak_psig: float = 20.0

    @classmethod
    def from_toml(cls, path: str | Path) -> TimingCriteria:
        d = tomllib.loads(Path(path).read_text())
        a, r, det = d["apply"], d["release"], d["detection"]
        return cls(
            apply_threshold_psig=a["threshold_psig"], apply_limit_s=a["limit_s"],
            low_pressure_fraction=a["low_pressure_fraction"], release_from_psig=r["from_psig"],
            release_to_psig=r["to_psig"], release_limit_s=r["limit_s"],
            control_on_n=det["control_on_n"], control_on_mm=det["control_on_mm"],
            release_drop_fraction=det["release_drop_fraction"], rapid_s=det["rapid_s"],
            min_peak_psig=det["min_peak_psig"])


@dataclass(frozen=True)
class Application:
    """One brake application of one chamber. Times [s] relative to ``t_start_ns``; pressures
    [kPa gauge]; verdicts ``pass``, ``fail`` or ``n/a``."""

    chamber_id: str
    t_start_ns: int
    t_release_ns: int | None
    t_end_ns: int
    peak_kpa: float
    peak_force_n: float
    apply_threshold_kpa: float
    apply_time_s: float | None
    release_time_s: float | None
    apply_verdict: str
    release_verdict: str
    rapid_apply: bool
    rapid_release: bool
    complete: bool

    @property
    def fmvss_pass(self) -> bool | None:
        """True/False when both phases were judged, None when either was not."""
        verdicts = {self.apply_verdict, self.release_verdict}
        if "n/a" in verdicts:
            return None
        return verdicts == {"pass"}


_IDLE, _APPLIED, _RELEASING = 0, 1, 2


class ApplicationDetector:
    """Detect applications of one chamber from (t, force, plunger, chamber pressure) samples."""

    def __init__(self, chamber_id: str, criteria: TimingCriteria = TimingCriteria()) -> None:
        self.chamber_id = chamber_id
        self.c = criteria
        self._state = _IDLE
        self._reset()

    def _reset(self) -> None:
        self._t0 = 0
        self._t_rel: int | None = None
        self._trace_t: list[int] = []
        self._trace_p: list[float] = []
        self._force: list[float] = []
        self._peak_force = 0.0
        self._min_force_release = float("inf")
        self._t_rest: int | None = None

    @property
    def state(self) -> str:
        """``idle``, ``applied`` (control applied, before its release) or ``releasing``."""
        return ("idle", "applied", "releasing")[self._state]

    @property
    def start_ns(self) -> int | None:
        """First control movement of the open application [ns], None when idle."""
        return None if self._state == _IDLE else self._t0

    def _active(self, force_n: float, plunger_mm: float) -> bool:
        return force_n > self.c.control_on_n or plunger_mm > self.c.control_on_mm

    def update(self, t_ns: int, force_n: float, plunger_mm: float,
               chamber_kpa: float) -> Application | None:
        """Feed one sample; returns an :class:`Application` when one completes."""
        done = None
        active = self._active(force_n, plunger_mm)
        if self._state == _IDLE:
            if active:
                self._start(t_ns)
        elif self._state == _APPLIED:
            if force_n < (1.0 - self.c.release_drop_fraction) * self._peak_force or not active:
                self._state = _RELEASING
                self._t_rel = t_ns
        else:  # releasing
            if not active and self._t_rest is None:
                self._t_rest = t_ns
            self._min_force_release = min(self._min_force_release, force_n)
            if active and force_n > self._min_force_release + self.c.control_on_n:
                # re-applied before the release finished: close this one, start the next
                done = self._finish(t_ns, complete=False)
                self._start(t_ns)
            elif not active and chamber_kpa <= self.c.release_to_psig * _PSI_KPA:
                self._record(t_ns, force_n, chamber_kpa)
                return self._finish(t_ns, complete=True)
        if self._state != _IDLE:
            self._record(t_ns, force_n, chamber_kpa)
        return done

    def _start(self, t_ns: int) -> None:
        self._reset()
        self._state = _APPLIED
        self._t0 = t_ns

    def _record(self, t_ns: int, force_n: float, chamber_kpa: float) -> None:
        self._trace_t.append(t_ns)
        self._trace_p.append(chamber_kpa)
        self._force.append(force_n)
        if force_n > self._peak_force:
            self._peak_force = force_n

    def flush(self, t_ns: int) -> Application | None:
        """Close an application still open at the end of a log (``complete`` False)."""
        if self._state == _IDLE:
            return None
        return self._finish(t_ns, complete=False)

    def _finish(self, t_end: int, complete: bool) -> Application:
        c = self.c
        tt, pp, ff = self._trace_t, self._trace_p, self._force
        peak = max(pp) if pp else 0.0
        threshold = min(c.apply_threshold_psig * _PSI_KPA, c.low_pressure_fraction * peak)
        # apply: first sample at or above the threshold
        t_apply = next((t for t, p in zip(tt, pp, strict=True) if p >= threshold), None)
        apply_s = (t_apply - self._t0) * 1e-9 if t_apply is not None and peak > 0 else None
        # was the control movement rapid? 90 % of the peak force within rapid_s
        f90 = 0.9 * self._peak_force
        t_f90 = next((t for t, f in zip(tt, ff, strict=True) if f >= f90), None)
        rapid_apply = t_f90 is not None and (t_f90 - self._t0) * 1e-9 <= c.rapid_s
        release_s = None
        rapid_release = False
        if self._t_rel is not None:
            to_kpa = c.release_to_psig * _PSI_KPA
            t_low = next((t for t, p in zip(tt, pp, strict=True)
                          if t >= self._t_rel and p <= to_kpa), None)
            if t_low is not None:
                release_s = (t_low - self._t_rel) * 1e-9
            rapid_release = self._t_rest is not None and (
                self._t_rest - self._t_rel) * 1e-9 <= c.rapid_s
        judged = peak >= c.min_peak_psig * _PSI_KPA
        apply_verdict = "n/a"
        if judged and rapid_apply and apply_s is not None:
            apply_verdict = "pass" if apply_s <= c.apply_limit_s else "fail"
        release_verdict = "n/a"
        if judged and rapid_release and release_s is not None:
            release_verdict = "pass" if release_s <= c.release_limit_s else "fail"
        app = Application(
            chamber_id=self.chamber_id, t_start_ns=self._t0, t_release_ns=self._t_rel,
            t_end_ns=t_end, peak_kpa=peak, peak_force_n=self._peak_force,
            apply_threshold_kpa=threshold, apply_time_s=apply_s, release_time_s=release_s,
            apply_verdict=apply_verdict, release_verdict=release_verdict,
            rapid_apply=rapid_apply, rapid_release=rapid_release, complete=complete)
        self._state = _IDLE
        self._reset()
        return app
