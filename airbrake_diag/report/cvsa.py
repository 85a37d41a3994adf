"""The CVSA out-of-service projection from push-rod stroke estimates. Pure.

CVSA North American Standard Out-of-Service Criteria (brake adjustment), as summarised in
``/work/shared/domain-facts.md``: a vehicle is out of service when 20 % or more of its
service brakes are defective. A brake whose stroke is 1/4 in (6.35 mm) or more past its
readjustment limit is one defective brake; a brake past the limit by less than 1/4 in counts
as half of one (two of them make one defective brake).

Here a chamber's stroke is the diagnostics' estimate after its latest application (with its
1-sigma), not a measurement with a ruler: a chamber whose estimate lies within ``k_sigma``
sigma of a boundary is flagged ``uncertain`` so that an inspector measures it by hand, and a
chamber with no application yet is ``not assessed``. The projection says whether the brakes
not assessed could still change the verdict (``incomplete``).

``airbrake_diag/stream/inspector.html`` implements the same rules in JavaScript for the live
page, with the numbers of :class:`CvsaCriteria` passed to it; the browser test holds the two
to the same verdict on a replay.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from airbrake_diag.units import INCH_M

#: 1/4 in [mm].
QUARTER_INCH_MM = 0.25 * INCH_M * 1000.0

#: Chamber states, in increasing severity.
WITHIN = "within limit"
PAST_LIMIT = "past limit < 1/4 in"
DEFECTIVE = "defective"
NOT_ASSESSED = "not assessed"

#: Vehicle verdicts.
OUT_OF_SERVICE = "OUT OF SERVICE"
NOT_OUT_OF_SERVICE = "not out of service"
INCOMPLETE = "incomplete"


@dataclass(frozen=True)
class CvsaCriteria:
    """The out-of-service rule: ``oos_fraction`` of the service brakes defective; a brake
    ``defective_margin_mm`` [mm] past its limit is one defective brake, less than that
    past it half of one. ``k_sigma``: an estimate this many sigma from a boundary is
    ``uncertain``."""

    oos_fraction: float = 0.20
    defective_margin_mm: float = QUARTER_INCH_MM
    half_weight: float = 0.5
    k_sigma: float = 2.0


#: The criteria as published.
DEFAULT_CVSA = CvsaCriteria()


@dataclass(frozen=True)
class BrakeStroke:
    """One chamber's stroke estimate [mm] with its 1-sigma [mm] and readjustment limit [mm];
    ``stroke_mm`` None: no estimate (no application yet)."""

    chamber_id: str
    stroke_limit_mm: float
    stroke_mm: float | None = None
    stroke_sigma_mm: float | None = None


@dataclass(frozen=True)
class ChamberCvsa:
    """One chamber's state: ``state`` one of :data:`WITHIN`, :data:`PAST_LIMIT`,
    :data:`DEFECTIVE`, :data:`NOT_ASSESSED`; ``weight`` [defective brakes];
    ``past_limit_mm`` stroke minus limit [mm] (None when not assessed); ``uncertain``: the
    estimate is within ``k_sigma`` sigma of the limit or of limit + 1/4 in."""

    chamber_id: str
    state: str
    weight: float
    stroke_mm: float | None
    stroke_sigma_mm: float | None
    stroke_limit_mm: float
    past_limit_mm: float | None
    uncertain: bool


@dataclass(frozen=True)
class CvsaVerdict:
    """The vehicle: ``defective`` [brakes, halves counted] of ``brakes`` configured service
    brakes, ``fraction`` = defective / brakes; ``verdict`` :data:`OUT_OF_SERVICE`,
    :data:`NOT_OUT_OF_SERVICE` or :data:`INCOMPLETE` (below the threshold, but the brakes
    not assessed could still reach it)."""

    chambers: tuple[ChamberCvsa, ...]
    brakes: int
    defective: float
    fraction: float
    verdict: str
    not_assessed: int
    uncertain: int
    criteria: CvsaCriteria

    @property
    def out_of_service(self) -> bool:
        return self.verdict == OUT_OF_SERVICE

    def text(self) -> str:
        """One line, e.g. ``OUT OF SERVICE: 0.5 of 1 service brakes defective (50 % >= 20 %)``."""
        pct = 100.0 * self.fraction
        lim = 100.0 * self.criteria.oos_fraction
        cmp = ">=" if self.fraction >= self.criteria.oos_fraction else "<"
        out = (f"{self.verdict}: {self.defective:g} of {self.brakes} service brake"
               f"{'s' if self.brakes != 1 else ''} defective ({pct:.0f} % {cmp} {lim:.0f} %)")
        if self.not_assessed:
            out += f"; {self.not_assessed} not assessed"
        if self.uncertain:
            out += f"; {self.uncertain} near a boundary: measure by hand"
        return out


def chamber_cvsa(brake: BrakeStroke, criteria: CvsaCriteria = DEFAULT_CVSA) -> ChamberCvsa:
    """The state of one chamber (see the module docstring)."""
    s, sigma, limit = brake.stroke_mm, brake.stroke_sigma_mm, float(brake.stroke_limit_mm)
    if not (math.isfinite(limit) and limit > 0):
        raise ValueError(f"{brake.chamber_id}: stroke limit must be > 0 mm, got {limit!r}")
    if s is None or not math.isfinite(s):
        return ChamberCvsa(brake.chamber_id, NOT_ASSESSED, 0.0, None, None, limit, None, False)
    past = s - limit
    if past < 0.0:
        state = WITHIN
    elif past < criteria.defective_margin_mm:
        state = PAST_LIMIT
    else:
        state = DEFECTIVE
    weight = {WITHIN: 0.0, PAST_LIMIT: criteria.half_weight, DEFECTIVE: 1.0}[state]
    band = criteria.k_sigma * sigma if sigma is not None and math.isfinite(sigma) else 0.0
    uncertain = (abs(past) < band or abs(past - criteria.defective_margin_mm) < band)
    return ChamberCvsa(brake.chamber_id, state, weight, s, sigma, limit, past, uncertain)


def cvsa_verdict(brakes: Iterable[BrakeStroke],
                 criteria: CvsaCriteria = DEFAULT_CVSA) -> CvsaVerdict:
    """The 20 % rule over every configured service brake (``brakes``: one per chamber,
    assessed or not).

    Raises
    ------
    ValueError
        No brakes, a duplicate chamber id, or a limit that is not > 0.
    """
    chambers = tuple(chamber_cvsa(b, criteria) for b in brakes)
    if not chambers:
        raise ValueError("the CVSA rule needs at least one configured service brake")
    ids = [c.chamber_id for c in chambers]
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate chamber ids in {ids}")
    n = len(chambers)
    defective = sum(c.weight for c in chambers)
    missing = sum(1 for c in chambers if c.state == NOT_ASSESSED)
    # 1e-9: 0.2 * 5 brakes is 1.0000000000000002 in floating point
    reach = criteria.oos_fraction * n - 1e-9
    if defective >= reach:
        verdict = OUT_OF_SERVICE
    elif defective + missing >= reach:
        verdict = INCOMPLETE
    else:
        verdict = NOT_OUT_OF_SERVICE
    return CvsaVerdict(chambers, n, defective, defective / n, verdict, missing,
                       sum(1 for c in chambers if c.uncertain), criteria)
