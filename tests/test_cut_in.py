"""benchmarks/cut_in.py's summary: read delay, lag, flipped and missed shares per resolution."""

from __future__ import annotations

import math

import pytest

from tests._benchmarks import load_benchmark

cut_in = load_benchmark("cut_in")
LANE1 = cut_in.LANE1_Y


def _row(t: float, y: float, det: dict | None) -> dict:
    return {"t": t, "y": y, "yaw": 0.7, "det": {"0.400": det}}


def test_summary_reads_the_cut_when_a_detection_leaves_the_lane() -> None:
    on_time = {"seed": 0, "frames": [
        _row(1.0, LANE1 + 0.1, {"y": LANE1, "yaw": 0.7 + math.pi, "vy": 0.0, "score": 0.5}),
        _row(1.1, LANE1 + 0.4, None),
        _row(1.2, LANE1 + 0.7, {"y": LANE1 + cut_in.READ_SHIFT, "yaw": 0.6, "vy": 1.5, "score": 0.6}),
        _row(1.3, LANE1 + 1.0, {"y": LANE1 + 0.9, "yaw": 0.7, "vy": 2.0, "score": 0.7}),
    ]}
    never = {"seed": 1, "frames": [
        _row(2.0, LANE1 + 0.1, {"y": LANE1, "yaw": 0.7, "vy": 0.0, "score": 0.5}),
        _row(2.5, LANE1 + 1.5, {"y": LANE1 + 0.2, "yaw": 0.7, "vy": 0.0, "score": 0.5}),
    ]}
    s = cut_in.summarize([on_time, never, {"seed": 2, "frames": []}], "0.400")
    # seed 0 read 0.2 s after the cut began; seed 1 never, counted as its whole cut (0.5 s)
    assert s["read_delay_s"] == pytest.approx([0.2, 0.5])
    assert s["median_read_delay_s"] == pytest.approx(0.35)
    assert s["flipped"] == pytest.approx(1 / 5)  # one of five detections turned back
    assert s["missed"] == pytest.approx(1 / 6)  # one of six cut keyframes without one
    # lags: 0.1, 0.2, 0.1, 0.1, 1.3 -> median 0.1
    assert s["lag_m"] == pytest.approx(0.1)
    assert cut_in.summarize([], "0.400")["median_read_delay_s"] is None
