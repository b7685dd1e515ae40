"""benchmarks/report.py: the latency section says how calibration passes were merged."""

from __future__ import annotations

import json
from pathlib import Path

from _benchmarks import load_benchmark

from mural.anytime.calibrate import PASS_MERGE

report = load_benchmark("report")
COMMITTED = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "latency.json"


def test_latency_section_names_the_pass_merge_of_its_file() -> None:
    d = json.loads(COMMITTED.read_text())
    d["calibration"].pop("pass_merge", None)
    old = "\n".join(report.latency_section(d))
    assert "PFE and sparse: the first pass's" in old
    d["calibration"]["pass_merge"] = PASS_MERGE
    new = "\n".join(report.latency_section(d))
    assert PASS_MERGE in new and "the first pass's" not in new
