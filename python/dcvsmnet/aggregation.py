"""Cost aggregation: the 3-D hourglass, the coupling module (Eq. 1) and one volume's branch."""

from __future__ import annotations

import math

import torch
from torch import nn

from .backend import OpSet
from .blocks import Conv3d, ConvBnAct
from .cost_volumes import COST_VOLUMES
from .features import Features

BRANCH_WIDTH = 8  # channels after each volume's stem


def _conv3d(in_channels: int, out_channels: int, kernel_size=3, stride=1, **kwargs) -> ConvBnAct:
    return ConvBnAct(in_channels, out_channels, kernel_size, stride, dims=3, **kwargs)


class Coupling(nn.Module):
    """Fuses the upper branch's geometry into the lower one at one decoder scale (Eq. 1):
    fused = fuse(lower_proj(G_l) + G_u) + G_l, with 1x3x3 convolutions in both paths.

    upper, lower: Tensor[B, C, D, H, W] -> Tensor[B, C, D, H, W]
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        c = channels
        self.lower = nn.Sequential(_conv3d(c, c, (1, 3, 3)), Conv3d(c, c, 1, bias=False))
        self.fuse = nn.Sequential(_conv3d(c, c, (1, 3, 3)), _conv3d(c, c, (1, 3, 3)), Conv3d(c, c, 1, bias=False))
        # The authors initialise only this module explicitly (He-normal convs, unit BatchNorm).
        for m in self.modules():
            if isinstance(m, nn.Conv3d):
                m.weight.data.normal_(0, math.sqrt(2.0 / (math.prod(m.kernel_size) * m.out_channels)))
            elif isinstance(m, nn.BatchNorm3d):
                m.weight.data.fill_(1)
                m.bias.data.zero_()

    def forward(self, upper: torch.Tensor, lower: torch.Tensor) -> torch.Tensor:
        return self.fuse(self.lower(lower) + upper) + lower


class Hourglass(nn.Module):
    """3-D UNet over a cost volume: three stride-2 encoder stages, three transposed-conv decoder
    stages, skip connections merged by 1x1x1 + two 3x3x3 convs.

    With `coupling_scales = n > 0` the first n decoder scales (coarsest first: 1/8, 1/4, 1/2 of the
    volume) are fused with the matching scales of another hourglass (`upper`) by `Coupling`.

    x: Tensor[B, C, D, H, W] (D, H, W divisible by 8) ->
      cost Tensor[B, 1, D, H, W] and the three decoder scales [B, 6C, D/8..], [B, 4C, D/4..], [B, 2C, D/2..]
    """

    def __init__(self, channels: int, coupling_scales: int = 0) -> None:
        super().__init__()
        c = channels
        widths = (2 * c, 4 * c, 6 * c)
        self.down = nn.ModuleList(
            nn.Sequential(_conv3d(cin, cout, 3, 2), _conv3d(cout, cout))
            for cin, cout in zip((c,) + widths[:2], widths)
        )
        self.up = nn.ModuleList([
            _conv3d(6 * c, 4 * c, 4, 2, padding=1, transposed=True),
            _conv3d(4 * c, 2 * c, 4, 2, padding=1, transposed=True),
            _conv3d(2 * c, 1, 4, 2, padding=1, transposed=True, bn=False, act=None),
        ])
        self.merge = nn.ModuleList(
            nn.Sequential(_conv3d(2 * w, w, 1), _conv3d(w, w), _conv3d(w, w)) for w in (4 * c, 2 * c)
        )
        self.coupling = nn.ModuleList(Coupling(w) for w in (6 * c, 4 * c, 2 * c)[:coupling_scales])

    def forward(self, x: torch.Tensor, upper: list[torch.Tensor] | None = None):
        assert upper is not None or not self.coupling, "a coupled hourglass needs the upper branch's scales"
        skips = []
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        x = skips.pop()
        scales = []
        for i, up in enumerate(self.up):
            if i < len(self.coupling):
                x = self.coupling[i](upper[i], x)
            scales.append(x)
            x = up(x)
            if skips:
                x = self.merge[i](torch.cat((x, skips.pop()), dim=1))
        return x, scales


class CostBranch(nn.Module):
    """One cost volume end to end: build it, stem (3x3x3) and 1x5x5 aggregation to 8 channels, hourglass.

    forward(ops, left, right, levels, upper) -> (cost Tensor[B, 1, levels, H/4, W/4], decoder scales)
    """

    def __init__(self, volume: str, coupling_scales: int = 0) -> None:
        super().__init__()
        self.volume = COST_VOLUMES[volume]
        self.stem = _conv3d(self.volume.channels, BRANCH_WIDTH)
        self.agg = _conv3d(BRANCH_WIDTH, BRANCH_WIDTH, (1, 5, 5))
        self.hourglass = Hourglass(BRANCH_WIDTH, coupling_scales)

    def forward(self, ops: OpSet, left: Features, right: Features, levels: int,
                upper: list[torch.Tensor] | None = None):
        volume = self.volume.build(ops, left, right, levels)
        return self.hourglass(self.agg(self.stem(volume)), upper)
