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


def test_latency_table_gives_the_noise_floor_as_a_share_of_the_median() -> None:
    """The least e2e p95 share a predictor could reach on that host, beside the one it did."""
    d = json.loads(COMMITTED.read_text())
    name, r = next(iter(d["resolutions"].items()))
    row = next(line for line in report.latency_section(d) if line.startswith(f"| {name} |"))
    want = r["e2e_noise_floor_p95_ms"] / r["median_e2e_ms"]
    assert row.rstrip(" |").endswith(f"{want:.3f}")
