"""Scene generation from a recipe, and simulation of a scene into sweeps and keyframes.

:func:`generate_world` draws a road layout, traffic, pedestrians and clutter from a recipe and
a seed; :class:`EgoPath` drives the sensor along a lane (through the intersection when there is
one); :func:`simulate_scene` casts every sweep and merges keyframes as nuScenes does.

Layout (world frame, road surface z = 0): the main road runs along +x, the ego starts at x = 0
in lane ``ego.lane`` of the +x direction. The cross-section from the centre line outwards on
each side is: driving lanes, bike lane, parking strip, kerb, sidewalk, building facades.
The crossing road runs along y at ``intersection_x``; its traffic waits at the red light
(``vehicle.stopped``) or drives away from the intersection, so it never meets main-road
traffic, and pedestrians cross it on the crosswalks.

Moving vehicles in one lane share that lane's speed, so traffic never drives through itself;
the ego's lane moves at the ego's speed.

Keyframes: keyframe ``k`` is sweep ``K - 1 + k * interval`` merged with its ``K - 1``
predecessors, each moved into the keyframe's ego frame, with ``time_lag = t_key - t_sweep``.

Visibility (``Frame.visibility``) is measured on the keyframe's own sweep: among the rays
aimed into an object's box, the fraction that reach the object rather than something in
front of it (rays that pass through the box without touching the object count for neither);
0 when no ray is aimed into the box.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from mural.data.records import Sweep, SweepSequence
from mural.data.sim.geometry import (
    invert_pose,
    points_in_boxes,
    pose_from_xyz_yaw,
    transform_points,
    wrap_angle,
    yaw_of,
)
from mural.data.sim.lidar import Lidar, Scan
from mural.data.sim.recipe import Recipe, load_recipe, recipe_seeds
from mural.data.sim.world import (
    CLASS_MEAN_SIZE,
    CYCLE_HEIGHT,
    VEHICLES,
    Motion,
    RoadLayout,
    SceneObject,
    World,
    make_distractor,
    make_target,
)
from mural.types import NUSCENES_CLASSES, Boxes, Frame, PointCloud

# ---------------------------------------------------------------- ego


@dataclass(frozen=True)
class EgoPath:
    """The ego drives straight along its lane at constant speed; the sensor sits at ``height``."""

    x: float
    y: float
    yaw: float
    speed: float
    height: float

    def pose_at(self, t: float) -> np.ndarray:
        """4x4 world-from-ego (= world-from-LiDAR) at time ``t``."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = self.speed * t
        return pose_from_xyz_yaw(self.x + c * d, self.y + s * d, self.height, self.yaw)


# ---------------------------------------------------------------- layout helpers


@dataclass(frozen=True)
class Strip:
    """A band parallel to one road direction: ``lateral`` metres right of the road axis.

    A point on it is ``origin + s * heading_vector + lateral * right_vector``.
    """

    key: str
    heading: float
    origin: tuple[float, float]
    lateral: float
    sections: tuple[tuple[float, float], ...]  # allowed intervals of s

    def xy(self, s: float, lateral_offset: float = 0.0) -> tuple[float, float]:
        c, sn = np.cos(self.heading), np.sin(self.heading)
        lat = self.lateral + lateral_offset
        return (self.origin[0] + s * c + lat * sn, self.origin[1] + s * sn - lat * c)

    def sample_s(self, rng: np.random.Generator, margin: float) -> float | None:
        usable = [(a + margin, b - margin) for a, b in self.sections if b - a > 2 * margin]
        if not usable:
            return None
        lengths = np.array([b - a for a, b in usable])
        a, b = usable[int(rng.choice(len(usable), p=lengths / lengths.sum()))]
        return float(rng.uniform(a, b))


@dataclass
class Occupancy:
    """Taken intervals of s per strip, so placed objects do not overlap."""

    taken: dict[str, list[tuple[float, float]]] = field(default_factory=dict)

    def take(self, strip: Strip, s: float, length: float, gap: float = 1.0) -> bool:
        lo, hi = s - length / 2 - gap, s + length / 2 + gap
        spans = self.taken.setdefault(strip.key, [])
        if any(lo < b and a < hi for a, b in spans):
            return False
        spans.append((lo, hi))
        return True


