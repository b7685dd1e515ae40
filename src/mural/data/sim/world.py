"""The simulated world: road layout, object shapes, motion models, and meshes for ray casting.

A :class:`World` is a :class:`RoadLayout` plus a list of :class:`SceneObject`. Each object owns a
mesh in its own frame (centre of its box, x along its length) and a :class:`Motion`, so
``state_at(t)`` gives its pose and velocity at any time. :meth:`World.cast_scene` moves every
mesh to time ``t`` and concatenates them, with a per-triangle object index, into the
:class:`~mural.data.sim.lidar.CastScene` the LiDAR casts against. A closed-loop simulation can
build its own object list and call :func:`build_cast_scene` (or move objects itself) and reuse
:class:`~mural.data.sim.lidar.Lidar` unchanged.

World frame: the road surface is the plane z = 0, the main road runs along +x centred on
y = 0, traffic drives on the right (lanes of the +x direction at y < 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
import trimesh

from mural.data.sim.lidar import CastScene, MeshLayer

#: Mean box size (l, w, h) per detection class, about the nuScenes class means.
CLASS_MEAN_SIZE: dict[str, tuple[float, float, float]] = {
    "car": (4.6, 1.9, 1.7),
    "truck": (6.9, 2.5, 2.8),
    "bus": (11.0, 2.9, 3.5),
    "trailer": (12.0, 2.9, 3.9),
    "construction_vehicle": (6.5, 2.7, 3.2),
    "pedestrian": (0.73, 0.67, 1.77),
    "motorcycle": (2.1, 0.77, 1.47),
    "bicycle": (1.7, 0.6, 1.3),
    "traffic_cone": (0.41, 0.41, 1.07),
    "barrier": (0.5, 2.5, 0.98),
}
#: Cycles are taller with a rider than without; the class means above mix both.
CYCLE_HEIGHT: dict[tuple[str, bool], float] = {
    ("bicycle", True): 1.7,
    ("bicycle", False): 1.05,
    ("motorcycle", True): 1.65,
    ("motorcycle", False): 1.2,
}
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
CYCLES = ("motorcycle", "bicycle")
#: Static clutter kinds that carry no box.
DISTRACTORS = ("lamppost", "sign_post", "pole", "tree", "facade")

#: Diffuse reflectivity (0..1) per object kind; the ground has its own in RoadLayout.
REFLECTIVITY: dict[str, float] = {
    "car": 0.35, "truck": 0.4, "bus": 0.4, "trailer": 0.45, "construction_vehicle": 0.55,
    "pedestrian": 0.25, "motorcycle": 0.4, "bicycle": 0.3, "traffic_cone": 0.9, "barrier": 0.7,
    "lamppost": 0.45, "sign_post": 0.8, "pole": 0.45, "tree": 0.3, "facade": 0.25,
}  # fmt: skip

MOVING_SPEED = 0.3  # m/s; below this a vehicle counts as stopped / parked, a pedestrian standing


# ---------------------------------------------------------------- shapes


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(bounds=np.array([lo, hi], dtype=np.float64))


def _cyl(p0: tuple[float, float, float], p1: tuple[float, float, float], r: float,
         sections: int = 6) -> trimesh.Trimesh:  # fmt: skip
    return trimesh.creation.cylinder(radius=r, segment=np.array([p0, p1]), sections=sections)


def _ball(c: tuple[float, float, float], r: float) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=0, radius=r)
    m.apply_translation(c)
    return m


def _wheels(xs: tuple[float, ...], half_track: float, r: float, width: float,
            z0: float) -> list[trimesh.Trimesh]:  # fmt: skip
    # boxes, not cylinders: at LiDAR resolution a wheel is a dark block, and every triangle
    # costs embree build time each sweep
    out = []
    for x in xs:
        for side in (-1.0, 1.0):
            yc = side * half_track
            out.append(_box((x - r, yc - width / 2, z0), (x + r, yc + width / 2, z0 + 2 * r)))
    return out


def _rider(x: float, seat_z: float, top_z: float) -> list[trimesh.Trimesh]:
    head_r = 0.11
    return [
        _cyl((x - 0.1, 0.0, seat_z), (x + 0.12, 0.0, top_z - 2 * head_r), 0.17, 5),
        _cyl((x - 0.05, -0.12, seat_z), (x + 0.25, -0.12, seat_z - 0.45), 0.07, 4),
        _cyl((x - 0.05, 0.12, seat_z), (x + 0.25, 0.12, seat_z - 0.45), 0.07, 4),
        _ball((x + 0.14, 0.0, top_z - head_r), head_r),
    ]


def _shape(kind: str, size: tuple[float, float, float], rider: bool) -> list[trimesh.Trimesh]:
    """Parts of a class template at size (l, w, h), centred on its box, x forward."""
    L, W, H = size  # noqa: N806 - the usual names for box sides
    z0, x0, x1, y1 = -H / 2, -L / 2, L / 2, W / 2
    if kind == "car":
        return [
            _box((x0, -y1, z0 + 0.3), (x1, y1, z0 + 0.95)),
            _box((x0 + 0.9, -y1 + 0.12, z0 + 0.95), (x1 - 1.3, y1 - 0.12, H / 2)),
            *_wheels((x0 + 0.85, x1 - 0.85), y1 - 0.15, 0.33, 0.22, z0),
        ]
    if kind == "truck":
        return [
            _box((x0, -y1 + 0.1, z0 + 0.55), (x1, y1 - 0.1, z0 + 1.1)),
            _box((x1 - 1.9, -y1, z0 + 0.55), (x1, y1, H / 2 - 0.25)),
            _box((x0, -y1, z0 + 1.1), (x1 - 2.1, y1, H / 2)),
            *_wheels((x0 + 1.2, x1 - 1.0), y1 - 0.3, 0.5, 0.4, z0),
        ]
    if kind == "bus":
        return [
            _box((x0, -y1, z0 + 0.35), (x1, y1, H / 2)),
            *_wheels((x0 + 2.5, x1 - 2.5), y1 - 0.35, 0.5, 0.4, z0),
        ]
    if kind == "trailer":
        return [
            _box((x0 + 1.0, -y1, z0 + 1.1), (x1, y1, H / 2)),
            _box((x0, -0.15, z0 + 0.9), (x0 + 1.0, 0.15, z0 + 1.1)),
            *_wheels((x1 - 2.6, x1 - 1.4), y1 - 0.35, 0.5, 0.4, z0),
        ]
    if kind == "construction_vehicle":
        return [
            _box((x0, -y1, z0), (x1 - 1.0, -y1 + 0.6, z0 + 0.9)),
            _box((x0, y1 - 0.6, z0), (x1 - 1.0, y1, z0 + 0.9)),
            _box((x0, -y1 + 0.2, z0 + 0.9), (x1 - 2.0, y1 - 0.2, z0 + 2.0)),
            _box((x0 + 0.6, -y1 + 0.3, z0 + 2.0), (x0 + 2.4, 0.3, H / 2)),
            _box((x1 - 2.0, -0.3, z0 + 1.2), (x1, 0.3, z0 + 1.6)),
            _box((x1 - 0.7, -y1 + 0.2, z0), (x1, y1 - 0.2, z0 + 0.7)),
        ]
    if kind == "pedestrian":
        hip, shoulder, head_r = z0 + 0.48 * H, z0 + 0.82 * H, 0.11
        return [
            _cyl((0.0, -0.1, z0), (0.0, -0.1, hip), 0.08, 4),
            _cyl((0.0, 0.1, z0), (0.0, 0.1, hip), 0.08, 4),
            _cyl((0.0, 0.0, hip), (0.0, 0.0, shoulder), 0.17, 6),
            _cyl((0.0, -0.24, hip + 0.05), (0.0, -0.24, shoulder), 0.05, 4),
            _cyl((0.0, 0.24, hip + 0.05), (0.0, 0.24, shoulder), 0.05, 4),
            _ball((0.0, 0.0, H / 2 - head_r), head_r),
        ]
    if kind in CYCLES:
        moto = kind == "motorcycle"
        r, tw = (0.3, 0.12) if moto else (0.33, 0.04)
        frame_w = 0.3 if moto else 0.06
        frame_top = z0 + (0.95 if moto else 0.85)
        parts = [
            *[_cyl((x, -tw / 2, z0 + r), (x, tw / 2, z0 + r), r, 6) for x in (x0 + r, x1 - r)],
            _box((x0 + r * 0.8, -frame_w / 2, z0 + r), (x1 - r * 0.8, frame_w / 2, frame_top)),
            _box((x1 - r - 0.05, -0.3, frame_top), (x1 - r + 0.05, 0.3, frame_top + 0.12)),
        ]
        if rider:
            parts += _rider(-0.1, frame_top, H / 2)
        return parts
    if kind == "traffic_cone":
        cone = trimesh.creation.cone(radius=0.45 * min(L, W), height=H - 0.03, sections=8)
        cone.apply_translation((0.0, 0.0, z0 + 0.03))
        return [_box((x0, -y1, z0), (x1, y1, z0 + 0.03)), cone]
    if kind == "barrier":
        feet = [_box((x0, y - 0.1, z0), (x1, y + 0.1, z0 + 0.25)) for y in (-y1 + 0.2, y1 - 0.2)]
        return [_box((-0.08, -y1, z0 + 0.25), (0.08, y1, H / 2)), *feet]
    raise ValueError(f"no shape for object kind {kind!r}")


def _coarse_shape(kind: str, size: tuple[float, float, float],
                  rider: bool) -> list[trimesh.Trimesh] | None:  # fmt: skip
    """A few boxes standing in for the detailed shape far away (None: use the detailed one).

    Beyond ``World.lod_distance`` the beams are half a metre apart or more, so limbs and
    wheels are not resolved, and the moving objects are rebuilt every sweep.
    """
    L, W, H = size  # noqa: N806
    z0, x0, x1, y1 = -H / 2, -L / 2, L / 2, W / 2
    if kind == "pedestrian":
        hip, shoulder = z0 + 0.48 * H, z0 + 0.82 * H
        return [
            _box((-0.1, -0.18, z0), (0.1, 0.18, hip)),
            _box((-0.14, -0.24, hip), (0.14, 0.24, shoulder)),
            _box((-0.1, -0.1, shoulder), (0.1, 0.1, H / 2)),
        ]
    if kind in CYCLES:
        moto = kind == "motorcycle"
        top = z0 + (0.95 if moto else 0.85)
        half_w = 0.15 if moto else 0.05
        parts = [_box((x0, -half_w, z0), (x1, half_w, top))]
        if rider:
            parts.append(_box((-0.3, -0.2, top), (0.15, 0.2, H / 2)))
        return parts
    if kind == "car":
        return [
            _box((x0, -y1, z0 + 0.1), (x1, y1, z0 + 0.95)),
            _box((x0 + 0.9, -y1 + 0.12, z0 + 0.95), (x1 - 1.3, y1 - 0.12, H / 2)),
        ]
    return None


@lru_cache(maxsize=64)
def class_template(kind: str, rider: bool = False,
                   coarse: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(vertices, faces, template size) of a class at its mean size; cached, read-only.

    ``coarse`` gives the few-box stand-in of :func:`_coarse_shape` where the class has one.
    """
    size = CLASS_MEAN_SIZE[kind]
    if kind in CYCLES:
        size = (size[0], size[1], CYCLE_HEIGHT[(kind, rider)])
    parts = (_coarse_shape(kind, size, rider) if coarse else None) or _shape(kind, size, rider)
    mesh = trimesh.util.concatenate(parts)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    verts.flags.writeable = False
    faces.flags.writeable = False
    return verts, faces, np.asarray(size)


