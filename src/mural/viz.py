"""Bird's-eye-view pictures of a frame at several pillar sizes (the paper's Figure 3)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display here or in CI; always render to files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mural.atomic import atomic_write  # noqa: E402
from mural.ops.boxes import bev_corners  # noqa: E402
from mural.types import NUSCENES_CLASSES, Frame, GridSpec  # noqa: E402

_CLASS_COLORS = dict(zip(NUSCENES_CLASSES, plt.get_cmap("tab10").colors, strict=True))


def bev_counts(points: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Points per pillar as an (ny, nx) array, rows along y, columns along x.

    Uses the half-open cell rule of :mod:`mural.ops.voxelize` (a point at the upper range
    edge is outside), so the picture shows the pillars the network sees.
    """
    nx, ny, _ = grid.shape
    r, c = grid.point_range, grid.cell_size
    ix = np.floor((points[:, 0] - r[0]) / c[0]).astype(np.int64)
    iy = np.floor((points[:, 1] - r[1]) / c[1]).astype(np.int64)
    keep = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    keep &= (points[:, 2] >= r[2]) & (points[:, 2] < r[5])
    flat = np.bincount(iy[keep] * nx + ix[keep], minlength=nx * ny)
    return flat.reshape(ny, nx)


def _draw_boxes(ax: plt.Axes, frame: Frame) -> None:
    corners = bev_corners(torch.from_numpy(frame.boxes.data)).numpy()
    for name, quad, box in zip(frame.boxes.names, corners, frame.boxes.data, strict=True):
        color = _CLASS_COLORS.get(name, "red")
        ax.fill(quad[:, 0], quad[:, 1], fill=False, edgecolor=color, linewidth=0.8)
        head = np.array([box[0], box[1]]) + 0.5 * box[3] * np.array([np.cos(box[6]), np.sin(box[6])])
        ax.plot([box[0], head[0]], [box[1], head[1]], color=color, linewidth=0.8)


def plot_bev_resolutions(
    frame: Frame,
    grids: Sequence[GridSpec],
    out: str | Path,
    title: str | None = None,
) -> Path:
    """Write a PNG: one BEV panel per grid, darkness = points per pillar, GT boxes drawn."""
    fig, axes = plt.subplots(1, len(grids), figsize=(5.2 * len(grids), 5.6), squeeze=False)
    points = frame.cloud.points
    for ax, grid in zip(axes[0], grids, strict=True):
        counts = bev_counts(points, grid)
        r = grid.point_range
        ax.imshow(
            np.log1p(counts),
            origin="lower",
            extent=(r[0], r[3], r[1], r[4]),
            cmap="gray_r",
            interpolation="nearest",
        )
        _draw_boxes(ax, frame)
        ax.set_xlim(r[0], r[3])
        ax.set_ylim(r[1], r[4])
        ax.plot(0, 0, marker=">", color="tab:red", markersize=7)
        nx, ny, _ = grid.shape
        ax.set_title(
            f"pillar {grid.cell_size[0]:.3f} m, grid {nx} x {ny}\n"
            f"{int((counts > 0).sum()):,} non-empty pillars"
        )
        ax.set_xlabel("x (m, forward)")
        ax.set_ylabel("y (m, left)")
    handles = [
        plt.Line2D([], [], color=c, label=n)
        for n, c in _CLASS_COLORS.items()
        if n in set(frame.boxes.names)
    ]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(10, len(handles)), fontsize=8)
    fig.suptitle(title or f"{frame.token}: {frame.cloud.num_points:,} points, {len(frame.boxes)} boxes")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    path = atomic_write(out, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)
    return path
