"""The dense 2D BEV backbone with an upsampling neck (SECOND-style, as in PointPillars).

Every block is conv-BN-ReLU with plain ``nn.BatchNorm2d``: the multi-resolution step swaps each
BatchNorm for a resolution-aware one, so none is hidden in custom code. Nothing here depends on
the input resolution: the same weights run on any BEV size that is a multiple of the stride.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> list[nn.Module]:
    return [
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01),
        nn.ReLU(inplace=True),
    ]


def _upsample(cin: int, cout: int, factor: float) -> nn.Sequential:
    if factor >= 1:
        f = int(round(factor))
        conv: nn.Module = nn.ConvTranspose2d(cin, cout, f, stride=f, bias=False)
    else:
        f = int(round(1 / factor))
        conv = nn.Conv2d(cin, cout, f, stride=f, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True))


class BEVBackbone(nn.Module):
    """Blocks of 3x3 convs at decreasing resolution, each upsampled to a common scale and
    concatenated.

    ``layer_strides`` are the strides of each block's first conv; ``upsample_factors`` bring
    each block's output to the neck's scale (a factor below one downsamples). The output stride
    relative to the input is ``prod(layer_strides[:i+1]) / upsample_factors[i]``, equal for all i.
    """

    def __init__(
        self,
        in_channels: int,
        layer_nums: Sequence[int],
        layer_strides: Sequence[int],
        num_filters: Sequence[int],
        upsample_factors: Sequence[float],
        num_upsample_filters: Sequence[int],
    ) -> None:
        super().__init__()
        n = len(layer_nums)
        if not (len(layer_strides) == len(num_filters) == len(upsample_factors) == n):
            raise ValueError("layer_nums, layer_strides, num_filters, upsample_factors differ in length")
        if len(num_upsample_filters) != n:
            raise ValueError("num_upsample_filters must have one entry per block")
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        cin = in_channels
        stride = 1
        out_strides = []
        for i in range(n):
            layers = conv_bn_relu(cin, num_filters[i], layer_strides[i])
            for _ in range(layer_nums[i]):
                layers += conv_bn_relu(num_filters[i], num_filters[i])
            self.blocks.append(nn.Sequential(*layers))
            self.deblocks.append(_upsample(num_filters[i], num_upsample_filters[i], upsample_factors[i]))
            stride *= layer_strides[i]
            out_strides.append(stride / upsample_factors[i])
            cin = num_filters[i]
        if len(set(out_strides)) != 1:
            raise ValueError(f"neck outputs have different strides {out_strides}")
        self.input_stride = stride  # the input side must be a multiple of this
        # Below one when the neck upsamples past its input (PillarNet on a stride-8 sparse map).
        self.output_stride = float(out_strides[0])
        self.out_channels = int(sum(num_upsample_filters))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks, strict=True):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1) if len(ups) > 1 else ups[0]
