"""The alert stream's pure part: messages against the JSON Schema, the frame-time decimator,
client-message parsing and the loopback rule."""

from __future__ import annotations

import json
import math

import jsonschema
import pytest

from airbrake_diag.diagnostics.applications import Application
from airbrake_diag.diagnostics.estimator import Estimate
from airbrake_diag.diagnostics.faults import FaultEdge
from airbrake_diag.records import ChamberEstimate
from airbrake_diag.stream.messages import (
    KINDS,
    MESSAGE_SCHEMA,
    STREAM_VERSION,
    ClientMessageError,
    SampleDecimator,
    application_message,
    dropped_message,
    encode,
    fault_message,
    hello_message,
    is_loopback,
    parse_client_message,
    sample_message,
    subscribe_message,
)

VALIDATOR = jsonschema.Draft202012Validator(MESSAGE_SCHEMA)


def edge(raised: bool = True, t_ns: int = 12_345_000_000, chamber: str | None = "front_left",
         detail: str = "stroke 55.1 mm, limit 50.8 mm") -> FaultEdge:
    return FaultEdge(t_ns, "PUSHROD_OUT_OF_ADJUSTMENT", chamber, raised, "red", 520208, 7,
                     "push rod out of adjustment", detail)


def application(**over) -> Application:
    base = dict(chamber_id="front_left", t_start_ns=1_000_000_000, t_release_ns=3_000_000_000,
                t_end_ns=3_600_000_000, peak_kpa=620.0, peak_force_n=800.0,
                apply_threshold_kpa=413.7, apply_time_s=0.31, release_time_s=0.42,
                apply_verdict="pass", release_verdict="pass", rapid_apply=True,
                rapid_release=True, complete=True)
    base.update(over)
    return Application(**base)


def chamber(t_ns: int, chamber_id: str = "front_left", measured: float = 500.0,
            predicted: float = 498.0) -> ChamberEstimate:
    return ChamberEstimate(t_ns, chamber_id, measured, predicted, measured - predicted, 45.0,
                           "apply", 2, 690.0, False)


def estimate(t_ns: int, chamber_id: str = "front_left") -> Estimate:
    return Estimate(t_ns, chamber_id, 499.0, 0.5, 0.2, 52.0, 1.5, 0.98, 0.03, 1.0, 0.3, 3.3)


def roundtrip(message: dict) -> dict:
    """Encode as the server does, decode as a client does, validate."""
    value = json.loads(encode(message))
    VALIDATOR.validate(value)
    return value


# ------------------------------------------------------------------ messages and schema
def test_schema_is_a_valid_2020_12_schema():
    jsonschema.Draft202012Validator.check_schema(MESSAGE_SCHEMA)


def test_fault_message_validates_and_keeps_the_edge():
    raised = roundtrip(fault_message(edge(True)))
    assert raised == {"type": "fault", "version": STREAM_VERSION, "t_ns": 12_345_000_000,
                      "t_s": 12.345, "edge": "raised", "code": "PUSHROD_OUT_OF_ADJUSTMENT",
                      "chamber_id": "front_left", "severity": "red", "spn": 520208, "fmi": 7,
                      "description": "push rod out of adjustment",
                      "detail": "stroke 55.1 mm, limit 50.8 mm"}
    cleared = roundtrip(fault_message(edge(False, chamber=None, detail="")))
    assert cleared["edge"] == "cleared" and cleared["chamber_id"] is None


def test_application_message_validates_with_and_without_judgement():
    full = roundtrip(application_message(application()))
    assert full["t_start_s"] == 1.0 and full["t_release_s"] == 3.0 and full["t_s"] == 3.6
    assert full["fmvss_pass"] is True and full["peak_kpa"] == 620.0
    open_ = roundtrip(application_message(application(
        t_release_ns=None, apply_time_s=None, release_time_s=None, apply_verdict="n/a",
        release_verdict="n/a", complete=False)))
    assert open_["t_release_s"] is None and open_["fmvss_pass"] is None


def test_sample_message_with_estimate_and_non_finite_numbers():
    plain = roundtrip(sample_message(chamber(2_000_000)))
    assert plain["residual_kpa"] == pytest.approx(2.0) and plain["estimate"] is None
    with_est = roundtrip(sample_message(chamber(2_000_000), estimate(1_990_000)))
    assert with_est["estimate"]["stroke_mm"] == 52.0
    assert with_est["estimate"]["t_ns"] == 1_990_000
    # NaN and inf are not JSON: they go out as null and still validate
    bad = chamber(3_000_000, measured=math.nan)
    bad.predicted_kpa = math.inf
    value = roundtrip(sample_message(bad))
    assert value["measured_kpa"] is None and value["predicted_kpa"] is None


def test_hello_and_dropped_validate():
    active = [fault_message(edge())]
    hello = roundtrip(hello_message("airbrake-diag test", ("front_left", "rear_left"), 25.0,
                                    frozenset({"fault", "sample"}), active))
    assert hello["kinds"] == ["fault", "sample"] and hello["active_faults"][0]["edge"] == "raised"
    assert roundtrip(dropped_message(7))["count"] == 7


