"""The rule that picks the closed loop's score threshold (benchmarks/score_threshold.py)."""

from __future__ import annotations

import json

import pytest
from _benchmarks import load_benchmark

from mural.closedloop.score import ScoreThreshold, ScoreThresholdError

_module = load_benchmark("score_threshold")
choose, parse_thresholds, work_folder = _module.choose, _module.parse_thresholds, _module.work_folder


def T(text: str) -> ScoreThreshold:
    return ScoreThreshold.parse(text)


def _row(completed: int, collisions: int, runs: int = 10) -> dict:
    return {"dense": {"runs": runs, "completed": completed},
            "hazard": {"runs": 30, "collisions": collisions}}


def test_a_threshold_that_stalls_dense_urban_is_never_chosen() -> None:
    # 0.3 avoids the most hazards but strands the ego in one dense run
    assert choose({T("0.3"): _row(9, 1), T("0.35"): _row(10, 4), T("0.4"): _row(10, 7)}) == T("0.35")


def test_ties_go_to_the_higher_threshold() -> None:
    assert choose({T("0.3"): _row(10, 5), T("0.4"): _row(10, 5)}) == T("0.4")
    # per class: the one that drops more wins the tie
    assert choose({T("0.3"): _row(10, 5), T("0.3,car=0.4"): _row(10, 5)}) == T("0.3,car=0.4")


def test_none_when_every_threshold_stalls() -> None:
    assert choose({T("0.3"): _row(8, 0), T("0.4"): _row(9, 2)}) is None
    assert choose({T("0.4"): {"dense": {"runs": 0}, "hazard": {"runs": 0}}}) is None


def test_thresholds_option_reads_old_lists_and_per_class_specs() -> None:
    assert parse_thresholds(["0.4,0.3"]) == [T("0.3"), T("0.4")]
    assert parse_thresholds(["0.4", "0.3,car=0.4"]) == [T("0.3,car=0.4"), T("0.4")]
    with pytest.raises(ScoreThresholdError, match="CLASS=SCORE"):
        parse_thresholds(["0.3,car=0.4,bus"])


def test_work_folders_of_single_thresholds_keep_their_old_names() -> None:
    # runs recorded before per-class thresholds existed are read back from these
    assert work_folder(T("0.3")) == "thr_0.3"
    assert work_folder(T("0.3,car=0.4")) == "thr_0.3_car0.4"


def test_earlier_rows_join_only_from_the_same_setup(tmp_path) -> None:  # noqa: ANN001
    expect = {"setup": {"checkpoint_sha256": "aaa"}, "method": "mural", "seeds": [2000],
              "still_yaw": "latest", "stop_hold": 0.0, "creep_speed": 0.0}
    rows = {"0.4": _row(10, 6)}
    path = tmp_path / "old.json"
    # a file from before the hold and the creep existed has neither field: it ran without
    old = {k: v for k, v in expect.items() if k not in ("stop_hold", "creep_speed")}
    path.write_text(json.dumps(old | {"thresholds": rows}))
    assert _module.earlier_rows(path, expect) == {T("0.4"): _row(10, 6)}
    with pytest.raises(ValueError, match="creep_speed 0.0, not 2.0"):
        _module.earlier_rows(path, expect | {"creep_speed": 2.0})