@dataclass
class Layout:
    road: RoadLayout
    lanes: list[Strip]  # driving lanes, main road, both directions
    lane_speed: dict[str, float]
    cross_lanes_in: list[Strip]  # crossing road, approaching the intersection
    cross_lanes_out: list[Strip]  # crossing road, leaving it
    bike: list[Strip]
    parking: list[Strip]
    kerb: list[Strip]  # sidewalk, kerb side (furniture: poles, trees)
    sidewalk: list[Strip]
    facade: list[Strip]
    crosswalks: list[Strip]


def _minus(lo: float, hi: float, cut: tuple[float, float] | None) -> tuple[tuple[float, float], ...]:
    if cut is None:
        return ((lo, hi),)
    return tuple((a, b) for a, b in ((lo, min(hi, cut[0])), (max(lo, cut[1]), hi)) if b > a)


def _build_layout(recipe: Recipe, rng: np.random.Generator, travel: float) -> Layout:
    rd, sensor = recipe.road, recipe.sensor
    n, w = rd.lanes_per_direction, rd.lane_width
    hw = n * w + rd.bike_lane_width + rd.parking_width
    margin = sensor.max_range + 20.0
    x_min = -margin
    x_max = x_min + max(rd.segment_length, travel + 2 * margin)
    xi = None
    if rd.intersection:
        pos = rd.intersection_position
        xi = float(travel * rng.uniform(pos.min, pos.max))
    ch = rd.cross_road_length / 2
    road = RoadLayout(x_min, x_max, hw, rd.sidewalk_width, w, n, xi, ch)
    cut_main = None if xi is None else (xi - hw - rd.sidewalk_width, xi + hw + rd.sidewalk_width)
    cut_cross = (-hw - rd.sidewalk_width, hw + rd.sidewalk_width)

    # directions: (key, heading, axis origin, s range, cut of the kerb-side strips)
    dirs = [("E", 0.0, (0.0, 0.0), (x_min, x_max), cut_main),
            ("W", np.pi, (0.0, 0.0), (-x_max, -x_min), None if xi is None else (-cut_main[1], -cut_main[0]))]  # fmt: skip # noqa: E501
    if xi is not None:
        dirs += [("N", np.pi / 2, (xi, 0.0), (-ch, ch), cut_cross),
                 ("S", -np.pi / 2, (xi, 0.0), (-ch, ch), cut_cross)]  # fmt: skip
    out: dict[str, list[Strip]] = {k: [] for k in ("lanes", "in", "out", "bike", "parking", "kerb",
                                                   "sidewalk", "facade", "cross")}  # fmt: skip
    speeds: dict[str, float] = {}
    for key, hd, org, (lo, hi), cut in dirs:
        side = _minus(lo, hi, cut)
        main = key in ("E", "W")
        for i in range(n):
            lat = (i + 0.5) * w
            if main:
                lane = Strip(f"{key}lane{i}", hd, org, lat, ((lo, hi),))
                out["lanes"].append(lane)
                vs = recipe.behaviour.vehicle_speed
                speeds[lane.key] = float(rng.uniform(vs.min, vs.max))
            else:
                out["in"].append(Strip(f"{key}in{i}", hd, org, lat, ((lo, -hw - 1.0),)))
                out["out"].append(Strip(f"{key}out{i}", hd, org, lat, ((hw + 1.0, hi),)))
        if rd.bike_lane_width > 0:
            bike = Strip(f"{key}bike", hd, org, n * w + rd.bike_lane_width / 2,
                         ((lo, hi),) if main else side)  # fmt: skip
            out["bike"].append(bike)
            cs = recipe.behaviour.cycle_speed
            speeds[bike.key] = float(rng.uniform(cs.min, cs.max))
        if rd.parking_width > 0:
            out["parking"].append(Strip(f"{key}park", hd, org, hw - rd.parking_width / 2, side))
        out["kerb"].append(Strip(f"{key}kerb", hd, org, hw + 0.6, side))
        out["sidewalk"].append(Strip(f"{key}walk", hd, org, hw + rd.sidewalk_width / 2, side))
        out["facade"].append(Strip(f"{key}facade", hd, org, hw + rd.sidewalk_width + 0.3, side))
    if xi is not None:
        # crosswalks over the crossing road, on the lines of the main road's sidewalks
        for sign in (-1.0, 1.0):
            y = sign * (hw + rd.sidewalk_width / 2)
            out["cross"].append(Strip(f"xwalk{sign:+.0f}", 0.0, (xi, y), 0.0, ((-hw, hw),)))
    return Layout(road, out["lanes"], speeds, out["in"], out["out"], out["bike"], out["parking"],
                  out["kerb"], out["sidewalk"], out["facade"], out["cross"])  # fmt: skip


