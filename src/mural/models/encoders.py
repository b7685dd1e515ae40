"""Pillar and voxel feature encoders (the ``pfe`` stage).

Both are dynamic (every point in range is kept, no per-cell cap), so the same weights run at
any cell size: the grid comes with the :class:`~mural.ops.voxelize.Voxelization` of each call.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mural.models.norm import ResolutionAwareBatchNorm
from mural.ops.voxelize import Decoration, Voxelization, decorate, scatter_to_cells

#: PointPillars/PillarNet per-point inputs: x, y, z, intensity, time_lag, offsets to the
#: pillar's point mean (3) and to the pillar centre (3), as OpenPCDet's dynamic pillar VFE.
PILLAR_DECORATION = Decoration(raw=True, mean_offset=True, centre_offset="xyz")


class PillarFeatureNet(nn.Module):
    """PointNet over the points of each pillar: Linear-BN-ReLU layers, max over the pillar.

    Between layers, each point's features are concatenated with its pillar's max (as the
    PFN layers of PointPillars/PillarNet do), so the final max sees pillar context.
    """

    def __init__(self, num_point_columns: int, channels: Sequence[int]) -> None:
        super().__init__()
        if not channels:
            raise ValueError("PillarFeatureNet needs at least one layer width")
        self.decoration = PILLAR_DECORATION
        cin = len(self.decoration.columns(num_point_columns))
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        for i, c in enumerate(channels):
            last = i == len(channels) - 1
            out = c if last else c // 2
            self.linears.append(nn.Linear(cin, out, bias=False))
            self.norms.append(nn.BatchNorm1d(out, eps=1e-3, momentum=0.01))
            cin = out * 2
        self.out_channels = int(channels[-1])

    def forward(self, vox: Voxelization) -> torch.Tensor:
        """(M, out_channels) features, one row per cell of ``vox``."""
        feats = decorate(vox, self.decoration)
        x = feats.features
        last = len(self.linears) - 1
        for i, (linear, norm) in enumerate(zip(self.linears, self.norms, strict=True)):
            if self.training:
                x = torch.relu(norm(linear(x)))
            else:
                x = _linear_bn_eval(linear, norm, x)
                if i < last:
                    x = torch.relu_(x)
            pooled = scatter_to_cells(x, feats.cell, vox.num_cells, "max")
            if i == last:
                # In eval the last ReLU runs after the max (ReLU is monotone, so both orders
                # agree): one row per cell instead of one per point.
                return pooled if self.training else torch.relu_(pooled)
            x = torch.cat([x, pooled.index_select(0, feats.cell)], dim=1)
        raise AssertionError("unreachable")


def _active_batch_norm(norm: nn.Module) -> nn.BatchNorm1d:
    if isinstance(norm, ResolutionAwareBatchNorm):
        norm = norm.active
    if not isinstance(norm, nn.BatchNorm1d) or norm.running_mean is None or norm.running_var is None:
        raise TypeError(f"PillarFeatureNet expects BatchNorm1d with running statistics, got {norm}")
    return norm


def _linear_bn_eval(linear: nn.Linear, norm: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``norm(linear(x))`` in eval mode as one matmul: the BatchNorm's affine map is folded
    into the weights (per call, so the active resolution slot is always the one used).

    The PFE runs on every point (~300k per 10-sweep frame); the separate BatchNorm pass cost
    about as much as the matmul itself on a CPU.
    """
    bn = _active_batch_norm(norm)
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    weight = linear.weight * scale.unsqueeze(1)
    if linear.bias is not None:
        shift = shift + linear.bias * scale
    return torch.addmm(shift, x, weight.t())


class MeanVFE(nn.Module):
    """Mean of each voxel's raw point columns (CenterPoint's voxel feature encoder)."""

    def __init__(self, num_point_columns: int) -> None:
        super().__init__()
        self.out_channels = num_point_columns

    def forward(self, vox: Voxelization) -> torch.Tensor:
        kept = vox.kept
        cell = vox.point_to_cell.index_select(0, kept)
        return scatter_to_cells(vox.points.index_select(0, kept), cell, vox.num_cells, "mean")


def scatter_to_bev(vox: Voxelization, features: torch.Tensor) -> torch.Tensor:
    """Place per-pillar features into a dense (B, C, ny, nx) BEV map (PointPillars' scatter)."""
    nx, ny, _ = vox.grid.shape
    c = features.shape[1]
    b = vox.coords[:, 0].long()
    flat = b * (ny * nx) + vox.coords[:, 2].long() * nx + vox.coords[:, 3].long()
    canvas = features.new_zeros(vox.batch_size * ny * nx, c)
    canvas = canvas.index_copy(0, flat, features)
    return canvas.view(vox.batch_size, ny, nx, c).permute(0, 3, 1, 2).contiguous()
