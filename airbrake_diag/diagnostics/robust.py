"""A robust combination of several applications' stroke and flow fits.

One application's transient fit is not the brake's stroke: the push-out plateau wanders from
one application to the next (diaphragm friction moves it by tenths of a kPa to ~1 kPa), and
within one transient stroke and flow trade off. Following each fit (or resetting to it when it
jumps) made the estimate of one 50.8 mm brake range from 39 to 50 mm. :class:`FitWindow` keeps
the last few accepted fits and gives their median, whose spread is reported; a real change (an
adjuster that let go, a brake serviced) is two fits in a row on the same side of the median by
more than ``change_k_sigma`` sigma, and the window then restarts from those two.

Pure: numbers in, numbers out.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FitEntry:
    """One accepted fit: stroke [mm], flow scale [-], preload [N] (None if not fitted), and
    the variances of stroke [mm^2] and flow [-] including the model error."""

    stroke_mm: float
    flow_scale: float
    f_kbi_n: float | None
    stroke_var: float
    flow_var: float


@dataclass(frozen=True)
class RobustEstimate:
    """Median stroke [mm] and flow [-] of the window with their 1-sigma."""

    stroke_mm: float
    stroke_sigma_mm: float
    flow_scale: float
    flow_sigma: float
    n: int


class FitWindow:
    """The last ``size`` accepted fits of one chamber."""

    def __init__(self, size: int = 5, change_k_sigma: float = 3.0) -> None:
        self.entries: deque[FitEntry] = deque(maxlen=max(int(size), 1))
        self.change_k_sigma = change_k_sigma
        self.restarts = 0

    def __len__(self) -> int:
        return len(self.entries)

    def _side(self, e: FitEntry, med_s: float, med_f: float) -> tuple[int, bool] | None:
        dev = ((e.stroke_mm - med_s) / math.sqrt(e.stroke_var),
               (e.flow_scale - med_f) / math.sqrt(e.flow_var))
        k = 0 if abs(dev[0]) >= abs(dev[1]) else 1
        return (k, dev[k] > 0) if abs(dev[k]) > self.change_k_sigma else None

    def add(self, entry: FitEntry) -> bool:
        """Add a fit; True when it and the previous one restarted the window (a change)."""
        restarted = False
        if len(self.entries) >= 2:
            med_s = float(np.median([e.stroke_mm for e in self.entries]))
            med_f = float(np.median([e.flow_scale for e in self.entries]))
            prev = self.entries[-1]
            now = self._side(entry, med_s, med_f)
            if now is not None and self._side(prev, med_s, med_f) == now:
                self.entries.clear()
                self.entries.append(prev)
                self.restarts += 1
                restarted = True
        self.entries.append(entry)
        return restarted

    def estimate(self, stroke_model_sigma_mm: float, flow_model_sigma: float
                 ) -> RobustEstimate:
        """The medians, with a sigma from the fits' own variances and the window's spread
        (1.4826 MAD; 1.253: the median's efficiency), never below the model error, which
        does not average out over applications of one truck."""
        n = len(self.entries)
        if n == 0:
            raise ValueError("no fits in the window")
        strokes = np.array([e.stroke_mm for e in self.entries])
        flows = np.array([e.flow_scale for e in self.entries])
        stat_s = math.sqrt(float(np.median([e.stroke_var for e in self.entries])) / n)
        stat_f = math.sqrt(float(np.median([e.flow_var for e in self.entries])) / n)
        if n >= 3:
            mad_s = 1.4826 * float(np.median(np.abs(strokes - np.median(strokes))))
            mad_f = 1.4826 * float(np.median(np.abs(flows - np.median(flows))))
            stat_s = max(stat_s, 1.253 * mad_s / math.sqrt(n))
            stat_f = max(stat_f, 1.253 * mad_f / math.sqrt(n))
        return RobustEstimate(
            stroke_mm=float(np.median(strokes)),
            stroke_sigma_mm=math.hypot(stat_s, stroke_model_sigma_mm),
            flow_scale=float(np.median(flows)),
            flow_sigma=math.hypot(stat_f, flow_model_sigma), n=n)

    def spread(self, area_m2: float) -> dict:
        """min, median, max of stroke [mm], flow [-] and push-out pressure [kPa gauge]
        (F_kbi / A_b) over the window."""
        def mmm(values) -> list[float]:
            v = np.asarray(values, dtype=np.float64)
            if v.size == 0:
                return [math.nan] * 3
            return [float(v.min()), float(np.median(v)), float(v.max())]
        return {"n": len(self.entries),
                "stroke_mm": mmm([e.stroke_mm for e in self.entries]),
                "flow_scale": mmm([e.flow_scale for e in self.entries]),
                "pushout_kpa": mmm([e.f_kbi_n / area_m2 * 1e-3 for e in self.entries
                                    if e.f_kbi_n is not None])}
