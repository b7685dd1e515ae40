"""Closed-loop driving: vehicle, tracker, planner, collisions, deadlines, latency, determinism,
the latency-sensitivity of the hazards, the CLI and the report."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from typing import Any

import numpy as np
import pytest
from _blocked_lane import blocked_lane, record
from _shared import one_thread  # noqa: F401 - autouse fixture

from mural.closedloop.cli import add_sim_parser
from mural.closedloop.collision import overlapping
from mural.closedloop.loop import DEFAULT_LOOP, DeadlineMap, run_closed_loop
from mural.closedloop.methods import (
    MethodError,
    Oracle,
    build_method,
    device_factor_for,
    parse_oracle,
)
from mural.closedloop.motion import Scripted
from mural.closedloop.planner import PlannerConfig, plan
from mural.closedloop.report import summarize, write_report
from mural.closedloop.route import Route
from mural.closedloop.scenarios import EGO_Y, Scenario, ScenarioError, build_scenario
from mural.closedloop.sensing import Sensing
from mural.closedloop.tracker import ClassNoise, Observation, Tracker, TrackerConfig, TrackView
from mural.closedloop.vehicle import (
    DEFAULT_PARAMS,
    VehicleState,
    centre,
    from_centre,
    sensor_pose,
    step,
)
from mural.data.sim.world import CLASS_MEAN_SIZE

# ---------------------------------------------------------------- helpers


def first_time(trace, reason: str) -> float:  # noqa: ANN001
    return next(e[0] for e, c in zip(trace.ego, trace.commands, strict=True) if c == reason)


# ---------------------------------------------------------------- vehicle


def test_bicycle_straight_line_and_stop_at_zero() -> None:
    s = VehicleState(0.0, 0.0, 0.3, 5.0)
    for _ in range(100):
        s = step(s, 0.0, 0.0, 0.01)
    assert math.isclose(s.x, 5.0 * math.cos(0.3), abs_tol=1e-9)
    assert math.isclose(s.y, 5.0 * math.sin(0.3), abs_tol=1e-9)
    # braking to a stop covers v^2 / 2a and never reverses
    s = VehicleState(0.0, 0.0, 0.0, 4.0)
    for _ in range(300):
        s = step(s, -2.0, 0.0, 0.01)
    assert s.v == 0.0 and math.isclose(s.x, 4.0**2 / (2 * 2.0), rel_tol=1e-9)


def test_bicycle_constant_steer_drives_a_circle() -> None:
    delta = 0.2
    radius = DEFAULT_PARAMS.wheelbase / math.tan(delta)
    s = VehicleState(0.0, 0.0, 0.0, 6.0)
    dists = []
    for _ in range(2000):
        s = step(s, 0.0, delta, 0.01)
        dists.append(math.hypot(s.x, s.y - radius))  # the circle's centre is to the left
    assert np.allclose(dists, radius, atol=1e-9)
    travelled = 6.0 * 20.0
    assert math.isclose((s.yaw - travelled / radius + math.pi) % (2 * math.pi) - math.pi, 0.0,
                        abs_tol=1e-9)


def test_sensor_pose_is_at_the_footprint_centre() -> None:
    s = from_centre(10.0, -2.0, 0.5, 3.0)
    assert np.allclose(centre(s), (10.0, -2.0))
    pose = sensor_pose(s)
    assert np.allclose(pose[:3, 3], (10.0, -2.0, DEFAULT_PARAMS.sensor_height))


# ---------------------------------------------------------------- tracker


def test_tracker_keeps_one_track_and_predicts() -> None:
    rng = np.random.default_rng(0)
    tr = Tracker(TrackerConfig(use_velocity=False))
    v = np.array([3.0, 1.0])
    for k in range(25):
        t = 0.1 * k
        xy = np.array([5.0, -2.0]) + v * t + rng.normal(0, 0.1, 2)
        box = np.array([[*xy, 0.0, 4.5, 1.9, 1.7, 0.3, np.nan, np.nan]])
        tr.update(Observation(box, ["car"], np.ones(1), t))
    assert len(tr.tracks) == 1
    (view,) = tr.confirmed(3.0)  # 0.6 s after the last update
    truth = np.array([5.0, -2.0]) + v * 3.0
    assert np.hypot(view.x - truth[0], view.y - truth[1]) < 0.4
    assert np.allclose((view.vx, view.vy), v, atol=0.3)


def test_tracker_weighs_detector_velocity_by_the_observations_noise() -> None:
    """A detector that reports near-zero velocity for a crossing truck (as the small reference
    models do): trusted at 0.1 m/s the track stays still; at the detector's measured noise
    the positions win and the track's velocity approaches the truth."""
    v = np.array([0.0, 6.0])
    est = {}
    for sigma in (0.1, 3.6):
        tr = Tracker(TrackerConfig())
        for k in range(6):
            t = 0.15 * k
            xy = np.array([10.0, -12.0]) + v * t
            box = np.array([[*xy, 0.0, 7.0, 2.5, 3.0, 1.57, 0.0, 0.0]])
            tr.update(Observation(box, ["truck"], np.ones(1), t, vel_sigma=sigma))
        (view,) = tr.confirmed(0.75)
        est[sigma] = view.vy
    assert est[0.1] < 0.5 and est[3.6] > 3.0
    # per class: the truck's box gets the truck's noise, whatever the other classes' are
    per_class = ClassNoise(0.1, (("truck", 3.6), ("bus", 0.1)))
    tr = Tracker(TrackerConfig())
    for k in range(6):
        xy = np.array([10.0, -12.0]) + v * 0.15 * k
        box = np.array([[*xy, 0.0, 7.0, 2.5, 3.0, 1.57, 0.0, 0.0]])
        tr.update(Observation(box, ["truck"], np.ones(1), 0.15 * k, vel_sigma=per_class))
    assert math.isclose(tr.confirmed(0.75)[0].vy, est[3.6])
    assert per_class.of("car") == 0.1 and per_class.describe()["per_class"]["truck"] == 3.6


def test_along_only_velocity_leaves_motion_across_the_heading_to_the_positions() -> None:
    """A truck crossing the ego's heading that the detector reports as still (its velocity
    across reads zero) while its along-heading velocity reads right: measured along the
    heading only, the crossing comes from the positions; the along component is still used."""
    v = np.array([1.0, 6.0])
    reads = {}
    for along_only in (False, True):
        tr = Tracker(TrackerConfig(velocity_along_only=along_only))
        for k in range(6):
            t = 0.15 * k
            xy = np.array([10.0, -12.0]) + v * t
            box = np.array([[*xy, 0.0, 7.0, 2.5, 3.0, 1.57, 1.0, 0.0]])  # vy read as 0
            tr.update(Observation(box, ["truck"], np.ones(1), t, vel_sigma=0.5, heading=0.0))
        (view,) = tr.confirmed(0.75)
        reads[along_only] = (view.vx, view.vy)
    assert reads[False][1] < 1.0  # the zero across, trusted at 0.5 m/s, holds the track back
    assert reads[True][1] > 4.0 and abs(reads[True][0] - 1.0) < 0.3
    # along another heading the roles turn: x is across, its velocity comes from positions
    tr = Tracker(TrackerConfig(velocity_along_only=True))
    box = np.array([[0.0, 0.0, 0.0, 4.5, 1.9, 1.7, 0.0, 2.0, 3.0]])
    tr.update(Observation(box, ["car"], np.ones(1), 0.0, heading=math.pi / 2))
    assert np.allclose(tr.tracks[0].x[2:], [0.0, 3.0])  # only the along-heading part kept
    # without a heading the observation measures both axes as before
    tr = Tracker(TrackerConfig(velocity_along_only=True))
    tr.update(Observation(box, ["car"], np.ones(1), 0.0))
    assert np.allclose(tr.tracks[0].x[2:], [2.0, 3.0])


