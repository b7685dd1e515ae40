"""The paper's dense-CNN optimisations: crop the BEV map to its occupied extent along x, and
run the head's attribute convolutions only on patches around the heatmap peaks.

Axis: the BEV map is (B, C, H, W) indexed [b, c, y, x], so the crop is along W = x (forward /
back), in whole slices of :func:`crop_alignment` cells, so the strided convolutions of the
cropped map see the same cells as those of the full map and the head's map maps back onto
the grid exactly. Decoding uses :func:`crop_grid`, the grid of the kept columns only.

The crop is not exact near its edges: the cut-away columns are all-zero input, but a network
with BatchNorm shifts (and conv biases) answers zeros with non-zero activations, which leak
inwards by the receptive field; the crop instead zero-pads at its edge. The difference decays
with distance from the edge, so the crop keeps :data:`DEFAULT_MARGIN_CELLS` columns beyond the
occupied extent. Measured on the synthetic PointPillars config with random BatchNorm
statistics (a 256 x 256 map, 64 occupied columns; tests/test_dense_opt.py checks the trend):
the largest change of any head output in the occupied columns is 5 logits at margin 0, 0.7 at
8, 0.02 at 16, 3e-3 at 24, 6e-4 at 32 and 8e-6 at 48 cells; at 32 the detections there match
the uncropped ones to 1e-3, at 24 one box on the score threshold flips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mural.models.detector import Detector
from mural.models.heads import BevGeometry, HeadOutput, TaskOutput
from mural.types import Detections, GridSpec

#: Columns kept beyond the occupied extent on each side (BEV cells; see the module doc).
DEFAULT_MARGIN_CELLS = 32
#: The patch path costs about ten map cells of convolution per peak (a 5 x 5 patch, then 3 x 3,
#: then 1), so past this fraction of head cells holding a peak above the score threshold
#: (an untrained model's flat heatmaps) the full attribute maps are cheaper.
PATCH_BREAK_EVEN = 0.1


@dataclass(frozen=True)
class CropPlan:
    """The kept BEV columns ``[x0, x0 + width)`` of a map ``full_width`` columns wide."""

    x0: int
    width: int
    full_width: int

    def __post_init__(self) -> None:
        if self.width < 1 or self.x0 < 0 or self.x0 + self.width > self.full_width:
            raise ValueError(
                f"CropPlan: columns [{self.x0}, {self.x0 + self.width}) do not lie inside a map "
                f"of width {self.full_width}"
            )

    @property
    def x1(self) -> int:
        return self.x0 + self.width

    @property
    def is_full(self) -> bool:
        return self.width == self.full_width

    def intersect(self, other: CropPlan) -> CropPlan:
        """The columns both plans keep (e.g. the occupied crop and a region-drop window)."""
        if other.full_width != self.full_width:
            raise ValueError(f"CropPlan.intersect: widths {self.full_width} and {other.full_width}")
        x0, x1 = max(self.x0, other.x0), min(self.x1, other.x1)
        if x1 <= x0:  # disjoint: keep the window, the narrower constraint wins
            return other
        return CropPlan(x0, x1 - x0, self.full_width)

    @staticmethod
    def full(width: int) -> CropPlan:
        return CropPlan(0, width, width)


@dataclass(frozen=True)
class DenseOptInfo:
    """What :func:`dense_stage` did: the crop (BEV columns) and the attribute path."""

    crop_x0: int
    crop_width: int
    full_width: int
    occupied: tuple[int, int] | None  # [first, last] non-zero column, None for an empty map
    sparse_attributes: bool  # the patch path ran (asked for, and enough cells were quiet)


@dataclass
class DenseOutput:
    """The dense stage's result: head features of the kept columns and their grid."""

    shared: torch.Tensor  # (B, shared_channels, h, w) of the crop
    heatmaps: list[torch.Tensor]
    attributes: list[torch.Tensor] | None  # full attribute maps; None on the patch path
    grid: GridSpec  # the crop's grid, for decoding
    stride: int  # grid cells per head cell
    info: DenseOptInfo


def crop_alignment(detector: Detector) -> int:
    """BEV columns a crop offset (and width) must be a multiple of: the dense backbone's input
    stride, and the head's output stride relative to the BEV map when that is over one."""
    step = int(detector.bev.input_stride)
    out = detector.bev.output_stride
    if out > 1:
        if out != int(out):
            raise ValueError(f"the BEV backbone's output stride {out} is not a whole number")
        step = math.lcm(step, int(out))
    return step


def occupied_columns(bev: torch.Tensor) -> tuple[int, int] | None:
    """[first, last] column of ``bev`` (B, C, H, W) with any non-zero value; None if all zero."""
    _check_bev(bev)
    cols = torch.nonzero(bev.abs().amax(dim=(0, 1, 2)) > 0).flatten()
    if cols.numel() == 0:
        return None
    return int(cols[0]), int(cols[-1])


