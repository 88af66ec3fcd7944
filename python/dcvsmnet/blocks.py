"""Small building blocks shared by every part of the network."""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

_ACTIVATIONS = {"leaky": lambda: nn.LeakyReLU(), "relu": lambda: nn.ReLU(), None: None}


def _tuple(value, dims: int) -> tuple[int, ...]:
    return tuple(value) if isinstance(value, (tuple, list)) else (value,) * dims


class Conv3d(nn.Conv3d):
    """nn.Conv3d that can be told to run on oneDNN, in its channels-last layout (`onednn = True`).

    On CPU, PyTorch sends a batch-1 3-D convolution whose N*C*D*H is at most 20480 to a slow
    im2col path: the hourglasses' coarse stages, about a third of a 384x1248 forward. oneDNN runs
    them ~10x faster, and the large ones ~2x faster on channels-last input (the layout then stays
    channels-last downstream). But it sums in another order: results move by float32 rounding,
    which through the top-k choice can shift single pixels, so this is opt-in
    (`DCVSMNet.use_onednn`); by default the convolutions are the authors' (with ops="reference", their
    numbers bit for bit on an AVX512 CPU, except that exactly equal top-k costs take the smaller
    disparity, where their unstable sort may take another; the fused ops differ by float32 rounding).
    """

    onednn = False

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if (self.onednn and x.device.type == "cpu" and x.dtype == torch.float32
                and self.padding_mode == "zeros" and not torch.compiler.is_compiling()):
            x = x.contiguous(memory_format=torch.channels_last_3d)
            return torch.ops.aten.mkldnn_convolution(x, weight, bias, self.padding, self.stride,
                                                     self.dilation, self.groups)
        return super()._conv_forward(x, weight, bias)


class ConvBnAct(nn.Sequential):
    """Convolution (no bias) -> BatchNorm -> activation, in 2-D or 3-D, plain or transposed.

    The authors' `BasicConv`: its activation is `LeakyReLU` with the default slope 0.01. A few of
    their blocks end in `ReLU` instead (`act="relu"`); `bn=False, act=None` leaves the bare conv.
    `padding=None` keeps the size ("same" padding for odd kernels, dilation included).
    Children are named `conv`, `bn`, `act`, as in the authors' state dicts.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size=3,
        stride=1,
        padding=None,
        dilation: int = 1,
        *,
        dims: int = 2,
        transposed: bool = False,
        bn: bool = True,
        act: str | None = "leaky",
    ) -> None:
        kernel_size = _tuple(kernel_size, dims)
        if padding is None:
            padding = tuple(dilation * (k // 2) for k in kernel_size)
        conv_cls = {
            (2, False): nn.Conv2d, (2, True): nn.ConvTranspose2d,
            (3, False): Conv3d, (3, True): nn.ConvTranspose3d,
        }[dims, transposed]
        layers = OrderedDict(conv=conv_cls(in_channels, out_channels, kernel_size, stride, padding,
                                           dilation=dilation, bias=False))
        if bn:
            layers["bn"] = (nn.BatchNorm3d if dims == 3 else nn.BatchNorm2d)(out_channels)
        if act is not None:
            layers["act"] = _ACTIVATIONS[act]()
        super().__init__(layers)


class ResidualBlock(nn.Module):
    """PSMNet's basic residual block: conv-bn-lrelu, conv-bn, plus the (projected) input.

    No activation after the sum, as in the authors' code.
    x: Tensor[B, C_in, H, W] -> Tensor[B, C_out, H / stride, W / stride]
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = ConvBnAct(in_channels, out_channels, 3, stride, dilation=dilation)
        self.conv2 = ConvBnAct(out_channels, out_channels, 3, dilation=dilation, act=None)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x)) + shortcut


def residual_layer(in_channels: int, out_channels: int, blocks: int, stride: int = 1,
                   dilation: int = 1) -> nn.Sequential:
    """`blocks` residual blocks; only the first one strides or changes the width."""
    return nn.Sequential(
        ResidualBlock(in_channels, out_channels, stride, dilation),
        *(ResidualBlock(out_channels, out_channels, 1, dilation) for _ in range(blocks - 1)),
    )
