"""benchmarks/cut_in_speed.py: the ego's speed at the cut and the per-method summary."""

from __future__ import annotations

import math

from mural.closedloop.loop import RunTrace
from tests._benchmarks import load_benchmark

cut_in_speed = load_benchmark("cut_in_speed")


def test_speed_at_interpolates_the_ego_trace_and_is_none_before_any_cut() -> None:
    trace = RunTrace(ego=[[0.0, 0.0, 0.0, 0.0, 8.0], [1.0, 8.0, 0.0, 0.0, 6.0]])
    assert cut_in_speed.speed_at(trace, 0.5) == 7.0
    assert cut_in_speed.speed_at(trace, math.inf) is None


def test_summary_counts_collisions_and_full_speed_and_skips_runs_without_a_cut() -> None:
    runs = [
        {"method": "mural", "seed": 0, "speed_at_cut_mps": 8.0, "at_full_speed": True, "collided": True},
        {"method": "mural", "seed": 1, "speed_at_cut_mps": 6.0, "at_full_speed": False, "collided": False},
        {"method": "mural", "seed": 2, "speed_at_cut_mps": None, "at_full_speed": False, "collided": False},
        {"method": "fixed:0.5", "seed": 0, "speed_at_cut_mps": 4.0, "at_full_speed": False, "collided": False},
    ]
    s = cut_in_speed.summarize(runs, ["mural", "fixed:0.5"])
    assert s["mural"] == {"runs": 3, "collisions": 1, "median_speed_at_cut_mps": 7.0, "at_full_speed": 1}
    assert s["fixed:0.5"]["median_speed_at_cut_mps"] == 4.0 and s["fixed:0.5"]["collisions"] == 0
