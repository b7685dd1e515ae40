"""Region dropping (voxel models): after the sparse stage, when the time left is shorter than
the predicted dense + post time, drop equal numbers of BEV columns from both ends of the map
until the prediction fits.

Axis: the paper crops "the left and right sides of the BEV input tensor"; our BEV map is
(B, C, H, W) indexed [b, c, y, x], so as an image its left and right sides are the ends of
W = x, the far back and the far front. The ego sits at the centre column, so dropping equally
from both ends keeps its surroundings; it is also the axis the dense-CNN crop uses
(:mod:`mural.anytime.dense_opt`) and the axis the latency calibration times per width.
Columns go in whole slices of ``slice_cells`` (use :func:`mural.anytime.dense_opt.crop_alignment`)
so the strided convolutions and the head's decoding still line up; decode with
:func:`region_drop_grid`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from mural.anytime.dense_opt import CropPlan, crop_grid
from mural.types import GridSpec


@dataclass(frozen=True)
class RegionDrop:
    """Columns to drop at each end, what is left, and whether its prediction fits."""

    drop_per_side: int
    kept_width: int
    predicted_s: float  # predicted dense + post seconds at ``kept_width``
    meets_deadline: bool  # False: even the narrowest map is predicted to be late

    def window(self, bev_width: int) -> CropPlan:
        """The kept columns as a crop window (for ``dense_opt.run_dense_optimised``)."""
        return CropPlan(self.drop_per_side, bev_width - 2 * self.drop_per_side, bev_width)


def plan_region_drop(
    bev_width: int,
    remaining_s: float,
    predict_dense_post: Callable[[int], float],
    slice_cells: int,
    occupied: CropPlan | None = None,
) -> RegionDrop:
    """The fewest whole slices to drop per side so that ``predict_dense_post(width)`` fits in
    ``remaining_s``; at least one slice is always kept (then ``meets_deadline`` is False).

    ``occupied`` (the dense-CNN crop, if it runs too) narrows the width that is predicted:
    the dense stage runs on the overlap of the crop and the kept window.
    """
    _check_inputs(bev_width, remaining_s, slice_cells)
    max_drop = (bev_width - slice_cells) // (2 * slice_cells)
    best = None
    for k in range(max_drop + 1):
        d = k * slice_cells
        width = _run_width(bev_width, d, occupied)
        predicted = _predicted(predict_dense_post, width)
        best = RegionDrop(d, bev_width - 2 * d, predicted, predicted <= remaining_s)
        if best.meets_deadline:
            return best
    assert best is not None  # max_drop >= 0 since bev_width >= slice_cells
    return best


def apply_region_drop(bev: torch.Tensor, drop_per_side: int) -> tuple[torch.Tensor, int]:
    """(the map without ``drop_per_side`` columns at each end of W, x offset of its first
    column in BEV cells)."""
    if bev.ndim != 4:
        raise ValueError(f"apply_region_drop: expected a BEV map (B, C, H, W), got {tuple(bev.shape)}")
    width = bev.shape[-1]
    if drop_per_side < 0 or width - 2 * drop_per_side < 1:
        raise ValueError(
            f"apply_region_drop: cannot drop {drop_per_side} columns per side of a map "
            f"{width} wide"
        )
    if drop_per_side == 0:
        return bev, 0
    return bev[..., drop_per_side : width - drop_per_side], drop_per_side


def region_drop_grid(grid: GridSpec, bev_width: int, drop_per_side: int, sparse_stride: int) -> GridSpec:
    """The grid to decode a region-dropped map with (the kept columns' x range)."""
    plan = CropPlan(drop_per_side, bev_width - 2 * drop_per_side, bev_width)
    return crop_grid(grid, plan, sparse_stride)


def _run_width(bev_width: int, drop: int, occupied: CropPlan | None) -> int:
    window = CropPlan(drop, bev_width - 2 * drop, bev_width)
    return window.width if occupied is None else occupied.intersect(window).width


def _predicted(predict: Callable[[int], float], width: int) -> float:
    seconds = float(predict(width))
    if not math.isfinite(seconds) or seconds < 0:
        raise ValueError(
            f"plan_region_drop: predicted dense + post time for width {width} is {seconds} s; "
            f"expected a finite number >= 0"
        )
    return seconds


def _check_inputs(bev_width: int, remaining_s: float, slice_cells: int) -> None:
    if slice_cells < 1 or bev_width < slice_cells or bev_width % slice_cells:
        raise ValueError(
            f"plan_region_drop: slices of {slice_cells} cells do not tile a map {bev_width} wide"
        )
    if not remaining_s >= 0:  # also NaN
        raise ValueError(
            f"plan_region_drop: remaining time must be >= 0 s, got {remaining_s}; a caller "
            f"already past its deadline passes 0 (drop the most, and learn it is late)"
        )