def test_velocity_sigma_per_class_keeps_each_class_with_an_error_and_the_mean_for_others(
        monkeypatch) -> None:  # noqa: ANN001
    from types import SimpleNamespace

    import mural.data.sim
    import mural.eval.evaluate
    from mural.closedloop.methods import velocity_sigma

    def cls(name: str, vel: float) -> SimpleNamespace:
        return SimpleNamespace(name=name, tp=SimpleNamespace(vel=vel))

    metrics = SimpleNamespace(tp=SimpleNamespace(vel=2.5),
                              classes=(cls("pedestrian", 0.9), cls("bus", 6.7),
                                       cls("barrier", math.nan)))
    monkeypatch.setattr(mural.data.sim, "recipe_frames", lambda *a: [])
    monkeypatch.setattr(mural.eval.evaluate, "evaluate_model",
                        lambda *a: SimpleNamespace(metrics=metrics))
    model = SimpleNamespace(resolutions=[SimpleNamespace(synthesized=False, pillar_size=0.25)])
    assert velocity_sigma(model) == 2.5
    noise = velocity_sigma(model, per_class=True)
    assert noise.of("pedestrian") == 0.9 and noise.of("bus") == 6.7 and noise.of("barrier") == 2.5


def test_score_noise_lets_a_weak_box_pull_a_track_less_than_a_confident_one() -> None:
    """With ``score_noise`` a box's pull on its track grows with its score; without it the
    score does not matter."""
    def pulled(score: float, score_noise: bool, ref: float = 0.0, before: float = 0.8) -> float:
        tr = Tracker(TrackerConfig(use_velocity=False, score_noise=score_noise,
                                   score_noise_ref=ref))
        still = np.array([[0.0, 0.0, 0.0, 4.5, 1.9, 1.7, 0.0, np.nan, np.nan]])
        for k in range(5):
            tr.update(Observation(still, ["car"], np.array([before]), 0.1 * k))
        off = still.copy()
        off[0, 1] = 1.0
        tr.update(Observation(off, ["car"], np.array([score]), 0.5))
        return float(tr.tracks[0].x[1])

    assert pulled(0.3, True) < pulled(0.9, True) - 0.1
    assert math.isclose(pulled(0.3, False), pulled(0.9, False))
    # boxes scoring the reference score get the plain filter's noise
    assert math.isclose(pulled(0.6, True, ref=0.6, before=0.6), pulled(0.6, False, before=0.6))
    assert pulled(0.3, True, ref=0.6) < pulled(0.6, True, ref=0.6) < pulled(0.9, True, ref=0.6)
    # positions only: a confident box's velocity keeps the detector's measured noise
    def vel_pull(velocity: bool) -> float:
        tr = Tracker(TrackerConfig(score_noise=True, score_noise_velocity=velocity))
        box = np.array([[0.0, 0.0, 0.0, 4.5, 1.9, 1.7, 0.0, 0.0, 0.0]])
        tr.update(Observation(box, ["car"], np.array([0.9]), 0.0, vel_sigma=2.0))
        box[0, 7] = 4.0
        tr.update(Observation(box, ["car"], np.array([0.9]), 0.1, vel_sigma=2.0))
        return float(tr.tracks[0].x[2])

    assert vel_pull(True) > vel_pull(False) + 0.5
    with pytest.raises(ValueError, match="score_noise_floor"):
        TrackerConfig(score_noise_floor=0.0)


def test_tracker_confirms_after_min_hits_and_drops_stale_tracks() -> None:
    tr = Tracker(TrackerConfig(min_hits=2, max_age=0.5))
    box = np.array([[0.0, 0.0, 0.0, 0.7, 0.7, 1.7, 0.0, 0.0, 0.0]])
    tr.update(Observation(box, ["pedestrian"], np.ones(1), 0.0))
    assert tr.confirmed(0.0) == []
    tr.update(Observation(box, ["pedestrian"], np.ones(1), 0.1))
    assert len(tr.confirmed(0.1)) == 1
    tr.update(Observation(np.zeros((0, 9)), [], np.zeros(0), 0.7))
    assert tr.tracks == []


def test_tentative_boxes_confirm_a_track_but_never_start_one_or_change_its_class() -> None:
    """ByteTrack's second stage: a pedestrian read once with confidence and then under the
    threshold (as the drive model reads one stepping out at 0.4 m) is confirmed by the weak
    boxes; weak boxes alone start nothing, and a weak box of another class keeps the class."""
    tr = Tracker(TrackerConfig(min_hits=2))
    ped = np.array([[20.0, -5.0, 0.0, 0.7, 0.7, 1.7, 0.0, 0.0, 1.5]])
    weak_bike = ped.copy()
    weak_bike[0, 1] += 0.2
    weak_bike[0, 3:7] = (1.8, 0.6, 1.5, 1.2)
    elsewhere = np.array([[5.0, 8.0, 0.0, 0.7, 0.7, 1.7, 0.0, 0.0, 0.0]])
    tr.update(Observation(ped, ["pedestrian"], np.ones(1), 0.0))
    tr.update(Observation(np.zeros((0, 9)), [], np.zeros(0), 0.15,
                          tentative=np.vstack([weak_bike, elsewhere])))
    (view,) = tr.confirmed(0.15)
    assert view.name == "pedestrian" and view.hits == 2
    assert (view.length, view.yaw) == (pytest.approx(0.7), 0.0)
    assert abs(view.y - (-4.8)) < 0.2 and len(tr.tracks) == 1
    # without the weak box the same track stays unconfirmed
    lone = Tracker(TrackerConfig(min_hits=2))
    lone.update(Observation(ped, ["pedestrian"], np.ones(1), 0.0))
    lone.update(Observation(np.zeros((0, 9)), [], np.zeros(0), 0.15))
    assert lone.confirmed(0.15) == []


def test_with_confirms_only_weak_boxes_update_unconfirmed_tracks_alone() -> None:
    ped = np.array([[20.0, -5.0, 0.0, 0.7, 0.7, 1.7, 0.0, 0.0, 0.0]])
    hits = {}
    for only in (False, True):
        tr = Tracker(TrackerConfig(min_hits=2, tentative_confirms_only=only))
        tr.update(Observation(ped, ["pedestrian"], np.ones(1), 0.0))
        for k in range(1, 4):  # one weak box confirms; later weak ones count only without the rule
            tr.update(Observation(np.zeros((0, 9)), [], np.zeros(0), 0.15 * k, tentative=ped))
        hits[only] = tr.tracks[0].hits
    assert hits == {False: 4, True: 2}


def test_confident_boxes_take_their_tracks_before_tentative_ones() -> None:
    """Tracks at x = 0 and 3.5, a confident box at 1.0 and a weak one at 0.2: one assignment
    over both would give the weak box the first track and the confident one the second; in
    two stages the confident box takes its nearest track, and the weak one has none left in
    its gate."""
    tr = Tracker(TrackerConfig(min_hits=1, gate=3.0))
    a = np.array([[0.0, 0.0, 0.0, 4.5, 1.9, 1.7, 0.0, 0.0, 0.0]])
    b = a.copy()
    b[0, 0] = 3.5
    tr.update(Observation(np.vstack([a, b]), ["car", "car"], np.ones(2), 0.0))
    confident, weak = a.copy(), a.copy()
    confident[0, 0], weak[0, 0] = 1.0, 0.2
    tr.update(Observation(confident, ["car"], np.ones(1), 0.1, tentative=weak))
    first, second = sorted(tr.tracks, key=lambda t: t.uid)
    assert first.hits == 2 and 0.2 < first.x[0] < 1.0
    assert second.hits == 1 and second.x[0] == pytest.approx(3.5)


