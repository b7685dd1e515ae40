"""Collision anatomy: the loop's hazard sightings and the timeline read back from a record."""

from __future__ import annotations

import dataclasses

from _blocked_lane import blocked_lane, record
from _shared import one_thread  # noqa: F401 - autouse fixture

from mural.closedloop.anatomy import (
    CONFIRMED_TOO_LATE,
    DETECTED_TOO_LATE,
    NOT_DETECTED,
    STOPPED_LATE,
    _first_run,
    _on_hazard,
    collision_anatomy,
)
from mural.closedloop.loop import DEFAULT_LOOP, HazardTrack
from mural.closedloop.methods import Oracle, parse_oracle
from mural.closedloop.planner import PlannerConfig
from mural.closedloop.report import summarize, tables_markdown, write_report
from mural.closedloop.scenarios import EGO_Y
from mural.closedloop.tracker import TrackerConfig


def test_frames_record_the_returns_on_each_hazard_and_its_true_box() -> None:
    rec = record(blocked_lane(time_limit=6.0), parse_oracle("oracle:50"))
    first = rec["trace"]["frames"][0]
    assert first["hazard_points"][0] > 0
    assert first["hazard_boxes"][0][:2] == [40.0, EGO_Y] and first["boxes"][0][:2] == [40.0, EGO_Y]
    assert rec["metrics"]["hazard_starts"] == [0.0]  # a standing car: there from the start
    reads = [r[0] for r in rec["trace"]["hazard_tracks"]]
    assert len(reads) == len(rec["trace"]["ego"]) and reads[0] == HazardTrack.NONE
    assert reads[-1] == HazardTrack.CONFLICT  # it stopped the ego
    assert HazardTrack.STILL in reads  # before: a standing car, not yet close enough to stop for


def test_a_blind_detector_never_detected_the_car_it_hit() -> None:
    a = collision_anatomy(record(blocked_lane(), Oracle(0.05, min_points=10**9)))
    assert a is not None and a.verdict == NOT_DETECTED
    assert a.visible_at == 0.0 and a.detected_at is None and a.stop_at is None
    assert a.collision_speed == 8.0


def test_a_detection_the_tracker_never_confirms_was_confirmed_too_late() -> None:
    config = dataclasses.replace(DEFAULT_LOOP, tracker=TrackerConfig(min_hits=10**6))
    a = collision_anatomy(record(blocked_lane(), parse_oracle("oracle:50"), config))
    assert a is not None and a.verdict == CONFIRMED_TOO_LATE
    assert a.detected_at == 0.0 and abs(a.delivered_at - 0.05) < 1e-9
    assert a.confirmed_at is None and a.stop_at is None
    assert a.braking_at_delivery < a.left_at_delivery  # 35 m left: a full brake stops in 4.6


def test_a_confirmed_track_the_planner_reads_late_was_stopped_late() -> None:
    short_sighted = dataclasses.replace(DEFAULT_LOOP, planner=PlannerConfig(lookahead=0.5))
    a = collision_anatomy(record(blocked_lane(), parse_oracle("oracle:50"), short_sighted))
    assert a is not None and a.verdict == STOPPED_LATE
    assert a.delivered_at < a.confirmed_at < 1.0 < a.stop_at < a.collision_at
    assert a.braking_at_confirmation < a.left_at_confirmation
    assert a.read_as == HazardTrack.STILL  # a standing car, beyond the planner's lookahead


def test_the_detection_is_the_first_run_of_boxes_the_tracker_would_confirm() -> None:
    def run(found: list[tuple[float, bool]], t_c: float) -> list[float]:
        frames = [{"t_start": t} for t, _ in found]
        return [f["t_start"] for f in _first_run(frames, [f for _, f in found], 2, 0.8, t_c)]

    assert run([(0.0, True), (0.5, False), (1.0, True), (1.2, True)], 3.0) == [1.0, 1.2]
    assert run([(0.0, True), (0.3, False), (0.6, True)], 3.0) == [0.0, 0.6]  # within max_age
    assert run([(0.0, False), (2.0, True)], 2.5) == [2.0]  # alive at the hit
    assert run([(0.0, False), (2.0, True)], 3.0) == []  # died before it


def test_a_box_of_another_kind_of_road_user_is_no_sighting() -> None:
    frame = {"hazard_boxes": [[10.0, 0.0, 7.0, 2.5, 0.0]], "boxes": [[10.5, 0.5, 0.7, 0.7, 0.0]]}
    assert _on_hazard([{**frame, "names": ["pedestrian"]}], 0, False, 2.0) == [False]
    assert _on_hazard([{**frame, "names": ["car"]}], 0, False, 2.0) == [True]  # truck as car
    far = {**frame, "boxes": [[13.0, 0.0, 7.0, 2.5, 0.0]], "names": ["truck"]}
    assert _on_hazard([far], 0, False, 2.0) == [False]


def test_a_car_that_jumps_in_close_ahead_is_detected_too_late() -> None:
    rec = record(blocked_lane(obstacle_x=30.0, time_limit=5.0, appear_gap=8.0),
                 parse_oracle("oracle:50"))
    a = collision_anatomy(rec)
    assert a is not None and a.verdict == DETECTED_TOO_LATE
    start = rec["metrics"]["hazard_starts"][0]
    assert a.started_at == start and start <= a.detected_at < a.delivered_at <= a.stop_at
    assert a.braking_at_delivery >= a.left_at_delivery


def test_no_anatomy_without_a_hazard_collision_or_for_records_made_before_sightings() -> None:
    assert collision_anatomy(record(blocked_lane(time_limit=6.0), parse_oracle("oracle:50"))) is None
    old = record(blocked_lane(), Oracle(0.05, min_points=10**9))
    del old["metrics"]["collision_hazard"]
    assert collision_anatomy(old) is None
    config = dataclasses.replace(DEFAULT_LOOP, planner=PlannerConfig(lookahead=0.5))
    unread = record(blocked_lane(), parse_oracle("oracle:50"), config)
    del unread["trace"]["hazard_tracks"]  # recorded before the loop kept the planner's reading
    a = collision_anatomy(unread)
    assert a is not None and a.verdict == STOPPED_LATE and a.read_as is None


def test_the_report_lists_each_collision_counts_the_verdicts_and_draws_the_chains(
        tmp_path) -> None:  # noqa: ANN001
    recs = [record(blocked_lane(), Oracle(0.05, min_points=10**9)),
            record(blocked_lane(time_limit=6.0), parse_oracle("oracle:50"))]
    recs[0]["metrics"]["method"] = "blind"
    summary = summarize(recs)
    assert [c["method"] for c in summary["collisions"]] == ["blind"]
    text = tables_markdown(summary)
    assert "| blind | blocked | 0 |" in text and f"- blind: 1 {NOT_DETECTED}" in text
    paths = write_report(recs, tmp_path)
    assert paths["collisions"].read_bytes().startswith(b"\x89PNG")
    assert "collisions" not in write_report(recs[1:], tmp_path / "none")
