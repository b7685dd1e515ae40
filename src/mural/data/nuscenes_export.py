"""Write simulated scenes (:class:`mural.data.records.SweepSequence`) in the nuScenes layout.

The result loads unchanged with ``NuScenes(version=<version>, dataroot=<out_dir>)`` of
nuscenes-devkit 1.2.0, and with :class:`mural.data.nuscenes.NuScenesSource`:

- ``<out_dir>/<version>/*.json``: the 13 tables ``NuScenes.__init__`` reads. Pass the same
  ``version`` string to the devkit (default ``"v1.0-synth"``; any ``v1.0-*`` name works, the
  devkit only checks the suffix for its predefined splits, which do not name simulated scenes).
- ``<out_dir>/<version>/splits.json``: scene names per split, in the devkit's custom-split
  format. Keys ``train`` and ``val`` are read by our loader (``scenes="val"``); because the
  devkit treats ``train``/``val`` as its own predefined splits, the same lists are also written
  under ``<suffix>_train`` / ``<suffix>_val`` (``synth_val`` for ``v1.0-synth``): pass that as
  ``eval_set`` to the devkit's ``DetectionEval``.
- ``samples/LIDAR_TOP/*.pcd.bin`` (keyframe sweeps) and ``sweeps/LIDAR_TOP/*.pcd.bin`` (the
  others): 5 float32 columns x, y, z, intensity, ring, in the sensor frame.
- ``maps/<token>.png``: a 1 x 1 blank semantic-prior mask, because the devkit requires a map
  record with an existing file for every log.

Simulated data has an identity LiDAR-to-ego calibration, so ``calibrated_sensor`` is
translation 0, rotation (1, 0, 0, 0), and each sweep's ``ego_pose`` is its ``Sweep.ego_pose``.
Annotations are written in the global frame: translation, size as (w, l, h) in nuScenes order,
rotation = ego rotation x yaw about z, ``num_lidar_pts`` from the Frame, ``num_radar_pts`` 0,
visibility token from the Frame's visibility fraction (< 0.4 -> "1", < 0.6 -> "2", < 0.8 -> "3",
else "4"), prev/next per instance. No velocity is stored: the devkit's ``box_velocity`` derives
it from neighbouring annotations, so it differs slightly from the simulator's analytic velocity
(exactly equal only for constant-velocity motion, up to the microsecond timestamp rounding).

Tokens: a sample's token is its Frame's token when every Frame token of the export is unique and
non-empty, otherwise a hash; every other token is an MD5 hex digest of a readable key, so an
export is reproducible. Instances are keyed by (scene, Frame.instance_ids); a frame without
instance ids gives each box its own instance (no velocity for it in the devkit).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mural.atomic import atomic_write_bytes
from mural.data.kitti import write_bin
from mural.data.nuscenes import LIDAR_CHANNEL, SPLITS_FILE
from mural.data.records import SweepSequence
from mural.types import Frame

DEFAULT_VERSION = "v1.0-synth"

#: Detection class -> the nuScenes category written for it (inverse of the devkit mapping).
CLASS_TO_CATEGORY: dict[str, str] = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction",
    "pedestrian": "human.pedestrian.adult",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}
ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VISIBILITY_LEVELS: tuple[tuple[str, str, float], ...] = (
    ("1", "v0-40", 0.4),
    ("2", "v40-60", 0.6),
    ("3", "v60-80", 0.8),
    ("4", "v80-100", math.inf),
)


class ExportError(ValueError):
    """Scenes that cannot be written in the nuScenes layout as given."""


@dataclass
class NuScenesExport:
    """What :func:`export_nuscenes` wrote."""

    root: Path
    version: str
    scenes: int
    samples: int
    sweeps: int
    annotations: int
    splits: dict[str, list[str]] = field(default_factory=dict)


def token(*key: object) -> str:
    return hashlib.md5("/".join(map(str, key)).encode()).hexdigest()


def microseconds(t: float) -> int:
    return int(round(t * 1e6))


def visibility_token(fraction: float) -> str:
    for tok, _, upper in VISIBILITY_LEVELS:
        if fraction < upper:
            return tok
    return VISIBILITY_LEVELS[-1][0]


def pose_record(pose: np.ndarray) -> tuple[list[float], list[float]]:
    """(translation, w-x-y-z quaternion) of a 4x4 pose."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    return [float(v) for v in pose[:3, 3]], [float(w), float(x), float(y), float(z)]


