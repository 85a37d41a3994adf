"""Every committed log in replay_logs/ replays deterministically into a valid MCAP, and shows
what its README row says it holds."""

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


def test_the_committed_logs_are_there():
    names = {p.name for p in LOGS}
    assert {"fault_free_60.mcap", "fault_free_80.mcap", "fault_free_90.mcap",
            "pushrod_50mm.mcap", "restricted_flow_0.5.mcap", "leak_20psi_min.mcap",
            "low_supply_55.mcap", "perturbed_5pct.mcap", "sensor_stuck_dropouts.mcap",
            "fault_free_90.log"} <= names
    assert sum(p.stat().st_size for p in LOGS) < 8 * 2**20  # a few MB in all


@pytest.fixture(scope="module")
def replays(tmp_path_factory):
    out = {}
    base = tmp_path_factory.mktemp("replays")
    for log in LOGS:
        a, b = base / f"{log.name}.a.mcap", base / f"{log.name}.b.mcap"
        summary, _, _ = replay_file(log, a)
        replay_file(log, b)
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
