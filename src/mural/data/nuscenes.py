"""nuScenes keyframes with merged sweeps, read through the official nuscenes-devkit (1.2.0).

Each keyframe becomes a :class:`mural.types.Frame` prepared as CenterPoint and OpenPCDet prepare
nuScenes:

- Points: the keyframe's LIDAR_TOP sweep and up to ``sweeps - 1`` earlier sweeps, found by
  following ``sample_data.prev``; each moved sweep lidar -> sweep ego -> global -> keyframe ego ->
  keyframe lidar with the ``calibrated_sensor`` and ``ego_pose`` records. Columns x, y, z,
  intensity, ``time_lag = keyframe time - sweep time`` (seconds). Sweeps are concatenated oldest
  first, the keyframe's own sweep last, the order :mod:`mural.data.sim` merges in, so a simulated
  scene exported and read back gives the same arrays. Unlike CenterPoint and OpenPCDet, points
  near the sensor are kept (no ``remove_close``).
- Boxes in the keyframe LiDAR frame: yaw from the annotation quaternion, ``l, w, h`` from the
  devkit's ``w, l, h`` size, velocity from ``NuScenes.box_velocity`` (global, finite differences
  of neighbouring annotations) rotated into the LiDAR axes. A NaN velocity (an instance seen in
  one sample only, or neighbours too far apart in time) becomes 0, as in CenterPoint.
- Classes: ``category_to_detection_name`` of the devkit; annotations of other categories are
  dropped. Attributes: the name of the first attribute token, "" when there is none.
- Visibility: token "1".."4" (0-40 %, 40-60 %, 60-80 %, 80-100 % visible) maps to the bin
  midpoints 0.2, 0.5, 0.7, 0.9; an empty or unknown token maps to 1.0 (unknown: assume visible).
- ``Frame.ego_pose`` is world-from-LiDAR of the keyframe; ``Frame.token`` the sample token.

Scenes are chosen by ``scenes``: ``"all"``, a list of scene names, or a split name. A split name
is looked up first in ``<dataroot>/<version>/splits.json`` (the devkit's custom-split file, which
:mod:`mural.data.nuscenes_export` writes), then in ``create_splits_scenes()``.

The dataset folder is only read.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mural.types import Boxes, Frame, PointCloud

#: Tables ``NuScenes.__init__`` loads; a missing one is reported before the devkit runs.
REQUIRED_TABLES: tuple[str, ...] = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
LIDAR_CHANNEL = "LIDAR_TOP"
SPLITS_FILE = "splits.json"
#: Visibility token -> fraction visible (midpoint of the devkit's bins).
VISIBILITY_FRACTION: dict[str, float] = {"1": 0.2, "2": 0.5, "3": 0.7, "4": 0.9}
UNKNOWN_VISIBILITY = 1.0


class NuScenesLayoutError(ValueError):
    """A folder that is not a loadable nuScenes dataset (missing tables, files, scenes)."""


def find_versions(dataroot: str | Path) -> list[str]:
    """Names of the ``v1.0-*`` table folders under ``dataroot``."""
    root = Path(dataroot)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))


def resolve_version(dataroot: Path, version: str | None) -> str:
    versions = find_versions(dataroot)
    if version is not None:
        if not (dataroot / version).is_dir():
            raise NuScenesLayoutError(
                f"{dataroot}: no table folder {version}/ (found: {', '.join(versions) or 'none'})"
            )
        return version
    if len(versions) != 1:
        raise NuScenesLayoutError(
            f"{dataroot}: expected exactly one v1.0-* table folder to pick the version from, "
            f"found {len(versions)} ({', '.join(versions) or 'none'}); name the version"
        )
    return versions[0]


def check_tables(table_root: Path) -> None:
    missing = [t for t in REQUIRED_TABLES if not (table_root / f"{t}.json").is_file()]
    if missing:
        raise NuScenesLayoutError(
            f"{table_root}: missing nuScenes table(s) {', '.join(m + '.json' for m in missing)}"
        )


def _check_map_files(dataroot: Path, table_root: Path) -> None:
    # The devkit asserts each map mask exists; say which file is missing instead.
    try:
        maps = json.loads((table_root / "map.json").read_text())
    except json.JSONDecodeError as e:
        raise NuScenesLayoutError(f"{table_root / 'map.json'}: not valid JSON ({e})") from e
    if not maps:
        raise NuScenesLayoutError(f"{table_root / 'map.json'}: the map table is empty")
    for rec in maps:
        f = dataroot / rec.get("filename", "")
        if not f.is_file():
            raise NuScenesLayoutError(f"{table_root / 'map.json'}: map file {f} does not exist")


def open_devkit(dataroot: str | Path, version: str | None = None):  # -> nuscenes.NuScenes
    """``NuScenes(version, dataroot)`` after checking the layout, with clear errors."""
    from nuscenes.nuscenes import NuScenes

    root = Path(dataroot)
    if not root.is_dir():
        raise NuScenesLayoutError(f"{root}: no such folder")
    version = resolve_version(root, version)
    table_root = root / version
    check_tables(table_root)
    _check_map_files(root, table_root)
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=False)
    except (AssertionError, KeyError, IndexError, TypeError, json.JSONDecodeError) as e:
        raise NuScenesLayoutError(
            f"{table_root}: the nuScenes devkit could not load these tables: "
            f"{type(e).__name__}: {e}"
        ) from e


def read_splits_file(table_root: Path) -> dict[str, list[str]]:
    f = table_root / SPLITS_FILE
    if not f.is_file():
        return {}
    try:
        data = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise NuScenesLayoutError(f"{f}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise NuScenesLayoutError(f"{f}: expected an object of split name -> list of scene names")
    return data


def split_scenes(table_root: Path, split: str) -> list[str]:
    """Scene names of ``split``: the custom splits file first, then the devkit's splits."""
    from nuscenes.utils.splits import create_splits_scenes

    custom = read_splits_file(table_root)
    if split in custom:
        return list(custom[split])
    official = create_splits_scenes()
    if split in official:
        return list(official[split])
    names = sorted(set(custom) | set(official))
    raise NuScenesLayoutError(f"{table_root}: unknown split {split!r}; known: {', '.join(names)}")


