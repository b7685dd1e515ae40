"""Overlap of rotated rectangles in the ground plane (separating-axis test)."""

from __future__ import annotations

import numpy as np


def corners(x: float, y: float, length: float, width: float, yaw: float) -> np.ndarray:
    """(4, 2) corners of a rectangle centred at (x, y), its length along ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    return half @ np.array([[c, s], [-s, c]]) + [x, y]


def _separated(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        for k in range(2):
            edge = poly[k + 1] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return True
    return False


def overlapping(ego: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which of ``boxes`` (M, 5: x, y, l, w, yaw) overlap ``ego`` (5,)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    out = np.zeros(len(boxes), dtype=bool)
    if not len(boxes):
        return out
    reach = 0.5 * (np.hypot(ego[2], ego[3]) + np.hypot(boxes[:, 2], boxes[:, 3]))
    near = np.hypot(boxes[:, 0] - ego[0], boxes[:, 1] - ego[1]) <= reach
    a = corners(*ego)
    for i in np.nonzero(near)[0]:
        out[i] = not _separated(a, corners(*boxes[i]))
    return out
