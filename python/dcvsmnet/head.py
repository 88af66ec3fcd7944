"""From the aggregated cost to disparities: top-k regression at 1/4 resolution, then the context
("superpixel") upsampling whose weights come from the left image (the spx branch)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backend import OpSet
from .blocks import ConvBnAct
from .features import COMPRESSED_CHANNELS

TOP_K = 2


class ContextNet(nn.Module):
    """The spx branch: 9 softmaxed upsampling weights per full-resolution pixel.

    left: Tensor[B, 3, H, W], compressed: Tensor[B, 12, H/4, W/4] (the left image's compressed
    features) -> Tensor[B, 9, H, W]
    """

    def __init__(self) -> None:
        super().__init__()
        self.down_2 = nn.Sequential(ConvBnAct(3, 32, stride=2), ConvBnAct(32, 32, act="relu"))
        self.down_4 = nn.Sequential(ConvBnAct(32, 48, stride=2), ConvBnAct(48, 48, act="relu"))
        self.merge_4 = nn.Sequential(ConvBnAct(48 + COMPRESSED_CHANNELS, 32), ConvBnAct(32, 32, act="relu"))
        self.up_2 = ConvBnAct(32, 32, 4, 2, padding=1, transposed=True)
        self.fuse_2 = ConvBnAct(64, 64)
        self.up_1 = nn.ConvTranspose2d(64, 9, 4, 2, 1)

    def forward(self, left: torch.Tensor, compressed: torch.Tensor) -> torch.Tensor:
        x2 = self.down_2(left)
        x4 = self.merge_4(torch.cat((compressed, self.down_4(x2)), dim=1))
        x2 = self.fuse_2(torch.cat((self.up_2(x4), x2), dim=1))
        return F.softmax(self.up_1(x2), dim=1)


def regress(ops: OpSet, cost: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Disparities in full-resolution pixels from the aggregated cost.

    cost: Tensor[B, 1, D, h, w], weights: Tensor[B, 9, 4h, 4w] ->
      (full Tensor[B, 4h, 4w], quarter Tensor[B, h, w])
    """
    if {cost.dtype, weights.dtype} & {torch.bfloat16, torch.float16}:
        # In float32: a bfloat16 disparity has 8 significant bits (40 px would step by 0.25 px), and
        # under autocast the cost (a convolution's) and the weights (a softmax's) differ in type.
        cost, weights = cost.float(), weights.float()
    quarter = ops.topk_regression(cost.squeeze(1), TOP_K)  # [B, 1, h, w], in quarter-resolution pixels
    full = ops.context_upsample(quarter, weights)
    return full * 4, quarter.squeeze(1) * 4
