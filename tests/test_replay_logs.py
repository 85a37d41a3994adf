"""Every committed log in replay_logs/ replays deterministically into a valid MCAP (the
diagnostics stage included), and shows what its README row says it holds: the residual of the
fault-free model and the faults the diagnostics find (and no others)."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_mcap_log import doctor

from airbrake_diag.replay import derived_messages, replay_file

LOGS = sorted((Path(__file__).resolve().parents[1] / "replay_logs").glob("*.*"))
LOGS = [p for p in LOGS if p.suffix in (".mcap", ".log")]

#: what each log must show in the fault-free model's residual RMS [kPa] over the log
EXPECTED_RMS = {
    "fault_free_60.mcap": (0.0, 1.0),
    "fault_free_80.mcap": (0.0, 1.0),
    "fault_free_90.mcap": (0.0, 1.0),
    "fault_free_90.log": (0.0, 1.0),
    "pushrod_50mm.mcap": (20.0, None),
    "restricted_flow_0.5.mcap": (20.0, None),
}

#: the faults the diagnostics must raise on each log, and no others
EXPECTED_FAULTS = {
    "fault_free_60.mcap": set(),
    "fault_free_80.mcap": set(),
    "fault_free_90.mcap": set(),
    "fault_free_90.log": set(),
    "perturbed_5pct.mcap": set(),
    "pushrod_50mm.mcap": {"PUSHROD_OUT_OF_ADJUSTMENT"},
    "restricted_flow_0.5.mcap": {"RESTRICTED_FLOW", "SLOW_APPLY"},
    "leak_6psi_min.mcap": {"LEAK"},
    "low_supply_55.mcap": {"LOW_SUPPLY_PRESSURE", "LOW_SUPPLY_PRESSURE_CRITICAL"},
    "sensor_stuck_dropouts.mcap": {"SENSOR_STUCK"},
}


def test_the_committed_logs_are_there():
    names = {p.name for p in LOGS}
    assert {"fault_free_60.mcap", "fault_free_80.mcap", "fault_free_90.mcap",
            "pushrod_50mm.mcap", "restricted_flow_0.5.mcap", "leak_6psi_min.mcap",
            "low_supply_55.mcap", "perturbed_5pct.mcap", "sensor_stuck_dropouts.mcap",
            "fault_free_90.log"} <= names
    # a few MB in all (12 MiB with the three truck_longhose logs of the independent plant)
    assert sum(p.stat().st_size for p in LOGS) < 12 * 2**20


@pytest.fixture(scope="module")
def replays(tmp_path_factory):
    out = {}
    base = tmp_path_factory.mktemp("replays")
    for log in LOGS:
        a, b = base / f"{log.name}.a.mcap", base / f"{log.name}.b.mcap"
        summary, _, _ = replay_file(log, a, diagnostics=True)
        replay_file(log, b, diagnostics=True)
        out[log.name] = (summary, a, b)
    return out


@pytest.mark.parametrize("name", [p.name for p in LOGS])
def test_replay_is_deterministic(replays, name):
    summary, a, b = replays[name]
    assert summary.frames > 8000
    assert derived_messages(a) == derived_messages(b)


def test_every_replay_passes_pymcap_doctor(replays):
    doctor(*[a for _, a, _ in replays.values()])


@pytest.mark.parametrize("name", sorted(EXPECTED_RMS))
def test_residual_matches_what_the_log_holds(replays, name):
    summary, _, _ = replays[name]
    lo, hi = EXPECTED_RMS[name]
    rms = summary.snapshot.residual_rms_kpa["front_left"]
    assert rms >= lo
    if hi is not None:
        assert rms < hi


@pytest.mark.parametrize("name", sorted(EXPECTED_FAULTS))
def test_diagnostics_find_what_the_log_holds(replays, name):
    summary, out, _ = replays[name]
    found = {f["code"] for f in summary.diagnostics["faults"]}
    assert found == EXPECTED_FAULTS[name]
    # the edges are in the replayed MCAP too, one raised edge per fault found
    edges = [t for t, _, _ in derived_messages(out) if t == "/diag/faults"]
    assert len(edges) >= len(found)


def test_stroke_and_leak_estimates_of_the_fault_logs(replays):
    est = replays["pushrod_50mm.mcap"][0].diagnostics["chambers"]["front_left"]
    # sigma: the median of the fits, with the 1.5 mm model error of a real valve that does
    # not average out over applications of one truck (docs/estimation.md, robust estimates)
    assert abs(est["stroke_mm"] - 50.8) < 2.0 and 1.5 <= est["stroke_sigma_mm"] < 2.0
    healthy = replays["fault_free_90.mcap"][0].diagnostics["chambers"]["front_left"]
    assert abs(healthy["stroke_mm"] - 25.4) < 2.0
    assert not healthy["leak_observable"]       # regulated supply: no reservoir signal
    leak = replays["leak_6psi_min.mcap"][0].diagnostics["chambers"]["front_left"]
    assert leak["leak_observable"] and abs(leak["leak_psi_min_at_90psi"] - 6.0) < 1.0
    flow = replays["restricted_flow_0.5.mcap"][0].diagnostics["chambers"]["front_left"]
    assert abs(flow["flow_scale"] - 0.5) < 0.05