# ---------------------------------------------------------------- placement


@dataclass
class _Placer:
    recipe: Recipe
    rng: np.random.Generator
    layout: Layout
    ego: EgoPath
    duration: float
    objects: list[SceneObject] = field(default_factory=list)
    occ: Occupancy = field(default_factory=Occupancy)

    def _size(self, kind: str, rider: bool = False) -> tuple[float, float, float]:
        mean = np.array(CLASS_MEAN_SIZE[kind])
        if kind in CYCLE_HEIGHT and (kind, rider) in CYCLE_HEIGHT:
            mean[2] = CYCLE_HEIGHT[(kind, rider)]
        j = self.recipe.behaviour.size_jitter
        scale = self.rng.normal(1.0, j) * self.rng.normal(1.0, j / 2, 3)
        return tuple(float(v) for v in mean * np.clip(scale, 0.6, 1.5))  # type: ignore[return-value]

    def _add(self, kind: str, size: tuple[float, float, float], strip: Strip, s: float,
             role: str, speed: float = 0.0, yaw_offset: float = 0.0, rider: bool = False,
             lateral: float = 0.0) -> SceneObject:  # fmt: skip
        x, y = strip.xy(s, lateral)
        hd = strip.heading
        yaw = float(wrap_angle(hd + yaw_offset))
        m = Motion(x, y, yaw, speed * np.cos(hd), speed * np.sin(hd))
        obj = make_target(len(self.objects), kind, size, m, role, rider)
        self.objects.append(obj)
        return obj

    def _pick(self, strips: list[Strip], length: float, gap: float = 1.0,
              avoid_ego: bool = False) -> tuple[Strip, float] | None:  # fmt: skip
        for _ in range(12):
            if not strips:
                return None
            strip = strips[int(self.rng.integers(len(strips)))]
            s = strip.sample_s(self.rng, length / 2 + gap)
            if s is None:
                continue
            if avoid_ego and strip.key == self._ego_lane and abs(s - self.ego.x) < length / 2 + 8:
                continue
            if self.occ.take(strip, s, length, gap):
                return strip, s
        return None

    @property
    def _ego_lane(self) -> str:
        return f"Elane{self.recipe.ego.lane}"

    def vehicle(self, kind: str) -> None:
        b = self.recipe.behaviour
        u = self.rng.random()
        lay = self.layout
        cycle = kind == "motorcycle"
        if u < b.vehicle_parked_fraction:
            size = self._size(kind, rider=False)
            got = self._pick(lay.parking or lay.kerb, size[0])
            if got:
                flip = np.pi * float(self.rng.random() < 0.2)
                self._add(kind, size, *got, "parked", yaw_offset=flip)
            return
        size = self._size(kind, rider=cycle)
        if u < b.vehicle_parked_fraction + b.vehicle_stopped_fraction:
            # waiting at the red light of the crossing road, or double-parked without one
            got = self._pick(lay.cross_lanes_in or lay.parking or lay.kerb, size[0], gap=0.8)
            if got:
                self._add(kind, size, *got, "stopped", rider=cycle)
            return
        if lay.cross_lanes_out and self.rng.random() < 0.2:
            got = self._pick(lay.cross_lanes_out, size[0], gap=3.0)
            if got:
                vs = b.vehicle_speed
                self._add(kind, size, *got, "moving", float(self.rng.uniform(vs.min, vs.max)),
                          rider=cycle)  # fmt: skip
            return
        trailer = kind == "trailer"
        length = size[0] + (7.0 if trailer else 0.0)
        got = self._pick(lay.lanes, length, gap=4.0, avoid_ego=True)
        if not got:
            return
        strip, s = got
        speed = self.ego.speed if strip.key == self._ego_lane else lay.lane_speed[strip.key]
        if trailer:
            # a moving trailer is pulled by a tractor (annotated as a truck, as in nuScenes)
            tractor = (6.0, size[1], 3.2)
            self._add(kind, size, strip, s - 3.5, "moving", speed)
            self._add("truck", tractor, strip, s + length / 2 - 3.0, "moving", speed)
            return
        self._add(kind, size, strip, s, "moving", speed, rider=cycle)

    def bicycle(self) -> None:
        lay, b = self.layout, self.recipe.behaviour
        if self.rng.random() < b.cycle_parked_fraction or not (lay.bike or lay.lanes):
            size = self._size("bicycle", rider=False)
            got = self._pick(lay.facade, size[0], gap=0.3)
            if got:
                self._add("bicycle", size, *got, "parked", lateral=-0.9,
                          yaw_offset=float(self.rng.choice([0.0, np.pi / 2, np.pi])))  # fmt: skip
            return
        size = self._size("bicycle", rider=True)
        strips = lay.bike or lay.parking
        got = self._pick(strips, size[0], gap=2.0)
        if got:
            strip, s = got
            speed = lay.lane_speed.get(strip.key, b.cycle_speed.min)
            self._add("bicycle", size, strip, s, "moving", speed, rider=True)

    def pedestrian(self) -> None:
        lay, b, rng = self.layout, self.recipe.behaviour, self.rng
        size = self._size("pedestrian")
        u = rng.random()
        sw = self.recipe.road.sidewalk_width
        if u < b.pedestrian_crossing_fraction and lay.crosswalks:
            self._crossing(size)
            return
        strip = lay.sidewalk[int(rng.integers(len(lay.sidewalk)))]
        s = strip.sample_s(rng, 1.0)
        if s is None:
            return
        lat = float(rng.uniform(-0.3, 0.3) * sw)
        if u < b.pedestrian_crossing_fraction + b.pedestrian_standing_fraction:
            self._add("pedestrian", size, strip, s, "standing", lateral=lat,
                      yaw_offset=float(rng.uniform(-np.pi, np.pi)))  # fmt: skip
            return
        ps = b.pedestrian_speed
        speed = float(rng.uniform(ps.min, ps.max))
        back = rng.random() < 0.5  # walk either way along the sidewalk
        obj = self._add("pedestrian", size, strip, s, "walking", speed, lateral=lat,
                        yaw_offset=np.pi if back else 0.0)  # fmt: skip
        if back:
            m = obj.motion
            obj.motion = Motion(m.x, m.y, m.yaw, -m.vx, -m.vy)

    def _crossing(self, size: tuple[float, float, float]) -> None:
        rng, lay, b = self.rng, self.layout, self.recipe.behaviour
        strip = lay.crosswalks[int(rng.integers(len(lay.crosswalks)))]
        hw = lay.road.half_width
        speed = float(rng.uniform(b.pedestrian_speed.min, b.pedestrian_speed.max))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        start = -sign * (hw + 0.5)
        lat = float(rng.uniform(-1.0, 1.0))
        t0 = float(rng.uniform(-0.5, 0.8) * self.duration)
        x, y = strip.xy(start, lat)
        walk = 2 * (hw + 0.5) / speed
        # (x, y) is the position at t = 0, so move the start back by what was walked before 0
        done = float(np.clip(0.0, t0, t0 + walk) - t0) * speed
        m = Motion(x + sign * done, y, 0.0 if sign > 0 else np.pi, sign * speed, 0.0,
                   t_begin=t0, t_end=t0 + walk)  # fmt: skip
        self.objects.append(make_target(len(self.objects), "pedestrian", size, m, "crossing"))

    def static_group(self, kind: str, count: int) -> int:
        """A row of cones or barriers along a parking strip, bike lane or kerb; returns placed."""
        lay, rng = self.layout, self.rng
        k = int(min(count, rng.integers(1, 6)))
        size = self._size(kind)
        spacing = float(size[1] + 0.1) if kind == "barrier" else float(rng.uniform(1.2, 3.0))
        strips = (lay.parking + lay.bike) if rng.random() < 0.7 else lay.kerb
        got = self._pick(strips or lay.kerb, spacing * k, gap=0.5)
        if not got:
            return 0
        strip, s = got
        start = s - spacing * (k - 1) / 2
        yaw = np.pi / 2 if kind == "barrier" else 0.0  # a barrier's long side (w) along the road
        for i in range(k):
            self._add(kind, self._size(kind), strip, start + i * spacing, "static", yaw_offset=yaw)
        return k

    def distractors(self, road_len: float) -> None:
        d, rng, lay = self.recipe.distractors, self.rng, self.layout
        for _ in range(int(rng.poisson(d.poles_per_100m * road_len / 100))):
            kind = str(rng.choice(["lamppost", "sign_post", "pole"], p=[0.4, 0.3, 0.3]))
            got = self._pick(lay.kerb, 0.6, gap=0.5)
            if not got:
                continue
            strip, s = got
            x, y = strip.xy(s)
            # the lamp arm and the sign face the road: the left of the strip's right vector
            toward_road = strip.heading + np.pi / 2
            h, r = {"lamppost": (rng.uniform(6.0, 9.0), rng.uniform(0.1, 0.15)),
                    "sign_post": (rng.uniform(2.2, 3.0), 0.04),
                    "pole": (rng.uniform(1.2, 2.2), rng.uniform(0.05, 0.12))}[kind]  # fmt: skip
            self.objects.append(make_distractor(len(self.objects), kind, x, y, 0.0, float(h),
                                                float(r), facing=toward_road))  # fmt: skip
        for _ in range(int(rng.poisson(d.trees_per_100m * road_len / 100))):
            got = self._pick(lay.kerb, 1.5, gap=0.5)
            if got:
                x, y = got[0].xy(got[1], 0.4)
                self.objects.append(make_distractor(len(self.objects), "tree", x, y, 0.0,
                                                    float(rng.uniform(4.0, 9.0)),
                                                    float(rng.uniform(0.15, 0.3))))  # fmt: skip
        for strip in lay.facade:
            for a, b in strip.sections:
                s = a
                while s < b:
                    length = float(min(rng.uniform(8.0, 40.0), b - s))
                    if rng.random() < d.facade_coverage and length > 2.0:
                        x, y = strip.xy(s + length / 2)
                        self.objects.append(make_distractor(
                            len(self.objects), "facade", x, y, strip.heading,
                            float(rng.uniform(4.0, 15.0)), 0.3, length=length))  # fmt: skip
                    s += length