def transform(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """4x4 matrix of a devkit (translation, w-x-y-z quaternion) record."""
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m


def visibility_fraction(token: str) -> float:
    return VISIBILITY_FRACTION.get(str(token), UNKNOWN_VISIBILITY)


@dataclass
class _Annotations:
    boxes: Boxes
    attributes: list[str]
    num_lidar_pts: np.ndarray
    instance_ids: list[str]
    visibility: np.ndarray


class NuScenesSource:
    """Keyframes of a nuScenes-layout folder as Frames (see the module docstring)."""

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        scenes: str | Sequence[str] = "all",
        sweeps: int = 10,
    ) -> None:
        if sweeps < 1:
            raise ValueError(f"sweeps must be at least 1 (the keyframe itself), got {sweeps}")
        self.dataroot = Path(dataroot)
        self.nusc = open_devkit(self.dataroot, version)
        self.version = self.nusc.version
        self.sweeps = sweeps
        self.scene_names = self._select_scenes(scenes)
        self.sample_tokens = self._sample_tokens()
        self._attribute_names = {a["token"]: a["name"] for a in self.nusc.attribute}

    def _select_scenes(self, scenes: str | Sequence[str]) -> list[str]:
        available = [s["name"] for s in self.nusc.scene]
        if isinstance(scenes, str):
            if scenes == "all":
                return available
            wanted = split_scenes(self.dataroot / self.version, scenes)
            # An official split names scenes of all versions; keep the ones this version has.
            return [n for n in wanted if n in set(available)]
        unknown = [n for n in scenes if n not in set(available)]
        if unknown:
            raise NuScenesLayoutError(
                f"{self.dataroot / self.version}: unknown scene(s) {', '.join(unknown)}"
            )
        return list(scenes)

    def _sample_tokens(self) -> list[str]:
        by_name = {s["name"]: s for s in self.nusc.scene}
        tokens: list[str] = []
        self._index_in_scene: dict[str, int] = {}
        for name in self.scene_names:
            token, i = by_name[name]["first_sample_token"], 0
            while token:
                tokens.append(token)
                self._index_in_scene[token] = i
                token, i = self.nusc.get("sample", token)["next"], i + 1
        return tokens

    def __len__(self) -> int:
        return len(self.sample_tokens)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> Frame:
        return self.frame(self.sample_tokens[i])

    def _lidar_pose(self, sd: dict) -> np.ndarray:
        """World-from-LiDAR of one sample_data record."""
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return transform(pose["translation"], pose["rotation"]) @ transform(
            cs["translation"], cs["rotation"]
        )

    def _read_sweep(self, sd: dict) -> np.ndarray:
        from mural.data.kitti import read_bin

        return read_bin(self.dataroot / sd["filename"], 5)

    def merged_points(self, sample: dict) -> tuple[np.ndarray, np.ndarray]:
        """(N x 5 merged points in the keyframe LiDAR frame, world-from-LiDAR of the keyframe)."""
        if LIDAR_CHANNEL not in sample["data"]:
            raise NuScenesLayoutError(
                f"{self.dataroot / self.version}: sample {sample['token']} has no {LIDAR_CHANNEL}"
            )
        ref = self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        world_from_ref = self._lidar_pose(ref)
        ref_from_world = np.linalg.inv(world_from_ref)
        parts, sd = [], ref
        for _ in range(self.sweeps):
            pts = self._read_sweep(sd).astype(np.float64)
            m = ref_from_world @ self._lidar_pose(sd)
            pts[:, :3] = pts[:, :3] @ m[:3, :3].T + m[:3, 3]
            pts[:, 4] = (ref["timestamp"] - sd["timestamp"]) * 1e-6
            parts.append(pts.astype(np.float32))
            if not sd["prev"]:
                break
            sd = self.nusc.get("sample_data", sd["prev"])
        return np.concatenate(parts[::-1], axis=0), world_from_ref

    def annotations(self, sample: dict, world_from_lidar: np.ndarray) -> _Annotations:
        from nuscenes.eval.detection.utils import category_to_detection_name
        from pyquaternion import Quaternion

        lidar_from_world = np.linalg.inv(world_from_lidar)
        rows, names, attrs, npts, inst, vis = [], [], [], [], [], []
        for token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            centre = lidar_from_world[:3, :3] @ np.asarray(ann["translation"]) + (
                lidar_from_world[:3, 3]
            )
            # Yaw of the box's x axis in the LiDAR frame (the devkit's yaw_pitch_roll[0]).
            heading = lidar_from_world[:3, :3] @ Quaternion(ann["rotation"]).rotation_matrix
            yaw = float(np.arctan2(heading[1, 0], heading[0, 0]))
            vel = np.nan_to_num(self.nusc.box_velocity(token), nan=0.0)
            vel = lidar_from_world[:3, :3] @ vel
            w, length, h = ann["size"]
            rows.append([*centre, length, w, h, yaw, vel[0], vel[1]])
            names.append(name)
            tokens = ann["attribute_tokens"]
            attrs.append(self._attribute_names[tokens[0]] if tokens else "")
            npts.append(ann["num_lidar_pts"])
            inst.append(ann["instance_token"])
            vis.append(visibility_fraction(ann.get("visibility_token", "")))
        return _Annotations(
            Boxes(np.asarray(rows, np.float32).reshape(-1, 9), names),
            attrs,
            np.asarray(npts, np.int64),
            inst,
            np.asarray(vis, np.float32),
        )

    def frame(self, sample_token: str) -> Frame:
        sample = self.nusc.get("sample", sample_token)
        points, world_from_lidar = self.merged_points(sample)
        scene = self.nusc.get("scene", sample["scene_token"])
        ann = self.annotations(sample, world_from_lidar)
        return Frame(
            token=sample_token,
            scene=scene["name"],
            timestamp=sample["timestamp"] * 1e-6,
            cloud=PointCloud.from_array(points, source=f"nuScenes sample {sample_token}"),
            ego_pose=world_from_lidar,
            boxes=ann.boxes,
            attributes=ann.attributes,
            num_lidar_pts=ann.num_lidar_pts,
            instance_ids=ann.instance_ids,
            visibility=ann.visibility,
            index_in_scene=self._index_in_scene.get(sample_token, 0),
        )


def load_nuscenes(
    dataroot: str | Path,
    version: str | None = None,
    scenes: str | Sequence[str] = "all",
    sweeps: int = 10,
) -> NuScenesSource:
    """Open a nuScenes-layout folder; see :class:`NuScenesSource`."""
    return NuScenesSource(dataroot, version, scenes, sweeps)
