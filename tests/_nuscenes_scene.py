"""A small hand-built nuScenes-like scene for the export / loader / source tests.

An ego that drives and turns, sweeps at 20 Hz, a keyframe every 10 sweeps (the first one with
only 3 earlier sweeps), three objects moving at constant world velocity (one of them appears
late), points sampled on the objects and on the background.
"""

from __future__ import annotations

import numpy as np

from mural.data.records import Sweep, SweepSequence
from mural.types import Boxes, Frame, PointCloud

SWEEP_DT = 0.05
T0 = 1_600_000_000.0
# (class, attribute, world position at T0, world velocity, size l-w-h, yaw, first keyframe)
OBJECTS = [
    ("car", "vehicle.moving", (530.0, 1206.0, 0.8), (3.0, 1.0), (4.5, 1.9, 1.6), 0.32, 0),
    ("pedestrian", "pedestrian.moving", (518.0, 1196.0, 0.9), (0.0, 1.2), (0.7, 0.7, 1.8), 1.4, 0),
    ("barrier", "", (525.0, 1200.0, 0.5), (0.0, 0.0), (2.0, 0.5, 1.0), -0.2, 1),
]
EGO_START = (500.0, 1200.0, 0.3)


def ego_pose(t: float) -> np.ndarray:
    dt = t - T0
    yaw = 0.1 + 0.2 * dt
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [EGO_START[0] + 5.0 * dt, EGO_START[1] + 1.0 * dt, EGO_START[2]]
    return pose


def object_world(obj: tuple, t: float) -> np.ndarray:
    _, _, pos, vel, _, _, _ = obj
    dt = t - T0
    return np.array([pos[0] + vel[0] * dt, pos[1] + vel[1] * dt, pos[2]])


def to_ego(pose: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(pose)
    return xyz @ inv[:3, :3].T + inv[:3, 3]


def make_sweep(rng: np.random.Generator, t: float) -> Sweep:
    pose = ego_pose(t)
    parts = [rng.uniform([-40, -40, -2], [40, 40, 3], size=(150, 3))]
    for obj in OBJECTS:
        size = np.array(obj[4])
        local = rng.uniform(-0.45, 0.45, size=(40, 3)) * size
        c, s = np.cos(obj[5]), np.sin(obj[5])
        world = local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + object_world(obj, t)
        parts.append(to_ego(pose, world))
    xyz = np.concatenate(parts)
    intensity = rng.uniform(0, 255, size=(len(xyz), 1))
    ring = rng.integers(0, 32, size=(len(xyz), 1))
    pts = np.concatenate([xyz, intensity, ring], axis=1).astype(np.float32)
    return Sweep(points=pts, timestamp=t, ego_pose=pose)


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    counts = []
    for x, y, z, length, w, h, yaw, *_ in boxes:
        d = xyz - [x, y, z]
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)
        counts.append(int(inside.sum()))
    return np.asarray(counts, np.int64)


def merge(sweeps: list[Sweep], k: int, num: int = 10) -> np.ndarray:
    ref = sweeps[k]
    ref_inv = np.linalg.inv(ref.ego_pose)
    parts = []
    for i in range(max(0, k - num + 1), k + 1):  # oldest first, as the simulator merges
        m = ref_inv @ sweeps[i].ego_pose
        pts = sweeps[i].points.astype(np.float64)
        pts[:, :3] = pts[:, :3] @ m[:3, :3].T + m[:3, 3]
        pts[:, 4] = ref.timestamp - sweeps[i].timestamp
        parts.append(pts.astype(np.float32))
    return np.concatenate(parts)


def make_keyframe(rng, name: str, sweeps: list[Sweep], k: int, index: int) -> Frame:
    ref = sweeps[k]
    rot = ref.ego_pose[:3, :3]
    ego_yaw = np.arctan2(rot[1, 0], rot[0, 0])
    rows, names, attrs, ids = [], [], [], []
    order = np.roll(np.arange(len(OBJECTS)), index)  # box order changes between keyframes
    for j in order:
        obj = OBJECTS[j]
        if index < obj[6]:
            continue
        centre = to_ego(ref.ego_pose, object_world(obj, ref.timestamp)[None])[0]
        vel = rot.T @ np.array([*obj[3], 0.0])
        yaw = (obj[5] - ego_yaw + np.pi) % (2 * np.pi) - np.pi
        rows.append([*centre, *obj[4], yaw, vel[0], vel[1]])
        names.append(obj[0])
        attrs.append(obj[1])
        ids.append(f"obj{j}")
    points = merge(sweeps, k)
    boxes = np.asarray(rows, np.float32)
    return Frame(
        token=f"{name}-kf{index}",
        scene=name,
        timestamp=ref.timestamp,
        cloud=PointCloud.from_array(points),
        ego_pose=ref.ego_pose,
        boxes=Boxes(boxes, names),
        attributes=attrs,
        num_lidar_pts=points_in_boxes(points[:, :3], boxes),
        instance_ids=ids,
        visibility=rng.uniform(0, 1, len(rows)).astype(np.float32),
        index_in_scene=index,
    )


def make_scene(name: str = "synth-0001", seed: int = 0, keyframes: int = 4) -> SweepSequence:
    rng = np.random.default_rng(seed)
    first = 3
    n = first + 10 * (keyframes - 1) + 3  # sweeps after the last keyframe too
    sweeps = [make_sweep(rng, T0 + i * SWEEP_DT) for i in range(n)]
    kf_idx = [first + 10 * i for i in range(keyframes)]
    frames = [make_keyframe(rng, name, sweeps, k, i) for i, k in enumerate(kf_idx)]
    return SweepSequence(name=name, sweeps=sweeps, keyframe_indices=kf_idx, keyframes=frames)
