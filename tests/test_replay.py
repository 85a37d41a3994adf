"""Replay: deterministic, the same from MCAP and candump, paced when asked, onto a bus."""

from __future__ import annotations

import json
import shutil

import pytest
from test_mcap_log import doctor

from airbrake_diag.cli.main import main
from airbrake_diag.io.candump import write_candump
from airbrake_diag.io.mcap_log import (
    TOPIC_FRAMES,
    TOPIC_STATUS,
    McapLog,
    read_frames,
    read_metadata,
)
from airbrake_diag.pipeline import Pipeline
from airbrake_diag.replay import (
    MIN_SLEEP_S,
    derived_messages,
    play_to_bus,
    replay_file,
    replay_frames,
)
from airbrake_diag.sim.frames import simulate_frames
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.vehicle import config_dir, load_vehicle


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def frames(vehicle):
    """apply_exhaust_90 at 250 Hz (3 s, 2253 frames) on vcan0, as a recorder sees them."""
    import dataclasses

    sim = simulate_frames(vehicle, build_scenario("apply_exhaust_90", vehicle.model, 250.0))
    return [dataclasses.replace(f, channel="vcan0") for f in sim.frames]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, vehicle, frames):
    """The frames as an MCAP log and as a candump log."""
    d = tmp_path_factory.mktemp("recorded")
    with McapLog.open(d / "rec.mcap", vehicle, "test") as log:
        for f in frames:
            log.write_frame(f)
    write_candump(d / "rec.log", frames)
    return d / "rec.mcap", d / "rec.log"


class FakeClock:
    """Wall time that only passes in ``sleep``."""

    def __init__(self) -> None:
        self.now = 1000.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.sleeps.append(seconds)
        self.now += seconds