def distractor_mesh(kind: str, height: float, radius: float, facing: float = 0.0,
                    length: float = 0.0) -> trimesh.Trimesh:  # fmt: skip
    """A static distractor in its own frame, base at z = 0 (not centred: it has no box).

    ``facing`` is the direction (radians) a lamp arm or sign points; ``length`` is a facade's
    length along its local x.
    """
    c, s = np.cos(facing), np.sin(facing)
    if kind == "pole":
        return _cyl((0, 0, 0), (0, 0, height), radius)
    if kind == "sign_post":
        plate = _box((-0.03, -0.3, height - 0.6), (0.03, 0.3, height))
        plate.apply_transform(trimesh.transformations.rotation_matrix(facing, (0, 0, 1)))
        return trimesh.util.concatenate([_cyl((0, 0, 0), (0, 0, height), radius), plate])
    if kind == "lamppost":
        arm_end = (1.6 * c, 1.6 * s, height)
        return trimesh.util.concatenate([
            _cyl((0, 0, 0), (0, 0, height), radius),
            _cyl((0, 0, height), arm_end, 0.05, 4),
            _ball((arm_end[0], arm_end[1], height - 0.1), 0.2),
        ])
    if kind == "tree":
        trunk_h = 0.45 * height
        crown_r = 0.55 * height - 0.2
        return trimesh.util.concatenate([
            _cyl((0, 0, 0), (0, 0, trunk_h + 0.3), radius),
            _ball((0, 0, trunk_h + crown_r), crown_r),
        ])
    if kind == "facade":
        return _box((-length / 2, -radius, 0.0), (length / 2, radius, height))
    raise ValueError(f"unknown distractor kind {kind!r}; expected one of {DISTRACTORS}")


