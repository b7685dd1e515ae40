"""Motions for scripted actors: cruise, then a piecewise-linear manoeuvre once triggered.

They have the interface :class:`mural.data.sim.world.SceneObject` asks of its motion
(``state_at(t)`` and ``is_static``), so the simulator's meshes, boxes and attributes work
unchanged. A :class:`Scripted` actor cruises at a constant velocity (zero: it waits) from
``start`` until its trigger fires, when the ego's centre comes within ``trigger_gap`` metres
of it along x; then it follows ``offsets`` (displacements from where it was at the trigger) in
time. Hazards thus meet the ego the same way whether or not it slowed for something earlier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mural.data.sim.world import ObjectState


@dataclass
class Scripted:
    """See the module doc. ``times`` (K,) seconds after the trigger, increasing, from 0;
    ``offsets`` (K, 2) metres, the first (0, 0). Yaw follows the direction of travel."""

    start: tuple[float, float]
    yaw0: float
    times: np.ndarray
    offsets: np.ndarray
    cruise: tuple[float, float] = (0.0, 0.0)  # m/s before the trigger
    trigger_gap: float = 0.0
    t_trigger: float = math.inf  # set when it fires (or given: a time-scripted actor)
    _yaws: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 2)
        if len(self.times) != len(self.offsets) or len(self.times) < 2:
            raise ValueError("Scripted: times and offsets need the same length, at least 2")
        if (np.diff(self.times) <= 0).any() or self.times[0] != 0:
            raise ValueError(f"Scripted.times must start at 0 and increase, got {self.times}")
        yaws = [self.yaw0]
        for dx, dy in np.diff(self.offsets, axis=0):
            yaws.append(math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-9 else yaws[-1])
        self._yaws = np.array(yaws)  # yaw on the segment that ends at keyframe k

    @property
    def is_static(self) -> bool:
        return False  # it moves once triggered: never part of the static mesh layer

    @property
    def triggered(self) -> bool:
        return math.isfinite(self.t_trigger)

    def _cruise_at(self, t: float) -> np.ndarray:
        return np.asarray(self.start) + np.asarray(self.cruise) * max(t, 0.0)

    def update(self, t: float, ego_x: float) -> None:
        if not self.triggered and ego_x >= self._cruise_at(t)[0] - self.trigger_gap:
            self.t_trigger = t

    def state_at(self, t: float) -> ObjectState:
        if not self.triggered or t < self.t_trigger:
            p = self._cruise_at(t)
            v = self.cruise if t >= 0 else (0.0, 0.0)
            return ObjectState(float(p[0]), float(p[1]), self.yaw0, float(v[0]), float(v[1]))
        base = self._cruise_at(self.t_trigger)
        tau, ts = t - self.t_trigger, self.times
        if tau >= ts[-1]:
            p = base + self.offsets[-1]
            return ObjectState(float(p[0]), float(p[1]), float(self._yaws[-1]), 0.0, 0.0)
        k = max(1, int(np.searchsorted(ts, tau, side="right")))  # segment k-1 -> k
        f = (tau - ts[k - 1]) / (ts[k] - ts[k - 1])
        p = base + self.offsets[k - 1] + f * (self.offsets[k] - self.offsets[k - 1])
        v = (self.offsets[k] - self.offsets[k - 1]) / (ts[k] - ts[k - 1])
        return ObjectState(float(p[0]), float(p[1]), float(self._yaws[k]), float(v[0]),
                           float(v[1]))