def test_replay_is_deterministic_and_the_same_from_mcap_and_candump(tmp_path, recorded,
                                                                    frames):
    mcap_in, log_in = recorded
    outs = [tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"]
    s1, src1, _ = replay_file(mcap_in, outs[0])
    s2, _, _ = replay_file(mcap_in, outs[1])
    s3, src3, _ = replay_file(log_in, outs[2])
    assert (src1.kind, src3.kind) == ("mcap", "candump")
    assert s1.frames == s2.frames == s3.frames == len(frames)
    derived = derived_messages(outs[0])
    assert len(derived) > 2 * len(frames) / 3  # decoded signals, estimates, health
    assert derived == derived_messages(outs[1])  # byte-identical derived messages
    assert outs[0].read_bytes() == outs[1].read_bytes()  # and the whole file
    assert derived == derived_messages(outs[2])  # from candump: the same
    assert list(read_frames(outs[2])) == list(read_frames(outs[0])) == frames
    assert s1.records == s3.records
    doctor(outs[2])  # (the writer itself is checked on every kind of file in test_mcap_log)


def test_fault_free_residual_is_small(tmp_path, recorded):
    summary, _, _ = replay_file(recorded[0], tmp_path / "out.mcap")
    rms = summary.snapshot.residual_rms_kpa
    assert set(rms) == {"front_left"} and 0.0 < rms["front_left"] < 1.0
    status = [json.loads(d) for t, _, d in derived_messages(tmp_path / "out.mcap")
              if t == TOPIC_STATUS]
    assert [s["t_ns"] % 10**9 for s in status] == [0, 0, 0]  # at 1, 2 and 3 s of the log
    assert status[-1]["residual_rms_kpa"]["front_left"] < 1.0
    estimates = [json.loads(d) for t, _, d in derived_messages(tmp_path / "out.mcap")
                 if t == "/chamber/front_left"]
    assert max(e["measured_kpa"] for e in estimates) > 600.0  # a real application
    assert summary.duration_s == pytest.approx(3.0001, abs=1e-3)


def test_realtime_pacing_sleeps_for_the_log_duration(vehicle, frames):
    fake = FakeClock()
    summary = replay_frames(frames, Pipeline(vehicle), realtime=True, clock=fake.clock,
                            sleep=fake.sleep)
    span_s = (frames[-1].t_ns - frames[0].t_ns) * 1e-9
    assert sum(fake.sleeps) == pytest.approx(span_s, abs=MIN_SLEEP_S)
    assert min(fake.sleeps) >= MIN_SLEEP_S  # no busy sub-millisecond sleeps
    assert summary.wall_s == pytest.approx(span_s, abs=MIN_SLEEP_S)
    assert summary.realtime_factor == pytest.approx(1.0, abs=1e-3)
    fast = FakeClock()
    replay_frames(frames, Pipeline(vehicle), clock=fast.clock, sleep=fast.sleep)
    assert fast.sleeps == []  # as fast as possible by default


def test_pacing_restarts_after_the_frame_clock_jumps_back(vehicle, frames):
    fake = FakeClock()
    twice = frames[:500] + frames[:500]  # a log that restarts
    replay_frames(twice, Pipeline(vehicle), realtime=True, clock=fake.clock, sleep=fake.sleep)
    one = (frames[499].t_ns - frames[0].t_ns) * 1e-9
    assert sum(fake.sleeps) == pytest.approx(2 * one, abs=2 * MIN_SLEEP_S)


def test_progress_is_reported_with_the_total(tmp_path, recorded, frames):
    calls = []
    replay_file(recorded[0], tmp_path / "p.mcap", progress=lambda n, total: calls.append(
        (n, total)))
    assert calls[-1] == (len(frames), len(frames))
    assert [n for n, _ in calls] == sorted(n for n, _ in calls)


def test_play_to_bus_delivers_every_frame_in_order(frames):
    import can

    channel = "airbrake-diag-test-play"
    special = [frames[0].__class__(frames[-1].t_ns + 1000 * (k + 1), 0x40 if k == 0 else 0x123,
                                   bytes(8) if k == 0 else bytes(2), False, k == 0, k == 1,
                                   "vcan0") for k in range(2)]  # an error and a remote frame
    sent = frames + special
    with can.Bus(interface="virtual", channel=channel) as rx, \
            can.Bus(interface="virtual", channel=channel) as tx:
        fake = FakeClock()
        assert play_to_bus(sent, tx, realtime=True, clock=fake.clock, sleep=fake.sleep) \
            == len(sent)
        got = []
        while (m := rx.recv(timeout=0.5)) is not None:
            got.append(m)
    assert [(m.arbitration_id, bytes(m.data) if not m.is_remote_frame else bytes(m.dlc),
             m.is_extended_id, m.is_error_frame, m.is_remote_frame) for m in got] == [
        (f.arbitration_id, f.data, f.is_extended, f.is_error, f.is_remote) for f in sent]
    assert sum(fake.sleeps) == pytest.approx((sent[-1].t_ns - sent[0].t_ns) * 1e-9,
                                             abs=MIN_SLEEP_S)


# ------------------------------------------------------------------ command line
def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_writes_frame_logs_that_replay_reads(tmp_path, capsys):
    sim_mcap, sim_log = tmp_path / "sim.mcap", tmp_path / "sim.log"
    for out in (sim_mcap, sim_log):
        code, stdout, err = _run(["simulate", "--scenario", "snap_100", "--rate-hz", "250",
                                  "--noise-kpa", "0.5", "--seed", "4", "--out", out], capsys)
        assert code == 0, err
        assert f"wrote {out}" in stdout
    first = sim_log.read_text().splitlines()[0]
    assert first.startswith("(1700000000.000000) vcan0 18FF1011#")
    # the same frames in both files; the MCAP also has the plant truth
    assert list(read_frames(sim_mcap)) == list(read_frames_of_candump(sim_log))
    truth = [json.loads(d) for t, _, d in derived_messages(sim_mcap, exclude=[TOPIC_FRAMES])]
    assert truth and all(set(x) == {"t_ns", "chamber_kpa", "pushrod_mm"} for x in truth)
    assert max(x["chamber_kpa"] for x in truth) > 680.0
    outs = []
    for src in (sim_mcap, sim_log):
        outs.append(tmp_path / f"replay-{src.suffix[1:]}.mcap")
        code, stdout, err = _run(["replay", src, "--out", outs[-1], "--no-progress"], capsys)
        assert code == 0, err
        line = next(ln for ln in stdout.splitlines() if ln.startswith("replay: "))
        assert line.startswith(f"replay: {len(list(read_frames(sim_mcap)))} frames, 3.000 s")
        # the diagnostics stage's account of the healthy log
        assert "faults: none" in stdout
        assert "applications: 1" in stdout and "apply 0.2" in stdout and "(pass)" in stdout
        assert "real time" in line and "residual RMS front_left" in line
        rms = float(line.split("residual RMS front_left ")[1].split(" kPa")[0])
        assert 0.1 < rms < 1.0  # 0.5 kPa sensor noise
    assert derived_messages(outs[0]) == derived_messages(outs[1])
    doctor(sim_mcap)  # the simulator's log, with its truth topics


def read_frames_of_candump(path):
    from airbrake_diag.io.candump import read_candump

    return read_candump(path)


def test_replay_uses_the_vehicle_stored_in_the_log(tmp_path, capsys):
    """A log recorded on another vehicle replays with that vehicle's chambers, not the
    bench default's."""
    cfg = tmp_path / "cfg"
    shutil.copytree(config_dir(), cfg)
    text = (cfg / "vehicle_bench.toml").read_text()
    (cfg / "truck.toml").write_text(text.replace('name = "TAMU', 'name = "Truck, was TAMU')
                                    .replace('id = "front_left"', 'id = "rear_right"')
                                    .replace("source_address = 0x21", "source_address = 0x2C"))
    sim = tmp_path / "truck.mcap"
    assert _run(["simulate", "--scenario", "apply_60", "--rate-hz", "250", "--vehicle",
                 cfg / "truck.toml", "--out", sim], capsys)[0] == 0
    (cfg / "truck.toml").unlink()  # the log alone must be enough
    code, stdout, err = _run(["replay", sim, "--out", tmp_path / "r.mcap"], capsys)
    assert code == 0, err
    assert "vehicle (stored in the log): Truck, was TAMU" in stdout
    assert "residual RMS rear_right" in stdout
    topics = {t for t, _, _ in derived_messages(tmp_path / "r.mcap")}
    assert "/chamber/rear_right" in topics and "/chamber/front_left" not in topics
    # with the bench config the chamber frames are from an unknown source
    code, stdout, err = _run(["replay", sim, "--out", tmp_path / "bench.mcap", "--config",
                              config_dir() / "vehicle_bench.toml"], capsys)
    assert code == 0, err
    events = [json.loads(d) for t, _, d in derived_messages(tmp_path / "bench.mcap")
              if t == "/health/events"]
    assert any(e["kind"] == "unknown_source" for e in events)


def test_replay_to_the_virtual_bus(tmp_path, recorded, frames, capsys):
    import can

    with can.Bus(interface="virtual", channel="airbrake-diag-cli-bus") as rx:
        code, stdout, err = _run(["replay", recorded[1], "--to-bus", "--interface", "virtual",
                                  "--channel", "airbrake-diag-cli-bus"], capsys)
        assert code == 0, err
        got = []
        while (m := rx.recv(timeout=0.5)) is not None:
            got.append(m)
    assert len(got) == len(frames)
    assert f"sent {len(frames)} frames" in stdout


@pytest.mark.parametrize("argv, expected", [
    (["replay", "{tmp}/missing.mcap", "--out", "{tmp}/o.mcap"], "cannot read"),
    (["replay", "{tmp}/cut.mcap", "--out", "{tmp}/o.mcap"], "airbrake-diag recover"),
    (["replay", "{tmp}/junk.log", "--out", "{tmp}/o.mcap"], "not a candump log"),
    (["replay", "{tmp}/cut.mcap"], "--out OUT.mcap is required"),
    (["replay", "{tmp}/cut.mcap", "--out", "{tmp}/cut.mcap"], "overwrite the input"),
])
def test_bad_input_is_exit_2_and_one_line(tmp_path, recorded, capsys, argv, expected):
    data = recorded[0].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:len(data) // 2])
    (tmp_path / "junk.log").write_text("this is not\na candump log\n")
    code, _, err = _run([a.format(tmp=tmp_path) for a in argv], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("airbrake-diag replay: error: "), err
    assert expected in lines[0]
    assert not (tmp_path / "o.mcap").exists()  # refused before an output was created


def test_a_simulated_fault_shows_in_the_replayed_residual(tmp_path, capsys):
    """A restricted valve (half the flow area) in the simulated plant: the fault-free model
    of the replay lags it by tens of kPa; the log says what was simulated."""
    sim = tmp_path / "restricted.mcap"
    code, stdout, err = _run(["simulate", "--scenario", "apply_exhaust_90", "--rate-hz", "250",
                              "--flow-scale", "0.5", "--out", sim], capsys)
    assert code == 0, err
    assert read_metadata(sim)["airbrake-diag"]["faults"] == "flow area x0.5"
    code, stdout, err = _run(["replay", sim, "--out", tmp_path / "r.mcap"], capsys)
    assert code == 0, err
    rms = float(stdout.split("residual RMS front_left ")[1].split(" kPa")[0])
    assert rms > 20.0
    code, _, err = _run(["simulate", "--scenario", "apply_60", "--flow-scale", "0.5",
                         "--fault-chamber", "rear_left", "--out", tmp_path / "x.mcap"], capsys)
    assert code == 2 and "--fault-chamber rear_left: not a chamber" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "x.mcap").exists()
