"""LiDAR sweeps of the world as it is at each instant, merged into keyframes as in training.

The simulator's sensor (:class:`~mural.data.sim.lidar.Lidar`) casts one revolution against the
world's meshes at time ``t`` from the ego's pose. Static objects sit in one mesh layer built
once per run; objects that move (including scripted actors) are rebuilt every sweep, with
their few-box mesh beyond ``lod_distance``, as :meth:`World.cast_scene` does. The last
``sweeps`` sweeps are merged into the newest sweep's ego frame with ``time_lag = t_key -
t_sweep`` by the simulator's own keyframe code (``scene.merge_sweeps``), since the models were
trained on 10-sweep keyframes built that way.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mural.data.records import Sweep
from mural.data.sim.lidar import CastScene, Lidar, MeshLayer, Scan
from mural.data.sim.recipe import SensorConfig
from mural.data.sim.scene import boxes_world_to_ego, merge_sweeps
from mural.data.sim.world import SceneObject, World, mesh_layer
from mural.types import PointCloud


def object_poses(objects: list[SceneObject], t: float) -> np.ndarray:
    """(O, 4): x, y, z, yaw of every object at time ``t``."""
    out = np.empty((len(objects), 4))
    for i, o in enumerate(objects):
        s = o.state_at(t)
        out[i] = (s.x, s.y, o.z, s.yaw)
    return out


def is_static(obj: SceneObject) -> bool:
    return bool(obj.motion.is_static)


class WorldCaster:
    """:class:`CastScene` of the world at any time; see the module doc."""

    def __init__(self, world: World, radius: float, lod_distance: float = 25.0) -> None:
        self.world = world
        self.radius = radius
        self.lod_distance = lod_distance
        objs = world.objects
        self.moving = np.array([i for i, o in enumerate(objs) if not is_static(o)], np.int64)
        static = np.array([i for i, o in enumerate(objs) if is_static(o)], np.int64)
        self.static_layer = mesh_layer(objs, 0.0, static, with_spans=True)
        self.reflectivity = np.array([o.reflectivity for o in objs])
        self.radii = np.array([o.radius for o in objs])

    def scene(self, t: float, centre: np.ndarray) -> CastScene:
        objs = self.world.objects
        poses = np.zeros((len(objs), 4))
        if len(self.moving):
            poses[self.moving] = object_poses([objs[i] for i in self.moving], t)
        dist = np.hypot(*(poses[self.moving, :2] - centre[:2]).T) if len(self.moving) else np.zeros(0)
        near = dist - self.radii[self.moving] <= self.radius
        idx = self.moving[near]
        dynamic: MeshLayer = mesh_layer(objs, t, idx, with_spans=True, poses=poses,
                                        coarse=dist[near] > self.lod_distance)
        return CastScene([self.static_layer, dynamic], self.reflectivity,
                         self.world.road.ground_reflectivity)


@dataclass
class Keyframe:
    """The merged cloud a detection job runs on, and what the newest sweep saw."""

    sweeps: list[Sweep]  # oldest first, the keyframe's own sweep last
    scan: Scan  # the newest sweep (its point_object says which object each point hit)

    @property
    def time(self) -> float:
        return self.sweeps[-1].timestamp

    @property
    def pose(self) -> np.ndarray:
        """4x4 world-from-ego at :attr:`time`."""
        return self.sweeps[-1].ego_pose

    @property
    def num_sweeps(self) -> int:
        return len(self.sweeps)

    @cached_property
    def cloud(self) -> PointCloud:
        """Merged on first use (an oracle never needs it: merging costs more than a sweep)."""
        merged = merge_sweeps(self.sweeps, self.pose, self.time)
        return PointCloud(np.ascontiguousarray(merged))


class Sensing:
    """Casts sweeps on demand and keeps the last ``sweeps`` of them."""

    def __init__(self, world: World, sensor: SensorConfig | None = None, sweeps: int = 10,
                 seed: int = 0) -> None:
        sensor = sensor or SensorConfig()
        if sweeps < 1:
            raise ValueError(f"Sensing: sweeps must be at least 1, got {sweeps}")
        self.world = world
        self.sensor = sensor
        self.lidar = Lidar(sensor)
        self.caster = WorldCaster(world, sensor.max_range)
        self.history: deque[Sweep] = deque(maxlen=sweeps)
        self.seed = seed
        self.count = 0
        self.last_scan: Scan | None = None

    @property
    def period(self) -> float:
        return 1.0 / self.sensor.rate_hz

    def sweep(self, t: float, pose: np.ndarray) -> Scan:
        """Cast the revolution at time ``t`` from ``pose`` and add it to the history."""
        scene = self.caster.scene(t, pose[:3, 3])
        scan = self.lidar.cast(scene, pose, np.random.default_rng([self.seed, 1, self.count]))
        self.count += 1
        self.history.append(Sweep(scan.points, float(t), pose.copy()))
        self.last_scan = scan
        return scan

    def keyframe(self) -> Keyframe:
        """The history merged into the newest sweep's ego frame (points: x y z i time_lag)."""
        if self.last_scan is None:
            raise RuntimeError("Sensing.keyframe: no sweep cast yet")
        return Keyframe(list(self.history), self.last_scan)


def target_index(world: World) -> np.ndarray:
    return np.array([i for i, o in enumerate(world.objects) if o.is_target], np.int64)


def boxes_world(world: World, t: float, index: np.ndarray) -> np.ndarray:
    """(len(index), 9) world-frame boxes at time ``t``."""
    return np.array([world.objects[i].box_at(t) for i in index]).reshape(-1, 9)


def boxes_to_ego(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World boxes (M, 9) into the ego frame of ``pose`` (velocities rotated too)."""
    return boxes_world_to_ego(np.asarray(boxes, np.float64).reshape(-1, 9), pose)


def boxes_to_world(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Ego-frame boxes (M, 9) into the world (the inverse of :func:`boxes_to_ego`)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 9).copy()
    rot = pose[:2, :2]
    b[:, :2] = b[:, :2] @ rot.T + pose[:2, 3]
    b[:, 2] = b[:, 2] + pose[2, 3]
    b[:, 6] = (b[:, 6] + np.arctan2(rot[1, 0], rot[0, 0]) + np.pi) % (2 * np.pi) - np.pi
    b[:, 7:9] = b[:, 7:9] @ rot.T
    return b


def points_per_object(scan: Scan, num_objects: int) -> np.ndarray:
    """(O,) returns of one sweep on each object."""
    hit = scan.point_object[scan.point_object >= 0]
    return np.bincount(hit, minlength=num_objects)