def test_a_tentative_box_needs_the_tighter_gate_and_leaves_the_velocity_to_positions() -> None:
    """A weak box 1.5 m from a parked car's track (inside the confident gate, outside the
    tentative one) leaves it alone; one 0.5 m off moves it, but its own velocity of 5 m/s
    towards the lane is not read."""
    cfg = TrackerConfig(min_hits=1, gate=3.0, tentative_gate=1.0)
    car = np.array([[10.0, -6.0, 0.0, 4.5, 1.9, 1.7, 0.0, 0.0, 0.0]])
    for offset, moved in ((1.5, False), (0.5, True)):
        tr = Tracker(cfg)
        tr.update(Observation(car, ["car"], np.ones(1), 0.0))
        weak = car.copy()
        weak[0, 1] += offset
        weak[0, 8] = 5.0
        tr.update(Observation(np.zeros((0, 9)), [], np.zeros(0), 0.1, tentative=weak))
        (track,) = tr.tracks
        assert track.hits == (2 if moved else 1) and bool(track.x[1] > -6.0 + 1e-6) == moved
        assert track.x[3] < 2.0  # positions alone: 0.5 m in 0.1 s against a 5 m/s box


def test_runtime_method_passes_boxes_between_the_association_score_and_the_threshold() -> None:
    from types import SimpleNamespace

    from mural.closedloop.methods import DetectionJob, RuntimeMethod
    from mural.closedloop.score import ScoreThreshold

    boxes = np.arange(27, dtype=np.float64).reshape(3, 9)
    dets = SimpleNamespace(boxes=boxes, scores=np.array([0.5, 0.2, 0.05]),
                           labels=np.array([0, 0, 0]), class_names=["car"])
    result = SimpleNamespace(detections=dets, resolution=None, latency=0.1, deadline_met=True,
                             reason="")
    detector = SimpleNamespace(detect=lambda *a, **k: result, warm_up=lambda cloud: None)
    job = DetectionJob(SimpleNamespace(cloud=None, time=0.0, pose=np.eye(4)), 0.2,
                       np.zeros((0, 9)), [], np.zeros(0))
    out = RuntimeMethod(detector, "mural", ScoreThreshold(0.3), association_score=0.1).run(job)
    assert out.scores.tolist() == [0.5] and out.tentative.tolist() == [boxes[1].tolist()]
    off = RuntimeMethod(detector, "mural", ScoreThreshold(0.3)).run(job)
    assert off.tentative.shape == (0, 9)
    with pytest.raises(MethodError, match="association score"):
        build_method("mural", object(), object(), association_score=1.5)


def test_track_speed_sigma_shrinks_with_updates() -> None:
    tr = Tracker(TrackerConfig(min_hits=1))
    box = np.array([[10.0, -5.0, 0.0, 5.5, 2.1, 2.6, 0.0, 0.0, 0.0]])
    sigmas = []
    for k in range(8):
        tr.update(Observation(box, ["truck"], np.ones(1), 0.15 * k, vel_sigma=2.5))
        sigmas.append(tr.confirmed(0.15 * k)[0].speed_sigma)
    assert sigmas[0] == pytest.approx(2.5) and sigmas[-1] < 0.5 * sigmas[0]
    assert all(a >= b for a, b in zip(sigmas, sigmas[1:], strict=False))


# ---------------------------------------------------------------- planner


def _car(x: float, y: float, vx: float = 0.0, vy: float = 0.0, length: float = 4.6,
         width: float = 1.9, yaw: float = 0.0, speed_sigma: float = 0.0,
         name: str = "car", hits: int = 20, uid: int = 0) -> TrackView:
    return TrackView(uid, x, y, vx, vy, length, width, yaw, name, speed_sigma, hits)


def test_planner_stops_for_the_corridor_not_beside_it() -> None:
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    ahead = plan(ego, route, [_car(15.0, EGO_Y)], 8.0)
    assert ahead.reason == "stop" and ahead.accel < 0
    beside = plan(ego, route, [_car(15.0, EGO_Y + 3.5)], 8.0)  # the oncoming lane
    assert beside.reason == "cruise" and beside.accel == 0.0
    slow = dataclasses.replace(ego, v=4.0)
    assert plan(slow, route, [_car(25.0, EGO_Y + 3.5)], 8.0).accel > 0
    # one that will cross into the corridor is a conflict before it gets there
    crossing = plan(ego, route, [_car(14.0, EGO_Y - 6.0, vy=4.0)], 8.0)
    assert plan(ego, route, [_car(14.0, EGO_Y - 6.0)], 8.0).reason == "cruise"
    assert crossing.reason == "stop"
    # the tracks a stop is for: the standing car and the crossing one alike, not the one beside
    both = plan(ego, route, [_car(15.0, EGO_Y, uid=1), _car(14.0, EGO_Y - 6.0, vy=4.0, uid=2),
                             _car(15.0, EGO_Y + 3.5, uid=3)], 8.0)
    assert both.stopping_uids == (1, 2) and both.conflict_uids == (2,)  # a hold: moving only
    assert beside.stopping_uids == ()


def test_planner_holds_slow_tracks_still() -> None:
    """A parked car beside the corridor whose track drifts at 0.4 m/s toward it (detection
    jitter) is not extrapolated into it; the same car at 2 m/s is a conflict."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    assert plan(ego, route, [_car(12.0, EGO_Y - 3.0, vy=0.4)], 8.0).reason == "cruise"
    assert plan(ego, route, [_car(12.0, EGO_Y - 3.0, vy=2.0)], 8.0).reason == "stop"


def test_planner_ignores_a_still_box_beside_the_ego_but_not_one_ahead_or_moving() -> None:
    """A van in the next lane whose box a yaw error turns into the corridor: beside the ego
    (near end behind the front bumper) it does not stop it; ahead of the bumper, moving, or
    centred in the corridor, it does."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 2.0)
    van = dict(length=5.5, width=2.1, yaw=0.8)
    stopping = PlannerConfig(creep_speed=0.0)  # the default creeps past the van ahead
    assert plan(ego, route, [_car(1.0, EGO_Y - 3.5, **van)], 8.0).reason == "cruise"
    assert plan(ego, route, [_car(8.0, EGO_Y - 3.5, **van)], 8.0, stopping).reason == "stop"
    assert plan(ego, route, [_car(8.0, EGO_Y - 3.5, **van)], 8.0).reason == "creep"
    moving = plan(ego, route, [_car(1.0, EGO_Y - 3.5, vx=1.0, **van)], 8.0)
    assert moving.reason == "stop" and moving.accel == -7.0
    # a truck across the ego's lane, 2 m ahead of the stopped ego's bumper but boxed along the
    # road (a yaw error), so its box reaches behind the bumper: it is ahead, not beside
    stopped = dataclasses.replace(ego, v=0.0)
    truck = _car(DEFAULT_PARAMS.length / 2 + 2.0 + 1.25, EGO_Y - 0.3, length=6.8, width=2.5,
                 yaw=math.pi)
    held = plan(stopped, route, [truck], 8.0)
    assert held.reason == "stop" and held.accel <= 0.0 and held.v_allowed == 0.0


