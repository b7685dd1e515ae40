"""How well a detector reads the motion of moving objects, along the sensor's heading or across it.

mAVE is one number over every box. The closed loop's hazards (a pedestrian or a truck
crossing the ego's path) need the velocity *across* the ego's heading, which a detector can
read poorly while mAVE stays fair, because most traffic moves along the road and so along the
sensor's x. This splits the reading by the direction of the true motion: ``along`` where
|vx| >= |vy| in the sensor frame, ``across`` otherwise.

It also counts *silent* readings: a velocity equal to the bias of its task's velocity branch
alone, which a CenterHead branch (conv-BN-ReLU-conv) gives exactly when every hidden unit
around the peak is off. Such an object sends the branch no gradient but to that bias, so
training cannot teach the branch to read it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mural.types import Detections, Frame

DIRECTIONS = ("along", "across")


@dataclass(frozen=True)
class MovingObject:
    """One moving annotated object and the velocity of the detection on it (None: missed)."""

    name: str
    truth: tuple[float, float]  # vx, vy (m/s, sensor frame)
    predicted: tuple[float, float] | None
    silent: bool = False  # the velocity branch gave its bias alone

    @property
    def direction(self) -> str:
        vx, vy = self.truth
        return "along" if abs(vx) >= abs(vy) else "across"


@dataclass(frozen=True)
class MatchRule:
    """Which objects count as moving, and which detection is the one on an object."""

    min_speed: float = 0.5  # m/s
    min_points: int = 5  # LiDAR points in the box
    max_dist: float = 1.5  # m between centres
    min_score: float = 0.3


def moving_objects(frame: Frame, detections: Detections, rule: MatchRule = MatchRule(),
                   silent_velocity: Mapping[str, tuple[float, float]] | None = None) -> list[MovingObject]:
    """The frame's moving objects with enough points, each with the velocity of the nearest
    detection of its class above ``min_score`` within ``max_dist``; ``silent_velocity``: per
    class, the velocity its branch gives with every hidden unit off (its output bias)."""
    boxes, names = frame.boxes.data, frame.boxes.names
    points = frame.num_lidar_pts
    if len(points) != len(boxes):  # a source without point counts: every box counts as seen
        points = np.full(len(boxes), rule.min_points)
    keep = detections.scores >= rule.min_score
    det_boxes = detections.boxes[keep]
    det_names = np.asarray([detections.class_names[k] for k in detections.labels[keep]], dtype=object)
    out = []
    for box, name, count in zip(boxes, names, points, strict=True):
        if count < rule.min_points or np.hypot(box[7], box[8]) < rule.min_speed:
            continue
        predicted = _velocity_near(box, det_boxes[det_names == name], rule.max_dist)
        silent = predicted is not None and predicted == (silent_velocity or {}).get(name)
        out.append(MovingObject(name, (float(box[7]), float(box[8])), predicted, silent))
    return out


def _velocity_near(box: np.ndarray, candidates: np.ndarray, max_dist: float) -> tuple[float, float] | None:
    if not len(candidates):
        return None
    dist = np.hypot(candidates[:, 0] - box[0], candidates[:, 1] - box[1])
    k = int(np.argmin(dist))
    return (float(candidates[k, 7]), float(candidates[k, 8])) if dist[k] <= max_dist else None


@dataclass(frozen=True)
class VelocityReading:
    """One class and direction: how many moving objects, how many found, and how their
    velocity was read (medians over the found ones)."""

    name: str
    direction: str
    moving: int
    found: int
    silent: int  # found ones whose velocity branch gave its bias alone
    true_speed: float | None  # m/s
    read_share: float | None  # detector's velocity along the true one, over the true speed
    error: float | None  # m/s, |predicted - true|


def summarize_velocity(objects: Sequence[MovingObject]) -> list[VelocityReading]:
    """One reading per class and direction present, classes in name order, along first."""
    out = []
    for name in sorted({o.name for o in objects}):
        for direction in DIRECTIONS:
            group = [o for o in objects if o.name == name and o.direction == direction]
            if group:
                out.append(_reading(name, direction, group))
    return out


def read_share(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per object, the (n, 2) predicted velocity's component along the true one over the true
    speed: 1 read right, 0 read as still, negative read backwards."""
    return np.einsum("ij,ij->i", predicted, truth) / np.einsum("ij,ij->i", truth, truth)


def _reading(name: str, direction: str, group: list[MovingObject]) -> VelocityReading:
    found = [o for o in group if o.predicted is not None]
    if not found:
        return VelocityReading(name, direction, len(group), 0, 0, None, None, None)
    truth = np.array([o.truth for o in found])
    pred = np.array([o.predicted for o in found])
    speed = np.hypot(truth[:, 0], truth[:, 1])
    return VelocityReading(name, direction, len(group), len(found), sum(o.silent for o in found),
                           float(np.median(speed)), float(np.median(read_share(pred, truth))),
                           float(np.median(np.hypot(*(pred - truth).T))))
