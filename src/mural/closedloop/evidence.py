"""What the detector and the tracker said of a hazard at each delivered result, against the truth.

The collision anatomy (:mod:`mural.closedloop.anatomy`) reads a record and says at which link
a collision lost its time. When the verdict is that a track existed in time, the record alone
cannot say whether the planner misread good evidence or the evidence itself was poor: it keeps
the boxes' centres and yaws, not their velocities, nor the tracks' states. :class:`EvidenceLog`
is a loop observer (:data:`~mural.closedloop.loop.Observer`) that keeps, per delivered result,
three readings of one hazard in the route's frame:

- the truth, at the keyframe's time (what a perfect box of that keyframe would say);
- the box on it: the detection of the same kind of road user (vulnerable or vehicle) nearest
  its true centre within the loop's ``fp_match_dist``, with the detector's own velocity;
- the confirmed track on it at the delivery (what the planner then reads), and whether the
  planner holds that track still (:func:`~mural.closedloop.planner.held_still`).

Lateral positions are offsets from the route (the ego's path); motion is the speed *towards*
it, the component that decides whether a hazard enters the corridor.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from mural.closedloop.planner import VULNERABLE, held_still, nearest_of_kind
from mural.closedloop.sensing import boxes_world
from mural.closedloop.tracker import Observation

if TYPE_CHECKING:
    from mural.closedloop.loop import ClosedLoop
    from mural.closedloop.route import Route

#: heading errors above this count as a box turned round (its velocity then points backwards)
FLIPPED_DEG = 90.0


@dataclass(frozen=True)
class Reading:
    """One road user as seen in the route's frame."""

    offset: float  # m: lateral offset from the route (signed, + to its left)
    toward: float  # m/s: speed towards the route (negative: away from it)
    heading_error: float | None = None  # deg in [0, 180] against the truth (None: the truth)


@dataclass(frozen=True)
class HazardEvidence:
    """The three readings of one hazard at one delivered result (None: nothing on it)."""

    hazard: int  # index into the scenario's hazards
    time: float  # s: the delivery
    keyframe_time: float  # s: the keyframe the result was made from
    resolution: str
    truth: Reading
    box: Reading | None
    score: float | None
    track: Reading | None
    track_hits: int | None
    held_still: bool | None


def reading(route: Route, x: float, y: float, vx: float, vy: float, yaw: float,
            true_yaw: float | None = None) -> Reading:
    """``(x, y)`` moving at ``(vx, vy)`` in the route's frame; ``true_yaw`` gives the heading
    error of ``yaw`` against it."""
    s, d = (float(v) for v in route.frenet(np.array([x, y])))
    h = route.heading_at(s)
    lateral = -vx * math.sin(h) + vy * math.cos(h)  # along the route's left normal
    toward = -math.copysign(1.0, d) * lateral
    err = None
    if true_yaw is not None:
        err = abs(math.degrees(math.remainder(yaw - true_yaw, 2 * math.pi)))
    return Reading(d, toward, err)


@dataclass
class EvidenceLog:
    """Loop observer: the evidence on every hazard of the scenario at every delivered result."""

    rows: list[HazardEvidence] = field(default_factory=list)

    def __call__(self, loop: ClosedLoop, t: float, obs: Observation) -> None:
        for k in range(len(loop.sc.hazards)):
            self.rows.append(self._evidence(loop, t, obs, k))

    def _evidence(self, loop: ClosedLoop, t: float, obs: Observation,
                  hazard: int) -> HazardEvidence:
        sc, route = loop.sc, loop.sc.route
        obj = sc.hazards[hazard]
        vulnerable = sc.world.objects[obj].kind in VULNERABLE
        true_kf = boxes_world(sc.world, obs.time, np.array([obj]))[0]
        truth = reading(route, *true_kf[[0, 1, 7, 8, 6]])
        box, score = self._box(obs, true_kf, vulnerable, loop.cfg.fp_match_dist, route)
        true_now = boxes_world(sc.world, t, np.array([obj]))[0]
        tracks = loop.tracker.confirmed(t)
        k = nearest_of_kind([(tr.x, tr.y) for tr in tracks], [tr.name for tr in tracks],
                            true_now[0], true_now[1], vulnerable, loop.cfg.fp_match_dist)
        track = hits = still = None
        if k is not None:
            tr = tracks[k]
            track = reading(route, tr.x, tr.y, tr.vx, tr.vy, tr.yaw, float(true_now[6]))
            hits = tr.hits
            still = bool(held_still([tr], route, loop.cfg.planner)[0])
        res = loop.trace.frames[-1].resolution if loop.trace.frames else ""
        return HazardEvidence(hazard, t, obs.time, res, truth, box, score, track, hits, still)

    @staticmethod
    def _box(obs: Observation, truth: np.ndarray, vulnerable: bool, match_dist: float,
             route: Route) -> tuple[Reading | None, float | None]:
        boxes = np.asarray(obs.boxes, np.float64).reshape(-1, 9)
        j = nearest_of_kind([(b[0], b[1]) for b in boxes], list(obs.names), truth[0], truth[1],
                            vulnerable, match_dist)
        if j is None:
            return None, None
        b = boxes[j]
        return reading(route, *b[[0, 1, 7, 8, 6]], float(truth[6])), float(obs.scores[j])


@dataclass(frozen=True)
class EvidenceSummary:
    """One collision's evidence from the hazard's start to the stop (or the hit)."""

    results: int  # delivered results in that window
    boxed: int  # of them, with a box on the hazard
    flipped: int  # of the boxes, turned round (heading error above FLIPPED_DEG)
    lag_m: float | None  # median: how much farther from the route the box stood than the truth
    true_toward: float | None  # median m/s towards the route: the truth
    box_toward: float | None  # the detector's velocity
    track_toward: float | None  # the confirmed track's (results with one)
    held_still: int  # results whose track the planner held still

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def median_or_none(vals: list[float]) -> float | None:
    """The median to 3 decimals (None: no values)."""
    return round(float(np.median(vals)), 3) if vals else None


def summarize(rows: list[HazardEvidence], hazard: int, since: float,
              until: float) -> EvidenceSummary:
    """``hazard``'s rows whose keyframe is at least ``since`` (its start) and whose delivery
    is at most ``until`` (the stop, or the hit)."""
    rows = [r for r in rows if r.hazard == hazard and r.keyframe_time >= since - 1e-9
            and r.time <= until + 1e-9]
    boxed = [r for r in rows if r.box is not None]
    tracked = [r for r in rows if r.track is not None]
    return EvidenceSummary(
        results=len(rows), boxed=len(boxed),
        flipped=sum((r.box.heading_error or 0.0) > FLIPPED_DEG for r in boxed),
        lag_m=median_or_none([abs(r.box.offset) - abs(r.truth.offset) for r in boxed]),
        true_toward=median_or_none([r.truth.toward for r in rows]),
        box_toward=median_or_none([r.box.toward for r in boxed]),
        track_toward=median_or_none([r.track.toward for r in tracked]),
        held_still=sum(bool(r.held_still) for r in tracked))