def test_planner_sizes_a_still_vehicle_by_its_least_reaching_recent_yaw() -> None:
    """The van double-parked ahead whose yaw flips between along the road and 60 degrees off:
    its latest (turned) box reaches into the corridor; with still_narrowest_yaw (off by
    default) the box of its along-the-road detection stands, so the ego passes. A moving one,
    or one whose every recent box reaches in, still stops it; so does one centred in the
    corridor."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 0.0)
    # (creep_speed 0: this tests the sizing, which decides whether the van is a conflict)
    on = PlannerConfig(still_narrowest_yaw=True, creep_speed=0.0)
    off = PlannerConfig(creep_speed=0.0)
    van = dict(length=5.4, width=2.1, yaw=-1.04)
    flipping = dataclasses.replace(_car(8.0, EGO_Y - 3.5, **van), recent_yaws=(3.1, -1.04))
    assert plan(ego, route, [flipping], 8.0, off).reason == "stop"
    assert plan(ego, route, [flipping], 8.0, on).reason == "cruise"
    turned = dataclasses.replace(flipping, recent_yaws=(-1.1, -1.04))
    assert plan(ego, route, [turned], 8.0, on).reason == "stop"
    moving = dataclasses.replace(flipping, vy=2.0)
    assert plan(ego, route, [moving], 8.0, on).reason == "stop"
    across = dataclasses.replace(flipping, y=EGO_Y - 0.5)
    assert plan(ego, route, [across], 8.0, on).reason == "stop"


def test_planner_holds_a_stop_for_a_held_track() -> None:
    """A car cutting in whose latest box reads as back in its lane: no conflict on its own,
    a stop while the loop holds it (its uid came back in conflict_uids when it stopped the
    ego); a held track behind the ego is not one, nor a still one."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    cutting = _car(10.0, EGO_Y - 3.5, vx=3.0)
    assert plan(ego, route, [cutting], 8.0).reason == "cruise"
    held = plan(ego, route, [cutting], 8.0, held=frozenset({0}))
    assert held.reason == "stop" and held.accel < 0
    assert held.conflict_uids == ()  # the hold alone does not renew itself
    assert plan(ego, route, [cutting], 8.0, held=frozenset({1})).reason == "cruise"
    behind = _car(-8.0, EGO_Y - 3.5)
    assert plan(ego, route, [behind], 8.0, held=frozenset({0})).reason == "cruise"
    in_lane = plan(ego, route, [_car(15.0, EGO_Y, vx=3.0)], 8.0)
    assert in_lane.reason == "stop" and in_lane.conflict_uids == (0,)
    # a still one is never held: its conflicts are its box's, frame by frame
    parked = plan(ego, route, [_car(15.0, EGO_Y)], 8.0)
    assert parked.reason == "stop" and parked.conflict_uids == ()
    van = dict(length=5.4, width=2.1, yaw=0.0)
    beside = _car(15.0, EGO_Y - 3.5, **van)
    assert plan(ego, route, [beside], 8.0, held=frozenset({0})).reason == "cruise"


def test_planner_holds_only_what_is_ahead_and_not_oncoming() -> None:
    """The hold is for a car cutting in ahead: a held oncoming car in its own lane, or a held
    car whose near end is behind the front bumper, is no conflict by default; with
    hold_ahead_only off (the planner before 2026-12-20) both stop the ego. An oncoming car
    that crosses the corridor by its own box stops the ego but is not held."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    anywhere = PlannerConfig(hold_ahead_only=False)
    oncoming = _car(25.0, EGO_Y + 3.5, vx=-8.0)
    alongside = _car(0.0, EGO_Y - 3.5, vx=1.0)  # its near end stays behind the bumper
    for track in (oncoming, alongside):
        assert plan(ego, route, [track], 8.0).reason == "cruise"
        assert plan(ego, route, [track], 8.0, held=frozenset({0})).reason == "cruise"
        assert plan(ego, route, [track], 8.0, anywhere, held=frozenset({0})).reason == "stop"
    crossing = plan(ego, route, [_car(25.0, EGO_Y + 3.5, vx=-8.0, vy=-2.0)], 8.0)
    assert crossing.reason == "stop" and crossing.conflict_uids == ()
    ahead = plan(ego, route, [_car(10.0, EGO_Y - 3.5, vx=3.0)], 8.0, held=frozenset({0}))
    assert ahead.reason == "stop"


def test_planner_creeps_past_a_still_vehicle_beside_the_corridor_when_asked() -> None:
    """The van double-parked in the next lane whose box a yaw error turns into the corridor,
    the ego stopped 2 m behind it: with creep_speed 0 it stays stopped; with creep_speed (2 m/s
    by default) it edges on at that speed. A van centred in the corridor, a moving one, or a
    pedestrian still stop it."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    stopped = from_centre(0.0, EGO_Y, 0.0, 0.0)
    front = DEFAULT_PARAMS.length / 2
    van = dict(length=5.5, width=2.1, yaw=-0.9)
    half_along = 0.5 * (5.5 * math.cos(0.9) + 2.1 * math.sin(0.9))  # the turned box's reach
    beside = _car(front + 2.0 + half_along, EGO_Y - 3.3, **van)
    creeping = PlannerConfig(creep_speed=2.0)
    stopping = PlannerConfig(creep_speed=0.0)
    assert plan(stopped, route, [beside], 8.0, stopping).v_allowed == pytest.approx(0.0, abs=1e-6)
    cmd = plan(stopped, route, [beside], 8.0, creeping)
    assert cmd.reason == "creep" and cmd.v_allowed == 2.0 and cmd.accel > 0
    # at speed it still slows for the van, down to the creep speed
    fast = plan(dataclasses.replace(stopped, v=8.0), route, [beside], 8.0, creeping)
    assert fast.reason == "creep" and fast.accel < 0
    for other in (dataclasses.replace(beside, y=EGO_Y - 0.5), dataclasses.replace(beside, vy=2.0),
                  _car(front + 4.0, EGO_Y - 1.0, length=0.7, width=0.6, name="pedestrian")):
        assert plan(stopped, route, [other], 8.0, creeping).reason == "stop"
    # the nearer of a creepable and a real conflict decides
    both = plan(stopped, route, [beside, _car(front + 8.0, EGO_Y)], 8.0, creeping)
    assert both.reason == "creep"
    assert plan(stopped, route, [beside, _car(front + 2.0, EGO_Y)], 8.0, creeping).reason == "stop"
    with pytest.raises(ValueError, match="creep_speed"):
        PlannerConfig(creep_speed=-1.0)


def test_tracker_keeps_the_latest_yaws() -> None:
    tracker = Tracker(TrackerConfig(yaw_history=2))
    for k, yaw in enumerate((0.1, 3.1, -1.0)):
        box = np.array([10.0, 0.0, 0.8, 4.6, 1.9, 1.6, yaw, 0.0, 0.0])
        tracker.update(Observation(box[None], ["car"], np.ones(1), 0.1 * k))
    (view,) = tracker.confirmed(0.2)
    assert view.recent_yaws == (3.1, -1.0) and view.yaw == -1.0
    with pytest.raises(ValueError, match="yaw_history"):
        TrackerConfig(yaw_history=0)
    with pytest.raises(ValueError, match="accel_sigma > 0"):
        TrackerConfig(accel_sigma=-3.0)


