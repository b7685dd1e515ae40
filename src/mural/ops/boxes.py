"""Box geometry in plain torch: yaw wrapping, BEV corners, rotated BEV IoU, points in boxes,
and rigid transforms of boxes by a 4x4 pose.

Boxes are rows (x, y, z, l, w, h, yaw, vx, vy) in the ego frame (x forward, y left, z up);
``l`` runs along the heading ``yaw`` and ``w`` across it. Functions that only need the BEV
footprint accept any row of at least 7 columns.
"""

from __future__ import annotations

import math

import numpy as np
import torch

#: Parallel edges and points on an edge are decided with this slack (metres, or unitless
#: for edge parameters), so identical and touching boxes give exact answers.
_EPS = 1e-6


def _check_boxes(boxes: torch.Tensor, name: str, min_cols: int = 7) -> None:
    if boxes.ndim != 2 or boxes.shape[1] < min_cols:
        raise ValueError(
            f"{name}: expected boxes of shape (K, >={min_cols}) with columns x, y, z, l, w, h, "
            f"yaw[, vx, vy]; got shape {tuple(boxes.shape)}"
        )


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angles wrapped into (-pi, pi], keeping the sign of every angle already in that range."""
    wrapped = torch.remainder(angle + math.pi, 2 * math.pi) - math.pi  # [-pi, pi)
    return torch.where(wrapped <= -math.pi, wrapped + 2 * math.pi, wrapped)


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(K, 4, 2) BEV corners of each box, counter-clockwise from the front-left corner.

    Order: (+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2), (+l/2, -w/2) in the box frame, rotated by
    yaw and moved to the centre; counter-clockwise for positive sizes.
    """
    _check_boxes(boxes, "bev_corners")
    half_l, half_w = boxes[:, 3] / 2, boxes[:, 4] / 2
    sx = torch.stack([half_l, -half_l, -half_l, half_l], dim=1)
    sy = torch.stack([half_w, half_w, -half_w, -half_w], dim=1)
    cos, sin = torch.cos(boxes[:, 6:7]), torch.sin(boxes[:, 6:7])
    x = boxes[:, 0:1] + cos * sx - sin * sy
    y = boxes[:, 1:2] + sin * sx + cos * sy
    return torch.stack([x, y], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_convex(points: torch.Tensor, poly: torch.Tensor) -> torch.Tensor:
    """Whether each of P points lies in (or on) a counter-clockwise convex quad.

    points (..., P, 2), poly (..., 4, 2) -> (..., P) bool.
    """
    edges = torch.roll(poly, -1, dims=-2) - poly  # (..., 4, 2)
    rel = points.unsqueeze(-2) - poly.unsqueeze(-3)  # (..., P, 4, 2)
    return (_cross(edges.unsqueeze(-3), rel) >= -_EPS).all(dim=-1)


def _edge_intersections(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """All 16 edge-edge crossings of quads a and b (..., 4, 2): points (..., 16, 2), valid."""
    pa, da = a, torch.roll(a, -1, dims=-2) - a
    pb, db = b, torch.roll(b, -1, dims=-2) - b
    pa, da = pa.unsqueeze(-2), da.unsqueeze(-2)  # (..., 4, 1, 2)
    pb, db = pb.unsqueeze(-3), db.unsqueeze(-3)  # (..., 1, 4, 2)
    denom = _cross(da, db)  # (..., 4, 4)
    parallel = denom.abs() < _EPS
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    diff = pb - pa
    t = _cross(diff, db) / safe
    u = _cross(diff, da) / safe
    valid = ~parallel & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    points = pa + t.unsqueeze(-1) * da
    shape = points.shape[:-3]
    return points.reshape(*shape, 16, 2), valid.reshape(*shape, 16)


def _convex_area(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Area of the convex hull of the valid points, given that they are a convex polygon's
    vertices (possibly repeated): sort by angle about their mean, then the shoelace formula.

    Invalid slots are moved to the end and replaced by the first vertex, so they add
    zero-length edges; fewer than three valid points give zero area.
    """
    w = valid.to(points.dtype).unsqueeze(-1)
    count = w.sum(dim=-2).clamp(min=1)
    centre = (points * w).sum(dim=-2, keepdim=True) / count.unsqueeze(-2)
    rel = points - centre
    angle = torch.atan2(rel[..., 1], rel[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # after every real angle
    order = angle.argsort(dim=-1)
    rel = torch.gather(rel, -2, order.unsqueeze(-1).expand_as(rel))
    valid_sorted = torch.gather(valid, -1, order)
    rel = torch.where(valid_sorted.unsqueeze(-1), rel, rel[..., :1, :])
    area = 0.5 * _cross(rel, torch.roll(rel, -1, dims=-2)).sum(dim=-1)
    return torch.where(valid.sum(dim=-1) >= 3, area.abs(), torch.zeros_like(area))


def bev_intersection_area(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """(N, M) area of the BEV overlap of every pair of rotated boxes (polygon clipping).

    Only pairs whose circumscribed circles meet are clipped, so sparse scenes cost about
    O(N + M + overlapping pairs) clipping work rather than O(N M).
    """
    _check_boxes(boxes_a, "bev_intersection_area boxes_a")
    _check_boxes(boxes_b, "bev_intersection_area boxes_b")
    # Float64 and coordinates relative to each pair's first centre keep the edge tests exact
    # to well below a millimetre far from the origin.
    a, b = boxes_a.to(torch.float64), boxes_b.to(torch.float64)
    reach_a = 0.5 * torch.hypot(a[:, 3], a[:, 4])
    reach_b = 0.5 * torch.hypot(b[:, 3], b[:, 4])
    near = torch.cdist(a[:, :2], b[:, :2]) <= reach_a[:, None] + reach_b[None, :] + _EPS
    ia, ib = torch.nonzero(near, as_tuple=True)
    inter = torch.zeros(len(a), len(b), dtype=torch.float64, device=a.device)
    if len(ia):
        inter[ia, ib] = _pair_intersection(a[ia], b[ib])
    return inter.to(boxes_a.dtype)


def _pair_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(P,) overlap areas of box pairs a[p], b[p] (float64)."""
    local_a, local_b = a.clone(), b.clone()
    local_a[:, :2] = 0.0
    local_b[:, :2] = b[:, :2] - a[:, :2]
    ca, cb = bev_corners(local_a), bev_corners(local_b)
    a_in_b = _inside_convex(ca, cb)
    b_in_a = _inside_convex(cb, ca)
    crossings, crossing_ok = _edge_intersections(ca, cb)
    points = torch.cat([ca, cb, crossings], dim=-2)
    valid = torch.cat([a_in_b, b_in_a, crossing_ok], dim=-1)
    return _convex_area(points, valid)


def rotated_iou_bev(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """(N, M) pairwise BEV IoU of rotated boxes, in plain torch (CPU or GPU)."""
    inter = bev_intersection_area(boxes_a, boxes_b)
    area_a = (boxes_a[:, 3] * boxes_a[:, 4]).unsqueeze(1)
    area_b = (boxes_b[:, 3] * boxes_b[:, 4]).unsqueeze(0)
    union = (area_a + area_b - inter).clamp(min=1e-9)
    return (inter / union).clamp(0.0, 1.0)


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(N, M) bool: whether point n lies inside (or on the surface of) 3-D box m.

    ``points`` (N, >=3) and ``boxes`` (M, >=7); yaw rotates about z through the box centre.
    """
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points_in_boxes: expected points (N, >=3), got {tuple(points.shape)}")
    _check_boxes(boxes, "points_in_boxes")
    rel = points[:, None, :3] - boxes[None, :, :3]  # (N, M, 3)
    cos, sin = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    local_x = rel[..., 0] * cos + rel[..., 1] * sin
    local_y = -rel[..., 0] * sin + rel[..., 1] * cos
    return (
        (local_x.abs() <= boxes[:, 3] / 2 + _EPS)
        & (local_y.abs() <= boxes[:, 4] / 2 + _EPS)
        & (rel[..., 2].abs() <= boxes[:, 5] / 2 + _EPS)
    )


def count_points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(M,) number of points inside each box."""
    return points_in_boxes(points, boxes).sum(dim=0)


def transform_boxes(
    boxes: np.ndarray | torch.Tensor, pose: np.ndarray | torch.Tensor
) -> np.ndarray | torch.Tensor:
    """Boxes (M, 9) moved by a 4x4 rigid transform ``pose`` (target-from-source).

    Centres are rotated and translated; the heading vector and the velocity (a free vector)
    are rotated only. The new yaw is the angle of the rotated heading, wrapped to
    (-pi, pi], so a -90 degree heading stays -90 degrees. Numpy in, numpy out (same dtype);
    torch in, torch out.
    """
    is_numpy = isinstance(boxes, np.ndarray)
    b = torch.as_tensor(np.asarray(boxes) if is_numpy else boxes)
    p = torch.as_tensor(np.asarray(pose)) if isinstance(pose, np.ndarray) else pose
    _check_boxes(b, "transform_boxes", min_cols=9)
    if tuple(p.shape) != (4, 4):
        raise ValueError(f"transform_boxes: pose must be a 4x4 matrix, got {tuple(p.shape)}")
    work = b.to(torch.float64)
    p = p.to(device=b.device, dtype=torch.float64)
    rot, trans = p[:3, :3], p[:3, 3]
    out = work.clone()
    out[:, :3] = work[:, :3] @ rot.T + trans
    zeros = torch.zeros_like(work[:, 0])
    heading = torch.stack([torch.cos(work[:, 6]), torch.sin(work[:, 6]), zeros], dim=1) @ rot.T
    out[:, 6] = wrap_angle(torch.atan2(heading[:, 1], heading[:, 0]))
    velocity = torch.stack([work[:, 7], work[:, 8], zeros], dim=1) @ rot.T
    out[:, 7:9] = velocity[:, :2]
    out = out.to(b.dtype)
    return out.numpy() if is_numpy else out
