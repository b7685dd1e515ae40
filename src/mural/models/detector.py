"""A detector as four timed stages: ``pfe``, ``sparse``, ``dense``, ``post``.

The stages pass typed values (no shared mutable dict, unlike OpenPCDet's ``batch_dict``):

    points (list of (N_i, 5) tensors)
      -> pfe:    Voxelization + per-cell features               (PFEOutput)
      -> sparse: sparse backbone (PillarNet, CenterPoint) or the pillar scatter
                 (PointPillars), ending in a dense BEV map       (B, C, H, W)
      -> dense:  BEV backbone + CenterHead convolutions          (HeadOutput)
      -> post:   decoding + NMS                                  (list of Detections)

The grid (pillar size) is run-time state set by :meth:`Detector.set_grid`; no module's
construction depends on it, so one set of weights runs at every resolution that is a
multiple of :attr:`Detector.total_stride`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mural.models.bev_backbone import BEVBackbone
from mural.models.config import ModelConfig
from mural.models.encoders import MeanVFE, PillarFeatureNet, scatter_to_bev
from mural.models.heads import CenterHead, CenterHeadConfig, HeadLosses, HeadOutput
from mural.models.multires import set_resolution, trained_resolutions
from mural.ops.voxelize import Voxelization, voxelize
from mural.types import Detections, GridSpec, Resolution

NUM_POINT_COLUMNS = 5  # x, y, z, intensity, time_lag


@dataclass
class PFEOutput:
    vox: Voxelization
    features: torch.Tensor  # (M, C) per cell


class Detector(nn.Module):
    """PointPillars, PillarNet or CenterPoint with a CenterPoint head, built from a config."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        if config.arch == "centerpoint":
            self.pfe: nn.Module = MeanVFE(NUM_POINT_COLUMNS)
        else:
            self.pfe = PillarFeatureNet(NUM_POINT_COLUMNS, config.pfe.channels)
        self.sparse_backbone, bev_in, self.sparse_stride = _build_sparse(config, self.pfe.out_channels)
        b = config.bev
        self.bev = BEVBackbone(
            bev_in, b.layer_nums, b.layer_strides, b.num_filters, b.upsample_factors,
            b.num_upsample_filters,
        )
        h = config.head
        self.head = CenterHead(
            CenterHeadConfig(
                in_channels=self.bev.out_channels,
                tasks=tuple(tuple(t) for t in h.tasks),
                shared_channels=h.shared_channels,
                head_channels=h.head_channels,
                score_threshold=h.score_threshold,
                max_detections=h.max_detections,
                nms="rotated" if h.nms == "rotated_iou" else "circle",
                code_weights=None if h.code_weights is None else tuple(h.code_weights),
                attribute_leak=h.attribute_leak,
            )
        )
        self.grid: GridSpec = config.grid_for(config.pillar_sizes[0])
        # The slot table: trained resolutions first, then synthesized ones (see multires).
        self.resolutions: list[Resolution] = trained_resolutions(config)

    # ----- resolution -----------------------------------------------------------------------

    @property
    def total_stride(self) -> int:
        return self.sparse_stride * self.bev.input_stride

    @property
    def output_stride(self) -> int:
        """Grid cells per cell of the head's feature map."""
        stride = self.sparse_stride * self.bev.output_stride
        if stride < 1 or stride != int(stride):
            raise ValueError(f"the head's output stride {stride} is not a whole number of cells")
        return int(stride)

    def set_grid(self, grid: GridSpec) -> None:
        """Run at ``grid`` without touching BatchNorm slots (any grid on the stride)."""
        grid.check_stride(self.total_stride)
        self.grid = grid

    def set_resolution(self, resolution: float | Resolution) -> Resolution:
        """Switch to one of :attr:`resolutions`: grid, BatchNorm slot and head decoding."""
        return set_resolution(self, resolution)

    # ----- the four stages ------------------------------------------------------------------

    def run_pfe(self, points: Sequence[torch.Tensor]) -> PFEOutput:
        vox = voxelize(list(points), self.grid)
        return PFEOutput(vox, self.pfe(vox))

    def run_sparse(self, pfe: PFEOutput) -> torch.Tensor:
        if self.sparse_backbone is None:
            return scatter_to_bev(pfe.vox, pfe.features)
        if pfe.vox.num_cells == 0:
            # An empty cloud (or all points out of range): spconv refuses zero sites, and the
            # answer is known anyway, an all-zero BEV map.
            nx, ny, _ = self.grid.shape
            s = self.sparse_stride
            shape = (pfe.vox.batch_size, self.sparse_backbone.out_channels, ny // s, nx // s)
            return pfe.features.new_zeros(shape)
        return self.sparse_backbone(pfe.vox, pfe.features)

    def run_dense(self, bev: torch.Tensor) -> HeadOutput:
        return self.head(self.bev(bev))

    def run_post(self, out: HeadOutput) -> list[Detections]:
        return self.head.decode(out, self.grid, self.output_stride)

    # ----- convenience ----------------------------------------------------------------------

    def forward(self, points: Sequence[torch.Tensor]) -> HeadOutput:
        return self.run_dense(self.run_sparse(self.run_pfe(points)))

    def loss(
        self, out: HeadOutput, gt_boxes: Sequence[np.ndarray], gt_names: Sequence[Sequence[str]]
    ) -> HeadLosses:
        labels = [self.head.labels_from_names(n) for n in gt_names]
        targets = self.head.targets(gt_boxes, labels, self.grid, self.output_stride)
        return self.head.loss(out, targets)

    @torch.no_grad()
    def predict(self, points: Sequence[torch.Tensor]) -> list[Detections]:
        return self.run_post(self.forward(points))


def _build_sparse(config: ModelConfig, pfe_channels: int) -> tuple[nn.Module | None, int, int]:
    """The sparse stage: (module or None, BEV channels it produces, its stride)."""
    if config.arch == "pointpillars":
        return None, pfe_channels, 1
    from mural.models.sparse_backbones import build_sparse_backbone

    module = build_sparse_backbone(config, pfe_channels)
    return module, module.out_channels, module.stride
