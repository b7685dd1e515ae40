"""A torch Dataset over Frames for training: ground-truth filtering, global augmentation, and
an on-disk frame cache so simulated scenes are not re-simulated every epoch.

Augmentation is a pure function of ``(seed, epoch, index)``: every item draws from its own
``numpy`` generator seeded by those three numbers. An epoch's samples are therefore the same
whichever process, worker or resumed run loads them, and a resumed run needs no RNG state
from the data pipeline.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator

from mural.atomic import atomic_write, atomic_write_json
from mural.types import Boxes, Frame, PointCloud

CACHE_VERSION = 1
CACHE_INDEX = "index.json"


class DatasetError(ValueError):
    """A frame, cache folder or cache file that cannot be used."""


# ----------------------------------------------------------------------------- augmentation


class AugmentConfig(BaseModel):
    """Global augmentations, applied in this order: flips, rotation, scaling, translation.

    ``flip_x`` flips along the x axis (y -> -y), ``flip_y`` along the y axis (x -> -x), each
    with probability 0.5 (OpenPCDet's ``random_world_flip`` axes). ``rotation``: yaw drawn
    uniformly in [-rotation, rotation] radians. ``scale``: factor drawn uniformly in
    [min, max]. ``translation_std``: gaussian shift per axis, metres.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    flip_x: bool = True
    flip_y: bool = True
    rotation: float = Field(default=math.pi / 4, ge=0.0, le=math.pi)
    scale: tuple[float, float] = (0.95, 1.05)
    translation_std: tuple[float, float, float] = (0.2, 0.2, 0.2)

    @field_validator("scale")
    @classmethod
    def _scale_order(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 < v[0] <= v[1]:
            raise ValueError(f"scale must be 0 < min <= max, got {list(v)}")
        return v

    @field_validator("translation_std")
    @classmethod
    def _std_positive(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(s < 0 for s in v):
            raise ValueError(f"translation_std must be >= 0, got {list(v)}")
        return v


def flip_x(points: np.ndarray, boxes: np.ndarray) -> None:
    """Mirror across the x axis (y -> -y), in place: yaw -> -yaw, vy -> -vy."""
    points[:, 1] = -points[:, 1]
    boxes[:, 1] = -boxes[:, 1]
    boxes[:, 6] = -boxes[:, 6]
    boxes[:, 8] = -boxes[:, 8]


def flip_y(points: np.ndarray, boxes: np.ndarray) -> None:
    """Mirror across the y axis (x -> -x), in place: yaw -> pi - yaw, vx -> -vx."""
    points[:, 0] = -points[:, 0]
    boxes[:, 0] = -boxes[:, 0]
    boxes[:, 6] = np.pi - boxes[:, 6]
    boxes[:, 7] = -boxes[:, 7]


def rotate_z(points: np.ndarray, boxes: np.ndarray, angle: float) -> None:
    """Rotate counter-clockwise about z by ``angle``, in place: centres, yaw and velocity."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]], dtype=np.float32)
    points[:, :2] = points[:, :2] @ rot.T
    boxes[:, :2] = boxes[:, :2] @ rot.T
    boxes[:, 7:9] = boxes[:, 7:9] @ rot.T
    boxes[:, 6] = boxes[:, 6] + angle


def scale(points: np.ndarray, boxes: np.ndarray, factor: float) -> None:
    """Scale about the origin, in place: centres, sizes and velocities (as OpenPCDet)."""
    points[:, :3] *= factor
    boxes[:, :6] *= factor
    boxes[:, 7:9] *= factor


def translate(points: np.ndarray, boxes: np.ndarray, shift: np.ndarray) -> None:
    points[:, :3] += shift
    boxes[:, :3] += shift


def wrap_yaw(boxes: np.ndarray) -> None:
    boxes[:, 6] = (boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi


def augment(
    points: np.ndarray, boxes: np.ndarray, config: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Augmented copies of ``points`` (N, 5) and ``boxes`` (M, 9)."""
    pts = np.array(points, dtype=np.float32, copy=True)
    bxs = np.array(boxes, dtype=np.float32, copy=True).reshape(-1, 9)
    # draw every number whether or not it is used, so enabling one step leaves the others'
    # draws unchanged
    flips = rng.random(2) < 0.5
    angle = rng.uniform(-config.rotation, config.rotation)
    factor = rng.uniform(*config.scale)
    shift = rng.normal(0.0, 1.0, 3) * np.asarray(config.translation_std)
    if config.flip_x and flips[0]:
        flip_x(pts, bxs)
    if config.flip_y and flips[1]:
        flip_y(pts, bxs)
    if config.rotation > 0:
        rotate_z(pts, bxs, angle)
    if config.scale != (1.0, 1.0):
        scale(pts, bxs, factor)
    translate(pts, bxs, shift.astype(np.float32))
    wrap_yaw(bxs)
    return pts, bxs


# ----------------------------------------------------------------------------- samples


@dataclass
class Sample:
    """One training item: points (N, 5) and ground truth (M, 9) with class names."""

    points: torch.Tensor  # (N, 5) float32
    boxes: torch.Tensor  # (M, 9) float32
    names: list[str]
    token: str


@dataclass
class Batch:
    """A list of samples kept as lists (every sample has its own number of points)."""

    points: list[torch.Tensor]
    boxes: list[torch.Tensor]
    names: list[list[str]]
    tokens: list[str]

    def __len__(self) -> int:
        return len(self.points)


def collate(samples: Sequence[Sample]) -> Batch:
    return Batch(
        [s.points for s in samples],
        [s.boxes for s in samples],
        [list(s.names) for s in samples],
        [s.token for s in samples],
    )


def training_boxes(frame: Frame, class_names: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """The frame's boxes of the given classes with at least one LiDAR point inside.

    Uses the frame's ``num_lidar_pts`` when it has one count per box, else counts the points.
    """
    boxes, names = frame.boxes.data, frame.boxes.names
    if len(boxes) == 0:
        return np.zeros((0, 9), np.float32), []
    counts = frame.num_lidar_pts
    if len(counts) != len(boxes):
        # imported here: the simulator package pulls in the ray-casting libraries
        from mural.data.sim.geometry import points_in_boxes

        counts = points_in_boxes(frame.cloud.points, boxes)
    wanted = set(class_names)
    keep = np.array([n in wanted for n in names]) & (np.asarray(counts) > 0)
    return boxes[keep].astype(np.float32), [n for n, k in zip(names, keep, strict=True) if k]


class FrameDataset(torch.utils.data.Dataset[Sample]):
    """Frames (a list or any FrameSource) as training Samples.

    ``augment=None`` turns augmentation off (evaluation). Call :meth:`set_epoch` before each
    epoch so every epoch draws new augmentations.
    """

    def __init__(
        self,
        frames: Sequence[Frame],
        class_names: Sequence[str],
        augment: AugmentConfig | None = None,
        seed: int = 0,
    ) -> None:
        if len(frames) == 0:
            raise DatasetError("FrameDataset: no frames to train on")
        self.frames = frames
        self.class_names = tuple(class_names)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frames)

    def rng_for(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, index])

    def __getitem__(self, index: int) -> Sample:
        frame = self.frames[index]
        points = frame.cloud.points
        boxes, names = training_boxes(frame, self.class_names)
        if self.augment is not None:
            points, boxes = augment(points, boxes, self.augment, self.rng_for(index))
        return Sample(
            torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            torch.from_numpy(np.ascontiguousarray(boxes, dtype=np.float32).reshape(-1, 9)),
            names,
            frame.token,
        )


# ----------------------------------------------------------------------------- frame cache


def _strings(values: Sequence[str]) -> np.ndarray:
    # fixed-width unicode, so np.load never needs pickle; "<U1" keeps empty lists typed
    return np.array(list(values), dtype=str) if len(values) else np.zeros(0, dtype="<U1")


def frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    return {
        "token": np.array(frame.token),
        "scene": np.array(frame.scene),
        "timestamp": np.array(frame.timestamp, dtype=np.float64),
        "index_in_scene": np.array(frame.index_in_scene, dtype=np.int64),
        "points": np.asarray(frame.cloud.points, dtype=np.float32),
        "ego_pose": np.asarray(frame.ego_pose, dtype=np.float64),
        "boxes": np.asarray(frame.boxes.data, dtype=np.float32).reshape(-1, 9),
        "names": _strings(frame.boxes.names),
        "attributes": _strings(frame.attributes),
        "num_lidar_pts": np.asarray(frame.num_lidar_pts, dtype=np.int64),
        "instance_ids": _strings(frame.instance_ids),
        "visibility": np.asarray(frame.visibility, dtype=np.float32),
    }


def save_frame(path: str | Path, frame: Frame) -> Path:
    """Write one Frame as an .npz (atomically)."""
    arrays = frame_arrays(frame)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to a path
            np.savez(f, **arrays)

    return atomic_write(path, write)


def load_frame(path: str | Path) -> Frame:
    """Read a Frame written by :func:`save_frame`; errors name the file and the field."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DatasetError(f"{path}: cached frame not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise DatasetError(f"{path}: not a readable cached frame ({err})") from None
    missing = sorted(set(frame_arrays(_EMPTY_FRAME)) - set(a))
    if missing:
        raise DatasetError(f"{path}: cached frame lacks fields {missing}")
    return Frame(
        token=str(a["token"]),
        scene=str(a["scene"]),
        timestamp=float(a["timestamp"]),
        cloud=PointCloud.from_array(a["points"], source=str(path)),
        ego_pose=a["ego_pose"],
        boxes=Boxes(a["boxes"], [str(n) for n in a["names"]]),
        attributes=[str(s) for s in a["attributes"]],
        num_lidar_pts=a["num_lidar_pts"],
        instance_ids=[str(s) for s in a["instance_ids"]],
        visibility=a["visibility"],
        index_in_scene=int(a["index_in_scene"]),
    )


_EMPTY_FRAME = Frame("", "", 0.0, PointCloud(np.zeros((0, 5), np.float32)), np.eye(4))


def cache_frames(frames: Iterator[Frame] | Sequence[Frame], folder: str | Path,
                 key: dict | None = None) -> CachedFrames:  # fmt: skip
    """Write every frame to ``folder`` (one .npz each) and an index; return them as a source.

    ``key`` (any JSON mapping, e.g. the recipe and seeds) is stored in the index so a caller
    can tell whether the cache holds what it wants (:func:`cache_key`). The index is written
    last: a folder whose caching was interrupted has no index and reads as empty.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CACHE_INDEX).unlink(missing_ok=True)
    files = []
    for i, frame in enumerate(frames):
        name = f"frame_{i:06d}.npz"
        save_frame(folder / name, frame)
        files.append(name)
    atomic_write_json(
        folder / CACHE_INDEX, {"version": CACHE_VERSION, "key": key or {}, "files": files}
    )
    return CachedFrames(folder, files)


def _read_index(folder: Path) -> dict:
    index = folder / CACHE_INDEX
    if not index.is_file():
        raise DatasetError(f"{folder}: no frame cache here ({CACHE_INDEX} missing)")
    try:
        data = json.loads(index.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{index}: not valid JSON ({err})") from None
    if not isinstance(data, dict) or data.get("version") != CACHE_VERSION:
        raise DatasetError(
            f"{index}: unsupported cache version {data.get('version') if isinstance(data, dict) else data!r}"
            f" (this mural reads version {CACHE_VERSION})"
        )
    return data


def cache_key(folder: str | Path) -> dict | None:
    """The key a cache was written with, or None when ``folder`` holds no complete cache."""
    try:
        return _read_index(Path(folder)).get("key", {})
    except DatasetError:
        return None


def load_cached(folder: str | Path) -> CachedFrames:
    """The frames cached in ``folder``, read lazily (a FrameSource)."""
    folder = Path(folder)
    files = _read_index(folder).get("files", [])
    absent = [f for f in files if not (folder / f).is_file()]
    if absent:
        raise DatasetError(f"{folder}: the cache index lists {len(absent)} missing files: {absent[:3]}")
    return CachedFrames(folder, list(files))


class CachedFrames:
    """Frames stored by :func:`cache_frames`, loaded one at a time on access."""

    def __init__(self, folder: Path, files: list[str]) -> None:
        self.folder = folder
        self.files = files

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self.files) <= i < len(self.files):
            raise IndexError(f"frame {i} of a cache with {len(self.files)} frames")
        return load_frame(self.folder / self.files[i])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self.files)):
            yield self[i]