def test_planner_holds_a_vehicle_whose_speed_is_within_its_noise() -> None:
    """A parked van whose track drifts at 1.2 m/s toward the corridor: held still when that is
    within still_sigmas of the track's speed noise, extrapolated when the filter is sure of
    it; a pedestrian's walk is never held by its noise."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    cfg = PlannerConfig(still_sigmas=1.5)
    noisy = _car(12.0, EGO_Y - 3.5, vy=1.2, speed_sigma=1.0)
    assert plan(ego, route, [noisy], 8.0, cfg).reason == "cruise"
    assert plan(ego, route, [noisy], 8.0, PlannerConfig(still_sigmas=0.0)).reason == "stop"
    sure = _car(12.0, EGO_Y - 3.5, vy=1.2, speed_sigma=0.3)
    assert plan(ego, route, [sure], 8.0, cfg).reason == "stop"
    walker = _car(12.0, EGO_Y - 3.5, vy=1.2, length=0.7, width=0.7, speed_sigma=1.0,
                  name="pedestrian")
    assert plan(ego, route, [walker], 8.0, cfg).reason == "stop"


def test_planner_extrapolates_a_young_vehicle_track_whatever_its_noise() -> None:
    """A truck that has just come out from behind a bus, read as drifting toward the corridor
    at 1.5 m/s with a noisy speed: held still once its track is established, but moving as
    measured while it is young (fewer than young_hits updates), so the ego stops for it."""
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    cfg = PlannerConfig(still_sigmas=1.5, young_hits=4)
    truck = dict(vy=1.5, length=6.8, width=2.5, speed_sigma=1.5)
    assert plan(ego, route, [_car(14.0, EGO_Y - 4.0, hits=2, **truck)], 8.0, cfg).reason == "stop"
    assert plan(ego, route, [_car(14.0, EGO_Y - 4.0, hits=4, **truck)], 8.0, cfg).reason == "cruise"
    off = PlannerConfig(still_sigmas=1.5, young_hits=0)
    assert plan(ego, route, [_car(14.0, EGO_Y - 4.0, hits=2, **truck)], 8.0, off).reason == "cruise"
    # walking pace holds a young track still all the same: a parked car seen anew
    creeping = _car(14.0, EGO_Y - 3.0, hits=2, **dict(truck, vy=0.45))
    assert plan(ego, route, [creeping], 8.0, cfg).reason == "cruise"
    moving = PlannerConfig(static_speed=0.4, still_sigmas=0.0)  # extrapolated, it reaches in
    assert plan(ego, route, [creeping], 8.0, moving).reason == "stop"


def test_planner_brakes_harder_the_closer_the_conflict() -> None:
    route = Route.straight(0.0, EGO_Y, 0.0, 200.0)
    ego = from_centre(0.0, EGO_Y, 0.0, 8.0)
    near = plan(ego, route, [_car(12.0, EGO_Y)], 8.0)
    far = plan(ego, route, [_car(16.0, EGO_Y)], 8.0)
    distant = plan(ego, route, [_car(40.0, EGO_Y)], 8.0)  # comfort braking later is enough
    assert near.accel < -4.0 < far.accel < 0 and distant.accel == 0.0


# ---------------------------------------------------------------- geometry, deadlines


def test_overlap_from_true_geometry() -> None:
    ego = np.array([0.0, 0.0, 4.6, 1.9, 0.0])
    boxes = np.array([[3.0, 0.0, 2.0, 2.0, 0.0],  # overlaps the front
                      [0.0, 2.5, 4.6, 1.9, 0.0],  # beside, 0.6 m gap
                      [3.5, 1.6, 1.0, 1.0, math.pi / 4]])  # corner to corner, just apart
    assert overlapping(ego, boxes).tolist() == [True, False, False]


def test_deadline_mapping() -> None:
    d = DeadlineMap()
    assert math.isclose(d.seconds(0.0), 0.250)
    assert math.isclose(d.seconds(8.0), 0.150)
    assert math.isclose(d.seconds(13.0), 0.0875)
    assert math.isclose(d.seconds(100.0), 0.050)  # the floor
    assert math.isclose(DeadlineMap(200.0, 10.0).seconds(5.0), 0.150)
    with pytest.raises(ValueError, match="base"):
        DeadlineMap(-1.0)


def test_loop_config_needs_a_sweep() -> None:
    with pytest.raises(ValueError, match="sweeps >= 1"):
        dataclasses.replace(DEFAULT_LOOP, sweeps=0)


# ---------------------------------------------------------------- scenarios, sensing


def test_scripted_actor_waits_for_its_trigger() -> None:
    m = Scripted((10.0, -5.0), math.pi / 2, np.array([0.0, 2.0]), np.array([[0, 0], [0, 4.0]]),
                 trigger_gap=5.0)
    m.update(1.0, 4.0)
    assert not m.triggered and m.state_at(1.0).y == -5.0
    m.update(1.5, 5.0)
    assert m.t_trigger == 1.5
    s = m.state_at(2.5)
    assert math.isclose(s.y, -3.0) and math.isclose(s.vy, 2.0)
    assert m.state_at(10.0).y == -1.0 and m.state_at(10.0).vy == 0.0


def test_scenarios_are_seeded_and_names_checked() -> None:
    a, b = build_scenario("truck", 3), build_scenario("truck", 3)
    assert [o.box_at(0.0).tolist() for o in a.world.targets] == \
        [o.box_at(0.0).tolist() for o in b.world.targets]
    assert a.hazards and a.kind == "hazard" and build_scenario("dense_urban", 0).kind == "dense"
    with pytest.raises(ScenarioError, match="dense_urban"):
        build_scenario("nope", 0)


def test_keyframe_merges_sweeps_with_time_lag() -> None:
    sc = blocked_lane()
    sensing = Sensing(sc.world, sweeps=3)
    ego = sc.start
    for k in range(4):
        sensing.sweep(0.05 * k, sensor_pose(ego))
        ego = step(ego, 0.0, 0.0, 0.05)
    kf = sensing.keyframe()
    lags = np.unique(kf.cloud.points[:, 4])
    assert kf.num_sweeps == 3 and np.allclose(lags, [0.0, 0.05, 0.1])
    # the stopped car is where it is in every sweep once moved into the newest ego frame
    p = kf.cloud.points
    car = p[(np.abs(p[:, 1]) < 1.5) & (p[:, 0] > 20) & (p[:, 2] > -1.2)]  # not the ground
    front = [car[np.isclose(car[:, 4], lag)][:, 0].min() for lag in lags]
    assert np.ptp(front) < 0.15


# ---------------------------------------------------------------- the loop


def test_blind_detector_collides_and_oracle_stops() -> None:
    blind, _ = run_closed_loop(blocked_lane(), Oracle(0.05, min_points=10**9))
    assert blind.collided and blind.collision_kind == "car" and blind.hazard_collision
    expected = (40.0 - CLASS_MEAN_SIZE["car"][0] / 2 - DEFAULT_PARAMS.length / 2) / 8.0
    assert abs(blind.collision_time - expected) < 0.05
    seen, trace = run_closed_loop(blocked_lane(time_limit=6.0), parse_oracle("oracle:50"))
    assert not seen.collided and trace.ego[-1][4] == 0.0  # stopped
    assert seen.frames > 0 and math.isclose(seen.mean_latency_ms, 50.0)


def test_result_reaches_the_planner_only_after_its_latency() -> None:
    def scenario() -> Scenario:
        return blocked_lane(obstacle_x=30.0, time_limit=3.5, appear_gap=16.0)

    _, fast = run_closed_loop(scenario(), parse_oracle("oracle:50"))
    _, slow = run_closed_loop(scenario(), parse_oracle("oracle:300"))
    # the car appears at t = 1.75 s, close enough to need braking at once; two hits confirm a
    # track: the slow detector's first one arrives 300 ms after its sweep, the second a job later
    appear = (30.0 - 16.0) / 8.0
    assert appear < first_time(fast, "stop") <= appear + 0.25
    assert first_time(slow, "stop") >= appear + 0.6
    done = [f.t_done - f.t_start for f in slow.frames]
    assert np.allclose(done, 0.3)
    assert all(b.t_start >= a.t_done - 1e-9 for a, b in zip(slow.frames[:-1], slow.frames[1:], strict=True))


def test_a_detector_that_finishes_before_a_sweep_takes_that_sweep() -> None:
    # sweeps every 50 ms: a 145 ms job is done before the third sweep after its start and
    # runs on it (every 150 ms); a 150 ms one is due at that sweep and takes it too; a
    # 155 ms one waits for the fourth
    def cadence(ms: float) -> set[float]:
        _, trace = run_closed_loop(blocked_lane(time_limit=2.0), parse_oracle(f"oracle:{ms:g}"))
        return {round(b.t_start - a.t_start, 3) for a, b in zip(trace.frames[:-1], trace.frames[1:],
                                                                strict=True)}

    assert cadence(145) == {0.15} and cadence(150) == {0.15} and cadence(155) == {0.2}


def test_runs_are_deterministic_for_a_seed() -> None:
    noisy = dataclasses.replace(parse_oracle("oracle:80"), position_sigma=0.3)
    a, ta = run_closed_loop(blocked_lane(seed=4), noisy)
    b, tb = run_closed_loop(blocked_lane(seed=4), noisy)
    da, db = a.to_dict(), b.to_dict()
    for d in (da, db):
        d.pop("wall_s"), d.pop("detector_wall_s")
    assert da == db and ta.ego == tb.ego


def test_mural_trained_schedules_only_the_trained_resolutions(tmp_path) -> None:  # noqa: ANN001
    from _tiny_runtime import build_tiny

    model, latency = build_tiny(tmp_path)  # three trained sizes and a synthesized 0.333 m
    synthesized = {r.name for r in model.resolutions if r.synthesized}
    config = dataclasses.replace(DEFAULT_LOOP, deadline=DeadlineMap(60.0, 2.0))
    shares = {}
    for spec in ("mural", "mural:trained"):
        method = build_method(spec, model, latency, device_factor=0.1, seed=1)
        assert method.name == spec
        m, _ = run_closed_loop(blocked_lane(time_limit=0.6, seed=2), method, config)
        shares[spec] = set(m.resolution_share)
    assert {r.name for r in build_method("mural", model, latency).detector.resolutions} & synthesized
    assert not {r.name for r in build_method("mural:trained", model, latency).detector.resolutions} & synthesized
    assert shares["mural:trained"] and not shares["mural:trained"] & synthesized
    with pytest.raises(MethodError, match="mural:trained"):
        build_method("mural:all", model, latency)


def test_runtime_method_is_deterministic_in_emulated_mode(tmp_path) -> None:  # noqa: ANN001
    from _tiny_runtime import build_tiny

    model, latency = build_tiny(tmp_path)
    # the tiny model's profile charges 2 us per point: 0.1 x that keeps jobs under 100 ms
    config = dataclasses.replace(DEFAULT_LOOP, deadline=DeadlineMap(60.0, 2.0))
    out = []
    for _ in range(2):
        method = build_method("mural", model, latency, device_factor=0.1, seed=1)
        m, tr = run_closed_loop(blocked_lane(time_limit=0.6, seed=2), method, config)
        out.append((m.resolution_share, m.mean_latency_ms, m.detections, [f.latency_ms for f in tr.frames]))
    assert out[0] == out[1] and out[0][1] > 0
    assert len(out[0][0]) >= 1
    # every frame of the trace says why the scheduler ran what it ran
    assert all(f.reason.startswith(f"{f.resolution} m: predicted") for f in tr.frames)
    # the device factor makes the finest resolution take the target on a given cloud
    from _tiny_runtime import random_cloud

    from mural.baselines.fixed import fixed_detector

    cloud = random_cloud(5000, 3)
    factor = device_factor_for(latency, 80.0, model, cloud)
    det = fixed_detector(model, None, latency, timing="emulated", noise_sigma=0.0,
                         emulate_device_factor=factor)
    assert det.detect(cloud, 1.0, now=0.0).latency == pytest.approx(0.080, rel=1e-6)
    # measured timing: this machine's clock, no latency file needed for a fixed resolution
    measured = build_method("fixed:0.25", model, None, timing="measured")
    warm_ups = []
    inner_warm_up = measured.detector.warm_up
    measured.detector.warm_up = lambda cloud: warm_ups.append(inner_warm_up(cloud))
    m, tr = run_closed_loop(blocked_lane(time_limit=1.5), measured, config)
    assert m.frames >= 2 and all(f.latency_ms > 0 for f in tr.frames)
    assert warm_ups == [1]  # once, before the first job: its one resolution ran untimed
    with pytest.raises(MethodError, match="latency file"):
        build_method("mural", model, None)
    with pytest.raises(MethodError, match="fixed:SIZE"):
        build_method("fixed", model, latency)
    with pytest.raises(MethodError, match="0.777") as err:
        build_method("fixed:0.777", model, latency)
    names = [r.name for r in model.resolutions]
    assert all(str(err.value).count(n) == 1 for n in names)  # the sizes held, said once
    with pytest.raises(MethodError, match="pillar size in metres") as err:
        build_method("fixed:abc", model, latency)
    assert all(n in str(err.value) for n in names)


def test_jaywalker_needs_a_fast_reaction() -> None:
    fast, _ = run_closed_loop(dataclasses.replace(build_scenario("jaywalker", 0), time_limit=7.5),
                              parse_oracle("oracle:50"))
    slow, _ = run_closed_loop(dataclasses.replace(build_scenario("jaywalker", 0), time_limit=7.5),
                              parse_oracle("oracle:400"))
    assert not fast.collided and fast.hazard_triggered
    assert slow.collided and slow.collision_kind == "pedestrian" and slow.hazard_collision


def test_truck_and_jaywalker_start_at_one_trigger_gap_while_the_layout_varies() -> None:
    # a seed-drawn gap spread the oracles' critical gaps wider than the 150/185 ms band
    # (benchmarks/hazard_margin.py); the layout still varies, so the phase of the detector's
    # cadence at the trigger does too
    for name in ("truck", "jaywalker"):
        a, b = build_scenario(name, 0), build_scenario(name, 1)
        assert a.scripted[0].trigger_gap == b.scripted[0].trigger_gap > 0
        assert a.scripted[0].start != b.scripted[0].start


def test_truck_tests_latency_once_a_detector_sees_it() -> None:
    # an oracle that needs 300 points of the truck (what the shipped model needs): MURAL's
    # budget at 8 m/s stops, the finest fixed model's time does not (seed 2)
    def run(ms: float) -> Any:
        sc = dataclasses.replace(build_scenario("truck", 2), time_limit=8.0)
        return run_closed_loop(sc, Oracle(ms / 1e3, min_points=300))[0]

    fast, slow = run(150.0), run(250.0)
    assert fast.hazard_triggered and not fast.collided
    assert slow.hazard_collision and slow.collision_kind == "truck"


# ---------------------------------------------------------------- CLI and report


def test_cli_parser_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    p = argparse.ArgumentParser(prog="mural")
    add_sim_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["sim", "--scenario", "hazards", "--method", "mural,fixed:0.25",
                         "--out", "x"])
    assert args.scenario == ["truck", "merge", "jaywalker"]
    assert args.method == ["mural", "fixed:0.25"] and args.runs == 10
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["sim", "--help"])
    assert exc.value.code == 0
    assert "250 - 12.5 v" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        p.parse_args(["sim", "--scenario", "moon", "--out", "x"])
    assert args.vel_sigma == "measured"
    base = ["sim", "--scenario", "truck", "--out", "x", "--vel-sigma"]
    assert p.parse_args([*base, "tracker"]).vel_sigma is None
    assert p.parse_args([*base, "2.5"]).vel_sigma == 2.5
    assert p.parse_args([*base, "measured-per-class"]).vel_sigma == "measured-per-class"
    for bad in ("-1", "fast"):
        with pytest.raises(SystemExit):
            p.parse_args([*base, bad])


def test_cli_runs_oracle_and_resumes(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: ANN001
    from mural.closedloop import scenarios

    scenarios.SCENARIOS["blocked"] = lambda seed: blocked_lane(time_limit=2.0, seed=seed)
    try:
        p = argparse.ArgumentParser(prog="mural")
        add_sim_parser(p.add_subparsers(dest="command"))
        argv = ["sim", "--scenario", "blocked", "--method", "oracle", "--runs", "1",
                "--out", str(tmp_path), "--no-progress"]
        args = p.parse_args(argv)
        args.func(args)
        run = next((tmp_path / "runs").glob("*.json"))
        stamp = run.stat().st_mtime_ns
        args.func(p.parse_args(argv))  # finished runs are read back, not run again
        assert run.stat().st_mtime_ns == stamp
    finally:
        del scenarios.SCENARIOS["blocked"]
    assert "| oracle |" in capsys.readouterr().out
    assert (tmp_path / "closed_loop_strip.png").read_bytes()[:4] == b"\x89PNG"


def _record(scenario: Scenario, method, snapshot_every: int = 0) -> dict:  # noqa: ANN001
    return record(scenario, method, dataclasses.replace(DEFAULT_LOOP, snapshot_every=snapshot_every))


def test_report_writes_tables_json_and_strip(tmp_path) -> None:  # noqa: ANN001
    fast = _record(blocked_lane(time_limit=4.0), parse_oracle("oracle:50"), snapshot_every=3)
    blind = _record(blocked_lane(time_limit=6.0), Oracle(0.05, min_points=10**9, name="blind"))
    dense = _record(dataclasses.replace(blocked_lane(obstacle_x=300.0, time_limit=3.0),
                                        kind="dense"), parse_oracle("oracle:50"))
    paths = write_report([fast, blind, dense], tmp_path, strip=fast)
    summary = json.loads(paths["json"].read_text())
    rows = summary["methods"]
    assert rows["blind"]["hazard"]["collisions"] == 1 and rows["oracle:50"]["hazard"]["collisions"] == 0
    assert rows["oracle:50"]["hazard"]["stalls"] == 1  # it stopped for the car, time ran out
    assert rows["oracle:50"]["dense"]["median_time_s"] == pytest.approx(3.0)  # a stall counts at its limit
    md = paths["markdown"].read_text()
    assert "| blind |" in md and "1/1" in md and "Median time" in md
    assert paths["strip"].read_bytes()[:4] == b"\x89PNG"
    assert summarize([fast])["methods"]["oracle:50"]["mean_latency_ms"] == pytest.approx(50.0)


def test_recorded_drive_keeps_annotated_keyframes_densely_near_the_hazard() -> None:
    from mural.closedloop.recording import FIRST_TRAINING_SEED, RecordingError, record_drive
    from mural.data.sim.geometry import points_in_boxes

    with pytest.raises(RecordingError, match="evaluation"):
        record_drive("jaywalker", 3)
    with pytest.raises(RecordingError, match="chosen from 2000 on"):
        record_drive("jaywalker", 2005)
    with pytest.raises(RecordingError, match="near_every"):
        record_drive("jaywalker", FIRST_TRAINING_SEED, every=0.5, near_every=1.0)
    frames = record_drive("jaywalker", FIRST_TRAINING_SEED, every=2.0, near_every=0.2)
    gaps = np.diff([f.timestamp for f in frames])
    assert gaps.min() == pytest.approx(0.2, abs=0.06) and gaps.max() >= 1.9
    sc = build_scenario("jaywalker", FIRST_TRAINING_SEED)
    walker = sc.world.objects[sc.hazards[0]]
    seen = 0
    for f in frames:
        assert f.scene == f"drive_jaywalker_{FIRST_TRAINING_SEED:05d}" and len(f.boxes) > 0
        # the annotations count the points of the merged cloud, as the simulator's frames do
        np.testing.assert_array_equal(f.num_lidar_pts, points_in_boxes(f.cloud.points, f.boxes.data))
        ids = [i.rsplit("_", 1)[-1] for i in f.instance_ids]
        if f"{walker.uid:04d}" in ids:
            seen += int(f.num_lidar_pts[ids.index(f"{walker.uid:04d}")] > 0)
    assert seen >= 5  # the jaywalker, hit, on the dense stretch


def test_a_drive_cache_recorded_in_another_world_or_planner_has_another_key(monkeypatch) -> None:
    from mural.closedloop import recording

    key = recording.drives_key(["jaywalker"], [1000], 2.0, 0.2)
    assert key == recording.drives_key(["jaywalker"], [1000], 2.0, 0.2)
    assert key != recording.drives_key(["jaywalker"], [1000], 2.0, 0.2, dense_every=0.5)
    monkeypatch.setattr(recording, "scenario_sha256", lambda name, seed: "an edited scenario")
    assert recording.drives_key(["jaywalker"], [1000], 2.0, 0.2) != key
    monkeypatch.undo()
    monkeypatch.setattr(recording, "RECORD_VERSION", recording.RECORD_VERSION + 1)
    assert recording.drives_key(["jaywalker"], [1000], 2.0, 0.2) != key


def test_completion_check_is_undecided_when_the_finest_baseline_stalls() -> None:
    from mural.closedloop.report import target_checks

    def dense(completed: int, median: float) -> dict:
        return {"dense": {"runs": 3, "completed": completed, "median_time_s": median},
                "hazard": {"runs": 0}}

    stalled = target_checks({"mural": dense(0, 70.0), "fixed:0.25": dense(0, 70.0)})
    assert stalled["mural_within_15pct_of_finest"] is None  # both at the time limit: no verdict
    done = target_checks({"mural": dense(3, 33.0), "fixed:0.25": dense(2, 31.0)})
    assert done["mural_within_15pct_of_finest"] is True
    slow = target_checks({"mural": dense(3, 40.0), "fixed:0.25": dense(2, 31.0)})
    assert slow["mural_within_15pct_of_finest"] is False
    # MURAL stalled in most runs: its median is the time limit, not a completion time, even
    # when that limit is within 15% of the finest baseline's median
    safe_but_stalled = {**dense(1, 70.0), "hazard": {"runs": 30, "collisions": 0,
                                                     "hazard_not_met": 0}}
    mural_stalled = target_checks({"mural": dense(1, 70.0), "fixed:0.25": dense(2, 64.0),
                                   "fixed:0.5": safe_but_stalled})
    assert mural_stalled["mural_within_15pct_of_finest"] is False
    assert mural_stalled["fixed_good_at_both"] == []  # its median is a stall, not quick


def _row(collisions: int, completed: int, median: float) -> dict:
    """A method's summary row: 30 hazard runs, 10 dense-urban ones."""
    return {"dense": {"runs": 10, "completed": completed, "median_time_s": median},
            "hazard": {"runs": 30, "collisions": collisions, "hazard_not_met": 0}}


