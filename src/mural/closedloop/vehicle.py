"""The ego vehicle: a kinematic bicycle model, its footprint and its sensor pose.

State at the rear axle (x, y, yaw, v). The ego (LiDAR) frame sits at the footprint's centre,
``wheelbase / 2`` ahead of the rear axle, at the sensor height: the frame the models were
trained in (the simulator's sensor at the middle of the car).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mural.data.sim.geometry import pose_from_xyz_yaw


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and actuator limits (metres, m/s^2, radians)."""

    wheelbase: float = 2.7
    length: float = 4.6
    width: float = 1.9
    max_steer: float = 0.6
    max_accel: float = 3.0
    max_decel: float = 8.0  # tyre limit on dry road; the planner's emergency brake uses less
    sensor_height: float = 1.84

    def __post_init__(self) -> None:
        for name in ("wheelbase", "length", "width", "max_steer", "max_accel", "max_decel"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"VehicleParams.{name} must be positive and finite, got {value}")


DEFAULT_PARAMS = VehicleParams()


@dataclass(frozen=True)
class VehicleState:
    """Rear-axle position (m), heading (rad) and speed (m/s, never negative)."""

    x: float
    y: float
    yaw: float
    v: float


def step(state: VehicleState, accel: float, steer: float, dt: float,
         params: VehicleParams = DEFAULT_PARAMS) -> VehicleState:
    """Advance ``dt`` seconds with constant commands, integrated exactly along the arc.

    Commands are clipped to the limits; the speed stops at zero (no reversing). With a
    constant steering angle the rear axle moves on a circle of radius wheelbase / tan(steer),
    so the arc is exact whatever ``dt`` is.
    """
    if not dt > 0:
        raise ValueError(f"step: dt must be positive, got {dt}")
    a = float(np.clip(accel, -params.max_decel, params.max_accel))
    delta = float(np.clip(steer, -params.max_steer, params.max_steer))
    v0 = state.v
    v1 = max(0.0, v0 + a * dt)
    # distance with the speed clamped at zero: stopping inside the step covers v0^2 / 2|a|
    dist = 0.5 * (v0 + v1) * dt if v1 > 0 or a >= 0 else v0 * v0 / (2 * -a)
    curvature = math.tan(delta) / params.wheelbase
    dyaw = dist * curvature
    if abs(dyaw) < 1e-9:
        x = state.x + dist * math.cos(state.yaw)
        y = state.y + dist * math.sin(state.yaw)
    else:
        r = 1.0 / curvature
        x = state.x + r * (math.sin(state.yaw + dyaw) - math.sin(state.yaw))
        y = state.y - r * (math.cos(state.yaw + dyaw) - math.cos(state.yaw))
    yaw = (state.yaw + dyaw + math.pi) % (2 * math.pi) - math.pi
    return VehicleState(x, y, yaw, v1)


def centre(state: VehicleState, params: VehicleParams = DEFAULT_PARAMS) -> tuple[float, float]:
    """The footprint's centre (= the ego frame's origin in xy)."""
    b = params.wheelbase / 2
    return state.x + b * math.cos(state.yaw), state.y + b * math.sin(state.yaw)


def footprint(state: VehicleState, params: VehicleParams = DEFAULT_PARAMS) -> np.ndarray:
    """(5,) ego box in the world: x, y, l, w, yaw."""
    cx, cy = centre(state, params)
    return np.array([cx, cy, params.length, params.width, state.yaw])


def sensor_pose(state: VehicleState, params: VehicleParams = DEFAULT_PARAMS) -> np.ndarray:
    """4x4 world-from-ego (= world-from-LiDAR) pose."""
    cx, cy = centre(state, params)
    return pose_from_xyz_yaw(cx, cy, params.sensor_height, state.yaw)


def from_centre(x: float, y: float, yaw: float, v: float,
                params: VehicleParams = DEFAULT_PARAMS) -> VehicleState:
    """The state whose footprint centre is (x, y)."""
    b = params.wheelbase / 2
    return VehicleState(x - b * math.cos(yaw), y - b * math.sin(yaw), yaw, v)