# ---------------------------------------------------------------- motion


@dataclass(frozen=True)
class ObjectState:
    """Pose and velocity of an object at one time (world frame)."""

    x: float
    y: float
    yaw: float
    vx: float
    vy: float

    @property
    def speed(self) -> float:
        return float(np.hypot(self.vx, self.vy))


@dataclass(frozen=True)
class Motion:
    """Constant velocity between ``t_begin`` and ``t_end``, at rest outside that window.

    Lanes are straight, so a straight constant-velocity path is exact for traffic; the window
    lets a pedestrian cross the road and then stand.
    """

    x: float
    y: float
    yaw: float
    vx: float = 0.0
    vy: float = 0.0
    t_begin: float = -np.inf
    t_end: float = np.inf

    @property
    def is_static(self) -> bool:
        return self.vx == 0.0 and self.vy == 0.0

    def state_at(self, t: float) -> ObjectState:
        """``(x, y)`` is the position at t = 0; it moves only inside the window."""
        if self.is_static:
            return ObjectState(self.x, self.y, self.yaw, 0.0, 0.0)
        lo, hi = self.t_begin, self.t_end
        tau = min(max(t, lo), hi) - min(max(0.0, lo), hi)  # scalar: np.clip costs 10 us
        vx, vy = (self.vx, self.vy) if lo <= t <= hi else (0.0, 0.0)
        return ObjectState(self.x + self.vx * tau, self.y + self.vy * tau, self.yaw, vx, vy)


