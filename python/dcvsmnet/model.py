"""DCVSMNet: one model body for every variant (see `config.py`)."""

from __future__ import annotations

import torch
from torch import nn

from .aggregation import CostBranch
from .backend import OpSet, get_ops
from .blocks import Conv3d, ConvBnAct
from .config import DCVSMNetConfig, get_variant
from .features import FeatureExtractor, Features
from .head import ContextNet, regress

INPUT_STRIDE = 32  # 4 (features) x 8 (the hourglass's three stride-2 stages)


class DCVSMNet(nn.Module):
    """Double Cost Volume Stereo Matching Network.

    `DCVSMNet(cost_volumes=("gwc", "norm_correlation"), max_disp=192, coupling_scales=None, ops="ext")`;
    `DCVSMNet.from_config(VARIANTS[name])` builds a named variant. `ops` picks the implementation of
    the fused ops ("ext" or "reference"); it changes speed, not the network.

    forward(left, right): normalised images, floating Tensor[B, 3, H, W] of one dtype and device, H and
      W positive multiples of 32 -> eval: disparity Tensor[B, H, W]; train: (full Tensor[B, H, W],
      quarter Tensor[B, H/4, W/4]), both in full-resolution pixels. Values are not checked (that would
      cost a device sync): a NaN or inf pixel makes the whole disparity NaN. `dcvsmnet.predict` pads,
      normalises and checks arbitrary images.
    """

    def __init__(self, cost_volumes=("gwc", "norm_correlation"), max_disp: int = 192,
                 coupling_scales: int | None = None, ops: str | OpSet = "ext") -> None:
        super().__init__()
        if isinstance(cost_volumes, DCVSMNetConfig):
            raise TypeError("DCVSMNet takes the config's fields; build from a config with DCVSMNet.from_config")
        self.config = DCVSMNetConfig(cost_volumes, max_disp, coupling_scales)
        self.ops = get_ops(ops)
        self.features = FeatureExtractor()
        # Only the lower (second) branch couples in the upper branch's decoder scales.
        self.branches = nn.ModuleList(
            CostBranch(volume, self.config.coupling_scales if i == 1 else 0)
            for i, volume in enumerate(self.config.cost_volumes)
        )
        self.cost_agg = ConvBnAct(1, 1, (1, 5, 5), dims=3)
        self.context = ContextNet()
        self.onednn = False
        # Eval only: left and right through the feature extractor as one batch of 2B (one call of each
        # layer instead of two; in train mode BatchNorm would pool both views' statistics). The fast
        # path (`dcvsmnet.fast`) turns it on; off, the network is the authors' call for call.
        self.batch_views = False

    @classmethod
    def from_config(cls, config: DCVSMNetConfig | str, ops: str | OpSet = "ext") -> "DCVSMNet":
        """The network of a config or a `VARIANTS` name."""
        config = get_variant(config)
        return cls(config.cost_volumes, config.max_disp, config.coupling_scales, ops)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        _check_images(left, right)
        weight = next(self.parameters(), None)  # None in nn.DataParallel's replicas: their weights are attributes
        if weight is not None:
            _check_against_weights(left, weight)
        if self.onednn and left.device.type == "cpu":  # oneDNN's 2-D convolutions prefer NHWC
            left, right = (t.contiguous(memory_format=torch.channels_last) for t in (left, right))
        features_left, features_right = self._features(left, right)
        levels = self.config.max_disp // 4
        cost, upper = None, None
        for branch in self.branches:
            branch_cost, upper = branch(self.ops, features_left, features_right, levels, upper)
            cost = branch_cost if cost is None else cost + branch_cost
        weights = self.context(left, features_left.compressed)
        full, quarter = regress(self.ops, self.cost_agg(cost), weights)
        return (full, quarter) if self.training else full

    def _features(self, left: torch.Tensor, right: torch.Tensor) -> tuple[Features, Features]:
        if not self.batch_views or self.training:
            return self.features(left), self.features(right)
        both = self.features(torch.cat((left, right)))
        b = left.shape[0]
        return Features(*(t[:b] for t in both)), Features(*(t[b:] for t in both))

    def use_onednn(self, enabled: bool = True) -> "DCVSMNet":
        """CPU speed-up: every 3-D convolution on oneDNN, all convolutions in channels-last layouts.

        About 1.5x faster at 384x1248, but float32 rounding differs from the authors' (see `Conv3d`).
        """
        self.onednn = enabled
        for m in self.modules():
            if isinstance(m, Conv3d):
                m.onednn = enabled
        return self

    def extra_repr(self) -> str:
        return f"variant={self.config.name!r}, ops={self.ops.name!r}"