def test_a_fixed_size_no_worse_than_mural_anywhere_is_named() -> None:
    from mural.closedloop.report import target_checks

    checks = target_checks({"mural": _row(13, 9, 33.9), "fixed:0.25": _row(17, 10, 32.8),
                            "fixed:0.32": _row(13, 9, 33.0), "fixed:0.5": _row(10, 6, 43.2)})
    assert checks["no_fixed_good_at_both"] is True  # every one collides
    assert checks["fixed_at_least_as_good_as_mural"] == ["fixed:0.32"]
    beaten = target_checks({"mural": _row(13, 10, 38.5), "fixed:0.32": _row(12, 3, 70.0)})
    assert beaten["fixed_at_least_as_good_as_mural"] == []


def test_a_finished_run_of_another_setup_is_refused_not_mixed_in(tmp_path) -> None:  # noqa: ANN001
    from mural.closedloop.runner import (
        RECORD_VERSION,
        SimSetup,
        StaleRunError,
        loop_dict,
        run_file,
        run_many,
        same_loop,
        stale_reason,
    )
    from mural.closedloop.scenarios import scenario_sha256

    setup = SimSetup(checkpoint="a.safetensors", checkpoint_sha256="aaa", vel_sigma=2.0)
    truck = scenario_sha256("truck", 0)
    rec = {"version": RECORD_VERSION, "setup": setup.describe(), "scenario_sha256": truck,
           "loop": loop_dict(dataclasses.replace(DEFAULT_LOOP, snapshot_every=8))}
    assert stale_reason(rec, setup, DEFAULT_LOOP, "mural", truck) is None  # pictures do not count
    per_class = dataclasses.replace(setup, vel_sigma=ClassNoise(2.0, (("pedestrian", 0.9),)))
    assert "detector_vel_sigma" in stale_reason(rec, per_class, DEFAULT_LOOP, "mural", truck)
    rec_pc = json.loads(json.dumps({**rec, "setup": per_class.describe()}))
    assert stale_reason(rec_pc, per_class, DEFAULT_LOOP, "mural", truck) is None
    other = dataclasses.replace(setup, checkpoint_sha256="bbb")
    assert "checkpoint_sha256 'aaa', not 'bbb'" in stale_reason(rec, other, DEFAULT_LOOP, "mural", truck)
    assert stale_reason(rec, other, DEFAULT_LOOP, "oracle:50", truck) is None  # no model reaches it
    slower = dataclasses.replace(setup, device_factor=2.0)
    assert "device_factor" in stale_reason(rec, slower, DEFAULT_LOOP, "fixed:0.25", truck)
    tracker = dataclasses.replace(DEFAULT_LOOP.tracker, gate=5.0)
    looser = dataclasses.replace(DEFAULT_LOOP, tracker=tracker)
    assert "loop settings" in stale_reason(rec, setup, looser, "oracle:50", truck)
    # a record from before a loop setting existed reads as that setting's value then (the
    # planner sized still vehicles by their latest yaw)
    older = json.loads(json.dumps(rec))
    del older["loop"]["planner"]["still_narrowest_yaw"], older["loop"]["tracker"]["yaw_history"]
    del older["loop"]["tracker"]["velocity_along_only"]
    assert stale_reason(older, setup, DEFAULT_LOOP, "mural", truck) is None
    assert same_loop(older["loop"], DEFAULT_LOOP) and not same_loop(older["loop"], looser)
    narrow = dataclasses.replace(DEFAULT_LOOP, planner=dataclasses.replace(
        DEFAULT_LOOP.planner, still_narrowest_yaw=True))
    assert "loop settings" in stale_reason(older, setup, narrow, "mural", truck)
    # another seed's world (or an edited scenario) has another digest; oracles too
    assert truck != scenario_sha256("truck", 1) == scenario_sha256("truck", 1)
    moved = stale_reason(rec, setup, DEFAULT_LOOP, "oracle:50", scenario_sha256("truck", 1))
    assert moved is not None and "the scenario changed" in moved
    path = run_file(tmp_path, "truck", "oracle:50", 0)
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(rec))
    with pytest.raises(StaleRunError, match="truck__oracle_50__000.json.*another output folder"):
        run_many(setup, ["truck"], ["oracle:50"], [0], tmp_path, looser, progress=False)
    fresh = run_many(setup, ["truck"], ["oracle:50"], [0], tmp_path, progress=False)
    assert fresh[0] == rec  # the same setup and scenario: read back, not run again