# ----------------------------------------------------------------------------- toy frames


def random_frames(
    count: int,
    seed: int = 0,
    class_names: Sequence[str] = ("car", "pedestrian"),
    extent: float = 8.0,
    background_points: int = 400,
    boxes_per_frame: int = 3,
    points_per_box: int = 60,
) -> list[Frame]:
    """Tiny annotated frames for tests and smoke runs: ground points in ``[-extent, extent)``
    squared plus boxes with points inside (``num_lidar_pts`` set), deterministic in ``seed``.
    Real training data comes from the simulator (mural.data.sim) or a source on disk."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(count):
        xy = rng.uniform(-extent, extent, (background_points, 2))
        ground = np.column_stack([xy, np.full(background_points, -1.8), rng.uniform(0, 255, background_points), np.zeros(background_points)])  # fmt: skip
        boxes = np.zeros((boxes_per_frame, 9), np.float32)
        boxes[:, :2] = rng.uniform(-0.7 * extent, 0.7 * extent, (boxes_per_frame, 2))
        boxes[:, 3:6] = rng.uniform([1.0, 0.8, 1.2], [4.5, 2.0, 2.0], (boxes_per_frame, 3))
        boxes[:, 2] = -1.8 + boxes[:, 5] / 2
        boxes[:, 6] = rng.uniform(-np.pi, np.pi, boxes_per_frame)
        boxes[:, 7:9] = rng.normal(0, 2.0, (boxes_per_frame, 2))
        inside = []
        for b in boxes:
            local = rng.uniform(-0.5, 0.5, (points_per_box, 3)) * b[3:6]
            c, s = np.cos(b[6]), np.sin(b[6])
            world = np.column_stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]]) + b[:3]  # fmt: skip
            inside.append(np.column_stack([world, rng.uniform(0, 255, points_per_box), np.zeros(points_per_box)]))  # fmt: skip
        pts = np.concatenate([ground, *inside]).astype(np.float32)
        names = [str(n) for n in rng.choice(list(class_names), boxes_per_frame)]
        frames.append(
            Frame(
                token=f"toy-{seed}-{i:04d}", scene=f"toy-{seed}", timestamp=0.5 * i,
                cloud=PointCloud(pts), ego_pose=np.eye(4), boxes=Boxes(boxes, names),
                num_lidar_pts=np.full(boxes_per_frame, points_per_box, np.int64),
                index_in_scene=i,
            )  # fmt: skip
        )
    return frames
