"""Raw sweep-level records, below the merged :class:`mural.types.Frame`.

The simulator produces a :class:`SweepSequence` per scene; the nuScenes exporter writes it in
the nuScenes layout, and the nuScenes loader reads it back as Frames. Conventions:

- The LiDAR frame is the ego frame (identity sensor calibration for simulated data), x forward,
  y left, z up, origin at the sensor, so the road surface is at about ``z = -sensor_height``.
- ``Sweep.points`` are in the ego frame at the sweep's own time: x, y, z, intensity, ring.
- A keyframe merges its own sweep and the previous ``K - 1`` sweeps, each moved into the
  keyframe's ego frame, with ``time_lag = keyframe time - sweep time`` (as CenterPoint and
  OpenPCDet prepare nuScenes).
- Box velocities are absolute (world) velocities expressed in the ego frame's axes, as in
  nuScenes / CenterPoint ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mural.types import Frame


@dataclass
class Sweep:
    """One revolution of the sensor."""

    points: np.ndarray  # (N, 5) float32: x, y, z, intensity (0..255), ring index
    timestamp: float  # seconds
    ego_pose: np.ndarray  # (4, 4) float64, world-from-ego at ``timestamp``


@dataclass
class SweepSequence:
    """A scene: every sweep in time order, and which of them are annotated keyframes."""

    name: str
    sweeps: list[Sweep]
    keyframe_indices: list[int]  # index into ``sweeps`` of each keyframe's own sweep
    keyframes: list[Frame]  # merged clouds and annotations, one per keyframe index
