"""The detection benchmark runs end to end on its quick matrix and writes its table (no timing
asserts: the figures are the benchmark's output, docs/detection.md)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_detection",
                                                  ROOT / "benchmarks" / "bench_detection.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_detection"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_quick_matrix_writes_the_table(tmp_path):
    bench = _bench()
    out = tmp_path / "detection.md"
    assert bench.main(["--quick", "--jobs", "1", "--out", str(out),
                       "--json", str(tmp_path / "d.json")]) == 0
    text, trucks = out.read_text().split(bench.TRUCKS_BEGIN)
    assert text.startswith("# Detection benchmark")
    targets = [ln for ln in text.splitlines() if ln.startswith("| ") and ln.endswith(" |")
               and ("yes" in ln.split("|")[-2] or "NO" in ln.split("|")[-2])]
    assert len(targets) == 6
    # the quick matrix's faults are found: pushrod, leak and restriction each flagged
    assert "| 50.8 | 1 | 1 |" in text
    assert "| reservoir | 6.0 | 1 | 1 |" in text
    assert "| 0.50 | 1 | 1 |" in text
    # the structurally different trucks: both columns, the leak flagged in each
    assert "## Trucks that are not our model" in trucks and bench.TRUCKS_END in trucks
    assert "| 6.0 | 1 | 1 / 1 |" in trucks
