"""Forecasting earlier detections to the current frame, and merging them with the current ones
(the paper's "Forecasting": objects missed now, e.g. occluded, but seen recently stay tracked).

Each frame the runtime calls, in this order::

    predicted = forecaster.forecast(now, ego_pose_now)
    merged = forecaster.merge(current, predicted)
    forecaster.update(current, now, ego_pose_now)   # the detector's own boxes, not ``merged``

``update`` must get the detector's own detections: fed the merged output, forecasts would be
stamped as fresh and never age out.

Motion: constant velocity in the world frame. Box velocities are world velocities expressed in
the ego axes at detection time (as nuScenes and the head's targets define them), so a box
detected at ``t`` moves by ``v * (now - t)`` in that frame's axes, then the ego motion
``inv(pose_now) @ pose_t`` carries it (centre, heading, velocity) into the current ego frame,
with :func:`mural.ops.boxes.transform_boxes`, which keeps yaw's sign.

Merging: a forecast is a duplicate of a current detection of the same class when their BEV
centres are closer than that class's radius (:data:`MERGE_RADIUS_M`). Centre distance rather
than BEV IoU: a forecast is off by its velocity error times its age, and for small objects
(a pedestrian is 0.7 m wide) that alone takes the IoU to zero and would keep both boxes.
Current detections always win; a forecast's score is ``score * score_decay ** age_s``, and
forecasts older than ``max_age_s`` are dropped. Among forecasts, newer ones win the same way.

Scene changes: :meth:`Forecaster.reset`, and automatically when time goes backwards or the ego
position jumps more than ``max_jump_m`` between calls (keep it above top speed times
``max_age_s``: 50 m allows 180 km/h at a 1 s age limit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mural.ops.boxes import transform_boxes
from mural.types import NUSCENES_CLASSES, Detections

#: Centre distance (m) within which a forecast duplicates a current box of the same class:
#: about half the class's length plus a forecast error allowance.
MERGE_RADIUS_M: dict[str, float] = {
    "car": 2.0,
    "truck": 3.5,
    "construction_vehicle": 3.5,
    "bus": 4.0,
    "trailer": 4.0,
    "pedestrian": 0.8,
    "motorcycle": 1.2,
    "bicycle": 1.2,
    "traffic_cone": 0.5,
    "barrier": 1.0,
}
DEFAULT_RADIUS_M = 1.0  # classes not in the table


class ForecastError(ValueError):
    """Detections, times or poses the forecaster cannot use."""


@dataclass(frozen=True)
class _Past:
    """One frame's detections with the ego pose and time they were made at."""

    detections: Detections
    time: float
    ego_pose: np.ndarray  # (4, 4) world-from-ego


