"""A route as a polyline: arc length, lateral offset of points, and pure-pursuit steering."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mural.closedloop.vehicle import DEFAULT_PARAMS, VehicleParams, VehicleState


@dataclass(frozen=True)
class Route:
    """Waypoints (N, 2) in the world frame, N >= 2, no repeated points."""

    points: np.ndarray
    _cum: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"Route.points: expected shape (N >= 2, 2), got {pts.shape}")
        seg = np.hypot(*np.diff(pts, axis=0).T)
        if not (seg > 1e-6).all():
            raise ValueError("Route.points: consecutive waypoints must differ")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(seg)]))

    @staticmethod
    def straight(x0: float, y0: float, yaw: float, length: float) -> Route:
        c, s = math.cos(yaw), math.sin(yaw)
        return Route(np.array([[x0, y0], [x0 + length * c, y0 + length * s]]))

    @property
    def length(self) -> float:
        return float(self._cum[-1])

    def frenet(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, d) of points (..., 2): arc length of the nearest route point (extended past
        both ends along the end segments) and signed lateral offset (left positive)."""
        xy = np.asarray(xy, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        seg_len = np.hypot(ab[:, 0], ab[:, 1])
        rel = flat[:, None, :] - a[None]
        u = (rel * ab[None]).sum(-1) / seg_len**2
        lo = np.where(np.arange(len(ab)) == 0, -np.inf, 0.0)
        hi = np.where(np.arange(len(ab)) == len(ab) - 1, np.inf, 1.0)
        uc = np.clip(u, lo, hi)
        near = a[None] + uc[..., None] * ab[None]
        dist = np.hypot(*(flat[:, None, :] - near).transpose(2, 0, 1))
        k = np.argmin(dist, axis=1)
        rows = np.arange(len(flat))
        s = self._cum[k] + uc[rows, k] * seg_len[k]
        cross = ab[k, 0] * rel[rows, k, 1] - ab[k, 1] * rel[rows, k, 0]
        d = np.sign(cross) * dist[rows, k]
        shape = xy.shape[:-1]
        return s.reshape(shape), d.reshape(shape)

    def point_at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self.length))
        return np.array([np.interp(s, self._cum, self.points[:, i]) for i in (0, 1)])

    def heading_at(self, s: float) -> float:
        k = int(np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self.points) - 2))
        d = self.points[k + 1] - self.points[k]
        return float(math.atan2(d[1], d[0]))


def pure_pursuit(state: VehicleState, route: Route, params: VehicleParams = DEFAULT_PARAMS,
                 min_lookahead: float = 4.0, gain: float = 0.8) -> float:
    """Steering angle that points the rear axle's arc at the route ``lookahead`` ahead."""
    lookahead = max(min_lookahead, gain * state.v)
    s, _ = route.frenet(np.array([state.x, state.y]))
    target = route.point_at(float(s) + lookahead)
    if float(s) + lookahead > route.length:  # past the end: keep the last heading
        h = route.heading_at(route.length)
        extra = float(s) + lookahead - route.length
        target = target + extra * np.array([math.cos(h), math.sin(h)])
    dx, dy = target[0] - state.x, target[1] - state.y
    alpha = math.atan2(dy, dx) - state.yaw
    dist = max(math.hypot(dx, dy), 1e-6)
    return float(np.clip(math.atan2(2 * params.wheelbase * math.sin(alpha), dist),
                         -params.max_steer, params.max_steer))
