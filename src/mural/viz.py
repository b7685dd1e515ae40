"""Bird's-eye-view pictures: a frame at several pillar sizes (the paper's Figure 3), and a
frame's detections beside its ground truth."""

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
from mural.types import NUSCENES_CLASSES, Detections, Frame, GridSpec, Resolution  # noqa: E402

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


def draw_bev(ax: plt.Axes, points: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Points per pillar on ``ax`` (darker = more), the ego marked; returns the counts."""
    counts = bev_counts(points, grid)
    r = grid.point_range
    ax.imshow(np.log1p(counts), origin="lower", extent=(r[0], r[3], r[1], r[4]), cmap="gray_r",
              interpolation="nearest")
    ax.set_xlim(r[0], r[3])
    ax.set_ylim(r[1], r[4])
    ax.plot(0, 0, marker=">", color="tab:blue", markersize=7)
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    return counts


def draw_boxes(ax: plt.Axes, boxes: np.ndarray, colors: str | Sequence[object],
               width: float = 0.8, label: str | None = None) -> None:  # fmt: skip
    """Box outlines with a heading tick; one colour, or one per box. ``label`` goes on the
    first box (and into the legend even when there is none)."""
    if not len(boxes):
        if label:
            ax.plot([], [], color=colors, label=label)
        return
    per_box = [colors] * len(boxes) if isinstance(colors, str) else list(colors)
    corners = bev_corners(torch.from_numpy(np.ascontiguousarray(boxes, np.float32))).numpy()
    for i, (quad, box, color) in enumerate(zip(corners, boxes, per_box, strict=True)):
        closed = np.vstack([quad, quad[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color=color, linewidth=width,
                label=label if i == 0 else None)
        head = box[:2] + 0.5 * box[3] * np.array([np.cos(box[6]), np.sin(box[6])])
        ax.plot([box[0], head[0]], [box[1], head[1]], color=color, linewidth=width)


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
        counts = draw_bev(ax, points, grid)
        draw_boxes(ax, frame.boxes.data, [_CLASS_COLORS.get(n, "red") for n in frame.boxes.names])
        nx, ny, _ = grid.shape
        ax.set_title(
            f"pillar {grid.cell_size[0]:.3f} m, grid {nx} x {ny}\n"
            f"{int((counts > 0).sum()):,} non-empty pillars"
        )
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


def plot_detections(frame: Frame, detections: Detections, resolution: Resolution, title: str,
                    out: str | Path, min_score: float = 0.3) -> Path:  # fmt: skip
    """Write a PNG: the BEV at ``resolution``, ground truth in green, detections with a score
    of at least ``min_score`` in red; ``title`` above (what ran, how long it took)."""
    fig, ax = plt.subplots(figsize=(7.0, 7.0))
    try:
        draw_bev(ax, frame.cloud.points, resolution.grid)
        draw_boxes(ax, frame.boxes.data, "tab:green", 1.0, "ground truth")
        keep = detections.scores >= min_score
        draw_boxes(ax, detections.boxes[keep], "tab:red", 1.2, f"detections (score >= {min_score})")
        ax.set_title(f"{title}\n{int(keep.sum())} detections, {len(frame.boxes)} ground-truth boxes",
                     fontsize=9)
        ax.legend(loc="upper right", fontsize=8)
        return atomic_write(out, lambda p: fig.savefig(p, format="png", dpi=110, bbox_inches="tight"))
    finally:
        plt.close(fig)
