"""Per-class detection score thresholds of the closed loop (mural.closedloop.score)."""

from __future__ import annotations

import numpy as np
import pytest

from mural.closedloop.score import ScoreThreshold, ScoreThresholdError


def test_parse_reads_one_score_or_a_default_with_per_class_scores() -> None:
    assert ScoreThreshold.parse("0.4") == ScoreThreshold.parse(0.4) == ScoreThreshold(0.4)
    t = ScoreThreshold.parse(" 0.3, truck=0.35 ,car=0.4")
    assert t.default == 0.3 and t.per_class == (("car", 0.4), ("truck", 0.35))
    assert t == ScoreThreshold.parse("0.3,car=0.4,truck=0.35")  # the order given does not count
    assert ScoreThreshold.parse(t) is t


@pytest.mark.parametrize(("text", "match"), [
    ("high", "expected a score"), ("1.5", r"in \[0, 1\]"), ("0.3,car", "CLASS=SCORE"),
    ("0.3,=0.4", "CLASS=SCORE"), ("0.3,car=0.4,car=0.5", "given twice"),
    ("0.3,car=-1", "'car'.*in \\[0, 1\\]"), ("nan", r"in \[0, 1\]")])
def test_bad_text_says_what_is_wrong(text: str, match: str) -> None:
    with pytest.raises(ScoreThresholdError, match=match):
        ScoreThreshold.parse(text)


def test_keep_uses_each_class_bar_and_the_default_for_the_rest() -> None:
    t = ScoreThreshold.parse("0.3,car=0.4")
    keep = t.keep(["car", "car", "truck", "pedestrian"], np.array([0.35, 0.4, 0.35, 0.29]))
    assert keep.tolist() == [False, True, True, False]
    assert t.keep([], np.zeros(0)).tolist() == []


def test_a_single_threshold_describes_as_the_number_old_run_records_hold() -> None:
    assert ScoreThreshold(0.4).describe() == 0.4 and str(ScoreThreshold(0.4)) == "0.4"
    assert ScoreThreshold.parse("0.3,car=0.4").describe() == "0.3,car=0.4"
    t = ScoreThreshold.parse("0.3,truck=0.5,car=0.4")
    assert ScoreThreshold.parse(t.describe()) == t  # the record reads back as the same


def test_unknown_class_names_are_refused_with_the_detector_classes() -> None:
    t = ScoreThreshold.parse("0.3,cars=0.4")
    with pytest.raises(ScoreThresholdError, match="cars.*car, truck"):
        t.check_classes(["car", "truck"])
    ScoreThreshold.parse("0.3,car=0.4").check_classes(["car", "truck"])


def test_strictness_orders_by_default_then_per_class_values() -> None:
    order = sorted((ScoreThreshold.parse(s) for s in ("0.4", "0.3,car=0.4", "0.3")),
                   key=ScoreThreshold.strictness)
    assert [str(t) for t in order] == ["0.3", "0.3,car=0.4", "0.4"]


def test_runtime_method_drops_each_class_below_its_own_bar() -> None:
    from types import SimpleNamespace

    from mural.closedloop.methods import DetectionJob, RuntimeMethod

    dets = SimpleNamespace(boxes=np.zeros((3, 9)), scores=np.array([0.35, 0.35, 0.5]),
                           labels=np.array([0, 1, 0]), class_names=["car", "truck"])
    result = SimpleNamespace(detections=dets, resolution=None, latency=0.1, deadline_met=True,
                             reason="")
    detector = SimpleNamespace(detect=lambda *a, **k: result, warm_up=lambda cloud: None)
    keyframe = SimpleNamespace(cloud=None, time=0.0, pose=np.eye(4))
    job = DetectionJob(keyframe, 0.2, np.zeros((0, 9)), [], np.zeros(0))
    out = RuntimeMethod(detector, "mural", ScoreThreshold.parse("0.3,car=0.4")).run(job)
    assert out.names == ["truck", "car"] and out.scores.tolist() == [0.35, 0.5]


def test_a_run_recorded_at_one_score_answers_the_same_threshold_and_no_other() -> None:
    import dataclasses

    from mural.closedloop.loop import DEFAULT_LOOP
    from mural.closedloop.runner import RECORD_VERSION, SimSetup, loop_dict, stale_reason
    from mural.closedloop.scenarios import scenario_sha256

    digest = scenario_sha256("truck", 0)
    setup = SimSetup(checkpoint="a.safetensors", checkpoint_sha256="aaa", score_threshold=0.4)
    # written before per-class thresholds: the plain number
    rec = {"version": RECORD_VERSION, "setup": setup.describe() | {"score_threshold": 0.4},
           "scenario_sha256": digest, "loop": loop_dict(DEFAULT_LOOP)}
    assert stale_reason(rec, setup, DEFAULT_LOOP, "mural", digest) is None
    per_class = dataclasses.replace(setup, score_threshold=ScoreThreshold.parse("0.4,car=0.5"))
    assert "score_threshold 0.4, not '0.4,car=0.5'" in stale_reason(rec, per_class, DEFAULT_LOOP,
                                                                   "mural", digest)