def box_to_global(row: np.ndarray, world_from_ego: np.ndarray) -> tuple[list, list, list]:
    """(translation, size w-l-h, rotation quaternion) of an ego-frame box row in the world."""
    from scipy.spatial.transform import Rotation

    x, y, z, length, w, h, yaw = (float(v) for v in row[:7])
    centre = world_from_ego[:3, :3] @ np.array([x, y, z]) + world_from_ego[:3, 3]
    rot = Rotation.from_matrix(world_from_ego[:3, :3]) * Rotation.from_euler("z", yaw)
    qx, qy, qz, qw = rot.as_quat()
    return [float(v) for v in centre], [w, length, h], [float(qw), float(qx), float(qy), float(qz)]


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name) or "scene"


def _blank_png() -> bytes:
    """A 1 x 1 8-bit greyscale PNG, written without an imaging library."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00\x00"))
        + chunk(b"IEND", b"")
    )


def _check_scene(seq: SweepSequence) -> None:
    where = f"scene {seq.name!r}"
    if len(seq.keyframe_indices) != len(seq.keyframes):
        raise ExportError(
            f"{where}: {len(seq.keyframe_indices)} keyframe indices but "
            f"{len(seq.keyframes)} keyframes"
        )
    if not seq.keyframes:
        raise ExportError(f"{where}: no keyframes (the devkit needs at least one sample)")
    if any(not 0 <= k < len(seq.sweeps) for k in seq.keyframe_indices):
        raise ExportError(f"{where}: keyframe index out of range 0..{len(seq.sweeps) - 1}")
    if list(seq.keyframe_indices) != sorted(set(seq.keyframe_indices)):
        raise ExportError(f"{where}: keyframe indices must be strictly increasing")
    stamps = [microseconds(s.timestamp) for s in seq.sweeps]
    if any(b <= a for a, b in zip(stamps, stamps[1:], strict=False)):
        raise ExportError(f"{where}: sweep timestamps must strictly increase (in microseconds)")
    for frame, k in zip(seq.keyframes, seq.keyframe_indices, strict=True):
        # Boxes are written with the pose stored for the keyframe's sweep, so the two must agree.
        if not np.allclose(frame.ego_pose, seq.sweeps[k].ego_pose, atol=1e-6):
            raise ExportError(
                f"{where}, frame {frame.token}: Frame.ego_pose differs from the ego_pose of its "
                f"sweep {k}"
            )
        for name in frame.boxes.names:
            if name not in CLASS_TO_CATEGORY:
                raise ExportError(
                    f"{where}, frame {frame.token}: class {name!r} is not a nuScenes detection "
                    f"class ({', '.join(CLASS_TO_CATEGORY)})"
                )
        for attr in frame.attributes:
            if attr and attr not in ATTRIBUTES:
                raise ExportError(f"{where}, frame {frame.token}: unknown attribute {attr!r}")


def default_splits(names: Sequence[str]) -> dict[str, list[str]]:
    """The last ceil(n / 5) scenes are ``val``, the rest ``train``; one scene is both."""
    if len(names) == 1:
        return {"train": list(names), "val": list(names)}
    n_val = max(1, math.ceil(len(names) / 5))
    return {"train": list(names[:-n_val]), "val": list(names[-n_val:])}


class _Tables:
    """Accumulates the table records of one export."""

    def __init__(self, sample_tokens: dict[tuple[str, int], str]) -> None:
        self.sample_tokens = sample_tokens
        self.t: dict[str, list[dict]] = {
            "category": [],
            "attribute": [],
            "visibility": [],
            "instance": [],
            "sensor": [],
            "calibrated_sensor": [],
            "ego_pose": [],
            "log": [],
            "scene": [],
            "sample": [],
            "sample_data": [],
            "sample_annotation": [],
            "map": [],
        }
        self.sensor_token = token("sensor", LIDAR_CHANNEL)
        self.calib_token = token("calibrated_sensor", LIDAR_CHANNEL)
        self._static_tables()

    def _static_tables(self) -> None:
        for i, (cls, cat) in enumerate(CLASS_TO_CATEGORY.items()):
            self.t["category"].append(
                {"token": token("category", cat), "name": cat, "description": cls, "index": i}
            )
        for attr in ATTRIBUTES:
            self.t["attribute"].append({"token": token("attribute", attr), "name": attr,
                                        "description": attr})
        for tok, level, _ in VISIBILITY_LEVELS:
            self.t["visibility"].append(
                {"token": tok, "level": level, "description": f"visibility of whole object {level}"}
            )
        self.t["sensor"].append(
            {"token": self.sensor_token, "channel": LIDAR_CHANNEL, "modality": "lidar"}
        )
        # The simulated LiDAR frame is the ego frame.
        self.t["calibrated_sensor"].append(
            {
                "token": self.calib_token,
                "sensor_token": self.sensor_token,
                "translation": [0.0, 0.0, 0.0],
                "rotation": [1.0, 0.0, 0.0, 0.0],
                "camera_intrinsic": [],
            }
        )

    def add_scene(self, idx: int, seq: SweepSequence, root: Path) -> tuple[int, int]:
        log_tok, scene_tok = token("log", seq.name), token("scene", seq.name)
        self.t["log"].append(
            {"token": log_tok, "logfile": seq.name, "vehicle": "mural-sim",
             "date_captured": "2000-01-01", "location": "simulation"}
        )
        samples = [self.sample_tokens[(seq.name, k)] for k in range(len(seq.keyframes))]
        self.t["scene"].append(
            {"token": scene_tok, "log_token": log_tok, "nbr_samples": len(samples),
             "first_sample_token": samples[0], "last_sample_token": samples[-1],
             "name": seq.name, "description": f"simulated scene {seq.name}"}
        )
        for k, kf_index in enumerate(seq.keyframe_indices):
            self.t["sample"].append(
                {"token": samples[k], "timestamp": microseconds(seq.sweeps[kf_index].timestamp),
                 "scene_token": scene_tok, "prev": samples[k - 1] if k else "",
                 "next": samples[k + 1] if k + 1 < len(samples) else ""}
            )
        self._add_sweeps(idx, seq, samples, root)
        return len(samples), self._add_annotations(seq, samples)

    def _add_sweeps(self, idx: int, seq: SweepSequence, samples: list[str], root: Path) -> None:
        keyframe_of = {s: k for k, s in enumerate(seq.keyframe_indices)}
        prefix = f"{idx:04d}-{_safe_name(seq.name)}"
        sd_tokens = [token("sample_data", seq.name, i) for i in range(len(seq.sweeps))]
        k_next = 0  # a sweep belongs to the first keyframe at or after it, as in nuScenes
        for i, sweep in enumerate(seq.sweeps):
            while k_next < len(seq.keyframe_indices) - 1 and seq.keyframe_indices[k_next] < i:
                k_next += 1
            us = microseconds(sweep.timestamp)
            key = i in keyframe_of
            folder = "samples" if key else "sweeps"
            rel = f"{folder}/{LIDAR_CHANNEL}/{prefix}__{LIDAR_CHANNEL}__{us}.pcd.bin"
            write_bin(root / rel, np.asarray(sweep.points, np.float32))
            pose_tok = token("ego_pose", seq.name, i)
            translation, rotation = pose_record(np.asarray(sweep.ego_pose, np.float64))
            self.t["ego_pose"].append(
                {"token": pose_tok, "timestamp": us, "rotation": rotation,
                 "translation": translation}
            )
            self.t["sample_data"].append(
                {"token": sd_tokens[i], "sample_token": samples[k_next], "ego_pose_token": pose_tok,
                 "calibrated_sensor_token": self.calib_token, "timestamp": us,
                 "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                 "filename": rel, "prev": sd_tokens[i - 1] if i else "",
                 "next": sd_tokens[i + 1] if i + 1 < len(sd_tokens) else ""}
            )

    def _add_annotations(self, seq: SweepSequence, samples: list[str]) -> int:
        tracks: dict[str, list[dict]] = {}
        categories: dict[str, str] = {}
        count = 0
        for k, frame in enumerate(seq.keyframes):
            for j, rec in enumerate(self._frame_annotations(seq.name, k, frame, samples[k])):
                inst = _instance_key(seq.name, k, j, frame)
                rec["instance_token"] = token("instance", seq.name, inst)
                tracks.setdefault(inst, []).append(rec)
                categories[inst] = token("category", CLASS_TO_CATEGORY[frame.boxes.names[j]])
                # Table order is frame order: the devkit builds sample["anns"] in table order,
                # so boxes load back in the order of Frame.boxes.
                self.t["sample_annotation"].append(rec)
                count += 1
        for inst, recs in tracks.items():
            for a, rec in enumerate(recs):
                rec["prev"] = recs[a - 1]["token"] if a else ""
                rec["next"] = recs[a + 1]["token"] if a + 1 < len(recs) else ""
            self.t["instance"].append(
                {"token": recs[0]["instance_token"], "category_token": categories[inst],
                 "nbr_annotations": len(recs), "first_annotation_token": recs[0]["token"],
                 "last_annotation_token": recs[-1]["token"]}
            )
        return count

    def _frame_annotations(self, scene: str, k: int, frame: Frame, sample: str) -> list[dict]:
        n = len(frame.boxes)
        npts = _per_box(frame.num_lidar_pts, n, 0, f"{scene} frame {k} num_lidar_pts")
        vis = _per_box(frame.visibility, n, 1.0, f"{scene} frame {k} visibility")
        attrs = frame.attributes if len(frame.attributes) == n else [""] * n
        pose = np.asarray(frame.ego_pose, np.float64)  # equal to its sweep's pose (checked)
        out = []
        for j in range(n):
            translation, size, rotation = box_to_global(frame.boxes.data[j], pose)
            out.append(
                {"token": token("sample_annotation", scene, k, j), "sample_token": sample,
                 "visibility_token": visibility_token(float(vis[j])),
                 "attribute_tokens": [token("attribute", attrs[j])] if attrs[j] else [],
                 "translation": translation, "size": size, "rotation": rotation,
                 "num_lidar_pts": int(npts[j]), "num_radar_pts": 0}
            )
        return out

    def add_map(self, root: Path) -> None:
        map_tok = token("map", "semantic_prior")
        rel = f"maps/{map_tok}.png"
        atomic_write_bytes(root / rel, _blank_png())
        self.t["map"].append(
            {"token": map_tok, "log_tokens": [r["token"] for r in self.t["log"]],
             "category": "semantic_prior", "filename": rel}
        )


def _instance_key(scene: str, k: int, j: int, frame: Frame) -> str:
    if len(frame.instance_ids) == len(frame.boxes):
        return f"id:{frame.instance_ids[j]}"
    return f"box:{k}:{j}"


def _per_box(values: np.ndarray, n: int, default: float, what: str) -> np.ndarray:
    values = np.asarray(values)
    if len(values) == n:
        return values
    if len(values) == 0:
        return np.full(n, default)
    raise ExportError(f"{what}: {len(values)} values for {n} boxes")


def _sample_tokens(scenes: Sequence[SweepSequence]) -> dict[tuple[str, int], str]:
    own = [f.token for s in scenes for f in s.keyframes]
    unique = all(own) and len(set(own)) == len(own)
    return {
        (s.name, k): (f.token if unique else token("sample", s.name, k))
        for s in scenes
        for k, f in enumerate(s.keyframes)
    }


def _splits_with_aliases(splits: Mapping[str, Sequence[str]], version: str) -> dict:
    from nuscenes.utils.splits import create_splits_scenes

    suffix = version.split("-", 1)[-1]
    out = {k: list(v) for k, v in splits.items()}
    for name in list(out):
        if name in create_splits_scenes():
            out.setdefault(f"{suffix}_{name}", out[name])
    return out


def export_nuscenes(
    scenes: Sequence[SweepSequence],
    out_dir: str | Path,
    version: str = DEFAULT_VERSION,
    splits: Mapping[str, Sequence[str]] | None = None,
    overwrite: bool = False,
) -> NuScenesExport:
    """Write ``scenes`` under ``out_dir`` in the nuScenes layout (see the module docstring).

    ``splits`` maps split names to scene names (default: :func:`default_splits`). An existing
    ``out_dir/version`` is an error unless ``overwrite``; files are replaced one by one, so stale
    point files of an earlier export may remain beside the new ones (the tables never name them).
    """
    if not version.startswith("v1.0-"):
        raise ExportError(f"version must look like 'v1.0-<name>', got {version!r}")
    names = [s.name for s in scenes]
    if not names:
        raise ExportError("no scenes to export")
    if len(set(names)) != len(names):
        raise ExportError(f"scene names must be unique, got {names}")
    for seq in scenes:
        _check_scene(seq)
    splits = dict(splits) if splits is not None else default_splits(names)
    for split, members in splits.items():
        unknown = set(members) - set(names)
        if unknown:
            raise ExportError(f"split {split!r} names unknown scenes {sorted(unknown)}")
    root = Path(out_dir)
    table_root = root / version
    if table_root.exists() and not overwrite:
        raise ExportError(f"{table_root} already exists; pass overwrite=True to replace it")
    tables = _Tables(_sample_tokens(scenes))
    n_samples = n_anns = 0
    for idx, seq in enumerate(scenes):
        s, a = tables.add_scene(idx, seq, root)
        n_samples, n_anns = n_samples + s, n_anns + a
    tables.add_map(root)
    for name, records in tables.t.items():
        atomic_write_bytes(table_root / f"{name}.json", json.dumps(records, indent=0).encode())
    full_splits = _splits_with_aliases(splits, version)
    atomic_write_bytes(table_root / SPLITS_FILE, json.dumps(full_splits, indent=1).encode())
    return NuScenesExport(
        root, version, len(scenes), n_samples, sum(len(s.sweeps) for s in scenes), n_anns,
        full_splits,
    )