def generate_world(recipe: Recipe, seed: int, duration: float) -> tuple[World, EgoPath]:
    """Draw a world and the ego's path for a scene of ``duration`` seconds."""
    rng = np.random.default_rng([seed, 0])
    es = recipe.ego.speed
    speed = float(rng.uniform(es.min, es.max))
    w = recipe.road.lane_width
    ego = EgoPath(0.0, -(recipe.ego.lane + 0.5) * w, 0.0, speed, recipe.sensor.height)
    layout = _build_layout(recipe, rng, speed * duration)
    road = layout.road
    road_len = road.x_max - road.x_min
    if road.intersection_x is not None:
        road_len += 2 * road.cross_half_length
    placer = _Placer(recipe, rng, layout, ego, duration)
    for kind in NUSCENES_CLASSES:
        count = int(rng.poisson(recipe.density.per_class()[kind] * road_len / 100))
        if kind in ("traffic_cone", "barrier"):
            while count > 0:
                placed = placer.static_group(kind, count)
                count -= max(placed, 1)
            continue
        for _ in range(count):
            if kind in VEHICLES or kind == "motorcycle":
                placer.vehicle(kind)
            elif kind == "bicycle":
                placer.bicycle()
            else:
                placer.pedestrian()
    placer.distractors(road_len)
    return World(road, placer.objects), ego


