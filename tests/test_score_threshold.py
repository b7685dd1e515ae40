"""The rule that picks the closed loop's score threshold (benchmarks/score_threshold.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("score_threshold", REPO / "benchmarks" / "score_threshold.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["score_threshold"] = module
    spec.loader.exec_module(module)
    return module


choose = _load().choose


def _row(completed: int, collisions: int, runs: int = 10) -> dict:
    return {"dense": {"runs": runs, "completed": completed},
            "hazard": {"runs": 30, "collisions": collisions}}


def test_a_threshold_that_stalls_dense_urban_is_never_chosen() -> None:
    # 0.3 avoids the most hazards but strands the ego in one dense run
    assert choose({0.3: _row(9, 1), 0.35: _row(10, 4), 0.4: _row(10, 7)}) == 0.35


def test_ties_go_to_the_higher_threshold() -> None:
    assert choose({0.3: _row(10, 5), 0.4: _row(10, 5)}) == 0.4


def test_none_when_every_threshold_stalls() -> None:
    assert choose({0.3: _row(8, 0), 0.4: _row(9, 2)}) is None
    assert choose({0.4: {"dense": {"runs": 0}, "hazard": {"runs": 0}}}) is None