def channels_last_format(dims: int) -> torch.memory_format | None:
    """The channels-last memory format of a tensor of `dims` dimensions: NHWC for 4, NDHWC for 5, else None."""
    return {4: torch.channels_last, 5: torch.channels_last_3d}.get(dims)


def to_channels_last(module: nn.Module) -> nn.Module:
    """In place: every 4-D and 5-D parameter of `module` in channels-last layout (NHWC / NDHWC), which
    cuDNN and oneDNN run natively; a convolution's output then takes that layout too. Returns `module`."""
    for p in module.parameters():
        layout = channels_last_format(p.dim())
        if layout is not None:
            p.data = p.data.contiguous(memory_format=layout)
    return module


def check_size(name: str, value, multiple: int = 1) -> None:
    """A static input size or count (height, width, batch...): a positive int, a multiple of `multiple`."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if value < 1 or value % multiple:
        what = f"a positive multiple of {multiple}" if multiple > 1 else "a positive int"
        why = " (the network's stride; dcvsmnet.predict pads images to it)" if multiple == INPUT_STRIDE else ""
        raise ValueError(f"{name} must be {what}, got {value}{why}")


def _check_against_weights(images: torch.Tensor, weight: torch.Tensor) -> None:
    """Images on the weights' device, in their dtype unless autocast casts them; no 16-bit weights on
    the CPU without autocast (its cost-volume kernels return float32, which the next convolution refuses)."""
    if images.device != weight.device:
        raise ValueError(f"the images are on {images.device} but the network's weights on {weight.device}: "
                         "move one of them (model.to(device) or images.to(device))")
    if not torch.amp.is_autocast_available(images.device.type) or torch.is_autocast_enabled(images.device.type):
        return  # autocast casts the images (and "meta", for counting shapes and FLOPs, has no autocast)
    if images.device.type == "cpu" and weight.dtype in (torch.float16, torch.bfloat16):
        raise ValueError(f"a {str(weight.dtype).removeprefix('torch.')} network on the CPU: run it in float32 "
                         "(model.float()), or use dcvsmnet.optimize_for_inference(model, dtype=torch.bfloat16)")
    if images.dtype != weight.dtype:
        raise ValueError(f"the images are {str(images.dtype).removeprefix('torch.')} but the network's weights "
                         f"{str(weight.dtype).removeprefix('torch.')}: give images of the weights' dtype "
                         "(dcvsmnet.predict does)")


def _check_images(left: torch.Tensor, right: torch.Tensor) -> None:
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, torch.Tensor) or image.dim() != 4 or image.shape[1] != 3:
            shape = tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
            raise ValueError(f"{name} must be a Tensor[B, 3, H, W], got {shape}")
        if not image.is_floating_point():
            raise ValueError(f"{name} must be a floating tensor of normalised images, got {image.dtype} "
                             "(dcvsmnet.predict takes uint8 images)")
    if left.shape != right.shape:
        raise ValueError(f"left and right must have the same shape, got {tuple(left.shape)} and {tuple(right.shape)}")
    if left.dtype != right.dtype or left.device != right.device:
        raise ValueError(f"left and right must share dtype and device, got {left.dtype} on {left.device} "
                         f"and {right.dtype} on {right.device}")
    h, w = left.shape[-2:]
    if h == 0 or w == 0 or h % INPUT_STRIDE or w % INPUT_STRIDE:
        raise ValueError(
            f"image height and width must be positive multiples of {INPUT_STRIDE}, got {h}x{w} "
            "(dcvsmnet.predict pads any size)"
        )
