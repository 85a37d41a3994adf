"""The CVSA out-of-service rule: 20 % of the service brakes, 1/4 in past the limit is one
defective brake, less than that is half of one."""

from __future__ import annotations

import pytest

from airbrake_diag.report.cvsa import (
    DEFECTIVE,
    INCOMPLETE,
    NOT_ASSESSED,
    NOT_OUT_OF_SERVICE,
    OUT_OF_SERVICE,
    PAST_LIMIT,
    QUARTER_INCH_MM,
    WITHIN,
    BrakeStroke,
    chamber_cvsa,
    cvsa_verdict,
)

LIMIT = 44.5  # Type 20 standard stroke [mm]


def brakes(*strokes):
    return [BrakeStroke(f"c{i}", LIMIT, s, 0.1 if s is not None else None)
            for i, s in enumerate(strokes)]


def test_quarter_inch():
    assert QUARTER_INCH_MM == pytest.approx(6.35)


@pytest.mark.parametrize("stroke, state, weight", [
    (40.0, WITHIN, 0.0), (LIMIT - 0.01, WITHIN, 0.0), (LIMIT, PAST_LIMIT, 0.5),
    (LIMIT + 6.3, PAST_LIMIT, 0.5), (LIMIT + 6.35, DEFECTIVE, 1.0), (60.0, DEFECTIVE, 1.0),
    (None, NOT_ASSESSED, 0.0)])
def test_chamber_states(stroke, state, weight):
    c = chamber_cvsa(BrakeStroke("c", LIMIT, stroke, 0.0))
    assert (c.state, c.weight) == (state, weight)


def test_twenty_percent_of_ten_brakes():
    # 10 brakes: 2 defective is 20 %: out of service; 1 defective + 1 half is 15 %: not
    assert cvsa_verdict(brakes(*[40.0] * 8, 52.0, 53.0)).verdict == OUT_OF_SERVICE
    v = cvsa_verdict(brakes(*[40.0] * 8, 52.0, 46.0))
    assert (v.defective, v.verdict) == (1.5, NOT_OUT_OF_SERVICE)
    # two brakes less than 1/4 in past count as one: 1 + 2 halves = 2 of 10
    assert cvsa_verdict(brakes(*[40.0] * 7, 52.0, 46.0, 47.0)).verdict == OUT_OF_SERVICE


def test_five_brakes_floating_point_edge():
    # 1 of 5 is exactly 20 % (0.2 * 5 is 1.0000000000000002 in floating point)
    assert cvsa_verdict(brakes(40.0, 40.0, 40.0, 40.0, 51.0)).verdict == OUT_OF_SERVICE


def test_brakes_not_assessed_leave_it_open_only_when_they_could_change_it():
    v = cvsa_verdict(brakes(*[40.0] * 8, 52.0, None))  # 1 + (0 or 1) of 10: open
    assert (v.verdict, v.not_assessed) == (INCOMPLETE, 1)
    assert cvsa_verdict(brakes(*[40.0] * 8, 46.0, None)).verdict == NOT_OUT_OF_SERVICE
    assert cvsa_verdict(brakes(*[40.0] * 9, None)).verdict == NOT_OUT_OF_SERVICE
    assert cvsa_verdict(brakes(*[40.0] * 7, 52.0, 53.0, None)).verdict == OUT_OF_SERVICE


def test_estimates_near_a_boundary_are_flagged():
    near_limit = chamber_cvsa(BrakeStroke("c", LIMIT, LIMIT + 0.5, 0.5))
    near_quarter = chamber_cvsa(BrakeStroke("c", LIMIT, LIMIT + 6.0, 0.3))
    clear = chamber_cvsa(BrakeStroke("c", LIMIT, LIMIT + 3.0, 0.5))
    assert near_limit.uncertain and near_quarter.uncertain and not clear.uncertain


def test_text():
    v = cvsa_verdict(brakes(50.6))
    assert v.text() == "OUT OF SERVICE: 0.5 of 1 service brake defective (50 % >= 20 %)"


def test_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        cvsa_verdict([])
    with pytest.raises(ValueError, match="duplicate"):
        cvsa_verdict([BrakeStroke("a", LIMIT, 40.0), BrakeStroke("a", LIMIT, 41.0)])
    with pytest.raises(ValueError, match="limit"):
        cvsa_verdict([BrakeStroke("a", 0.0, 40.0)])