def test_a_run_recorded_before_tentative_boxes_answers_none_and_not_a_score() -> None:
    import dataclasses

    from mural.closedloop.runner import RECORD_VERSION, SimSetup, loop_dict, stale_reason
    from mural.closedloop.scenarios import scenario_sha256

    digest = scenario_sha256("truck", 0)
    setup = SimSetup(checkpoint="a.safetensors", checkpoint_sha256="aaa")
    old = setup.describe()
    del old["association_score"]  # records written before 2026-12-22 lack the field
    rec = {"version": RECORD_VERSION, "setup": old, "scenario_sha256": digest,
           "loop": loop_dict(DEFAULT_LOOP)}
    assert stale_reason(rec, setup, DEFAULT_LOOP, "mural", digest) is None
    scored = dataclasses.replace(setup, association_score=0.1)
    assert "association_score None, not 0.1" in stale_reason(rec, scored, DEFAULT_LOOP,
                                                             "mural", digest)
    assert stale_reason(rec, scored, DEFAULT_LOOP, "oracle", digest) is None


def test_runs_on_the_training_drives_seeds_are_warned_of() -> None:
    import warnings

    from mural.closedloop.runner import _warn_on_training_seeds

    with pytest.warns(UserWarning, match=r"seeds 1005-1007 in the training drives' range"):
        _warn_on_training_seeds([999, 1005, 1007, 2000])
    with pytest.warns(UserWarning, match=r"^seed 1003 in the training drives' range"):
        _warn_on_training_seeds([1003])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _warn_on_training_seeds(list(range(30)) + list(range(2000, 2030)))


def test_the_finest_and_coarsest_checks_follow_the_issues_spelled_out_target() -> None:
    from mural.closedloop.report import target_checks

    # the middle size is good at both: the strict check fails, the spelled-out form holds
    checks = target_checks({"mural": _row(0, 10, 33.8), "fixed:0.25": _row(17, 10, 31.6),
                            "fixed:0.32": _row(0, 10, 34.2), "fixed:0.5": _row(1, 10, 43.6)})
    assert checks["no_fixed_good_at_both"] is False and checks["fixed_good_at_both"] == ["fixed:0.32"]
    assert checks["finest_fixed_collides"] is True and checks["coarsest_fixed_stalls_or_slow"] is True
    quick = target_checks({"fixed:0.25": _row(0, 10, 31.6), "fixed:0.5": _row(0, 10, 36.0)})
    assert quick["finest_fixed_collides"] is False and quick["coarsest_fixed_stalls_or_slow"] is False
    stalled = target_checks({"fixed:0.25": _row(3, 10, 31.6), "fixed:0.5": _row(0, 4, 70.0)})
    assert stalled["coarsest_fixed_stalls_or_slow"] is True
    assert "finest_fixed_collides" not in target_checks({"fixed:0.25": _row(3, 10, 31.6)})