# ---------------------------------------------------------------- keyframes


def merge_sweeps(sweeps: list[Sweep], key_pose: np.ndarray, key_time: float) -> np.ndarray:
    """Sweeps moved into the keyframe's ego frame: x, y, z, intensity, time_lag."""
    inv = invert_pose(key_pose)
    out = np.empty((sum(len(sw.points) for sw in sweeps), 5), dtype=np.float32)
    start = 0
    for sw in sweeps:
        part = out[start:start + len(sw.points)]
        rel = inv @ sw.ego_pose
        # transform_points, with the translation added in place (same arithmetic)
        moved = sw.points[:, :3].astype(np.float64) @ rel[:3, :3].T
        moved += rel[:3, 3]
        part[:, :3] = moved
        part[:, 3] = sw.points[:, 3]
        part[:, 4] = key_time - sw.timestamp
        start += len(sw.points)
    return out


def boxes_world_to_ego(world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 9) world boxes in the ego frame of ``pose``: centres, yaw and velocity rotated."""
    inv = invert_pose(pose)
    out = world.copy()
    out[:, :3] = transform_points(inv, world[:, :3])
    out[:, 6] = wrap_angle(world[:, 6] - yaw_of(pose))
    out[:, 7:9] = world[:, 7:9] @ pose[:2, :2]  # R^T v, row-vector form
    return out


def _boxes_in_ego(objs: list[SceneObject], t: float, pose: np.ndarray) -> np.ndarray:
    return boxes_world_to_ego(np.array([o.box_at(t) for o in objs]).reshape(-1, 9), pose)


def _visibility(lidar: Lidar, scan: Scan, boxes: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Per box: unblocked rays / rays aimed into the box, on the keyframe sweep (see module).

    All (box, ray) pairs at once: rays are azimuth-major, so a box's azimuth span is a block
    of ray indices, and each pair is a slab test in the box's frame.
    """
    vis = np.zeros(len(boxes), dtype=np.float32)
    n_az, beams = lidar.sensor.azimuth_steps, lidar.sensor.beams
    step = 2 * np.pi / n_az
    hit_any = np.zeros(max(int(index.max(initial=-1)) + 1, 1), dtype=bool)
    seen = scan.ray_object[(scan.ray_object >= 0) & (scan.ray_object < len(hit_any))]
    hit_any[seen] = True
    todo = np.nonzero(hit_any[index])[0] if len(index) else np.zeros(0, np.int64)
    if len(todo) == 0:
        return vis  # no ray reaches any box: visibility 0 whatever blocks it
    bx = boxes[todo]
    dist, reach = np.hypot(bx[:, 0], bx[:, 1]), 0.5 * np.hypot(bx[:, 3], bx[:, 4])
    around = dist <= reach  # the sensor is inside the box's circle: every ray
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.minimum(reach / np.where(around, 1.0, dist), 1.0)
    half = np.ceil(np.arcsin(ratio) / step).astype(np.int64) + 1
    k_c = np.round(np.arctan2(bx[:, 1], bx[:, 0]) / step).astype(np.int64)
    first = np.where(around, 0, k_c - half)
    count = np.where(around, n_az, half + np.minimum(half, (n_az - 1) // 2) + 1)
    owner = np.repeat(np.arange(len(bx)), count)
    ks = (first[owner] + np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count))
    ks %= n_az
    sel = (ks[:, None] * beams + np.arange(beams)).ravel()
    owner = np.repeat(owner, beams)
    c, s = np.cos(bx[:, 6])[owner], np.sin(bx[:, 6])[owner]
    d = lidar.directions[sel]
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    o = -bx[:, :3]
    cb, sb = np.cos(bx[:, 6]), np.sin(bx[:, 6])
    ol = np.stack([cb * o[:, 0] + sb * o[:, 1], -sb * o[:, 0] + cb * o[:, 1], o[:, 2]], 1)
    size = bx[:, 3:6]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = ((-size / 2 - ol)[owner]) / dl
        t2 = ((size / 2 - ol)[owner]) / dl
        t_in = np.nanmax(np.minimum(t1, t2), axis=1)
        t_out = np.nanmin(np.maximum(t1, t2), axis=1)
    aimed = (t_in <= t_out) & (t_out > 0) & (t_in < lidar.sensor.max_range)
    rays, who = sel[aimed], owner[aimed]
    reached = np.bincount(who, scan.ray_object[rays] == index[todo][who], len(bx))
    blocked = np.bincount(who, scan.ray_range[rays] < np.maximum(t_in[aimed], 0) - 0.05,
                          len(bx))  # fmt: skip
    seen_any = reached + blocked > 0
    vis[todo[seen_any]] = reached[seen_any] / (reached[seen_any] + blocked[seen_any])
    return vis


def make_keyframe(world: World, lidar: Lidar, history: list[Sweep], scan: Scan, scene: str,
                  index: int) -> Frame:  # fmt: skip
    """Merge ``history`` (oldest first, the keyframe's own sweep last) and annotate."""
    key = history[-1]
    t, pose = key.timestamp, key.ego_pose
    merged = merge_sweeps(history, pose, t)
    targets = [(i, o) for i, o in enumerate(world.objects) if o.is_target]
    world_boxes = np.array([o.box_at(t) for _, o in targets]).reshape(-1, 9)
    gap = world_boxes[:, :2] - pose[:2, 3]
    near = np.nonzero(np.hypot(gap[:, 0], gap[:, 1]) <= lidar.sensor.max_range)[0]
    objs = [targets[k][1] for k in near]
    # Counted against the boxes as stored (float32), so a recount of the Frame agrees exactly.
    boxes = boxes_world_to_ego(world_boxes[near], pose).astype(np.float32)
    return Frame(
        token=f"{scene}_{index:04d}",
        scene=scene,
        timestamp=float(t),
        cloud=PointCloud.from_array(merged, source=f"{scene} keyframe {index}"),
        ego_pose=pose.copy(),
        boxes=Boxes(boxes, [o.kind for o in objs]),
        attributes=[o.attribute_at(t) for o in objs],
        num_lidar_pts=points_in_boxes(merged, boxes),
        instance_ids=[f"{scene}_{o.uid:04d}" for o in objs],
        visibility=_visibility(lidar, scan, boxes, np.array([targets[k][0] for k in near],
                                                             np.int64)),  # fmt: skip
        index_in_scene=index,
    )


# ---------------------------------------------------------------- simulation


def _num_sweeps(recipe: Recipe, num_keyframes: int) -> int:
    kf = recipe.keyframes
    return kf.sweeps_per_keyframe + (num_keyframes - 1) * kf.keyframe_interval


def _run(recipe: Recipe, seed: int, num_keyframes: int, name: str, keep_all: bool,
         progress: bool) -> Iterator[tuple[Sweep | None, Frame | None]]:  # fmt: skip
    """Yield (sweep, keyframe or None) in time order; sweeps outside keyframe windows are
    skipped (yielded as None) unless ``keep_all``."""
    if num_keyframes < 1:
        raise ValueError(f"num_keyframes must be at least 1, got {num_keyframes}")
    s, kf = recipe.sensor, recipe.keyframes
    K, interval = kf.sweeps_per_keyframe, kf.keyframe_interval  # noqa: N806
    n = _num_sweeps(recipe, num_keyframes)
    world, ego = generate_world(recipe, seed, (n - 1) / s.rate_hz)
    lidar = Lidar(s)
    history: list[Sweep] = []
    steps: Iterable[int] = range(n)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=name, unit="sweep")
    for j in steps:
        offset = j - (K - 1)
        is_key = offset >= 0 and offset % interval == 0
        needed = keep_all or interval <= K or j % interval < K
        if not needed:
            history.clear()
            yield None, None
            continue
        t = j / s.rate_hz
        pose = ego.pose_at(t)
        scene = world.cast_scene(t, pose[:2, 3], s.max_range)
        scan = lidar.cast(scene, pose, np.random.default_rng([seed, 1, j]))
        sweep = Sweep(scan.points, float(t), pose)
        history = (history + [sweep])[-K:]
        frame = None
        if is_key:
            frame = make_keyframe(world, lidar, history, scan, name, offset // interval)
        yield sweep, frame


def scene_name(recipe: Recipe, seed: int) -> str:
    return f"sim-{recipe.name}-{seed:05d}"


def simulate_scene(recipe: Recipe, seed: int, num_keyframes: int, name: str | None = None,
                   progress: bool = False) -> SweepSequence:  # fmt: skip
    """Every sweep of one scene and its annotated keyframes; deterministic in ``seed``."""
    name = name or scene_name(recipe, seed)
    sweeps: list[Sweep] = []
    key_idx: list[int] = []
    frames: list[Frame] = []
    for sweep, frame in _run(recipe, seed, num_keyframes, name, True, progress):
        assert sweep is not None
        sweeps.append(sweep)
        if frame is not None:
            key_idx.append(len(sweeps) - 1)
            frames.append(frame)
    return SweepSequence(name, sweeps, key_idx, frames)


def iter_frames(recipe: Recipe, seeds: Iterable[int], num_keyframes: int) -> Iterator[Frame]:
    """Keyframes of one scene per seed, without keeping the sweeps (memory stays flat)."""
    for seed in seeds:
        for _, frame in _run(recipe, seed, num_keyframes, scene_name(recipe, seed), False, False):
            if frame is not None:
                yield frame


def recipe_frames(recipe: str, scenes: int, keyframes: int) -> list[Frame]:
    """The keyframes of the first ``scenes`` scenes of the named recipe (its seeds in order)."""
    r = load_recipe(recipe)
    return list(iter_frames(r, recipe_seeds(r, scenes), keyframes))