class Forecaster:
    """Keeps recent detections and forecasts them to the current frame."""

    def __init__(
        self,
        max_age_s: float = 1.0,
        score_decay: float = 0.5,
        overlap: Mapping[str, float] | None = None,
        max_jump_m: float = 50.0,
        min_score: float = 0.0,
    ) -> None:
        """``score_decay``: factor per second of age, in (0, 1]; ``overlap``: merge radius per
        class name in metres (default :data:`MERGE_RADIUS_M`); forecasts whose decayed score
        falls below ``min_score`` are dropped."""
        _positive("max_age_s", max_age_s)
        _positive("max_jump_m", max_jump_m)
        if not 0.0 < score_decay <= 1.0:
            raise ForecastError(f"Forecaster: score_decay must be in (0, 1], got {score_decay}")
        if not 0.0 <= min_score < 1.0:
            raise ForecastError(f"Forecaster: min_score must be in [0, 1), got {min_score}")
        radii = dict(MERGE_RADIUS_M if overlap is None else overlap)
        for name, r in radii.items():
            _positive(f"overlap[{name!r}]", r)
        self.max_age_s, self.score_decay, self.radii = max_age_s, score_decay, radii
        self.max_jump_m, self.min_score = max_jump_m, min_score
        self._history: list[_Past] = []  # oldest first

    def reset(self) -> None:
        """Forget everything (a new scene)."""
        self._history = []

    @property
    def num_kept(self) -> int:
        """Frames of detections currently kept."""
        return len(self._history)

    def update(self, detections: Detections, time: float, ego_pose: np.ndarray) -> None:
        """Keep this frame's own detections (made at ``time`` with ``ego_pose``)."""
        check_detections(detections, "Forecaster.update")
        pose = _check_pose(ego_pose, "Forecaster.update")
        _check_time(time, "Forecaster.update")
        self._check_continuity(time, pose)
        if self._history and self._history[-1].detections.class_names != detections.class_names:
            raise ForecastError(
                "Forecaster.update: class names changed from "
                f"{self._history[-1].detections.class_names} to {detections.class_names}"
            )
        kept = [p for p in self._history if time - p.time <= self.max_age_s]
        self._history = kept + [_Past(_copy(detections), float(time), pose)]

    def forecast(self, now: float, ego_pose_now: np.ndarray) -> Detections:
        """The kept detections moved to ``now`` in the ego frame of ``ego_pose_now``, with
        decayed scores; newer forecasts win over older duplicates."""
        pose = _check_pose(ego_pose_now, "Forecaster.forecast")
        _check_time(now, "Forecaster.forecast")
        self._check_continuity(now, pose)
        names = self._history[-1].detections.class_names if self._history else NUSCENES_CLASSES
        out = Detections.empty(names)
        for past in reversed(self._history):
            age = now - past.time
            if age <= self.max_age_s:
                out = self.merge(out, self._move(past, age, pose))
        return out

    def merge(self, current: Detections, forecast: Detections) -> Detections:
        """Current detections plus the forecasts that duplicate none of them (same class,
        centres within the class radius), sorted by score."""
        check_detections(current, "Forecaster.merge current")
        check_detections(forecast, "Forecaster.merge forecast")
        if len(forecast) == 0:
            return current
        if len(current) and current.class_names != forecast.class_names:
            raise ForecastError(
                f"Forecaster.merge: class names differ: current {current.class_names}, "
                f"forecast {forecast.class_names}"
            )
        fresh = ~self._duplicates(current, forecast)
        boxes = np.concatenate([current.boxes, forecast.boxes[fresh]])
        scores = np.concatenate([current.scores, forecast.scores[fresh]])
        labels = np.concatenate([current.labels, forecast.labels[fresh]])
        order = np.argsort(-scores, kind="stable")
        return Detections(boxes[order], scores[order], labels[order], forecast.class_names)

    # ----- internals --------------------------------------------------------------------------

    def _duplicates(self, current: Detections, forecast: Detections) -> np.ndarray:
        """(F,) bool: which forecasts lie within their class radius of a current box."""
        if len(current) == 0:
            return np.zeros(len(forecast), dtype=bool)
        names = forecast.class_names
        radius = np.array([self.radii.get(names[i], DEFAULT_RADIUS_M) for i in forecast.labels])
        dist = np.linalg.norm(forecast.boxes[:, None, :2] - current.boxes[None, :, :2], axis=-1)
        same = forecast.labels[:, None] == current.labels[None, :]
        return ((dist < radius[:, None]) & same).any(axis=1)

    def _move(self, past: _Past, age: float, pose_now: np.ndarray) -> Detections:
        det = past.detections
        boxes = det.boxes.astype(np.float64)
        boxes[:, :2] += boxes[:, 7:9] * age  # constant world velocity, in the old ego axes
        now_from_then = np.linalg.inv(pose_now) @ past.ego_pose
        moved = transform_boxes(boxes, now_from_then).astype(np.float32)
        scores = (det.scores * self.score_decay**age).astype(np.float32)
        keep = scores >= self.min_score
        return Detections(moved[keep], scores[keep], det.labels[keep], det.class_names)

    def _check_continuity(self, time: float, pose: np.ndarray) -> None:
        if not self._history:
            return
        last = self._history[-1]
        jump = float(np.linalg.norm(pose[:3, 3] - last.ego_pose[:3, 3]))
        if time < last.time or jump > self.max_jump_m:
            self.reset()


def check_detections(det: Detections, where: str) -> None:
    """Raise :class:`ForecastError` unless boxes (K, 9), scores (K,), labels (K,) agree, the
    values are finite and every label names a class."""
    if not isinstance(det, Detections):
        raise ForecastError(f"{where}: expected Detections, got {type(det).__name__}")
    boxes, scores, labels = np.asarray(det.boxes), np.asarray(det.scores), np.asarray(det.labels)
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ForecastError(f"{where}: boxes must be (K, 9), got shape {boxes.shape}")
    k = boxes.shape[0]
    if scores.shape != (k,) or labels.shape != (k,):
        raise ForecastError(
            f"{where}: {k} boxes but scores of shape {scores.shape} and labels of shape "
            f"{labels.shape}; each needs ({k},)"
        )
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise ForecastError(f"{where}: boxes or scores hold NaN or inf")
    if k and (labels.min() < 0 or labels.max() >= len(det.class_names)):
        raise ForecastError(
            f"{where}: labels must index the {len(det.class_names)} class names, got "
            f"{labels.min()}..{labels.max()}"
        )


def _copy(det: Detections) -> Detections:
    return Detections(
        np.array(det.boxes, np.float32), np.array(det.scores, np.float32),
        np.array(det.labels, np.int64), det.class_names,
    )


def _check_pose(pose: np.ndarray, where: str) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4) or not np.isfinite(p).all():
        raise ForecastError(f"{where}: ego_pose must be a finite 4x4 matrix, got shape {p.shape}")
    return p


def _check_time(time: float, where: str) -> None:
    if not math.isfinite(time):
        raise ForecastError(f"{where}: time must be finite seconds, got {time}")


def _positive(name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise ForecastError(f"Forecaster: {name} must be positive and finite, got {value}")
