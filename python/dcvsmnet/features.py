"""The feature extractor: PSMNet's backbone at half dilation, without its SPP module."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .blocks import ConvBnAct, residual_layer

FULL_CHANNELS = 320  # layer2 (64) + layer3 (128) + layer4 (128)
COMPRESSED_CHANNELS = 12


class Features(NamedTuple):
    """Quarter-resolution features of one image."""

    full: torch.Tensor  # Tensor[B, 320, H/4, W/4], the last three scales concatenated (gwc, gwc_subtract)
    compressed: torch.Tensor  # Tensor[B, 12, H/4, W/4] (norm_correlation, concat, context branch)


class FeatureExtractor(nn.Module):
    """image: Tensor[B, 3, H, W] -> Features at H/4 x W/4 (3,320,352 parameters)."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(ConvBnAct(3, 32, stride=2), ConvBnAct(32, 32), ConvBnAct(32, 32))
        self.layer1 = residual_layer(32, 32, 3)
        self.layer2 = residual_layer(32, 64, 16, stride=2)
        self.layer3 = residual_layer(64, 128, 3)
        self.layer4 = residual_layer(128, 128, 3, dilation=2)
        self.compress = nn.Sequential(
            ConvBnAct(FULL_CHANNELS, 128), nn.Conv2d(128, COMPRESSED_CHANNELS, 1, bias=False)
        )

    def forward(self, image: torch.Tensor) -> Features:
        l2 = self.layer2(self.layer1(self.stem(image)))
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        full = torch.cat((l2, l3, l4), dim=1)
        return Features(full, self.compress(full))
