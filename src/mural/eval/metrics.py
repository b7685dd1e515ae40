"""nuScenes detection metrics (AP, TP errors, NDS) through the official nuscenes-devkit.

The module has three layers so that every number comes from the devkit's own code:

1. conversion: our Frames and Detections (ego frame) -> devkit ``EvalBoxes`` of ``DetectionBox``;
2. filtering: the devkit's class-range and zero-point filters (:func:`filter_boxes`);
3. scoring: :func:`compute_metrics`, which runs the devkit's ``accumulate``, ``calc_ap``,
   ``calc_tp`` and ``DetectionMetrics`` (mAP, TP errors, NDS) on any pair of ``EvalBoxes``.

Boxes stay in the ego frame: every nuScenes metric (centre distance in xy, velocity L2, yaw
difference, scale IoU) is invariant to the ego pose, and the ego distance used by the range
filter is the box centre's xy norm because the ego sits at the origin. (For real nuScenes, whose
Frames are in the LiDAR frame, that distance is measured from the LiDAR rather than the ego
origin, about 1 m apart; the devkit's ``DetectionEval`` on a results file measures from the ego.)

Predicted attributes come from the predicted speed, as CenterPoint and the devkit baselines do:
above :data:`MOVING_SPEED` (0.2 m/s, CenterPoint's threshold) a vehicle is ``vehicle.moving``, a
pedestrian ``pedestrian.moving`` and a cycle ``cycle.with_rider``; at or below it they are
``vehicle.parked``, ``pedestrian.standing`` and ``cycle.without_rider``; cones and barriers have
no attribute.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
from nuscenes.eval.detection.constants import DETECTION_NAMES, TP_METRICS
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionConfig
from nuscenes.eval.detection.data_classes import DetectionMetrics as DevkitMetrics
from pyquaternion import Quaternion

from mural.atomic import atomic_write_text
from mural.types import NUSCENES_CLASSES, Detections, Frame

#: The devkit's evaluation configuration that every number here uses.
CONFIG_NAME = "detection_cvpr_2019"
#: Speed (m/s) above which a predicted object gets the "moving" attribute (CenterPoint's value).
MOVING_SPEED = 0.2
#: The devkit rejects result files with more boxes per sample; we keep the top-scoring ones.
MAX_BOXES_PER_SAMPLE = 500

_VEHICLES = frozenset({"car", "truck", "bus", "trailer", "construction_vehicle"})
_CYCLES = frozenset({"bicycle", "motorcycle"})

# TP errors that DetectionEval.evaluate sets to NaN (not defined for these classes); copied from
# the devkit because it hard-codes them there rather than exposing them.
_UNDEFINED_TP = {
    "traffic_cone": frozenset({"attr_err", "vel_err", "orient_err"}),
    "barrier": frozenset({"attr_err", "vel_err"}),
}


class MetricsError(ValueError):
    """Inputs to the evaluation that cannot be scored as given."""


@dataclass(frozen=True)
class TPErrors:
    """The five nuScenes true-positive errors (NaN where undefined for a class)."""

    trans: float  # metres
    scale: float  # 1 - IoU
    orient: float  # radians
    vel: float  # m/s
    attr: float  # 1 - accuracy

    @staticmethod
    def from_devkit(errors: dict[str, float]) -> TPErrors:
        return TPErrors(*(float(errors[m]) for m in TP_METRICS))


@dataclass(frozen=True)
class ClassMetrics:
    """Metrics of one class; counts are of the boxes left after range/point filtering."""

    name: str
    ap: float  # mean over the distance thresholds
    aps: tuple[float, ...]  # one per threshold of DetectionMetrics.dist_ths
    tp: TPErrors
    num_gt: int
    num_pred: int


@dataclass(frozen=True)
class DetectionMetrics:
    """nuScenes detection metrics, computed by the devkit."""

    mean_ap: float
    nd_score: float
    tp: TPErrors  # mean over classes, ignoring NaN (as the devkit)
    classes: tuple[ClassMetrics, ...]
    dist_ths: tuple[float, ...]
    class_range: tuple[tuple[str, float], ...]
    num_frames: int

    def by_class(self, name: str) -> ClassMetrics:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(f"class {name!r} was not evaluated; have {[c.name for c in self.classes]}")

    def to_dict(self) -> dict:
        """JSON-ready values; NaN becomes None so the output is strict JSON."""
        return _nan_to_none(
            {
                "mean_ap": self.mean_ap,
                "nd_score": self.nd_score,
                "tp_errors": asdict(self.tp),
                "classes": {c.name: asdict(c) for c in self.classes},
                "dist_ths": list(self.dist_ths),
                "class_range": dict(self.class_range),
                "num_frames": self.num_frames,
                "config": CONFIG_NAME,
            }
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)

    def format_table(self) -> str:
        tp = self.tp
        lines = [
            f"mAP:  {self.mean_ap:.4f}",
            f"mATE: {tp.trans:.4f}",
            f"mASE: {tp.scale:.4f}",
            f"mAOE: {tp.orient:.4f}",
            f"mAVE: {tp.vel:.4f}",
            f"mAAE: {tp.attr:.4f}",
            f"NDS:  {self.nd_score:.4f}",
            f"frames: {self.num_frames}",
            "",
            f"{'class':<22}{'AP':>7}{'ATE':>7}{'ASE':>7}{'AOE':>7}{'AVE':>7}{'AAE':>7}"
            f"{'nGT':>7}{'nPred':>7}",
        ]
        for c in self.classes:
            errs = "".join(f"{_fmt(v):>7}" for v in asdict(c.tp).values())
            lines.append(f"{c.name:<22}{c.ap:>7.3f}{errs}{c.num_gt:>7}{c.num_pred:>7}")
        return "\n".join(lines)


def _fmt(value: float) -> str:
    return "nan" if math.isnan(value) else f"{value:.3f}"


def _nan_to_none(obj):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------- configuration


def make_config(max_dist: float | None = None) -> DetectionConfig:
    """The devkit's ``detection_cvpr_2019`` config, class ranges optionally capped at ``max_dist``.

    By default the nuScenes class ranges (30-50 m) are kept. A model whose point range is
    smaller (our simulated scenes span +-32 m) can pass its range so that boxes it cannot see
    do not count as misses. Only the range values change: DetectionConfig insists on all ten
    classes being present in ``class_range``.
    """
    cfg = config_factory(CONFIG_NAME)
    if max_dist is None:
        return cfg
    if not (isinstance(max_dist, int | float) and math.isfinite(max_dist) and max_dist > 0):
        raise MetricsError(f"max_dist must be a positive number of metres, got {max_dist!r}")
    content = cfg.serialize()
    content["class_range"] = {k: min(float(v), float(max_dist)) for k, v in cfg.class_range.items()}
    return DetectionConfig.deserialize(content)


def _check_class_names(class_names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(class_names)
    unknown = [n for n in names if n not in DETECTION_NAMES]
    if not names or unknown or len(set(names)) != len(names):
        raise MetricsError(
            f"class_names must be distinct nuScenes detection names {DETECTION_NAMES}; "
            f"got {list(names)} (unknown: {unknown})"
        )
    return names


# ----------------------------------------------------------------------------- conversion


def default_attribute(name: str, speed: float) -> str:
    """The attribute a prediction of class ``name`` moving at ``speed`` m/s is given."""
    moving = speed > MOVING_SPEED
    if name in _VEHICLES:
        return "vehicle.moving" if moving else "vehicle.parked"
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if name in _CYCLES:
        return "cycle.with_rider" if moving else "cycle.without_rider"
    return ""


def _yaw_quaternion(yaw: float) -> Quaternion:
    return Quaternion(axis=[0.0, 0.0, 1.0], angle=float(yaw))


def _make_box(
    token: str, row: np.ndarray, name: str, score: float, attribute: str, num_pts: int
) -> DetectionBox:
    x, y, z, length, width, height, yaw, vx, vy = (float(v) for v in row)
    return DetectionBox(
        sample_token=token,
        translation=(x, y, z),
        size=(width, length, height),  # nuScenes orders sizes (w, l, h)
        rotation=tuple(float(q) for q in _yaw_quaternion(yaw).elements),
        velocity=(vx, vy),
        ego_translation=(x, y, z),  # the ego is at the origin of the frame the boxes are in
        num_pts=num_pts,
        detection_name=name,
        detection_score=score,
        attribute_name=attribute,
    )


def _frame_annotations(frame: Frame, where: str) -> tuple[list[str], list[int]]:
    n = len(frame.boxes)
    attrs = list(frame.attributes) if len(frame.attributes) else [""] * n
    # An unknown point count is -1, which the devkit's zero-point filter keeps.
    pts = [int(p) for p in frame.num_lidar_pts] if len(frame.num_lidar_pts) else [-1] * n
    if len(attrs) != n or len(pts) != n:
        raise MetricsError(
            f"{where}: {n} boxes but {len(frame.attributes)} attributes and "
            f"{len(frame.num_lidar_pts)} num_lidar_pts (each must be empty or one per box)"
        )
    return attrs, pts


def frames_to_eval_boxes(frames: Sequence[Frame]) -> EvalBoxes:
    """Ground truth of ``frames`` as devkit boxes keyed by ``Frame.token``."""
    out = EvalBoxes()
    for i, frame in enumerate(frames):
        where = f"gt_frames[{i}] (token {frame.token!r})"
        attrs, pts = _frame_annotations(frame, where)
        data = frame.boxes.data
        if not np.isfinite(data[:, :7]).all():
            raise MetricsError(f"{where}: ground-truth boxes have NaN/inf position, size or yaw")
        boxes = []
        for j, (row, name) in enumerate(zip(data, frame.boxes.names, strict=True)):
            if name not in DETECTION_NAMES:
                raise MetricsError(
                    f"{where}: box {j} has class {name!r}, not a nuScenes detection name"
                )
            if attrs[j] and not _attribute_fits(name, attrs[j]):
                raise MetricsError(f"{where}: box {j} ({name}) has attribute {attrs[j]!r}")
            boxes.append(_make_box(frame.token, row, name, -1.0, attrs[j], pts[j]))
        out.add_boxes(frame.token, boxes)
    return out


def _attribute_fits(name: str, attribute: str) -> bool:
    if name in _VEHICLES:
        return attribute.startswith("vehicle.")
    if name == "pedestrian":
        return attribute.startswith("pedestrian.")
    if name in _CYCLES:
        return attribute.startswith("cycle.")
    return False


def _check_detections(det: Detections, where: str) -> None:
    k = len(det.scores)
    boxes, labels = np.asarray(det.boxes), np.asarray(det.labels)
    if boxes.shape != (k, 9) or labels.shape != (k,):
        raise MetricsError(
            f"{where}: expected boxes (K, 9), scores (K,), labels (K,); got {boxes.shape}, "
            f"{np.shape(det.scores)}, {labels.shape}"
        )
    if k and not (np.isfinite(boxes).all() and np.isfinite(det.scores).all()):
        raise MetricsError(f"{where}: boxes or scores contain NaN/inf")
    if k and (labels.min() < 0 or labels.max() >= len(det.class_names)):
        raise MetricsError(
            f"{where}: labels must index class_names ({len(det.class_names)} classes); "
            f"got range [{labels.min()}, {labels.max()}]"
        )
    unknown = sorted({det.class_names[i] for i in labels} - set(DETECTION_NAMES))
    if unknown:
        raise MetricsError(f"{where}: classes {unknown} are not nuScenes detection names")


def _top_boxes(det: Detections, max_boxes: int) -> np.ndarray:
    """Indices of the ``max_boxes`` best-scoring boxes (stable, so ties keep input order)."""
    order = np.argsort(-np.asarray(det.scores, np.float64), kind="stable")
    return order[:max_boxes]


def detections_to_eval_boxes(
    frames: Sequence[Frame],
    detections: Sequence[Detections],
    max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE,
) -> EvalBoxes:
    """Predictions as devkit boxes; ``detections[i]`` belongs to ``frames[i]``."""
    tokens = _check_pairing(frames, detections)
    out = EvalBoxes()
    for i, (token, det) in enumerate(zip(tokens, detections, strict=True)):
        _check_detections(det, f"detections[{i}] (token {token!r})")
        boxes = []
        for k in _top_boxes(det, max_boxes_per_sample):
            row, name = det.boxes[k], det.class_names[int(det.labels[k])]
            attr = default_attribute(name, math.hypot(float(row[7]), float(row[8])))
            boxes.append(_make_box(token, row, name, float(det.scores[k]), attr, -1))
        out.add_boxes(token, boxes)
    return out


def _check_pairing(frames: Sequence[Frame], detections: Sequence[Detections]) -> list[str]:
    if len(frames) != len(detections):
        raise MetricsError(
            f"got {len(frames)} ground-truth frames but {len(detections)} Detections; "
            "detections[i] must belong to gt_frames[i]"
        )
    tokens = [f.token for f in frames]
    if len(set(tokens)) != len(tokens):
        dup = sorted({t for t in tokens if tokens.count(t) > 1})
        raise MetricsError(f"frame tokens must be unique; repeated: {dup[:5]}")
    return tokens


# ----------------------------------------------------------------------------- filtering


def filter_boxes(boxes: EvalBoxes, class_range: dict[str, float]) -> EvalBoxes:
    """The devkit's ``filter_eval_boxes`` without its bike-rack step, on a copy.

    The devkit's function needs a NuScenes database for one step (dropping cycles inside
    annotated bike racks), which does not apply here: there is no map or bike-rack annotation.
    Its other two steps are replicated verbatim: drop boxes at ego distance >= the class range,
    then boxes with zero points (unknown counts are -1 and are kept).
    """
    out = EvalBoxes()
    for token in boxes.sample_tokens:
        kept = [b for b in boxes[token] if b.ego_dist < class_range[b.detection_name]]
        out.add_boxes(token, [b for b in kept if not b.num_pts == 0])
    return out


# ----------------------------------------------------------------------------- scoring


def compute_metrics(
    gt: EvalBoxes,
    pred: EvalBoxes,
    cfg: DetectionConfig,
    class_names: Sequence[str] | None = None,
) -> DetectionMetrics:
    """Score ``pred`` against ``gt`` as ``DetectionEval.evaluate`` does (no filtering here).

    ``class_names`` (default: all ten of ``cfg``) are the classes averaged into mAP and the TP
    errors; a class with no ground truth scores AP 0 and TP errors 1, as in nuScenes.
    """
    names = _check_class_names(class_names if class_names is not None else list(cfg.class_names))
    missing = sorted(set(pred.sample_tokens) - set(gt.sample_tokens))
    if missing:
        raise MetricsError(f"predictions for samples without ground truth: {missing[:5]}")
    dev = DevkitMetrics(cfg)
    for name in names:
        mds = {th: accumulate(gt, pred, name, cfg.dist_fcn_callable, th) for th in cfg.dist_ths}
        for th, md in mds.items():
            dev.add_label_ap(name, th, calc_ap(md, cfg.min_recall, cfg.min_precision))
        md_tp = mds[cfg.dist_th_tp]
        for metric in TP_METRICS:
            undefined = metric in _UNDEFINED_TP.get(name, ())
            tp = np.nan if undefined else calc_tp(md_tp, cfg.min_recall, metric)
            dev.add_label_tp(name, metric, tp)
    return _from_devkit(dev, gt, pred, cfg, names)


def _from_devkit(
    dev: DevkitMetrics,
    gt: EvalBoxes,
    pred: EvalBoxes,
    cfg: DetectionConfig,
    names: tuple[str, ...],
) -> DetectionMetrics:
    # The devkit's summaries iterate cfg.class_names; a shallow copy limited to the evaluated
    # classes keeps them from reading unset (defaulting to 0) entries of other classes.
    sub_cfg = DetectionConfig.deserialize(cfg.serialize())
    sub_cfg.class_names = list(names)
    dev.cfg = sub_cfg
    n_gt = _count(gt)
    n_pred = _count(pred)
    classes = tuple(
        ClassMetrics(
            name=n,
            ap=float(dev.mean_dist_aps[n]),
            aps=tuple(float(dev.get_label_ap(n, th)) for th in cfg.dist_ths),
            tp=TPErrors(*(float(dev.get_label_tp(n, m)) for m in TP_METRICS)),
            num_gt=n_gt.get(n, 0),
            num_pred=n_pred.get(n, 0),
        )
        for n in names
    )
    return DetectionMetrics(
        mean_ap=float(dev.mean_ap),
        nd_score=float(dev.nd_score),
        tp=TPErrors.from_devkit(dev.tp_errors),
        classes=classes,
        dist_ths=tuple(float(t) for t in cfg.dist_ths),
        class_range=tuple((k, float(v)) for k, v in cfg.class_range.items()),
        num_frames=len(gt.sample_tokens),
    )


def _count(boxes: EvalBoxes) -> dict[str, int]:
    counts: dict[str, int] = {}
    for b in boxes.all:
        counts[b.detection_name] = counts.get(b.detection_name, 0) + 1
    return counts


def evaluate(
    gt_frames: Sequence[Frame],
    detections: Sequence[Detections],
    class_names: Sequence[str] = NUSCENES_CLASSES,
    max_dist: float | None = None,
) -> DetectionMetrics:
    """nuScenes mAP, TP errors and NDS of ``detections`` against the ground truth of frames.

    ``detections[i]`` belongs to ``gt_frames[i]``. Boxes beyond the class range (the devkit's
    30-50 m, or ``max_dist`` if smaller; see :func:`make_config`) and ground truth with zero
    lidar points are dropped first. Only the ``MAX_BOXES_PER_SAMPLE`` best-scoring predictions
    of a frame count, as a results file for the devkit may hold no more.
    """
    names = _check_class_names(class_names)
    if not len(gt_frames):
        raise MetricsError("no frames to evaluate")
    cfg = make_config(max_dist)
    gt = filter_boxes(frames_to_eval_boxes(gt_frames), cfg.class_range)
    pred = filter_boxes(detections_to_eval_boxes(gt_frames, detections), cfg.class_range)
    return compute_metrics(gt, pred, cfg, names)


# ----------------------------------------------------------------------------- files


def _atomic_write_json(path: str | os.PathLike, payload: dict) -> Path:
    # allow_nan=False: the devkit and other readers reject NaN, so fail here instead.
    return atomic_write_text(path, json.dumps(payload, allow_nan=False))


def write_metrics(path: str | os.PathLike, metrics: DetectionMetrics) -> Path:
    """Write ``metrics.to_dict()`` as JSON atomically (temp file + rename)."""
    return _atomic_write_json(path, metrics.to_dict())


def _pose_parts(pose: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, Quaternion]:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise MetricsError(f"{where}: ego_pose must be a finite 4x4 matrix, got shape {pose.shape}")
    rot = pose[:3, :3]
    try:
        q = Quaternion(matrix=rot, atol=1e-6)
    except ValueError as err:
        raise MetricsError(f"{where}: ego_pose rotation is not orthonormal ({err})") from None
    return rot, pose[:3, 3], q


def to_global_results(
    frames: Sequence[Frame],
    detections: Sequence[Detections],
    max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE,
) -> dict[str, list[dict]]:
    """Detections in the devkit's results format, boxes moved to the global frame."""
    tokens = _check_pairing(frames, detections)
    results: dict[str, list[dict]] = {}
    for i, (frame, det) in enumerate(zip(frames, detections, strict=True)):
        where = f"detections[{i}] (token {tokens[i]!r})"
        _check_detections(det, where)
        rot, trans, q_pose = _pose_parts(frame.ego_pose, f"frames[{i}]")
        rows = []
        for k in _top_boxes(det, max_boxes_per_sample):
            row = det.boxes[k].astype(np.float64)
            name = det.class_names[int(det.labels[k])]
            centre = rot @ row[:3] + trans
            vel = rot @ np.array([row[7], row[8], 0.0])
            rows.append(
                {
                    "sample_token": frame.token,
                    "translation": [float(v) for v in centre],
                    "size": [float(row[4]), float(row[3]), float(row[5])],  # (w, l, h)
                    "rotation": [float(v) for v in (q_pose * _yaw_quaternion(row[6])).elements],
                    "velocity": [float(vel[0]), float(vel[1])],
                    "detection_name": name,
                    "detection_score": float(det.scores[k]),
                    "attribute_name": default_attribute(name, math.hypot(row[7], row[8])),
                }
            )
        results[frame.token] = rows
    return results


def write_nuscenes_results(
    path: str | os.PathLike,
    frames: Sequence[Frame],
    detections: Sequence[Detections],
    max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE,
) -> Path:
    """Write a nuScenes detection results JSON (meta + results by sample token) atomically.

    Boxes are transformed from each frame's ego frame to the global frame with
    ``Frame.ego_pose``; velocities are rotated. Every frame gets an entry, empty if it has no
    detections, as the devkit requires one per sample of the split.
    """
    meta = {
        "use_camera": False,
        "use_lidar": True,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    results = to_global_results(frames, detections, max_boxes_per_sample)
    return _atomic_write_json(path, {"meta": meta, "results": results})
