"""benchmarks/bench_stream.py works end to end on a short run (no timing is asserted: the
figures depend on the machine and its load; what is asserted is that every message arrived)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_stream.py"


@pytest.mark.timeout(120)
def test_bench_stream_runs_and_everything_arrives(tmp_path, capsys):
    sys.path.insert(0, str(BENCH_PATH.parent))
    spec = importlib.util.spec_from_file_location("bench_stream", BENCH_PATH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "bench.json"
    assert bench.main(["--seconds", "0.5", "--clients", "2", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "messages/s over all 2 clients" in text and "p99" in text
    report = json.loads(out.read_text())
    live, sat = report["daemon_like"], report["saturation"]
    # every fault edge reached both clients, and each chamber's samples came at 25 Hz of
    # frame time (the decimator's rate: nothing was lost between publish and the clients)
    assert live["latency"]["edges_received"] == 2 * live["edges_published"]
    assert live["samples_per_chamber_hz_min"] >= 20.0
    assert sat["delivered_per_client"] == [sat["published"]] * 2
    assert report["hub"]["ingress_drops"] == 0 and report["hub"]["client_drops"] == 0
    assert live["latency"]["p99_ms"] > 0 and sat["delivered_per_s_total"] > 0
