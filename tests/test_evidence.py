"""Hazard evidence: the loop's observer hook and what the evidence log reads of a hazard."""

from __future__ import annotations

import math

from _blocked_lane import blocked_lane
from _shared import one_thread  # noqa: F401 - autouse fixture

from mural.closedloop.evidence import (
    EvidenceLog,
    HazardEvidence,
    Reading,
    reading,
    summarize,
)
from mural.closedloop.loop import ClosedLoop, run_closed_loop
from mural.closedloop.methods import Oracle, parse_oracle
from mural.closedloop.route import Route


def test_the_observer_sees_each_delivery_after_the_tracker_and_changes_nothing() -> None:
    seen: list[tuple[float, float, int]] = []

    def watch(loop: ClosedLoop, t: float, obs: object) -> None:
        seen.append((t, obs.time, len(loop.tracker.tracks)))  # type: ignore[attr-defined]

    plain, plain_trace = run_closed_loop(blocked_lane(), parse_oracle("oracle:50"))
    watched, trace = run_closed_loop(blocked_lane(), parse_oracle("oracle:50"), observer=watch)
    assert watched.collided == plain.collided and watched.completion_time == plain.completion_time
    assert trace.ego == plain_trace.ego
    assert [round(t, 6) for t, _, _ in seen] == [round(f.t_done, 6) for f in trace.frames]
    assert all(t > kt for t, kt, _ in seen)  # delivered after the keyframe, by the latency
    assert seen[0][2] == 1  # the first box already started its track


def test_reading_is_the_offset_from_the_route_and_the_speed_towards_it() -> None:
    route = Route.straight(0.0, 0.0, 0.0, 100.0)
    right = reading(route, 10.0, -3.0, 1.0, 2.0, math.pi / 2, true_yaw=math.pi / 2)
    assert right == Reading(-3.0, 2.0, 0.0)  # right of the route, moving left: towards it
    left = reading(route, 10.0, 3.0, 0.0, 2.0, -math.pi / 2, true_yaw=math.pi / 2)
    assert left.offset == 3.0 and left.toward == -2.0 and left.heading_error == 180.0


def test_the_log_reads_a_car_jumping_into_the_lane_from_true_boxes() -> None:
    log = EvidenceLog()
    metrics, _ = run_closed_loop(blocked_lane(appear_gap=30.0), Oracle(0.05, min_points=1),
                                 observer=log)
    start = metrics.hazard_starts[0]
    assert start is not None and start > 0
    before = [r for r in log.rows if r.keyframe_time < start]
    assert before and all(abs(r.truth.offset + 10.0) < 1e-6 for r in before)
    boxed = [r for r in log.rows if r.box is not None]
    assert boxed, "the oracle boxed the car"
    for r in boxed:  # an oracle's box is the truth of its keyframe
        assert abs(r.box.offset - r.truth.offset) < 1e-6 and r.box.heading_error == 0.0
    tracked = [r for r in log.rows if r.track is not None]
    assert tracked and all(r.track_hits >= 2 for r in tracked)  # confirmed tracks only
    assert tracked[-1].held_still  # in the lane it stands: the planner holds it still


def _row(t: float, box: Reading | None, truth: Reading, hazard: int = 0) -> HazardEvidence:
    return HazardEvidence(hazard, t + 0.1, t, "0.250", truth, box, 0.5 if box else None, None,
                          None, None)


def test_summary_windows_rows_and_counts_turned_boxes_and_lag() -> None:
    truth = Reading(-3.0, 2.0)
    rows = [_row(0.0, Reading(-3.5, 0.5, 10.0), truth),
            _row(0.2, Reading(-3.0, -1.0, 170.0), truth),
            _row(0.4, None, truth),
            _row(0.2, Reading(0.0, 0.0, 0.0), truth, hazard=1),  # another hazard
            _row(0.9, Reading(-3.0, 2.0, 0.0), truth)]  # delivered after the window
    s = summarize(rows, hazard=0, since=0.0, until=0.6)
    assert (s.results, s.boxed, s.flipped) == (3, 2, 1)
    assert s.lag_m == 0.25 and s.box_toward == -0.25 and s.true_toward == 2.0
    assert s.track_toward is None and s.held_still == 0
    assert summarize(rows, hazard=0, since=0.1, until=0.6).results == 2
