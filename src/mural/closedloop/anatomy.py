"""Where a hazard collision lost its time: the hazard's timeline in one run, from a run record.

A collision with a hazard ends a chain: the hazard starts its manoeuvre (a truck pulls out, a
car cuts in, a pedestrian steps out), the detector finds it, the result reaches the tracker
after the job's latency, the tracker confirms a track after ``min_hits`` updates, and the
planner reads the track's motion as a conflict and stops. The loop records, per detection
frame, the newest sweep's returns on each hazard and its true box; :func:`collision_anatomy`
reads the chain back. A box lies *on* the hazard when its centre is within the loop's
``fp_match_dist`` of the true one and the planner would read it as the same kind of road user
(vulnerable or vehicle): a pedestrian on the sidewalk by an alley is no sighting of the truck
in it.

- *detected*: the first frame after the start with a box on the hazard that begins a run of
  ``min_hits`` such frames, each within the tracker's ``max_age`` of the last (a lone box
  whose track died does not count), and its delivery;
- *confirmed*: the delivery of the run's ``min_hits``-th frame, when the tracker could first
  hand the planner a confirmed track (the reading ignores association: it assumes the boxes
  reached one track);
- *stop*: the planner's first stop command from the detection's delivery on (for whatever
  track; from the start when nothing was detected).

Then one question of kinematics at each link: had the ego braked at ``max_decel`` at that
instant, would it have stopped within what it drove from there to the hit? The verdict names
the first link from which it would not have: ``detected too late`` (a shorter latency or an
earlier detection was needed), ``confirmed too late`` (the tracker's confirmation cost it),
or, when even the confirmation left room, ``tracked in time, stopped late``: the time went
in reading the track as a conflict (its box and velocity lagging the manoeuvre, as a cutting-
in car's do, or the planner's rules). ``read_as`` says how the planner read the hazard's track
on most plan steps from the confirmation to the stop (the loop records it per step): held
still (the walking-pace rule, or a vehicle's speed within its noise), moving clear of the
corridor, or no confirmed track on it at all. The check stops the ego on its recorded path and leaves
the hazard as it moved, so "would have stopped" is necessary for avoiding the hit, not
sufficient (a pedestrian can walk into a stopped car).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from mural.closedloop.planner import VULNERABLE, nearest_of_kind

#: Returns on the hazard in the newest sweep for it to count as visible (the oracle's
#: ``min_points``); reported only, the chain starts with a box on it.
VISIBLE_POINTS = 5

NOT_DETECTED = "not detected"
DETECTED_TOO_LATE = "detected too late"
CONFIRMED_TOO_LATE = "confirmed too late"
STOPPED_LATE = "tracked in time, stopped late"
VERDICTS = (NOT_DETECTED, DETECTED_TOO_LATE, CONFIRMED_TOO_LATE, STOPPED_LATE)


@dataclass(frozen=True)
class CollisionAnatomy:
    """One hazard collision's chain (s of sim time; None: the link did not happen before the
    hit). Distances in m: a full brake's from the speed at a link, and what the ego drove
    from that link to the hit."""

    scenario: str
    method: str
    seed: int
    started_at: float  # the hazard's manoeuvre
    collision_at: float
    collision_speed: float  # m/s
    visible_at: float | None  # keyframe time of the first frame with VISIBLE_POINTS on it
    detected_at: float | None  # keyframe time of the detection (see the module doc)
    delivered_at: float | None  # when it reached the tracker
    resolution: str | None  # the size it ran at
    confirmed_at: float | None
    stop_at: float | None  # the first stop from the delivery on (from the start: not detected)
    braking_at_delivery: float | None
    left_at_delivery: float | None
    braking_at_confirmation: float | None
    left_at_confirmation: float | None
    verdict: str
    # how the planner read the hazard's track on most plan steps from the confirmation to the
    # stop (or the hit): loop.HazardTrack's none, held still, moving clear (None: no window,
    # or a record made before the loop kept it)
    read_as: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def collision_anatomy(record: dict[str, Any]) -> CollisionAnatomy | None:
    """The chain of ``record``'s hazard collision (None: the run hit no hazard, or was
    recorded before the loop kept hazard sightings)."""
    m, trace = record["metrics"], record["trace"]
    hazard = m.get("collision_hazard")  # absent from records made before the sightings
    if not m.get("hazard_collision") or hazard is None:
        return None
    t_c, start = float(m["collision_time"]), m["hazard_starts"][hazard] or 0.0
    # a car in the next lane is seen long before it cuts in: the chain starts with the manoeuvre
    frames = [f for f in trace["frames"]
              if f["t_start"] >= start - 1e-9 and f["t_done"] <= t_c + 1e-9]
    visible = next((f["t_start"] for f in frames
                    if f["hazard_points"][hazard] >= VISIBLE_POINTS), None)
    match_dist, hits, max_age, decel = _settings(record)
    on = _on_hazard(frames, hazard, m["collision_kind"] in VULNERABLE, match_dist)
    run = _first_run(frames, on, hits, max_age, t_c)
    ego = np.asarray(trace["ego"], dtype=np.float64).reshape(-1, 5)
    head = (m["scenario"], m["method"], m["seed"], start, t_c, _speed(ego, t_c), visible)
    if not run:
        return CollisionAnatomy(*head, None, None, None, None, _first_stop(trace, start, t_c),
                                None, None, None, None, NOT_DETECTED)
    t_d = float(run[0]["t_done"])
    t_k = float(run[-1]["t_done"]) if len(run) == hits else None
    brake_d, left_d = _margin(ego, t_d, t_c, decel)
    brake_k, left_k = _margin(ego, t_k, t_c, decel) if t_k is not None else (None, None)
    if brake_d >= left_d:
        verdict = DETECTED_TOO_LATE
    elif brake_k is None or left_k is None or brake_k >= left_k:
        verdict = CONFIRMED_TOO_LATE
    else:
        verdict = STOPPED_LATE
    stop = _first_stop(trace, t_d, t_c)
    read = _read_as(trace, hazard, t_k, stop if stop is not None else t_c) if t_k else None
    return CollisionAnatomy(*head, run[0]["t_start"], t_d, run[0]["resolution"], t_k, stop,
                            brake_d, left_d, brake_k, left_k, verdict, read)


def _settings(record: dict[str, Any]) -> tuple[float, int, float, float]:
    """The loop settings the chain depends on, as the run recorded them: match distance, the
    tracker's min_hits and max_age, the planner's max_decel."""
    loop = record["loop"]
    return (float(loop["fp_match_dist"]), int(loop["tracker"]["min_hits"]),
            float(loop["tracker"]["max_age"]), float(loop["planner"]["max_decel"]))


def _on_hazard(frames: list[dict[str, Any]], hazard: int, vulnerable: bool,
               match_dist: float) -> list[bool]:
    """Per frame: whether a box lay on the hazard (see the module doc)."""
    out = []
    for f in frames:
        x, y = f["hazard_boxes"][hazard][:2]
        points = [(b[0], b[1]) for b in f["boxes"]]
        out.append(nearest_of_kind(points, f["names"], x, y, vulnerable, match_dist) is not None)
    return out


def _first_run(frames: list[dict[str, Any]], on: list[bool], hits: int,
               max_age: float, t_c: float) -> list[dict[str, Any]]:
    """The first ``hits`` frames with a box on the hazard (``on``), none more than ``max_age`` after
    the last (the tracker keeps a track that long without an update); fewer: the run still
    alive at the hit ``t_c``, which came first; none: no box on it, or only runs that died."""
    run: list[dict[str, Any]] = []
    for f, found in zip(frames, on, strict=True):
        if not found:
            continue
        if run and f["t_start"] - run[-1]["t_start"] > max_age + 1e-9:
            run = []
        run.append(f)
        if len(run) == hits:
            return run
    return run if run and t_c - run[-1]["t_start"] <= max_age + 1e-9 else []


def _margin(ego: np.ndarray, t: float, t_c: float, decel: float) -> tuple[float, float]:
    """A full brake's stopping distance from the speed at ``t``, and what the ego drove from
    ``t`` to the hit at ``t_c``."""
    return _speed(ego, t) ** 2 / (2 * decel), _driven(ego, t, t_c)


def _speed(ego: np.ndarray, t: float) -> float:
    return float(np.interp(t, ego[:, 0], ego[:, 4])) if len(ego) else 0.0


def _driven(ego: np.ndarray, t0: float, t1: float) -> float:
    """Metres the ego drove between ``t0`` and ``t1``, from its sampled speeds (the last
    sample's speed carried on to ``t1``)."""
    t, v = ego[:, 0], ego[:, 4]
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])

    def at(x: float) -> float:
        if x <= t[-1]:
            return float(np.interp(x, t, dist))
        return float(dist[-1] + v[-1] * (x - t[-1]))

    return at(t1) - at(t0)