# ---------------------------------------------------------------- objects


@dataclass
class SceneObject:
    """One object: a detection target (with a box) or a static distractor (no box).

    ``vertices`` and ``faces`` are its mesh in its own frame: for targets centred on the box
    (so the box centre sits at height h/2), for distractors with the base at z = 0.
    """

    uid: int
    kind: str
    size: tuple[float, float, float]  # l, w, h (distractors: bounding size)
    motion: Motion
    vertices: np.ndarray
    faces: np.ndarray
    role: str = "static"  # moving, parked, stopped, walking, standing, crossing, static
    with_rider: bool = False
    z: float = 0.0  # height of the object frame's origin above the road
    coarse: tuple[np.ndarray, np.ndarray] | None = None  # (vertices, faces) for far away

    @property
    def is_target(self) -> bool:
        return self.kind in CLASS_MEAN_SIZE

    @property
    def reflectivity(self) -> float:
        return REFLECTIVITY[self.kind]

    @cached_property
    def radius(self) -> float:
        """Bounding radius in the xy plane around the object origin."""
        return float(np.hypot(self.vertices[:, 0], self.vertices[:, 1]).max(initial=0.0))

    def state_at(self, t: float) -> ObjectState:
        return self.motion.state_at(t)

    def attribute_at(self, t: float) -> str:
        """The nuScenes attribute name at time ``t`` ("" for cones and barriers)."""
        if self.kind in VEHICLES:
            if self.state_at(t).speed > MOVING_SPEED:
                return "vehicle.moving"
            return "vehicle.parked" if self.role == "parked" else "vehicle.stopped"
        if self.kind == "pedestrian":
            moving = self.state_at(t).speed > MOVING_SPEED
            return "pedestrian.moving" if moving else "pedestrian.standing"
        if self.kind in CYCLES:
            return "cycle.with_rider" if self.with_rider else "cycle.without_rider"
        return ""

    def box_at(self, t: float) -> np.ndarray:
        """(9,) world-frame box (x, y, z, l, w, h, yaw, vx, vy) at time ``t``."""
        s = self.state_at(t)
        return np.array([s.x, s.y, self.z, *self.size, s.yaw, s.vx, s.vy], dtype=np.float64)


