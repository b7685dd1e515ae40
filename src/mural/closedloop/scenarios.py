"""Closed-loop scenarios: a simulator world, the ego's route and start, and scripted hazards.

Every scenario is a function of its seed (layout jitter, actor speeds, the merge's trigger
gap); the truck and the jaywalker start at one trigger gap for every seed.
World frame as in :mod:`mural.data.sim.world`: road surface z = 0, main road along +x centred
on y = 0, the ego drives in the +x direction's lane 0 (y = -lane_width / 2).

- ``dense_urban``: a boulevard through an intersection: lampposts and bollards on the centre
  line (1.75 m from the ego's path), vans double-parked in lane 1, parked cars, pedestrians on
  the sidewalks and on the crosswalks of the crossing road, oncoming traffic and cars waiting
  at the crossing road's red light. The ego's own path is clear: a perfect detector never
  needs to slow; false pedestrians at the poles make it slow (the planner's caution zone).
- ``truck``: a truck pulls out of an alley on the right, hidden by the buildings and a parked
  bus, and stops across the ego's lane for 3 s.
- ``merge``: a slower car in the lane to the right cuts into the ego's lane just ahead.
- ``jaywalker``: a pedestrian steps out in front of a van double-parked in lane 1.

The hazards start when the ego passes a trigger line, so they meet the ego the same way
whatever it did before; they are tuned so that a detector with a short reaction time stops
and one with a long reaction time (latency) does not (see tests/test_closedloop.py,
benchmarks/hazard_margin.py and benchmarks/hazard_reaction.py). :func:`scenario_sha256` is a
digest of what a scenario builds for a seed: finished runs record it, so an edited scenario's
old runs are not read back.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

from mural.closedloop.motion import Scripted
from mural.closedloop.route import Route
from mural.closedloop.vehicle import DEFAULT_PARAMS, VehicleState, from_centre
from mural.data.sim.world import (
    CLASS_MEAN_SIZE,
    Motion,
    RoadLayout,
    SceneObject,
    World,
    make_distractor,
    make_target,
)

# The training recipes' cross-section (mural/recipes/train.yaml): two lanes per direction, a
# bike lane, a parking strip, a sidewalk; the ego in lane 0 (innermost). The models never saw
# another street, so the scenarios keep this one and differ in what stands and moves on it.
# Who uses which seeds: the evaluation the low ones (0-29 so far), training drives
# (closedloop.recording) FIRST_TRAINING_SEED up to FIRST_SELECTION_SEED, and the choice of
# settings and candidates FIRST_SELECTION_SEED on, so that none is judged on what shaped it.
FIRST_TRAINING_SEED = 1000
FIRST_SELECTION_SEED = 2000

LANES = 2
LANE = 3.5
BIKE = 1.5
PARKING = 2.5
SIDEWALK = 3.5
EGO_Y = -LANE / 2
LANE1_Y = -1.5 * LANE
EGO_HALF = DEFAULT_PARAMS.length / 2  # centre to bumper


class ScenarioError(ValueError):
    """An unknown scenario name."""


@dataclass
class Scenario:
    """Everything one closed-loop run needs from the world side."""

    name: str
    kind: str  # "dense" (completion time, false positives) or "hazard" (collisions)
    seed: int
    world: World
    route: Route
    start: VehicleState
    target_speed: float  # m/s
    time_limit: float  # s: a run that has not reached the goal by then is a stall
    hazards: tuple[int, ...] = ()  # indices into world.objects
    scripted: list[Scripted] = field(default_factory=list)

    def update(self, t: float, ego_x: float) -> None:
        """Fire the triggers the ego has passed."""
        for m in self.scripted:
            m.update(t, ego_x)


@dataclass
class _Builder:
    rng: np.random.Generator
    objects: list[SceneObject] = field(default_factory=list)

    def size(self, kind: str, jitter: float = 0.06) -> tuple[float, float, float]:
        mean = np.asarray(CLASS_MEAN_SIZE[kind])
        return tuple(float(v) for v in mean * self.rng.normal(1.0, jitter, 3).clip(0.8, 1.2))  # type: ignore[return-value]

    def target(self, kind: str, x: float, y: float, yaw: float, motion: object = None,
               role: str = "parked", size: tuple[float, float, float] | None = None) -> int:
        m = motion if motion is not None else Motion(x, y, yaw)
        self.objects.append(make_target(len(self.objects), kind, size or self.size(kind),
                                        m, role))  # type: ignore[arg-type]
        return len(self.objects) - 1

    def distractor(self, kind: str, x: float, y: float, height: float, radius: float,
                   facing: float = 0.0, length: float = 0.0, yaw: float = 0.0) -> None:
        self.objects.append(make_distractor(len(self.objects), kind, x, y, yaw, height, radius,
                                            facing, length))

    def facades(self, y: float, x0: float, x1: float, gaps: tuple[tuple[float, float], ...] = ()) -> None:
        """Building walls along y from x0 to x1, leaving ``gaps`` (alleys, side roads)."""
        edges = [x0]
        for a, b in sorted(gaps):
            edges += [a, b]
        edges.append(x1)
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            s = a
            while b - s > 2.0:
                length = float(min(self.rng.uniform(10.0, 30.0), b - s))
                self.distractor("facade", s + length / 2, y, float(self.rng.uniform(6.0, 14.0)),
                                0.3, length=length)
                s += length

    def kerb_furniture(self, y: float, x0: float, x1: float, spacing: float, toward: float,
                       bollards: bool = False) -> None:
        """Lampposts every ``spacing`` metres (and bollards between them) along a kerb."""
        for x in np.arange(x0, x1, spacing):
            x = float(x + self.rng.uniform(-1.0, 1.0))
            self.distractor("lamppost", x, y, float(self.rng.uniform(6.0, 8.5)),
                            float(self.rng.uniform(0.1, 0.15)), facing=toward)
            if bollards:
                for dx in (spacing / 3, 2 * spacing / 3):
                    self.distractor("pole", x + dx, y, float(self.rng.uniform(1.0, 1.6)),
                                    float(self.rng.uniform(0.06, 0.12)))

    def parked_row(self, y: float, x0: float, x1: float, fill: float,
                   kinds: tuple[str, ...] = ("car",)) -> None:
        """Parked vehicles along a parking strip, each slot taken with probability ``fill``."""
        x = x0
        while x < x1:
            kind = kinds[int(self.rng.integers(len(kinds)))]
            size = self.size(kind)
            if self.rng.random() < fill:
                self.target(kind, x + size[0] / 2, y + self.rng.uniform(-0.15, 0.15),
                            float(self.rng.choice([0.0, math.pi], p=[0.8, 0.2])), size=size)
            x += size[0] + float(self.rng.uniform(0.8, 2.5))

    def sidewalk_people(self, y: float, x0: float, x1: float, count: int) -> None:
        for _ in range(count):
            x = float(self.rng.uniform(x0, x1))
            yy = y + float(self.rng.uniform(-0.5, 0.5)) * math.copysign(1.0, y)
            if self.rng.random() < 0.4:
                self.target("pedestrian", x, yy, float(self.rng.uniform(-math.pi, math.pi)),
                            role="standing")
                continue
            speed = float(self.rng.uniform(0.8, 1.6)) * (1 if self.rng.random() < 0.5 else -1)
            m = Motion(x, yy, 0.0 if speed > 0 else math.pi, speed, 0.0)
            self.target("pedestrian", x, yy, m.yaw, motion=m, role="walking")


def _road(x_min: float, x_max: float, intersection_x: float | None = None) -> RoadLayout:
    hw = LANES * LANE + BIKE + PARKING
    return RoadLayout(x_min, x_max, hw, SIDEWALK, LANE, LANES, intersection_x, 60.0)


def _ego_start(x: float, v: float) -> VehicleState:
    return from_centre(x, EGO_Y, 0.0, v)


# ---------------------------------------------------------------- dense urban


def dense_urban(seed: int) -> Scenario:
    """250 m through an intersection from standstill at up to 9 m/s (see the module doc)."""
    rng = np.random.default_rng([seed, 7001])
    b = _Builder(rng)
    length, xi = 250.0, float(rng.uniform(110.0, 140.0))
    road = _road(-60.0, length + 60.0, xi)
    hw = road.half_width
    side = hw + SIDEWALK + 0.3
    gap = ((xi - hw - SIDEWALK, xi + hw + SIDEWALK),)
    for sign in (-1.0, 1.0):
        b.facades(sign * side, -50.0, length + 50.0, gap)
        b.kerb_furniture(sign * (hw + 0.45), -20.0, length + 30.0, 12.0,
                         toward=-sign * math.pi / 2, bollards=True)
        for a, c in ((-30.0, gap[0][0] - 2.0), (gap[0][1] + 2.0, length + 40.0)):
            b.parked_row(sign * (hw - PARKING / 2), a, c, 0.7, ("car", "car", "car", "truck"))
            b.sidewalk_people(sign * (hw + SIDEWALK / 2), a, c, int(rng.integers(8, 13)))
    # a boulevard: lampposts and bollards on the centre line, 1.75 m from the ego's path
    for x in np.arange(-10.0, length + 30.0, 14.0):
        x = float(x + rng.uniform(-1.0, 1.0))
        if abs(x - xi) < hw + 3.0:
            continue
        b.distractor("lamppost", x, 0.0, float(rng.uniform(7.0, 9.0)), 0.14, facing=math.pi / 2)
        for dx in (4.7, 9.3):
            if abs(x + dx - xi) >= hw + 3.0:
                b.distractor("pole", x + dx, 0.0, float(rng.uniform(1.0, 1.6)), 0.1)
    # delivery vans double-parked in lane 1, beside the ego's lane
    for _ in range(int(rng.integers(2, 4))):
        x = float(rng.uniform(20.0, length - 20.0))
        if abs(x - xi) > hw + 8.0:
            b.target("truck", x, LANE1_Y, 0.0, role="stopped", size=(5.5, 2.1, 2.6))
    # pedestrians on the crosswalks over the crossing road: they never enter the main road
    for sign in (-1.0, 1.0):
        y = sign * (hw + SIDEWALK / 2)
        for _ in range(int(rng.integers(3, 6))):
            speed = float(rng.uniform(0.9, 1.5)) * (1 if rng.random() < 0.5 else -1)
            x0 = xi - math.copysign(hw, speed) + float(rng.uniform(-2.0, 2.0))
            t0 = float(rng.uniform(0.0, 30.0))
            walk = 2 * hw / abs(speed)
            m = Scripted((x0, y), 0.0 if speed > 0 else math.pi, np.array([0.0, walk]),
                         np.array([[0.0, 0.0], [speed * walk, 0.0]]), t_trigger=t0)
            b.target("pedestrian", x0, y, m.yaw0, motion=m, role="crossing")
    # cars waiting at the crossing road's red light, both approaches
    for sign in (-1.0, 1.0):
        x_lane = xi + sign * LANE / 2
        y = -sign * (hw + 4.0)
        for k in range(int(rng.integers(1, 4))):
            yaw = sign * math.pi / 2
            b.target("car", x_lane, y - sign * k * 6.5, yaw, role="stopped")
    # oncoming traffic in the other lane
    for _ in range(int(rng.integers(3, 6))):
        x0 = float(rng.uniform(40.0, 400.0))
        speed = float(rng.uniform(6.0, 9.0))
        m = Motion(x0, LANE / 2, math.pi, -speed, 0.0)
        b.target("car", x0, LANE / 2, math.pi, motion=m, role="moving")
    route = Route.straight(0.0, EGO_Y, 0.0, length)
    scripted = [o.motion for o in b.objects if isinstance(o.motion, Scripted)]
    return Scenario("dense_urban", "dense", seed, World(road, b.objects), route,
                    _ego_start(0.0, 0.0), 9.0, 70.0, (), scripted)  # type: ignore[arg-type]


# ---------------------------------------------------------------- hazards

HAZARD_SPEED = 8.0  # m/s, the paper's "approximately 8 m/s"
# How far the ego is from a hazard's trigger when the hazard starts, one gap for every seed (a
# seed-drawn gap spread the oracles' critical gaps by more than the 150/185 ms band). Chosen by
# docs/hazard_redesign.md's second rule, oracles only (benchmarks/hazard_margin.py, seeds
# 2060-2099): the largest gap at which an oracle of 150 ms (the deadline at 8 m/s) collides,
# plus 0.4 m (one 50 ms sweep of ego travel), so that a detector meeting the deadline has a
# margin. The truck's oracle needs 300 points of it (what the shipped model needs), the
# jaywalker's 5. The merge keeps its seed-drawn gap: no one gap kept a 150 ms oracle clear of
# it (at 7.98, 8.10 and 8.20 m it collided in 1 of 20, while 185 ms did in 5 to 7).
# Run there (benchmarks/results/hazard_redesign2_check/): 150 ms collides in 0 of the 40 seeds
# (0 at 0.4 m less too), 185 ms in 12 and 9, 250 ms in 30 and 30.
TRUCK_GAP = 25.28  # m: the 150 ms oracle's worst critical gap 24.88, plus 0.4
JAYWALKER_GAP = 19.81  # m: 19.41, plus 0.4


def _hazard_street(b: _Builder, length: float,
                   gaps: tuple[tuple[float, float], ...] = ()) -> RoadLayout:
    road = _road(-60.0, length + 60.0, None)
    hw = road.half_width
    for sign in (-1.0, 1.0):
        b.facades(sign * (hw + SIDEWALK + 0.3), -50.0, length + 50.0, gaps if sign < 0 else ())
        b.kerb_furniture(sign * (hw + 0.45), -20.0, length + 30.0, 20.0, toward=-sign * math.pi / 2)
        b.sidewalk_people(sign * (hw + SIDEWALK / 2), -20.0, length + 30.0,
                          int(b.rng.integers(3, 7)))
    return road


def _hazard(name: str, b: _Builder, road: RoadLayout, length: float, motion: Scripted,
            hazard: int, seed: int) -> Scenario:
    route = Route.straight(0.0, EGO_Y, 0.0, length)
    return Scenario(name, "hazard", seed, World(road, b.objects), route,
                    _ego_start(0.0, HAZARD_SPEED), HAZARD_SPEED, 30.0, (hazard,), [motion])


def jaywalker(seed: int) -> Scenario:
    """A pedestrian steps out in front of a van double-parked in lane 1, 45 m ahead."""
    rng = np.random.default_rng([seed, 7002])
    b = _Builder(rng)
    length = 100.0
    road = _hazard_street(b, length)
    hw = road.half_width
    x_h = 45.0 + float(rng.uniform(-3.0, 3.0))
    park_y = -(hw - PARKING / 2)
    b.parked_row(park_y, 5.0, length + 30.0, 0.7)
    van = (5.5, 2.1, 2.6)
    b.target("truck", x_h - 1.0 - van[0] / 2, LANE1_Y, 0.0, size=van, role="stopped")
    speed = float(rng.uniform(1.6, 2.0))
    y0, y1 = LANE1_Y - 1.1, LANE + 1.0
    rng.uniform()  # the old trigger jitter's draw, kept so that a seed's layout stays as tuned
    m = Scripted((x_h, y0), math.pi / 2, np.array([0.0, (y1 - y0) / speed]),
                 np.array([[0.0, 0.0], [0.0, y1 - y0]]), trigger_gap=JAYWALKER_GAP)
    k = b.target("pedestrian", x_h, y0, math.pi / 2, motion=m, role="crossing")
    return _hazard("jaywalker", b, road, length, m, k, seed)


def truck(seed: int) -> Scenario:
    """A truck pulls out of an alley on the right, behind a parked bus, and stops across the
    ego's lane for 3 s."""
    rng = np.random.default_rng([seed, 7003])
    b = _Builder(rng)
    length = 100.0
    x_h = 50.0 + float(rng.uniform(-3.0, 3.0))  # centre line of the alley
    road = _hazard_street(b, length, gaps=((x_h - 5.0, x_h + 5.0),))
    hw = road.half_width
    park_y = -(hw - PARKING / 2)
    # the bus covers the near half of the alley's mouth: from the road, the truck (in the far
    # half) shows only once its nose is past the bus, whatever the ego's distance
    bus = b.size("bus")
    b.target("bus", x_h + 1.0 - bus[0] / 2, park_y, 0.0, size=bus)
    b.parked_row(park_y, 5.0, x_h - 1.5 - bus[0], 0.7)
    b.parked_row(park_y, x_h + 6.0, length + 30.0, 0.7)
    x_t = x_h + 2.5
    size = b.size("truck")
    speed = float(rng.uniform(6.0, 7.0))
    y0 = -(hw + SIDEWALK + 2.0 + size[0] / 2)
    y1 = LANE + 2.0
    # it stops across lanes 1 and 0 (waiting to turn, say) for 3 s, then drives on. Its gap
    # (TRUCK_GAP) was chosen with an oracle that needs 300 points of it (mural_pp_drive finds
    # it at 300-1,600)
    t_in = (EGO_Y - y0) / speed
    rng.uniform()  # the old trigger jitter's draw, kept so that a seed's layout stays as tuned
    m = Scripted((x_t, y0), math.pi / 2,
                 np.array([0.0, t_in, t_in + 3.0, t_in + 3.0 + (y1 - EGO_Y) / speed]),
                 np.array([[0.0, 0.0], [0.0, EGO_Y - y0], [0.0, EGO_Y - y0], [0.0, y1 - y0]]),
                 trigger_gap=TRUCK_GAP)
    k = b.target("truck", x_t, y0, math.pi / 2, motion=m, role="moving", size=size)
    return _hazard("truck", b, road, length, m, k, seed)


