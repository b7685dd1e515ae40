"""Speed planning along the route: stop for predicted conflicts in the ego corridor, slow near
vulnerable road users at its edge, accelerate to the target speed otherwise.

Every confirmed track is predicted at constant velocity over ``horizon`` seconds; one slower
than ``static_speed`` is held where it is (at walking pace and below, a track's velocity is
mostly its detections' jitter, and extrapolating it walks parked cars and poles into the
corridor, as a real stack's static-object filter prevents); nor is a vehicle whose speed is
within ``still_sigmas`` standard deviations of the tracker's own speed noise (a parked van's
box centre jumps with its yaw errors, and the small models' velocities are noisy: mAVE 2.6
m/s; pedestrians are exempt, as their walk is within that noise). The noise rule does not
hold a vehicle whose track is younger than ``young_hits`` updates (the walking-pace rule
still does): one just out from behind an occluder is read with a lagging velocity (the merged
sweeps show it appearing more than moving), and holding it still hid a truck pulling out
until it was in the lane; and a car cutting in, whose first track a stray box had dragged
behind it, was tracked anew two frames from the ego's lane and, held still at 1.5 m/s (its
young filter's noise), released the stop it had caused (merge seed 1 on the what-if device
of benchmarks/stage_mix.py). Off by default: with 4, the shipped setup on the selection seeds
collided in the same 6 of 60 hazard runs and dense urban's median rose from 38.50 to 39.94 s
(benchmarks/results/young_hits_selection/). A predicted
box that overlaps the corridor (the ego's width plus ``corridor_margin`` on each side, along
the route) ahead of the ego is a conflict: the ego must stop ``stop_gap`` metres before the
nearest one. A still track beside the corridor (its centre outside it) whose near end is
already behind the front bumper is not one: stopping cannot keep clear of what stands beside
the ego (if it really reaches into the corridor the two have touched), and a van beside the
lane whose box a yaw error turns into the corridor would otherwise hold the ego there for
good; as in Autoware's obstacle stop planner, only what lies ahead of the front bumper stops
the ego. One centred in the corridor is ahead whatever its box says: a truck standing across
the lane, seen nose-on and boxed along the road, reaches behind the bumper of an ego stopped
2 m short of it, and must not let that ego creep into it. With ``still_narrowest_yaw``, a
still vehicle's box is laid out with whichever of its recent detections' yaws reaches least
across the route (:func:`_sizing_yaw`). With ``stop_hold``, a track that stopped the ego
stays a conflict for that many seconds wherever it is predicted ahead of the front bumper
(:func:`_holdable`; with ``hold_ahead_only`` off, also beside the ego): the small
models' box of a car cutting in turns back along the lane and its lateral velocity drops to
zero on alternate frames, and without a hold the ego released the brake between them (as a
real stop planner keeps its decision for a while rather than chatter). Only a moving track
(not held still by the rules above) is held: a still one's conflicts come from its box alone,
and holding parked vans, whose boxes the small models turn into the corridor every other
frame, held the ego for good in most jaywalker runs and in dense urban. Nor, with
``hold_ahead_only`` (the default), an oncoming one. The default 0.5 s
(0: off, as before 2026-12-19) cleared the merge collisions of score 0.3 on the selection
seeds (benchmarks/score_threshold.py --stop-hold). Held anywhere it is predicted, it also
cost dense urban's median completion 6 s there (43.81 s against 37.63 s without a hold);
ahead of the bumper and not oncoming, 1 s (38.63 s), the hazards still 0 of 30
(score_threshold_hold_ahead.json).
A still vehicle whose centre stands outside the corridor and whose box reaches into it slows
the ego to ``creep_speed`` instead of stopping it (:func:`_creepable`; 0 stops, as before
2026-12-19): the ego edges past a double-parked van whose box a yaw error turns, where it
used to stop behind it for good. With it, score 0.3 reached the goal in every dense-urban run
of the selection seeds (benchmarks/score_threshold.py), where 4 of 10 had stalled.
A pedestrian or cyclist predicted within ``caution_margin`` of the corridor ahead limits the speed to
``caution_speed`` (one standing at the kerb may step out). Speed limits are turned into
allowed speeds with the comfortable deceleration; above the allowed speed for a
stop, the ego brakes with the constant deceleration that stops it there, harder than comfort
when the conflict is close, up to ``max_decel`` (the emergency brake).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mural.closedloop.route import Route
from mural.closedloop.tracker import TrackView
from mural.closedloop.vehicle import DEFAULT_PARAMS, VehicleParams, VehicleState, centre

VULNERABLE = ("pedestrian", "bicycle", "motorcycle")


def nearest_of_kind(points: list[tuple[float, float]], names: list[str], x: float, y: float,
                    vulnerable: bool, max_dist: float) -> int | None:
    """The index of the point nearest ``(x, y)`` among those of the same kind of road user
    (vulnerable or vehicle, as the planner treats them), if within ``max_dist`` (else None):
    how the closed loop's diagnostics find what lies on a hazard."""
    best = min(((math.hypot(px - x, py - y), k)
                for k, ((px, py), n) in enumerate(zip(points, names, strict=True))
                if (n in VULNERABLE) == vulnerable), default=(math.inf, -1))
    return best[1] if best[0] <= max_dist else None