def make_target(uid: int, kind: str, size: tuple[float, float, float], motion: Motion,
                role: str, with_rider: bool = False) -> SceneObject:  # fmt: skip
    """A detection target of class ``kind`` scaled from the class template to ``size``."""
    if kind not in CLASS_MEAN_SIZE:
        raise ValueError(f"unknown detection class {kind!r}")
    verts, faces, tsize = class_template(kind, with_rider)
    scale = np.asarray(size) / tsize
    c_verts, c_faces, _ = class_template(kind, with_rider, coarse=True)
    coarse = (c_verts * scale, c_faces) if len(c_faces) < len(faces) else None
    return SceneObject(uid, kind, tuple(float(v) for v in size), motion, verts * scale, faces,
                       role, with_rider, z=size[2] / 2, coarse=coarse)  # fmt: skip


def make_distractor(uid: int, kind: str, x: float, y: float, yaw: float, height: float,
                    radius: float, facing: float = 0.0, length: float = 0.0) -> SceneObject:  # fmt: skip
    """A static distractor standing on the road surface at (x, y)."""
    mesh = distractor_mesh(kind, height, radius, facing, length)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    ext = verts.max(0) - verts.min(0)
    return SceneObject(uid, kind, (float(ext[0]), float(ext[1]), float(ext[2])),
                       Motion(x, y, yaw), verts, np.asarray(mesh.faces, np.int64))  # fmt: skip


# ---------------------------------------------------------------- road and world


@dataclass(frozen=True)
class RoadLayout:
    """Where road, sidewalk and the crossing road lie on the ground plane z = 0."""

    x_min: float
    x_max: float
    half_width: float  # centre line to kerb (lanes + bike lane + parking)
    sidewalk_width: float
    lane_width: float
    lanes_per_direction: int
    intersection_x: float | None = None
    cross_half_length: float = 60.0
    road_reflectivity: float = 0.12
    sidewalk_reflectivity: float = 0.22
    marking_reflectivity: float = 0.65

    def on_road(self, xy: np.ndarray) -> np.ndarray:
        on = np.abs(xy[:, 1]) <= self.half_width
        if self.intersection_x is not None:
            on |= np.abs(xy[:, 0] - self.intersection_x) <= self.half_width
        return on

    def _on_marking(self, xy: np.ndarray) -> np.ndarray:
        # dashed lane lines (3 m of paint every 9 m) and the solid centre line of the main road
        y = np.abs(xy[:, 1])
        near = np.zeros(len(xy), dtype=bool)
        for i in range(self.lanes_per_direction):
            near |= np.abs(y - i * self.lane_width) < 0.08
        dashed = (np.mod(xy[:, 0], 9.0) < 3.0) | (y < 0.1)
        marking = near & dashed
        if self.intersection_x is not None:
            marking &= np.abs(xy[:, 0] - self.intersection_x) > self.half_width
        return marking

    def ground_reflectivity(self, xy: np.ndarray) -> np.ndarray:
        """(N,) reflectivity of the ground at world points (N, 2)."""
        refl = np.full(len(xy), self.sidewalk_reflectivity)
        refl[self.on_road(xy)] = self.road_reflectivity
        refl[self._on_marking(xy)] = self.marking_reflectivity
        return refl