def merge(seed: int) -> Scenario:
    """A car in the right lane, slower than the ego, cuts into the ego's lane just ahead."""
    rng = np.random.default_rng([seed, 7004])
    b = _Builder(rng)
    length = 110.0
    road = _hazard_street(b, length)
    hw = road.half_width
    park_y = -(hw - PARKING / 2)
    b.parked_row(park_y, -20.0, length + 30.0, 0.5)
    size = b.size("car")
    v_car = float(rng.uniform(2.5, 3.5))
    lateral = float(rng.uniform(2.3, 2.9))
    lane1 = LANE1_Y
    x0 = float(rng.uniform(28.0, 32.0))  # it starts ahead of the ego and is overtaken
    t_side = (EGO_Y - lane1) / lateral  # seconds to move one lane left
    # after the cut it speeds up (6 then 10 m/s), so the ego is not stuck behind it
    times = np.array([0.0, t_side, t_side + 2.0, t_side + 22.0])
    xs = np.cumsum([0.0, v_car * t_side, 6.0 * 2.0, 10.0 * 20.0])
    m = Scripted((x0, lane1), 0.0, times,
                 np.column_stack([xs, [0.0, EGO_Y - lane1, EGO_Y - lane1, EGO_Y - lane1]]),
                 cruise=(v_car, 0.0),
                 trigger_gap=size[0] / 2 + EGO_HALF + float(rng.uniform(3.5, 5.0)))
    k = b.target("car", x0, lane1, 0.0, motion=m, role="moving", size=size)
    return _hazard("merge", b, road, length, m, k, seed)


