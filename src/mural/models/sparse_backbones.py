"""Sparse ResNet backbones: PillarNet's 2D one and CenterPoint's 3D one (both stride 8 in x, y).

Each stage after the first starts with a strided sparse conv (kernel 3, stride 2, padding 1)
and continues with submanifold residual blocks, as OpenPCDet's ``PillarRes18BackBone8x`` and
``VoxelResBackBone8x``. Every conv is bias-free and followed by a plain ``nn.BatchNorm1d``
(spconv's CPU eval path refuses conv biases, and the multi-resolution step swaps every
BatchNorm). The sparse convs carry their geometry, so the max-pool emulator of the latency
predictor can be built from this module alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mural.models.config import ModelConfig
from mural.ops.sparse import (
    SparseConv2d,
    SparseConv3d,
    SparseModule,
    SparseSequential,
    SparseTensor,
    SubMConv2d,
    SubMConv3d,
)
from mural.ops.voxelize import Voxelization


def _bn(c: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(c, eps=1e-3, momentum=0.01)


class SparseBasicBlock(SparseModule):
    """Two submanifold 3x3 convs with a residual connection (ResNet basic block)."""

    def __init__(self, ndim: int, channels: int, key: str) -> None:
        super().__init__()
        subm = SubMConv2d if ndim == 2 else SubMConv3d
        self.conv1 = subm(channels, channels, 3, padding=1, indice_key=key)
        self.bn1 = _bn(channels)
        self.conv2 = subm(channels, channels, 3, padding=1, indice_key=key)
        self.bn2 = _bn(channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv1(x)
        y = y.replace_features(torch.relu(self.bn1(y.features)))
        y = self.conv2(y)
        return y.replace_features(torch.relu(self.bn2(y.features) + x.features))


def _stage(
    ndim: int, cin: int, cout: int, blocks: int, index: int, down: bool,
    down_stride: int | tuple[int, ...] = 2, down_padding: int | tuple[int, ...] = 1,
) -> SparseSequential:
    layers: list[nn.Module] = []
    if down:
        conv = SparseConv2d if ndim == 2 else SparseConv3d
        layers += [conv(cin, cout, 3, stride=down_stride, padding=down_padding,
                        indice_key=f"down{index}"), _bn(cout), nn.ReLU()]
    else:
        subm = SubMConv2d if ndim == 2 else SubMConv3d
        layers += [subm(cin, cout, 3, padding=1, indice_key=f"subm{index}"), _bn(cout), nn.ReLU()]
    layers += [SparseBasicBlock(ndim, cout, f"subm{index}") for _ in range(blocks)]
    return SparseSequential(*layers)


class PillarResBackbone(nn.Module):
    """PillarNet's sparse 2D ResNet over the pillar grid; returns a dense (B, C, H/8, W/8) map."""

    def __init__(self, in_channels: int, channels: Sequence[int], blocks_per_stage: int) -> None:
        super().__init__()
        cins = [in_channels, *channels[:-1]]
        self.stages = nn.ModuleList(
            _stage(2, cin, cout, blocks_per_stage, i, down=i > 0)
            for i, (cin, cout) in enumerate(zip(cins, channels, strict=True))
        )
        self.stride = 2 ** (len(channels) - 1)
        self.out_channels = int(channels[-1])

    def forward(self, vox: Voxelization, features: torch.Tensor) -> torch.Tensor:
        x = SparseTensor.create(
            features, vox.coords[:, [0, 2, 3]], vox.bev_shape, vox.batch_size, check_unique=False
        )
        for stage in self.stages:
            x = stage(x)
        return x.to_dense()


class VoxelResBackbone(nn.Module):
    """CenterPoint's sparse 3D ResNet, then a z-compressing conv and the height-to-channels
    reshape (OpenPCDet's HeightCompression); returns a dense (B, C * D, H/8, W/8) map.

    ``num_z`` (voxels along z) is fixed by the config's voxel height, not by the pillar size,
    so the output channel count is the same at every resolution.
    """

    def __init__(
        self, in_channels: int, channels: Sequence[int], blocks_per_stage: int, num_z: int
    ) -> None:
        super().__init__()
        cins = [in_channels, *channels[:-1]]
        stages = []
        z = num_z
        for i, (cin, cout) in enumerate(zip(cins, channels, strict=True)):
            # The last stage does not pad z, as VoxelResBackBone8x's conv4, to shrink depth.
            pad = (0, 1, 1) if i == len(channels) - 1 and i > 0 else 1
            stages.append(_stage(3, cin, cout, blocks_per_stage, i, down=i > 0, down_padding=pad))
            if i > 0:
                z = (z + 2 * (pad if isinstance(pad, int) else pad[0]) - 3) // 2 + 1
        self.stages = nn.ModuleList(stages)
        c = int(channels[-1])
        self.conv_out = SparseSequential(
            SparseConv3d(c, c, (3, 1, 1), stride=(2, 1, 1), padding=0, indice_key="out"),
            _bn(c),
            nn.ReLU(),
        )
        z = (z - 3) // 2 + 1
        if z < 1:
            raise ValueError(
                f"{num_z} voxels along z are too few for {len(channels)} sparse stages; "
                "use a smaller voxel height or fewer stages"
            )
        self.stride = 2 ** (len(channels) - 1)
        self.out_channels = c * z

    def forward(self, vox: Voxelization, features: torch.Tensor) -> torch.Tensor:
        x = SparseTensor.create(
            features, vox.coords, vox.spatial_shape, vox.batch_size, check_unique=False
        )
        for stage in self.stages:
            x = stage(x)
        dense = self.conv_out(x).to_dense()  # (B, C, D, H, W)
        b, c, d, h, w = dense.shape
        return dense.reshape(b, c * d, h, w)


def build_sparse_backbone(config: ModelConfig, in_channels: int) -> nn.Module:
    assert config.sparse is not None
    s = config.sparse
    if config.arch == "pillarnet":
        return PillarResBackbone(in_channels, s.channels, s.blocks_per_stage)
    if config.arch == "centerpoint":
        r = config.point_range
        assert config.voxel_height is not None
        num_z = round((r[5] - r[2]) / config.voxel_height)
        return VoxelResBackbone(in_channels, s.channels, s.blocks_per_stage, num_z)
    raise ValueError(f"arch {config.arch} has no sparse backbone")