@dataclass
class World:
    """Road layout and every object (targets and distractors).

    :meth:`cast_scene` keeps the static objects in one mesh layer that is rebuilt only after
    the sensor has moved ``static_margin`` metres (it covers ``radius + static_margin``), and
    rebuilds only the moving objects every sweep, with a few-box mesh beyond
    ``lod_distance`` (the embree build costs about 1 us per triangle and vertex).
    """

    road: RoadLayout
    objects: list[SceneObject]
    static_margin: float = 30.0
    lod_distance: float = 25.0  # moving objects farther than this use their coarse mesh
    _static: tuple[np.ndarray, float, MeshLayer] | None = field(default=None, init=False,
                                                                 repr=False)  # fmt: skip

    @property
    def targets(self) -> list[SceneObject]:
        return [o for o in self.objects if o.is_target]

    @cached_property
    def _static_mask(self) -> np.ndarray:
        return np.array([o.motion.is_static for o in self.objects], dtype=bool)

    @cached_property
    def _motion(self) -> MotionTable:
        # objects are fixed once the world is built; a caller that edits them makes a new World
        return MotionTable.of(self.objects)

    @cached_property
    def _reflectivity(self) -> np.ndarray:
        return np.array([o.reflectivity for o in self.objects])

    def cast_scene(self, t: float, center: np.ndarray | None = None,
                   radius: float = np.inf) -> CastScene:  # fmt: skip
        """All meshes at time ``t`` of objects that reach within ``radius`` of ``center``."""
        if center is None or not np.isfinite(radius):
            return build_cast_scene(self.objects, t, self.road)
        center = np.asarray(center, dtype=np.float64)[:2]
        poses, radii = self._motion.poses_at(t), self._motion.radius
        cached = self._static
        if cached is None or np.hypot(*(center - cached[0])) > self.static_margin or (
            cached[1] < radius
        ):
            near = _near(poses, radii, center, radius + self.static_margin)
            layer = mesh_layer(self.objects, t, near[self._static_mask[near]], with_spans=True,
                               poses=poses)  # fmt: skip
            self._static = cached = (center.copy(), radius, layer)
        near = _near(poses, radii, center, radius)
        moving = near[~self._static_mask[near]]
        far = np.hypot(*(poses[moving, :2] - center).T) > self.lod_distance
        dynamic = mesh_layer(self.objects, t, moving, with_spans=True, poses=poses, coarse=far)
        return CastScene([cached[2], dynamic], self._reflectivity, self.road.ground_reflectivity)


def _object_poses(objects: list[SceneObject], t: float, index: np.ndarray) -> np.ndarray:
    """(len(index), 4): x, y, z, yaw of the indexed objects at time t."""
    out = np.empty((len(index), 4))
    for row, i in enumerate(index):
        o = objects[i]
        s = o.state_at(t)
        out[row] = (s.x, s.y, o.z, s.yaw)
    return out


