"""Small rigid-body helpers: poses, transforms and points-in-rotated-boxes.

Poses are 4x4 world-from-ego (or world-from-object) float64 matrices. Boxes are rows
``(x, y, z, l, w, h, yaw, ...)`` with the centre at the box centre and yaw about +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def pose_from_xyz_yaw(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """A 4x4 pose that rotates by ``yaw`` about z and then translates to (x, y, z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = (x, y, z)
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (rotation transposed, no general inverse)."""
    inv = np.eye(4)
    rot = pose[:3, :3]
    inv[:3, :3] = rot.T
    inv[:3, 3] = -rot.T @ pose[:3, 3]
    return inv


def transform_points(pose: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return xyz @ pose[:3, :3].T + pose[:3, 3]


def yaw_of(pose: np.ndarray) -> float:
    """Heading of a pose's x axis in the xy plane."""
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _check(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points)
    boxes = np.asarray(boxes)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, 3+), got {points.shape}")
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"boxes: expected shape (M, 7+) (x, y, z, l, w, h, yaw), got {boxes.shape}")
    return points[:, :3].astype(np.float64), boxes[:, :7].astype(np.float64)


def _inside_one(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    d = xyz - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    # rotate into the box frame: inverse yaw
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)


_CELL = 1.0  # metres: points are bucketed in a 1 m BEV grid, sorted by (column, row)
_OFF = 16384  # cell offset, so that keys of +-16 km fit an int32
_PRE_CELL = 0.5  # metres: cells of the coarse test of which points can be in a box at all


def _cell_keys(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    ix = np.clip(np.floor(x / _CELL), -_OFF + 1, _OFF - 1).astype(np.int32) + _OFF
    iy = np.clip(np.floor(y / _CELL), -_OFF + 1, _OFF - 1).astype(np.int32) + _OFF
    return ix * np.int32(2 * _OFF) + iy


def _sort_points(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point order by BEV cell, and the sorted cell keys."""
    keys = _cell_keys(xyz[:, 0], xyz[:, 1])
    order = np.argsort(keys)
    return order, keys[order]


def _candidate_ranges(keys_sorted: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    """Per box, the positions (into the sorted points) of points in cells its footprint meets."""
    r = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    cols = [np.arange(np.floor((cx - rr) / _CELL), np.floor((cx + rr) / _CELL) + 1)
            for cx, rr in zip(boxes[:, 0], r, strict=True)]  # fmt: skip
    n_cols = np.array([len(c) for c in cols])
    col = np.concatenate(cols) if cols else np.zeros(0)
    owner = np.repeat(np.arange(len(boxes)), n_cols)
    # one search for every (box, column) pair: the rows from y - r to y + r of that column
    lo_keys = _cell_keys(col * _CELL, boxes[owner, 1] - r[owner])
    hi_keys = _cell_keys(col * _CELL, boxes[owner, 1] + r[owner])
    lo = np.searchsorted(keys_sorted, lo_keys, side="left")
    hi = np.searchsorted(keys_sorted, hi_keys, side="right")
    out, start = [], 0
    for n in n_cols:
        spans = [np.arange(a, b) for a, b in zip(lo[start:start + n], hi[start:start + n],
                                                  strict=True) if b > a]  # fmt: skip
        out.append(np.concatenate(spans) if spans else np.zeros(0, np.int64))
        start += n
    return out


def points_in_boxes_mask(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M, N) bool: point n lies inside box m (rotated box, in 3D, faces inclusive)."""
    xyz, bx = _check(points, boxes)
    mask = np.zeros((len(bx), len(xyz)), dtype=bool)
    if len(xyz) == 0 or len(bx) == 0:
        return mask
    order, keys = _sort_points(xyz)
    for m, (box, pos) in enumerate(zip(bx, _candidate_ranges(keys, bx), strict=True)):
        idx = order[pos]
        mask[m, idx] = _inside_one(xyz[idx], box)
    return mask


@dataclass(frozen=True)
class _BoxCells:
    """The cells of a coarse BEV grid that each box's bounding square meets.

    Squares grow by a margin far above the rounding of float32 points, so every point
    inside a box lies in one of its cells.
    """

    lo: np.ndarray  # (2,) float64 corner of the grid
    side: np.ndarray  # (2,) int64 cells along x and y
    first: np.ndarray  # (M, 2) int64 first cell of each box's square along x and y
    stop: np.ndarray  # (M, 2) int64 one past the last

    @staticmethod
    def of(boxes: np.ndarray) -> _BoxCells:
        r = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) + 0.01
        lo = np.array([(boxes[:, 0] - r).min(), (boxes[:, 1] - r).min()]) - _PRE_CELL
        hi = np.array([(boxes[:, 0] + r).max(), (boxes[:, 1] + r).max()])
        side = np.ceil((hi - lo) / _PRE_CELL).astype(np.int64) + 2
        first = np.floor((boxes[:, :2] - r[:, None] - lo) / _PRE_CELL).astype(np.int64)
        stop = np.floor((boxes[:, :2] + r[:, None] - lo) / _PRE_CELL).astype(np.int64) + 1
        return _BoxCells(lo, side, first, stop)

    def point_cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the points inside the grid, and their cells (computed in their dtype)."""
        dt = points.dtype if points.dtype in (np.float32, np.float64) else np.float64
        gx = np.floor((points[:, 0] - dt.type(self.lo[0])) / dt.type(_PRE_CELL))
        gy = np.floor((points[:, 1] - dt.type(self.lo[1])) / dt.type(_PRE_CELL))
        ok = np.nonzero((gx >= 0) & (gx < self.side[0]) & (gy >= 0) & (gy < self.side[1]))[0]
        return ok, gx[ok].astype(np.int64) * self.side[1] + gy[ok].astype(np.int64)

    def covered(self) -> np.ndarray:
        """(side_x * side_y,) bool: the cell lies in some box's square."""
        diff = np.zeros((self.side[0] + 1, self.side[1] + 1), dtype=np.int32)
        # rectangles marked in a 2D difference array, filled by two cumulative sums
        np.add.at(diff, (self.first[:, 0], self.first[:, 1]), 1)
        np.add.at(diff, (self.stop[:, 0], self.first[:, 1]), -1)
        np.add.at(diff, (self.first[:, 0], self.stop[:, 1]), -1)
        np.add.at(diff, (self.stop[:, 0], self.stop[:, 1]), 1)
        return (diff.cumsum(0).cumsum(1)[: self.side[0], : self.side[1]] > 0).ravel()


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) int64: how many of the points lie inside each box (see :func:`points_in_boxes_mask`).

    Only the points in a coarse cell that some box's bounding square meets are tested (in
    float64); the cells are found in the points' own dtype, so a float32 cloud is not
    converted as a whole (most of a merged cloud is road and walls far from every box).
    """
    pts, bx = np.asarray(points), np.asarray(boxes)
    _check(pts[:0], bx)
    bx = bx[:, :7].astype(np.float64)
    counts = np.zeros(len(bx), dtype=np.int64)
    if len(pts) == 0 or len(bx) == 0:
        return counts
    grid = _BoxCells.of(bx)
    idx, cell = grid.point_cells(pts)
    xyz = pts[idx[grid.covered()[cell]], :3].astype(np.float64)
    if len(xyz) == 0:
        return counts
    order, keys = _sort_points(xyz)
    sorted_xyz = xyz[order]
    for m, (box, pos) in enumerate(zip(bx, _candidate_ranges(keys, bx), strict=True)):
        counts[m] = int(_inside_one(sorted_xyz[pos], box).sum())
    return counts