@dataclass(frozen=True)
class PlannerConfig:
    comfort_accel: float = 1.5  # m/s^2
    comfort_decel: float = 3.0
    max_decel: float = 7.0  # emergency brake
    corridor_margin: float = 0.4  # m beyond the ego's half width
    caution_margin: float = 3.4  # m beyond the corridor where vulnerable users cause caution
    caution_speed: float = 3.0  # m/s
    caution_distance: float = 25.0  # m ahead
    horizon: float = 3.0  # s of constant-velocity prediction
    step: float = 0.1  # s between predicted samples
    stop_gap: float = 2.0  # m between the front bumper and a conflict when stopped
    lookahead: float = 45.0  # m: conflicts farther ahead are ignored
    static_speed: float = 0.5  # m/s: slower tracks are not extrapolated
    still_sigmas: float = 1.5  # nor vehicles whose speed is within this many of its std (0: off)
    time_constant: float = 0.5  # s: speed tracking
    young_hits: int = 0  # vehicle tracks with fewer updates are never held still (0: off)
    still_narrowest_yaw: bool = False  # size a still vehicle by its least-reaching recent yaw
    stop_hold: float = 0.5  # s a moving track that stopped the ego stays a conflict (0: off)
    creep_speed: float = 2.0  # m/s past a still vehicle beside the corridor (0: it stops)
    # a held track is a conflict only ahead of the front bumper and while not coming towards
    # the ego (False: wherever it is predicted ahead of the ego's centre, as before 2026-12-20)
    hold_ahead_only: bool = True

    def __post_init__(self) -> None:
        for name in ("comfort_accel", "comfort_decel", "max_decel", "horizon", "step",
                     "time_constant"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PlannerConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("stop_hold", "creep_speed"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PlannerConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.still_sigmas >= 0:
            raise ValueError(f"PlannerConfig.still_sigmas must be >= 0, got {self.still_sigmas}")


@dataclass(frozen=True)
class SpeedCommand:
    accel: float  # m/s^2
    v_allowed: float  # m/s
    reason: str  # "cruise", "caution", "creep", "stop"
    conflict_gap: float | None = None  # m from the front bumper to the nearest conflict
    conflict_uids: tuple[int, ...] = ()  # on a stop: moving tracks in conflict by their own boxes
    stopping_uids: tuple[int, ...] = ()  # on a stop: every track it stops for


@dataclass(frozen=True)
class _Extents:
    s: np.ndarray  # (T, S) arc length of each predicted centre
    d: np.ndarray  # (T, S) lateral offset
    half_s: np.ndarray  # (T,) half extent along the route
    half_d: np.ndarray  # (T,) half extent across it
    still: np.ndarray  # (T,) bool: held where it is (see the module doc)
    along: np.ndarray  # (T,) m/s: its velocity along the route there (even where still)


def _predict(tracks: list[TrackView], route: Route, cfg: PlannerConfig) -> _Extents:
    taus = np.arange(0.0, cfg.horizon + 1e-9, cfg.step)
    xy0 = np.array([[t.x, t.y] for t in tracks])
    vel = np.array([[t.vx, t.vy] for t in tracks])
    # vehicles only: a pedestrian's walk is slow enough to hide in its own noise, and missing
    # a jaywalker's first steps costs more than slowing for a standing one
    sigma = np.array([0.0 if t.name in VULNERABLE else t.speed_sigma for t in tracks])
    speed = np.hypot(vel[:, 0], vel[:, 1])
    young = np.array([t.name not in VULNERABLE and t.hits < cfg.young_hits for t in tracks])
    # the noise rule needs a filter that has settled; walking pace holds anything still
    still = (speed < cfg.static_speed) | ((speed < cfg.still_sigmas * sigma) & ~young)
    measured = vel.copy()
    vel[still] = 0.0
    pts = xy0[:, None, :] + vel[:, None, :] * taus[None, :, None]
    s, d = route.frenet(pts)
    heading = np.array([route.heading_at(float(v)) for v in s[:, 0]])
    along = measured[:, 0] * np.cos(heading) + measured[:, 1] * np.sin(heading)
    ln, wd = np.array([t.length for t in tracks]), np.array([t.width for t in tracks])
    yaws = [_sizing_yaw(t, h, narrow and cfg.still_narrowest_yaw)
            for t, h, narrow in zip(tracks, heading, still, strict=True)]
    rel = np.array(yaws) - heading
    half_s = 0.5 * (ln * np.abs(np.cos(rel)) + wd * np.abs(np.sin(rel)))
    half_d = 0.5 * (ln * np.abs(np.sin(rel)) + wd * np.abs(np.cos(rel)))
    return _Extents(s, d, half_s, half_d, still, along)


def held_still(tracks: list[TrackView], route: Route, cfg: PlannerConfig) -> np.ndarray:
    """(N,) bool: the tracks the planner holds where they are (not extrapolated; see the
    module doc), as :func:`plan` reads them."""
    if not tracks:
        return np.zeros(0, dtype=bool)
    return _predict(tracks, route, cfg).still


def _sizing_yaw(track: TrackView, heading: float, narrowest: bool) -> float:
    """The yaw a track's box is laid out with: its latest, or for a still vehicle (with
    ``still_narrowest_yaw``) the one of its recent detections that reaches least across the
    route. A still object's recent boxes are all of the same object; the small models' yaw of
    a van double-parked beside the lane flips between along the road and 60 degrees off it
    from one frame to the next, and the turned box, reaching into the corridor every other
    frame, held an ego stopped behind the van for good (dense_urban at score 0.3). Off by
    default: the same turned boxes had slowed the ego beside the van a jaywalker steps out
    from, and without them more jaywalkers were hit (benchmarks/score_threshold.py)."""
    if not narrowest or not track.recent_yaws:
        return track.yaw
    return min(track.recent_yaws, key=lambda y: abs(math.sin(y - heading)))


def _stop_speed(gap: float, cfg: PlannerConfig) -> float:
    """The highest speed from which comfort braking stops ``stop_gap`` short of ``gap``."""
    return math.sqrt(2 * cfg.comfort_decel * max(0.0, gap - cfg.stop_gap))


def _creepable(tracks: list[TrackView], ext: _Extents, corridor: float,
               cfg: PlannerConfig) -> np.ndarray:
    """(N,) bool: conflicts the ego may pass at ``creep_speed`` rather than stop for: still
    vehicles whose centre stands outside the corridor, whose conflict is their box's reach
    across it. The small models turn the box of a van double-parked beside the lane 20 to 60
    degrees off the road on alternate frames; stopped behind it, the ego sees the same cloud
    for good (dense_urban seeds 2004 and 2008 at score 0.3 with cars at 0.4).
    A person edging past such a van creeps by; the collision check uses the true geometry, so
    a van that really reached into the lane would still be hit and counted."""
    if cfg.creep_speed <= 0:
        return np.zeros(len(tracks), dtype=bool)
    vehicle = np.array([t.name not in VULNERABLE for t in tracks])
    return ext.still & vehicle & (np.abs(ext.d[:, 0]) > corridor)


def _holdable(ext: _Extents, cfg: PlannerConfig) -> np.ndarray:
    """(N,) bool: tracks the stop hold may keep as conflicts. Only moving ones: a still one's
    conflicts come from its box alone, and holding a parked van whose turned box reaches in
    every other frame held the ego for good. With ``hold_ahead_only`` not oncoming ones
    either: the hold is for a car cutting in ahead, whose box turns back along its lane on
    alternate frames; a car coming the other way that one noisy velocity sent across the
    corridor, held, stopped the ego while it passed in its own lane (dense_urban seed 2000:
    half the plan steps spent stopping were such holds, most of them beside the ego)."""
    moving = ~ext.still
    if not cfg.hold_ahead_only:
        return moving
    return moving & (ext.along >= -cfg.static_speed)


def plan(ego: VehicleState, route: Route, tracks: list[TrackView], target_speed: float,
         cfg: PlannerConfig = PlannerConfig(), params: VehicleParams = DEFAULT_PARAMS,
         held: frozenset[int] = frozenset()) -> SpeedCommand:
    """The acceleration command for this instant (see the module doc). ``held``: uids of
    tracks that stay conflicts wherever they are predicted while ahead (the loop's stop hold)."""
    cx, cy = centre(ego, params)
    s_ego = float(route.frenet(np.array([cx, cy]))[0])
    front = s_ego + params.length / 2
    v_allowed, reason, gap_min, uids, stopping = target_speed, "cruise", None, (), ()
    if tracks:
        ext = _predict(tracks, route, cfg)
        near_end = ext.s - ext.half_s[:, None]  # (T, S) nearest point along the route
        ahead = (ext.s + ext.half_s[:, None] > s_ego) & (near_end - front < cfg.lookahead)
        lateral = np.abs(ext.d) - ext.half_d[:, None]
        corridor = params.width / 2 + cfg.corridor_margin
        alongside = ext.still[:, None] & (near_end < front) & (np.abs(ext.d) > corridor)
        relevant = ahead & ~alongside
        own = relevant & (lateral <= corridor)
        # A held track's own conflicts renew its hold, not the hold itself.
        holdable = _holdable(ext, cfg)
        uids = tuple(t.uid for t, c in zip(tracks, own.any(axis=1) & holdable, strict=True) if c)
        hold = (np.array([t.uid in held for t in tracks]) & holdable)[:, None]
        if cfg.hold_ahead_only:
            hold = hold & (near_end >= front)
        conflict = own | (relevant & hold)
        creep = conflict & _creepable(tracks, ext, corridor, cfg)[:, None]
        stop = conflict & ~creep
        if stop.any():
            stopping = tuple(t.uid for t, c in zip(tracks, stop.any(axis=1), strict=True) if c)
            gap_min = float(np.min(np.where(stop, near_end - front, np.inf)))
            v_stop = _stop_speed(gap_min, cfg)
            if v_stop < v_allowed:
                v_allowed, reason = v_stop, "stop"
        if creep.any():
            gap = float(np.min(np.where(creep, near_end - front, np.inf)))
            v_creep = max(cfg.creep_speed, _stop_speed(gap, cfg))
            if v_creep < v_allowed:
                v_allowed, reason = v_creep, "creep"
        vru = np.array([t.name in VULNERABLE for t in tracks])
        caution = ahead & vru[:, None] & (lateral <= corridor + cfg.caution_margin)
        caution &= near_end - front <= cfg.caution_distance
        if caution.any():
            gap = max(0.0, float(np.min(np.where(caution, near_end - front, np.inf))))
            v_c = math.sqrt(cfg.caution_speed**2 + 2 * cfg.comfort_decel * gap)
            if v_c < v_allowed:
                v_allowed, reason = v_c, "caution"
    accel = (v_allowed - ego.v) / cfg.time_constant
    accel = float(np.clip(accel, -cfg.comfort_decel, cfg.comfort_accel))
    if gap_min is not None and reason == "stop" and ego.v >= v_allowed:
        # the constant deceleration that stops stop_gap short of the conflict (harder than
        # comfort when the conflict is close; the comfort profile otherwise)
        free = gap_min - cfg.stop_gap
        accel = -cfg.max_decel if free <= 0.1 else -min(ego.v**2 / (2 * free), cfg.max_decel)
    return SpeedCommand(max(accel, -cfg.max_decel), v_allowed, reason, gap_min,
                        uids if reason == "stop" else (), stopping if reason == "stop" else ())