def plan_crop(
    width: int, occupied: tuple[int, int] | None, slice_cells: int, margin_cells: int
) -> CropPlan:
    """Whole slices covering ``occupied`` widened by ``margin_cells`` on each side.

    An empty map keeps one slice at the centre (the ego): there is nothing to detect, and the
    dense stage still runs, at its cheapest.
    """
    if slice_cells < 1 or width % slice_cells:
        raise ValueError(f"plan_crop: slice of {slice_cells} cells does not tile width {width}")
    if margin_cells < 0:
        raise ValueError(f"plan_crop: margin must be >= 0 cells, got {margin_cells}")
    if occupied is None:
        x0 = (width // 2) // slice_cells * slice_cells
        return CropPlan(min(x0, width - slice_cells), slice_cells, width)
    lo, hi = occupied
    if not 0 <= lo <= hi < width:
        raise ValueError(f"plan_crop: occupied columns {occupied} outside width {width}")
    x0 = max(0, (lo - margin_cells) // slice_cells * slice_cells)
    x1 = min(width, -(-(hi + 1 + margin_cells) // slice_cells) * slice_cells)
    return CropPlan(x0, x1 - x0, width)


def crop_grid(grid: GridSpec, plan: CropPlan, sparse_stride: int) -> GridSpec:
    """The grid of the kept columns: x range moved, same cells (``sparse_stride`` grid cells
    per BEV column)."""
    nx = grid.shape[0]
    if plan.full_width * sparse_stride != nx:
        raise ValueError(
            f"crop_grid: a BEV map of {plan.full_width} columns at sparse stride {sparse_stride} "
            f"does not fit a grid of {nx} cells along x"
        )
    if plan.is_full:
        return grid
    r, dx = grid.point_range, grid.cell_size[0]
    xmin = r[0] + plan.x0 * sparse_stride * dx
    xmax = r[0] + plan.x1 * sparse_stride * dx
    return GridSpec((xmin, r[1], r[2], xmax, r[4], r[5]), grid.cell_size)


def plan_for(
    detector: Detector,
    bev: torch.Tensor,
    crop: bool = True,
    margin_cells: int = DEFAULT_MARGIN_CELLS,
    window: CropPlan | None = None,
) -> tuple[CropPlan, tuple[int, int] | None]:
    """The columns :func:`dense_stage` keeps: the occupied crop (if ``crop``) within
    ``window`` (a region-drop window, if given); and the occupied extent."""
    _check_bev(bev)
    width = bev.shape[-1]
    occupied = occupied_columns(bev) if crop else None
    plan = (
        plan_crop(width, occupied, crop_alignment(detector), margin_cells)
        if crop
        else CropPlan.full(width)
    )
    if window is not None:
        plan = plan.intersect(window)
    return plan, occupied


@torch.no_grad()
def dense_stage(
    detector: Detector,
    bev: torch.Tensor,
    crop: bool = True,
    sparse_attributes: bool = True,
    margin_cells: int = DEFAULT_MARGIN_CELLS,
    window: CropPlan | None = None,
) -> DenseOutput:
    """BEV backbone, shared head conv and heatmaps on the kept columns; the full attribute
    maps too unless ``sparse_attributes`` (then :func:`post_stage` computes them at peaks)."""
    if detector.training:
        # BatchNorm in train mode would use the crop's (or the patches') statistics.
        raise ValueError("dense_stage: the detector is in train mode; call detector.eval() first")
    plan, occupied = plan_for(detector, bev, crop, margin_cells, window)
    feats = detector.bev(bev[..., plan.x0 : plan.x1] if not plan.is_full else bev)
    head = detector.head
    shared = head.forward_shared(feats)
    heatmaps = head.forward_heatmaps(shared)
    sparse_attributes = sparse_attributes and _patches_pay(heatmaps, head.config.score_threshold)
    attributes = None if sparse_attributes else head.forward_attributes(shared)
    grid = crop_grid(detector.grid, plan, detector.sparse_stride)
    info = DenseOptInfo(plan.x0, plan.width, plan.full_width, occupied, sparse_attributes)
    return DenseOutput(shared, heatmaps, attributes, grid, detector.output_stride, info)


@torch.no_grad()
def post_stage(detector: Detector, out: DenseOutput) -> list[Detections]:
    """Decoding and NMS of :func:`dense_stage`'s output, with the crop's grid."""
    head = detector.head
    if out.attributes is not None:
        tasks = [TaskOutput(h, a) for h, a in zip(out.heatmaps, out.attributes, strict=True)]
        return head.decode(HeadOutput(out.shared, tasks), out.grid, out.stride)
    geo = BevGeometry.from_grid(out.grid, out.stride)
    geo.check(out.shared.shape, "post_stage")
    # CenterHead.predict runs the whole head in one call; here the heatmaps come from the
    # dense stage, so the head's decoder is called directly with the patch attributes.
    return head._decode(out.heatmaps, lambda t, p: head.attributes_at(out.shared, t, p), geo)


def run_dense_optimised(
    detector: Detector,
    bev: torch.Tensor,
    crop: bool = True,
    sparse_attributes: bool = True,
    margin_cells: int = DEFAULT_MARGIN_CELLS,
    window: CropPlan | None = None,
) -> tuple[list[Detections], DenseOptInfo]:
    """In place of ``detector.run_post(detector.run_dense(bev))``: detections and the crop."""
    out = dense_stage(detector, bev, crop, sparse_attributes, margin_cells, window)
    return post_stage(detector, out), out.info


def _patches_pay(heatmaps: list[torch.Tensor], threshold: float) -> bool:
    """Whether few enough cells hold a peak above ``threshold`` for the patch path to win."""
    peaks, cells = 0, 0
    for logits in heatmaps:
        heat = torch.sigmoid(logits)
        local_max = F.max_pool2d(heat, 3, stride=1, padding=1)
        peaks += int(((heat == local_max) & (heat >= threshold)).sum())
        cells += logits[:, 0].numel()
    return peaks <= PATCH_BREAK_EVEN * cells


def _check_bev(bev: torch.Tensor) -> None:
    if not isinstance(bev, torch.Tensor) or bev.ndim != 4:
        shape = tuple(bev.shape) if isinstance(bev, torch.Tensor) else type(bev).__name__
        raise ValueError(f"expected a BEV map (B, C, H, W), got {shape}")