def _first_stop(trace: dict[str, Any], t0: float, t1: float) -> float | None:
    for (t, *_), reason in zip(trace["ego"], trace["commands"], strict=True):
        if t0 - 1e-9 <= t <= t1 and reason == "stop":
            return float(t)
    return None


def _read_as(trace: dict[str, Any], hazard: int, t0: float, t1: float) -> str | None:
    """The planner's most frequent reading of the hazard's track on the plan steps in
    [t0, t1) (see ``read_as``)."""
    reads = trace.get("hazard_tracks")
    if not reads:
        return None
    window = [r[hazard] for (t, *_), r in zip(trace["ego"], reads, strict=True)
              if t0 - 1e-9 <= t < t1 - 1e-9]
    return max(dict.fromkeys(window), key=window.count) if window else None


def verdict_counts(collisions: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per method (in first-seen order): how many of its collisions had each verdict (as
    :meth:`CollisionAnatomy.to_dict` dicts)."""
    out: dict[str, dict[str, int]] = {}
    for a in collisions:
        per = out.setdefault(a["method"], dict.fromkeys(VERDICTS, 0))
        per[a["verdict"]] += 1
    return out


def anatomies(records: list[dict[str, Any]]) -> list[CollisionAnatomy]:
    """Every hazard collision in ``records`` that has a chain, in method, scenario, seed
    order."""
    out = [a for r in records if (a := collision_anatomy(r)) is not None]
    return sorted(out, key=lambda a: (a.method, a.scenario, a.seed))