SCENARIOS: dict[str, Callable[[int], Scenario]] = {
    "dense_urban": dense_urban,
    "truck": truck,
    "merge": merge,
    "jaywalker": jaywalker,
}
HAZARD_SCENARIOS = ("truck", "merge", "jaywalker")


def build_scenario(name: str, seed: int) -> Scenario:
    """A fresh scenario (its scripted actors are untriggered)."""
    if name not in SCENARIOS:
        raise ScenarioError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    return SCENARIOS[name](int(seed))


@functools.lru_cache(maxsize=256)
def scenario_sha256(name: str, seed: int) -> str:
    """A digest of everything the scenario builds for this seed (layout, meshes, route, scripts):
    a finished run records it, so a run of an older version of a scenario is not read back as
    one of the current version."""
    blob = json.dumps(_canonical(build_scenario(name, seed)), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _canonical(x: Any) -> Any:
    if is_dataclass(x) and not isinstance(x, type):
        return [type(x).__name__, {f.name: _canonical(getattr(x, f.name)) for f in fields(x)}]
    if isinstance(x, np.ndarray):
        # rounded: the last bits of trigonometry may differ between platforms' maths libraries
        a = np.round(x, 6) if x.dtype.kind == "f" else x
        return [str(x.dtype), list(x.shape), hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()]
    if isinstance(x, (list, tuple)):
        return [_canonical(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _canonical(v) for k, v in x.items()}
    if isinstance(x, np.generic):
        return _canonical(x.item())
    if isinstance(x, float):
        return repr(round(x, 6))
    if x is None or isinstance(x, (bool, int, str)):
        return x
    raise TypeError(f"scenario_sha256: no canonical form for {type(x).__name__}")