def test_the_schema_rejects_what_it_should():
    """A negative control: the schema is not a pass-everything."""
    good = json.loads(encode(fault_message(edge())))
    for broken in ({**good, "version": 2}, {**good, "edge": "maybe"},
                   {**good, "severity": "green"}, {k: v for k, v in good.items() if k != "code"},
                   {**good, "extra": 1}, {**good, "type": "nonsense"}):
        assert not VALIDATOR.is_valid(broken), broken
    sample = json.loads(encode(sample_message(chamber(1))))
    assert not VALIDATOR.is_valid({**sample, "measured_kpa": "500"})


def test_encode_is_one_line_strict_json():
    text = encode(fault_message(edge(detail="two\nlines")))
    assert "\n" not in text
    with pytest.raises(ValueError):
        encode({"x": math.nan})


# ------------------------------------------------------------------ decimator
def test_decimator_gives_exactly_the_rate_per_second_of_frame_time():
    dec = SampleDecimator(25.0)
    # 1 kHz frames with jitter, 10 s of frame time
    t = [int(i * 1e6 + (i * 7919 % 300_000)) for i in range(10_000)]
    due = [x for x in t if dec.due("front_left", x)]
    assert len(due) == 250
    gaps = [b - a for a, b in zip(due, due[1:], strict=False)]
    assert max(gaps) < 2 * dec.period_ns and min(gaps) > 0


def test_decimator_twenty_hz_at_a_slower_frame_rate_keeps_every_slot():
    dec = SampleDecimator(20.0)
    due = [t for t in range(0, 5_000_000_000, 10_000_000) if dec.due("c", t)]  # 100 Hz, 5 s
    assert len(due) == 100  # 20 per second


def test_decimator_chambers_are_independent_and_time_going_back_is_due():
    dec = SampleDecimator(25.0)
    assert dec.due("a", 0) and dec.due("b", 0)
    assert not dec.due("a", 1_000_000) and not dec.due("b", 39_999_999)
    assert dec.due("a", 40_000_000)
    assert dec.due("a", 0)              # a replay started again
    assert not dec.due("a", 10)
    dec.reset()
    assert dec.due("a", 10)


@pytest.mark.parametrize("rate", [0.0, -1.0, math.nan, math.inf])
def test_decimator_refuses_a_nonsense_rate(rate):
    with pytest.raises(ValueError, match="sample rate"):
        SampleDecimator(rate)


# ------------------------------------------------------------------ client messages
def test_subscribe_round_trip():
    assert parse_client_message(subscribe_message(["fault"])) == frozenset({"fault"})
    assert parse_client_message('{"type":"subscribe","kinds":["sample","fault"]}') == \
        frozenset({"sample", "fault"})
    assert parse_client_message(subscribe_message(list(KINDS))) == frozenset(KINDS)


@pytest.mark.parametrize("message, code", [
    (b'{"type":"subscribe","kinds":["fault"]}', 1003),
    ("{bad json", 1008),
    ("[1, 2]", 1008),
    ('{"type":"hello"}', 1008),
    ('{"type":"subscribe"}', 1008),
    ('{"type":"subscribe","kinds":[]}', 1008),
    ('{"type":"subscribe","kinds":["fault","everything"]}', 1008),
    ('{"type":"subscribe","kinds":"fault"}', 1008),
    ('{"type":"subscribe","kinds":["fault"],"version":9}', 1008),
    ('{"type":"subscribe","kinds":["fault"],"admin":true}', 1008),
    ("[" * 100_000 + "]" * 100_000, 1008),
])
def test_malformed_client_messages_are_refused_with_a_close_code(message, code):
    with pytest.raises(ClientMessageError) as info:
        parse_client_message(message)
    assert info.value.code == code
    assert len(info.value.reason.encode()) <= 123  # fits a WebSocket close frame


def test_loopback_rule():
    for host in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost", "LOCALHOST"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "", None, "192.168.1.10", "10.0.0.1", "vehicle.local"):
        assert not is_loopback(host), host


def test_application_report_evidence():
    """A report (an ``application`` plus estimates, like the diagnostics engine's
    ApplicationReport) adds its evidence; a missing or non-finite field is null."""

    class Report:
        stroke_mm, stroke_sigma_mm, stroke_limit_mm = 55.0, 1.2, 50.8
        flow_scale, flow_sigma, leak_psi_min = 0.97, 0.02, math.nan

    value = roundtrip(application_message(application(), Report()))
    assert value["evidence"] == {"stroke_mm": 55.0, "stroke_sigma_mm": 1.2,
                                 "stroke_limit_mm": 50.8, "flow_scale": 0.97,
                                 "flow_sigma": 0.02, "leak_psi_min": None,
                                 "leak_sigma_psi_min": None, "fit_stroke_mm": None,
                                 "fit_rms_kpa": None, "fit_accepted": None,
                                 "leak_observed_psi_min": None}
    assert roundtrip(application_message(application()))["evidence"] is None
