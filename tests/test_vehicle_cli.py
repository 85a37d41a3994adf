"""``simulate --vehicle WHOLE.toml --wheel-fault ID:KIND=VALUE`` end to end (issue 10).

The whole-vehicle plant (one treadle valve, the rear relay valve and its line, six chambers,
the packed contract at 100 Hz) through the CLI into an MCAP log, replayed through the
diagnostics. What the diagnostics can say of it today: the per-chamber thesis model has no
relay valve, so the relay-fed brakes do not fit it (MODEL_DOES_NOT_FIT: not assessed, never a
parameter fault), and FMVSS timing finds the wheel with the long push rod.
"""

from __future__ import annotations

import json

from airbrake_diag.cli.main import main
from airbrake_diag.io.mcap_log import iter_messages
from airbrake_diag.vehicle import config_dir


def test_a_wheel_fault_on_the_6x4_tractor_is_found_on_that_wheel(tmp_path, capsys):
    log = tmp_path / "t6.mcap"
    cfg = config_dir() / "vehicle_tractor_6x4.toml"
    assert main(["simulate", "--scenario", "snap_cycles_100", "--vehicle", str(cfg),
                 "--wheel-fault", "drive1_left:pushrod=57mm", "--noise-kpa", "0.3",
                 "--seed", "7", "--out", str(log)]) == 0
    truth = {m.topic for m in iter_messages(log) if m.topic.startswith("/sim/truth/")}
    assert len(truth) == 6
    summary = tmp_path / "s.json"
    assert main(["replay", str(log), "--out", str(tmp_path / "r.mcap"), "--summary",
                 str(summary), "--quiet-faults"]) == 0
    s = json.loads(summary.read_text())
    assert sorted(s["chambers"]) == sorted(["steer_left", "steer_right", "drive1_left",
                                            "drive1_right", "drive2_left", "drive2_right"])
    slow = {f["chamber"] for f in s["faults"] if f["code"] == "SLOW_APPLY"}
    assert slow == {"drive1_left"}
    assert not [f for f in s["faults"] if f["severity"] == "red"]
    assert not {f["code"] for f in s["faults"]} & {"PUSHROD_OUT_OF_ADJUSTMENT",
                                                    "RESTRICTED_FLOW", "LEAK"}
    capsys.readouterr()


def test_wheel_faults_need_a_frame_output_and_a_known_wheel(tmp_path, capsys):
    cfg = config_dir() / "vehicle_tractor_6x4.toml"
    assert main(["simulate", "--scenario", "snap_100", "--wheel-fault",
                 "drive1_left:pushrod=57mm", "--out", str(tmp_path / "a.csv")]) == 2
    assert "--wheel-fault apply to a .log or .mcap" in capsys.readouterr().err
    assert main(["simulate", "--scenario", "snap_100", "--vehicle", str(cfg), "--wheel-fault",
                 "drive9_left:pushrod=57mm", "--out", str(tmp_path / "b.mcap")]) == 2
    assert "drive9_left" in capsys.readouterr().err
    assert main(["simulate", "--scenario", "snap_100", "--vehicle", str(cfg),
                 "--pushrod-contact-mm", "57", "--out", str(tmp_path / "c.mcap")]) == 2
    assert "per wheel" in capsys.readouterr().err
