"""Region dropping: the plan (fewest slices that fit, symmetric, never everything), the crop
and the decoding offset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mural.anytime.dense_opt import CropPlan
from mural.anytime.region_drop import (
    RegionDrop,
    apply_region_drop,
    plan_region_drop,
    region_drop_grid,
)
from mural.models.heads import CenterHead, CenterHeadConfig, HeadOutput, TaskOutput
from mural.types import GridSpec


def linear(per_column_s: float, fixed_s: float = 0.0):
    return lambda width: fixed_s + per_column_s * width


def test_no_drop_when_it_fits() -> None:
    plan = plan_region_drop(128, 0.2, linear(1e-3), slice_cells=8)
    assert plan == RegionDrop(0, 128, pytest.approx(0.128), True)


def test_drops_the_fewest_slices_that_fit() -> None:
    # 1 ms per column: 100 ms fits 96 columns, i.e. drop 16 per side in slices of 8.
    plan = plan_region_drop(128, 0.100, linear(1e-3), slice_cells=8)
    assert (plan.drop_per_side, plan.kept_width, plan.meets_deadline) == (16, 96, True)
    one_less = linear(1e-3)(plan.kept_width + 2 * 8)
    assert one_less > 0.100 >= plan.predicted_s


def test_symmetric_and_aligned() -> None:
    for remaining in np.linspace(0.01, 0.13, 13):
        plan = plan_region_drop(128, float(remaining), linear(1e-3), slice_cells=8)
        assert plan.drop_per_side % 8 == 0
        assert plan.kept_width == 128 - 2 * plan.drop_per_side
        bev = torch.arange(128.0).expand(1, 1, 2, 128)
        kept, offset = apply_region_drop(bev, plan.drop_per_side)
        assert offset == plan.drop_per_side
        assert kept.shape[-1] == plan.kept_width
        # Equal columns gone from both ends: the centre stays the centre.
        assert kept[0, 0, 0, 0] == 127 - kept[0, 0, 0, -1]


def test_never_drops_everything() -> None:
    plan = plan_region_drop(128, 0.0, linear(1e-3, fixed_s=0.01), slice_cells=8)
    assert plan.kept_width >= 8 and not plan.meets_deadline
    assert plan.drop_per_side == 56  # 16 columns left: one more slice per side would empty it
    odd = plan_region_drop(120, 0.0, linear(1e-3), slice_cells=8)  # 15 slices: keep one
    assert (odd.kept_width, odd.meets_deadline) == (8, False)


def test_occupied_crop_narrows_the_predicted_width() -> None:
    widths: list[int] = []

    def predict(width: int) -> float:
        widths.append(width)
        return 1e-3 * width

    # The dense crop keeps columns [32, 96): already 64 wide, which fits 70 ms undropped.
    plan = plan_region_drop(128, 0.070, predict, 8, occupied=CropPlan(32, 64, 128))
    assert plan.drop_per_side == 0 and widths == [64]
    assert plan.window(128) == CropPlan(0, 128, 128)


@pytest.mark.parametrize("remaining", [-0.01, math.nan])
def test_rejects_bad_remaining_time(remaining: float) -> None:
    with pytest.raises(ValueError, match="remaining time"):
        plan_region_drop(128, remaining, linear(1e-3), 8)


@pytest.mark.parametrize("value", [-1.0, math.nan, math.inf])
def test_rejects_bad_predictions(value: float) -> None:
    with pytest.raises(ValueError, match="predicted dense"):
        plan_region_drop(128, 0.1, lambda w: value, 8)


def test_rejects_bad_slices_and_drops() -> None:
    with pytest.raises(ValueError, match="tile"):
        plan_region_drop(100, 0.1, linear(1e-3), 8)
    with pytest.raises(ValueError, match="cannot drop"):
        apply_region_drop(torch.zeros(1, 1, 4, 16), 8)
    with pytest.raises(ValueError, match="cannot drop"):
        apply_region_drop(torch.zeros(1, 1, 4, 16), -1)


def test_decoding_with_offset_places_boxes_correctly() -> None:
    """A box decoded from the dropped map with region_drop_grid lands where the same peak of
    the full map decodes."""
    grid = GridSpec((-16.0, -8.0, -3.0, 16.0, 8.0, 3.0), (0.5, 0.5, 6.0))  # 64 x 32 cells
    head = CenterHead(CenterHeadConfig(in_channels=4, tasks=(("car",),), nms="none")).eval()
    width, stride, drop = 64, 1, 8
    heat = torch.full((1, 1, 32, width), -10.0)
    reg = torch.zeros(1, 10, 32, width)
    reg[:, 7] = 1.0  # cos yaw
    for x_cell, y_cell in ((10, 5), (50, 20), (drop, 3)):  # the last one on the kept edge
        heat[0, 0, y_cell, x_cell] = 5.0
        reg[0, 0:2, y_cell, x_cell] = 0.5  # centre of the cell
    shared = torch.zeros(1, 4, 32, width)
    full = head.decode(HeadOutput(shared, [TaskOutput(heat, reg)]), grid, stride)[0]
    kept, offset = apply_region_drop(torch.cat([heat, reg], 1), drop)
    dgrid = region_drop_grid(grid, width, drop, sparse_stride=1)
    out = HeadOutput(shared[..., offset : width - offset], [TaskOutput(kept[:, :1], kept[:, 1:])])
    dropped = head.decode(out, dgrid, stride)[0]
    assert dgrid.point_range[0] == pytest.approx(-16.0 + drop * 0.5)
    assert len(full) == 3 and len(dropped) == 3
    np.testing.assert_allclose(np.sort(dropped.boxes[:, 0]), np.sort(full.boxes[:, 0]), atol=1e-5)
    np.testing.assert_allclose(np.sort(dropped.boxes[:, 1]), np.sort(full.boxes[:, 1]), atol=1e-5)
    assert np.isclose(full.boxes[:, 0], -16.0 + (drop + 0.5) * 0.5).any()