@dataclass(frozen=True)
class MotionTable:
    """Every object's :class:`Motion` as arrays, to move all objects at once."""

    start: np.ndarray  # (O, 4): x, y, z, yaw at t = 0
    velocity: np.ndarray  # (O, 2)
    window: np.ndarray  # (O, 2): t_begin, t_end
    radius: np.ndarray  # (O,)

    @staticmethod
    def of(objects: list[SceneObject]) -> MotionTable:
        m = [o.motion for o in objects]
        return MotionTable(
            np.array([(q.x, q.y, o.z, q.yaw) for q, o in zip(m, objects, strict=True)]).reshape(-1, 4),
            np.array([(q.vx, q.vy) for q in m]).reshape(-1, 2),
            np.array([(q.t_begin, q.t_end) for q in m]).reshape(-1, 2),
            np.array([o.radius for o in objects]),
        )

    def poses_at(self, t: float) -> np.ndarray:
        """(O, 4): x, y, z, yaw at time t (same rule as :meth:`Motion.state_at`)."""
        lo, hi = self.window[:, 0], self.window[:, 1]
        tau = np.minimum(np.maximum(t, lo), hi) - np.minimum(np.maximum(0.0, lo), hi)
        out = self.start.copy()
        moving = np.any(self.velocity != 0, axis=1)
        out[moving, :2] += self.velocity[moving] * tau[moving, None]
        return out


def _near(poses: np.ndarray, radii: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Indices of objects whose mesh may reach within ``radius`` of ``center``."""
    dist = np.hypot(poses[:, 0] - center[0], poses[:, 1] - center[1])
    return np.nonzero(dist - radii <= radius)[0]


def mesh_layer(objects: list[SceneObject], t: float, index: np.ndarray,
               with_spans: bool = False, poses: np.ndarray | None = None,
               coarse: np.ndarray | None = None) -> MeshLayer:  # fmt: skip
    """The meshes of ``objects[index]`` at time ``t``; ``face_object`` indexes ``objects``.

    ``with_spans`` records each object's bounding circle and top so the LiDAR casts only the
    rays that can reach it.
    """
    index = np.asarray(index, dtype=np.int64)
    if len(index) == 0:
        return MeshLayer(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64))
    poses = _object_poses(objects, t, index) if poses is None else poses[index]
    far = np.zeros(len(index), bool) if coarse is None else np.asarray(coarse, bool)
    meshes = [
        objects[i].coarse if f and objects[i].coarse is not None  # type: ignore[misc]
        else (objects[i].vertices, objects[i].faces)
        for i, f in zip(index, far, strict=True)
    ]  # fmt: skip
    nv = np.array([len(v) for v, _ in meshes], dtype=np.int64)
    nf = np.array([len(f) for _, f in meshes], dtype=np.int64)
    local = np.concatenate([v for v, _ in meshes])
    p = poses[np.repeat(np.arange(len(index)), nv)]
    c, s = np.cos(p[:, 3]), np.sin(p[:, 3])
    verts = np.empty_like(local)
    verts[:, 0] = c * local[:, 0] - s * local[:, 1] + p[:, 0]
    verts[:, 1] = s * local[:, 0] + c * local[:, 1] + p[:, 1]
    verts[:, 2] = local[:, 2] + p[:, 2]
    offsets = np.concatenate([[0], np.cumsum(nv)[:-1]])
    faces = np.concatenate([f for _, f in meshes]) + np.repeat(offsets, nf)[:, None]
    if not with_spans:
        return MeshLayer(verts, faces, np.repeat(index, nf))
    radii = np.array([objects[i].radius for i in index])
    spans = np.column_stack([poses[:, 0], poses[:, 1], radii + 0.05])
    tops = np.maximum.reduceat(verts[:, 2], offsets) + 0.05
    return MeshLayer(verts, faces, np.repeat(index, nf), spans, tops)


def build_cast_scene(objects: list[SceneObject], t: float, road: RoadLayout,
                     center: np.ndarray | None = None, radius: float = np.inf) -> CastScene:  # fmt: skip
    """One mesh layer of ``objects`` at time ``t`` (for callers that move objects themselves).

    Objects farther than ``radius`` (plus their own size) from ``center`` are left out.
    """
    index = np.arange(len(objects))
    if center is not None and np.isfinite(radius):
        table = MotionTable.of(objects)
        index = _near(table.poses_at(t), table.radius, np.asarray(center, np.float64), radius)
    refl = np.array([o.reflectivity for o in objects])
    return CastScene([mesh_layer(objects, t, index)], refl, road.ground_reflectivity)
