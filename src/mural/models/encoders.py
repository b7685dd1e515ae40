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
            if not self.training and i == last:
                # In eval the last ReLU runs after the max (ReLU is monotone, so both orders
                # agree): one row per cell instead of one per point.
                return torch.relu_(_linear_bn_max_eval(linear, norm, x, feats.cell, vox.num_cells))
            if self.training:
                x = torch.relu(norm(linear(x)))
            else:
                x = torch.relu_(_linear_bn_eval(linear, norm, x))
            pooled = scatter_to_cells(x, feats.cell, vox.num_cells, "max")
            if i == last:
                return pooled
            x = torch.cat([x, pooled.index_select(0, feats.cell)], dim=1)
        raise AssertionError("unreachable")


def _active_batch_norm(norm: nn.Module) -> nn.BatchNorm1d:
    if isinstance(norm, ResolutionAwareBatchNorm):
        norm = norm.active
    if not isinstance(norm, nn.BatchNorm1d) or norm.running_mean is None or norm.running_var is None:
        raise TypeError(f"PillarFeatureNet expects BatchNorm1d with running statistics, got {norm}")
    return norm


def _folded(linear: nn.Linear, norm: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, shift) of ``norm(linear(x))`` in eval mode as one affine map, folded per
    call so that the active resolution slot is always the one used."""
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
    return weight, shift


def _linear_bn_eval(linear: nn.Linear, norm: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``norm(linear(x))`` in eval mode as one matmul. The PFE runs on every point (~300k
    per 10-sweep frame); the separate BatchNorm pass cost about as much as the matmul itself
    on a CPU."""
    weight, shift = _folded(linear, norm)
    return torch.addmm(shift, x, weight.t())


#: CPU eval: per-point rows of the last PFE layer are made and max-pooled this many bytes at
#: a time. Made at once they are one ~35 MB block per PointPillars frame (290k points x 32
#: channels), above glibc's largest mmap threshold (32 MB), so every frame mapped fresh
#: memory: ~8.5k page faults, +12-15 ms of a 40 ms PFE on this CPU in some frames and not in
#: others, whatever the heap held (measured with getrusage, 2026-12-15). Blocks this small
#: come from the heap again and again; the max over cells is the same.
PFE_CHUNK_BYTES = 4 << 20


def _linear_bn_max_eval(linear: nn.Linear, norm: nn.Module, x: torch.Tensor, cell: torch.Tensor,
                        num_cells: int) -> torch.Tensor:
    """``scatter_to_cells(norm(linear(x)), cell, num_cells, "max")`` in eval mode, in chunks
    of points on the CPU (:data:`PFE_CHUNK_BYTES`); at once elsewhere (CUDA's caching
    allocator keeps its blocks)."""
    weight, shift = _folded(linear, norm)
    rows = max(1, PFE_CHUNK_BYTES // (4 * weight.shape[0]))
    if x.device.type != "cpu" or x.shape[0] <= rows:
        return scatter_to_cells(torch.addmm(shift, x, weight.t()), cell, num_cells, "max")
    out = x.new_full((num_cells, weight.shape[0]), -torch.inf)
    for lo in range(0, x.shape[0], rows):
        y = torch.addmm(shift, x[lo:lo + rows], weight.t())
        out.scatter_reduce_(0, cell[lo:lo + rows].unsqueeze(1).expand_as(y), y, "amax")
    return out.masked_fill_(out == -torch.inf, 0.0)  # a cell without points gets 0, as at once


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
