"""benchmarks/hazard_evidence.py: which results it replays, and its summary by outcome."""

from __future__ import annotations

import dataclasses

from mural.closedloop.loop import DEFAULT_LOOP, HazardTrack, RunTrace
from mural.closedloop.runner import SimSetup, loop_dict
from tests._benchmarks import load_benchmark

evidence = load_benchmark("hazard_evidence")


def test_results_of_another_setup_or_loop_are_refused() -> None:
    setup = SimSetup(checkpoint="a.safetensors", checkpoint_sha256="aaa", vel_sigma=2.0)
    results = {"setup": setup.describe(), "loop": loop_dict(DEFAULT_LOOP)}
    assert evidence.check_setup(results, setup) is None
    other = dataclasses.replace(setup, vel_sigma=1.0)
    assert "detector_vel_sigma" in evidence.check_setup(results, other)
    tracker = dataclasses.replace(DEFAULT_LOOP.tracker, accel_sigma=6.0)
    results["loop"] = loop_dict(dataclasses.replace(DEFAULT_LOOP, tracker=tracker))
    assert "loop settings" in evidence.check_setup(results, setup)


def test_the_reaction_is_the_first_stop_for_the_hazard_from_its_start() -> None:
    trace = RunTrace(ego=[[0.0, 0, 0, 0, 8], [0.5, 0, 0, 0, 8], [1.0, 0, 0, 0, 8], [1.5, 0, 0, 0, 7]],
                     hazard_tracks=[[HazardTrack.CONFLICT], [HazardTrack.STILL],
                                    [HazardTrack.CLEAR], [HazardTrack.CONFLICT]])
    assert evidence.reacted_at(trace, 0, since=0.4) == 1.5  # the stop before the start is another's
    assert evidence.reacted_at(trace, 0, since=2.0) is None


def _run(scenario: str, hit: float | None, reacted: float | None, box: float | None) -> dict:
    summary = {"lag_m": 0.3, "true_toward": 2.0, "box_toward": box, "track_toward": 1.0}
    return {"scenario": scenario, "collision_at": hit, "started_at": 1.0, "reacted_at": reacted,
            "summary": summary}


def test_runs_are_summarized_per_scenario_and_outcome() -> None:
    runs = [_run("merge", 3.0, 2.0, 0.5), _run("merge", None, 1.5, 1.0), _run("merge", None, 1.3, None),
            _run("truck", 4.0, None, 0.0)]
    out = evidence.aggregate(runs)
    assert list(out) == ["merge hit", "merge not hit", "truck hit"]
    assert out["merge not hit"] == {"runs": 2, "reaction_s": 0.4, "never_reacted": 0, "lag_m": 0.3,
                                    "true_toward": 2.0, "box_toward": 1.0, "track_toward": 1.0}
    assert out["truck hit"]["never_reacted"] == 1 and out["truck hit"]["reaction_s"] is None


def test_the_picture_is_drawn_from_the_json_alone(tmp_path) -> None:  # noqa: ANN001
    truth = {"offset": -3.0, "toward": 2.0, "heading_error": None}
    rows = [{"hazard": 0, "time": 1.1 + 0.1 * k, "keyframe_time": 1.0 + 0.1 * k,
             "resolution": "0.400", "truth": truth, "box": {**truth, "heading_error": 5.0} if k else None,
             "score": 0.5, "track": truth if k > 1 else None, "track_hits": 2, "held_still": False}
            for k in range(4)]
    run = {**_run("merge", 1.6, 1.4, 0.5), "seed": 5, "verdict": "tracked in time, stopped late",
           "read_as": None, "rows": rows}
    path = evidence.plot([run], tmp_path / "e.png")
    assert path.exists() and path.stat().st_size > 0
