"""The dense-CNN optimisations: crop planning, decode offsets and equivalence with the full
dense + post stages, on the synthetic PointPillars config with random weights."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from mural.anytime.dense_opt import (
    DEFAULT_MARGIN_CELLS,
    CropPlan,
    crop_alignment,
    crop_grid,
    dense_stage,
    occupied_columns,
    plan_crop,
    run_dense_optimised,
)
from mural.models.detector import Detector
from mural.train.config import load_run_config
from mural.types import Detections, GridSpec

CONFIG = "configs/pointpillars_synth.yaml"
# x spans 64 m in 256 cells (0.25 m); y only 16 m so the tests run fast.
GRID = GridSpec((-32.0, -8.0, -3.0, 32.0, 8.0, 3.0), (0.25, 0.25, 6.0))
OCCUPIED = (96, 159)  # BEV columns holding features, x in [-8, 8) m


def _model(seed: int, shifted_bn: bool) -> Detector:
    torch.manual_seed(seed)
    det = Detector(load_run_config(CONFIG).model)
    det.set_grid(GRID)
    if shifted_bn:
        # Trained BatchNorm shifts zeros to non-zero activations: the source of crop leakage.
        for m in det.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.data.uniform_(0.5, 1.5)
                m.bias.data.uniform_(-0.3, 0.3)
    return det.eval()


def _bev(seed: int, occupied: tuple[int, int] = OCCUPIED) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    nx, ny, _ = GRID.shape
    bev = torch.zeros(1, 32, ny, nx)
    lo, hi = occupied
    bev[..., lo : hi + 1] = torch.relu(torch.randn(1, 32, ny, hi + 1 - lo, generator=gen))
    return bev


def _responsive_heatmaps(det: Detector, bev: torch.Tensor) -> None:
    """Random weights barely respond to the input: scale each heatmap conv to a spread of
    2 logits over the occupied columns of ``bev`` and set its bias so that 2% of those cells
    pass the score threshold; keep every peak (no top-K cut), so spurious background peaks
    cannot push real ones out."""
    s, (lo, hi) = det.output_stride, OCCUPIED
    threshold = det.head.config.score_threshold
    with torch.no_grad():
        for head in det.head.heatmap_heads:
            head[-1].bias.zero_()
        out = det.run_dense(bev)
        for head, task in zip(det.head.heatmap_heads, out.tasks, strict=True):
            z = task.heatmap[..., lo // s : (hi + 1) // s].transpose(0, 1).flatten(1)
            scale = 2.0 / z.std(dim=1)
            top = (z * scale[:, None]).quantile(0.98, dim=1)
            head[-1].weight.mul_(scale[:, None, None, None])
            head[-1].bias.copy_(math.log(threshold / (1 - threshold)) - top)
    det.head.config = dataclasses.replace(det.head.config, topk=10**6)


def _in_occupied(d: Detections) -> Detections:
    """Detections whose centre lies in the occupied columns (x in [-8, 8) m)."""
    keep = (d.boxes[:, 0] >= -8.0) & (d.boxes[:, 0] < 8.0)
    return Detections(d.boxes[keep], d.scores[keep], d.labels[keep], d.class_names)


def _match(a: Detections, b: Detections, tol: float) -> None:
    assert len(a) == len(b) > 0
    order_a = np.lexsort((a.boxes[:, 1], a.boxes[:, 0], a.labels))
    order_b = np.lexsort((b.boxes[:, 1], b.boxes[:, 0], b.labels))
    np.testing.assert_array_equal(a.labels[order_a], b.labels[order_b])
    np.testing.assert_allclose(a.boxes[order_a], b.boxes[order_b], atol=tol)
    np.testing.assert_allclose(a.scores[order_a], b.scores[order_b], atol=tol)


# ----- planning -------------------------------------------------------------------------------


def test_alignment_of_pointpillars_is_its_input_stride() -> None:
    det = _model(0, shifted_bn=False)
    assert crop_alignment(det) == 8  # input stride 8, head stride 4 relative to the BEV map


def test_occupied_columns_finds_extent_over_batch_and_channels() -> None:
    bev = torch.zeros(2, 3, 4, 40)
    assert occupied_columns(bev) is None
    bev[0, 1, 2, 7] = 1.0
    bev[1, 2, 0, 30] = -0.5
    assert occupied_columns(bev) == (7, 30)


def test_plan_crop_covers_extent_plus_margin_in_whole_slices() -> None:
    plan = plan_crop(256, (100, 150), slice_cells=8, margin_cells=10)
    assert plan.x0 % 8 == 0 and plan.width % 8 == 0
    assert plan.x0 <= 90 and plan.x1 >= 161
    assert plan.x0 > 90 - 8 and plan.x1 < 161 + 8  # no more than needed
    # Clamped to the map at both ends.
    assert plan_crop(256, (3, 250), 8, 32) == CropPlan(0, 256, 256)
    # An empty map keeps one slice at the centre.
    empty = plan_crop(256, None, 8, 32)
    assert empty.width == 8 and empty.x0 <= 128 < empty.x1


@pytest.mark.parametrize(
    "args, match",
    [((250, (0, 10), 8, 4), "tile"), ((256, (0, 10), 8, -1), "margin"), ((256, (5, 300), 8, 0), "outside")],
)
def test_plan_crop_rejects_bad_input(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        plan_crop(*args)


def test_crop_grid_moves_x_range_and_keeps_cells() -> None:
    grid = crop_grid(GRID, CropPlan(64, 96, 256), sparse_stride=1)
    assert grid.cell_size == GRID.cell_size
    assert grid.point_range[0] == pytest.approx(-32.0 + 64 * 0.25)
    assert grid.point_range[3] == pytest.approx(-32.0 + 160 * 0.25)
    assert grid.point_range[1:3] == GRID.point_range[1:3]
    assert grid.shape == (96, 64, 1)
    with pytest.raises(ValueError, match="does not fit"):
        crop_grid(GRID, CropPlan(0, 64, 128), sparse_stride=1)


def test_intersect_with_window() -> None:
    a, window = CropPlan(40, 100, 256), CropPlan(64, 128, 256)
    assert a.intersect(window) == CropPlan(64, 76, 256)


# ----- equivalence with the full dense + post stages -----------------------------------------


def test_crop_and_patches_match_full_detections_near_crop_edge() -> None:
    """Plain BatchNorm statistics: empty input stays zero, so the crop is exact and every box,
    including those at the edge of the occupied columns, lands in the same place."""
    det = _model(1, shifted_bn=False)
    bev = _bev(1)
    _responsive_heatmaps(det, bev)
    with torch.no_grad():
        full = det.run_post(det.run_dense(bev))[0]
    dets, info = run_dense_optimised(det, bev)
    assert info.occupied == OCCUPIED and info.crop_width < info.full_width
    assert info.sparse_attributes  # the patch path ran
    full, crop = _in_occupied(full), _in_occupied(dets[0])
    _match(full, crop, tol=1e-4)
    near_edge = np.min(np.abs(full.boxes[:, :1] - np.array([-8.0, 8.0])), axis=1) < 1.0
    assert near_edge.sum() >= 3


def test_shifted_batchnorm_detections_unchanged_at_default_margin() -> None:
    det = _model(2, shifted_bn=True)
    bev = _bev(2)
    _responsive_heatmaps(det, bev)
    with torch.no_grad():
        full = det.run_post(det.run_dense(bev))[0]
    dets, info = run_dense_optimised(det, bev)
    assert info.crop_width < info.full_width
    # Boxes outside the occupied columns are background artefacts of the random model (the
    # far ones exist only without the crop); the crop must keep every box within them.
    _match(_in_occupied(full), _in_occupied(dets[0]), tol=1e-3)


def test_leakage_decays_with_margin() -> None:
    """Head outputs in the occupied columns change by the crop (BatchNorm shifts leak in from
    the cut-away zeros) far more at margin 0 than at the default margin."""
    det = _model(3, shifted_bn=True)
    bev = _bev(3)
    with torch.no_grad():
        full = det.run_dense(bev)

    def worst(margin: int) -> float:
        out = dense_stage(det, bev, sparse_attributes=False, margin_cells=margin)
        s = det.output_stride
        a, lo, hi = out.info.crop_x0 // s, OCCUPIED[0] // s, (OCCUPIED[1] + 1) // s
        diffs = [
            (ref[..., lo:hi] - got[..., lo - a : hi - a]).abs().max().item()
            for task, h, r in zip(full.tasks, out.heatmaps, out.attributes, strict=True)
            for ref, got in ((task.heatmap, h), (task.regression, r))
        ]
        return max(diffs)

    assert worst(0) > 0.1
    assert worst(DEFAULT_MARGIN_CELLS) < 5e-3


def test_full_occupancy_keeps_whole_map_and_empty_map_one_slice() -> None:
    det = _model(4, shifted_bn=False)
    _, info = run_dense_optimised(det, _bev(4, occupied=(0, 255)))
    assert (info.crop_x0, info.crop_width) == (0, 256)
    dets, info = run_dense_optimised(det, torch.zeros(1, 32, 64, 256))
    assert info.crop_width == 8 and info.occupied is None
    assert isinstance(dets[0], Detections)


def test_rejects_train_mode_and_bad_shapes() -> None:
    det = _model(5, shifted_bn=False)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        run_dense_optimised(det, torch.zeros(32, 64, 256))
    det.train()
    with pytest.raises(ValueError, match="eval"):
        run_dense_optimised(det, _bev(5))


def test_flat_heatmaps_fall_back_to_full_attribute_maps() -> None:
    """An untrained head scores nearly every cell alike; patches at every peak would cost more
    than the full maps, so the full maps run, with the same detections."""
    det = _model(6, shifted_bn=False)
    with torch.no_grad():
        for head in det.head.heatmap_heads:
            head[-1].bias.fill_(3.0)  # every cell far above the score threshold
    bev = _bev(6)
    dets, info = run_dense_optimised(det, bev, crop=False)
    assert not info.sparse_attributes
    with torch.no_grad():
        _match(det.run_post(det.run_dense(bev))[0], dets[0], tol=1e-4)
