"""Typed values that flow between the stages of the pipeline.

Everything here depends on numpy only, so every room of the package may import it.
Units: metres, radians, seconds. Frames: ego (LiDAR) frame, x forward, y left, z up.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

#: The ten nuScenes detection classes, in the devkit's order.
NUSCENES_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)

#: Column names of a point cloud, in order.
POINT_COLUMNS: tuple[str, ...] = ("x", "y", "z", "intensity", "time_lag")
#: Column names of a box row, in order.
BOX_COLUMNS: tuple[str, ...] = ("x", "y", "z", "l", "w", "h", "yaw", "vx", "vy")

#: The four timed stages of every detector; the names are fixed everywhere.
STAGES: tuple[str, ...] = ("pfe", "sparse", "dense", "post")


class PointCloudError(ValueError):
    """A point cloud that cannot be used as given (shape, dtype, values)."""


class GridError(ValueError):
    """A cell size or range that does not give a valid integer grid."""


@dataclass(frozen=True)
class PointCloud:
    """N x 5 float32 points (x, y, z, intensity, time_lag) in the ego frame.

    Construct through :meth:`from_array` to validate; the constructor trusts its input.
    """

    points: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @cached_property
    def x_extent(self) -> tuple[float, float] | None:
        """(min, max) of x, None when empty; kept, as the scheduler asks once per candidate
        resolution and the cloud does not change."""
        if self.num_points == 0:
            return None
        x = self.points[:, 0]
        return float(x.min()), float(x.max())

    @staticmethod
    def from_array(
        arr: np.ndarray, *, source: str = "point cloud", nonfinite: str = "drop"
    ) -> PointCloud:
        """Validate ``arr`` and return a PointCloud.

        Accepts N x 4 (time_lag set to 0) or N x 5 arrays of any real floating dtype
        (converted to float32). Rows with NaN or inf are dropped with a warning that counts
        them (``nonfinite="drop"``, the default) or rejected (``nonfinite="raise"``).
        An empty cloud is valid: it encodes to zero cells.
        """
        if not isinstance(arr, np.ndarray):
            raise PointCloudError(f"{source}: expected a numpy array, got {type(arr).__name__}")
        if arr.ndim != 2 or arr.shape[1] not in (4, 5):
            raise PointCloudError(
                f"{source}: expected shape (N, 4) or (N, 5) with columns "
                f"{', '.join(POINT_COLUMNS)}; got shape {tuple(arr.shape)}"
            )
        if not np.issubdtype(arr.dtype, np.floating):
            raise PointCloudError(
                f"{source}: expected a floating-point array (float32), got dtype {arr.dtype}"
            )
        pts = np.asarray(arr, dtype=np.float32)
        if pts.shape[1] == 4:
            pts = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)
        finite = np.isfinite(pts).all(axis=1)
        bad = int((~finite).sum())
        if bad:
            if nonfinite == "raise":
                raise PointCloudError(f"{source}: {bad} of {len(pts)} points have NaN or inf")
            warnings.warn(
                f"{source}: dropped {bad} of {len(pts)} points with NaN or inf values",
                stacklevel=2,
            )
            pts = pts[finite]
        return PointCloud(np.ascontiguousarray(pts))


@dataclass(frozen=True)
class GridSpec:
    """A regular grid over a point range.

    ``point_range`` is (xmin, ymin, zmin, xmax, ymax, zmax) and ``cell_size`` is
    (dx, dy, dz). Pillar grids have one cell along z (dz = zmax - zmin).

    A pillar size maps to an exact integer grid as follows: the number of cells along x is
    ``(xmax - xmin) / dx`` and must be an integer to within 1e-6 of a cell, else
    :class:`GridError`. Rather than search a pillar size to the micrometre that divides the
    range (as the reference code does), construct from the grid side with
    :meth:`from_grid`, which sets ``dx = (xmax - xmin) / n`` exactly; e.g. 64 m / 200 cells is
    0.32 m. Every grid side must also be a whole multiple of the network's total stride.
    """

    point_range: tuple[float, float, float, float, float, float]
    cell_size: tuple[float, float, float]

    def __post_init__(self) -> None:
        r, c = self.point_range, self.cell_size
        if len(r) != 6 or len(c) != 3:
            raise GridError(f"point_range needs 6 numbers and cell_size 3; got {r}, {c}")
        for axis, size in zip("xyz", c, strict=True):
            if not (size > 0 and math.isfinite(size)):
                raise GridError(f"cell size along {axis} must be positive and finite, got {size}")
        for axis, lo, hi, size in zip("xyz", r[:3], r[3:], c, strict=True):
            extent = hi - lo
            if not extent > 0:
                raise GridError(f"point range along {axis} is empty: [{lo}, {hi}]")
            n = extent / size
            if abs(n - round(n)) > 1e-6 * max(1.0, n) or round(n) < 1:
                raise GridError(
                    f"cell size {size} m along {axis} does not divide the range {extent:g} m "
                    f"into whole cells ({n:.4f}); use GridSpec.from_grid or a size such as "
                    f"{extent / max(1, round(n)):.6g}"
                )

    @staticmethod
    def pillars(
        point_range: tuple[float, float, float, float, float, float],
        pillar_size: float,
        stride: int = 1,
    ) -> GridSpec:
        """A one-cell-high pillar grid of square pillars, checked against ``stride``."""
        dz = point_range[5] - point_range[2]
        grid = GridSpec(tuple(point_range), (pillar_size, pillar_size, dz))  # type: ignore[arg-type]
        grid.check_stride(stride)
        return grid

    @staticmethod
    def from_grid(
        point_range: tuple[float, float, float, float, float, float],
        nx: int,
        nz: int = 1,
        stride: int = 1,
    ) -> GridSpec:
        """Square cells that divide the x extent into exactly ``nx`` cells (and z into ``nz``)."""
        if nx < 1 or nz < 1:
            raise GridError(f"grid sides must be positive, got nx={nx}, nz={nz}")
        ex = point_range[3] - point_range[0]
        ey = point_range[4] - point_range[1]
        ez = point_range[5] - point_range[2]
        d = ex / nx
        if abs(ey / d - round(ey / d)) > 1e-6 * max(1.0, ey / d):
            raise GridError(f"{nx} cells of {d:g} m along x do not tile the y extent {ey:g} m")
        grid = GridSpec(tuple(point_range), (d, d, ez / nz))  # type: ignore[arg-type]
        grid.check_stride(stride)
        return grid

    def check_stride(self, stride: int) -> None:
        nx, ny, _ = self.shape
        if stride < 1 or nx % stride or ny % stride:
            ex = self.point_range[3] - self.point_range[0]
            lo = max(stride, (nx // stride) * stride)
            hi = lo + stride
            raise GridError(
                f"grid {nx} x {ny} (cell {self.cell_size[0]:g} m) is not a whole multiple of the "
                f"network stride {stride}; nearest valid pillar sizes: {ex / hi:.6g} m "
                f"({hi} cells) or {ex / lo:.6g} m ({lo} cells)"
            )

    @cached_property
    def shape(self) -> tuple[int, int, int]:
        """Cells along (x, y, z). Cached: the scheduler asks for it per candidate and layer
        (cached_property writes the instance dict, which a frozen dataclass allows)."""
        r, c = self.point_range, self.cell_size
        return tuple(int(round((r[i + 3] - r[i]) / c[i])) for i in range(3))  # type: ignore[return-value]

    @property
    def num_bev_cells(self) -> int:
        nx, ny, _ = self.shape
        return nx * ny


@dataclass(frozen=True)
class Resolution:
    """A named input resolution: its grid and whether its BN slot was trained or synthesized."""

    grid: GridSpec
    synthesized: bool = False

    @property
    def pillar_size(self) -> float:
        return float(self.grid.cell_size[0])

    @property
    def name(self) -> str:
        return f"{self.pillar_size:.3f}"


@dataclass
class Boxes:
    """M boxes (x, y, z, l, w, h, yaw, vx, vy) with nuScenes class names."""

    data: np.ndarray  # (M, 9) float32
    names: list[str]

    def __post_init__(self) -> None:
        self.data = np.asarray(self.data, dtype=np.float32).reshape(-1, len(BOX_COLUMNS))
        if len(self.names) != len(self.data):
            raise ValueError(f"{len(self.data)} boxes but {len(self.names)} names")

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class Frame:
    """One keyframe: merged sweeps and, when known, ground truth.

    Every data source (simulator, nuScenes, KITTI-style files, the real scan) yields this.
    """

    token: str
    scene: str
    timestamp: float  # seconds
    cloud: PointCloud
    ego_pose: np.ndarray  # 4x4 world-from-ego
    boxes: Boxes = field(default_factory=lambda: Boxes(np.zeros((0, 9), np.float32), []))
    attributes: list[str] = field(default_factory=list)  # nuScenes attribute names, "" if none
    num_lidar_pts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    instance_ids: list[str] = field(default_factory=list)
    visibility: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # 0..1
    index_in_scene: int = 0

    @property
    def has_annotations(self) -> bool:
        return len(self.boxes) > 0 or bool(self.attributes)


@dataclass
class Detections:
    """K detected boxes with scores and class indices into ``class_names``."""

    boxes: np.ndarray  # (K, 9) float32
    scores: np.ndarray  # (K,) float32
    labels: np.ndarray  # (K,) int64
    class_names: tuple[str, ...] = NUSCENES_CLASSES

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty(class_names: tuple[str, ...] = NUSCENES_CLASSES) -> Detections:
        return Detections(
            np.zeros((0, 9), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64), class_names
        )


@dataclass(frozen=True)
class StageTimes:
    """Seconds spent (or predicted) in each of the four stages."""

    pfe: float = 0.0
    sparse: float = 0.0
    dense: float = 0.0
    post: float = 0.0

    @property
    def total(self) -> float:
        return self.pfe + self.sparse + self.dense + self.post

    def as_ms(self) -> dict[str, float]:
        return {f"{s}_ms": 1e3 * getattr(self, s) for s in STAGES} | {"total_ms": 1e3 * self.total}
