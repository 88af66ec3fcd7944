"""The four kinds of cost volume, as data: which features each uses and how many channels it has."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .backend import OpSet
from .features import COMPRESSED_CHANNELS, Features

NUM_GROUPS = 20  # groups of the 320-channel features in gwc / gwc_subtract (16 channels each)


@dataclass(frozen=True)
class CostVolume:
    """One kind of cost volume.

    op: the name of the `OpSet` function that builds it; grouped: whether it takes `NUM_GROUPS`;
    compressed: built from the 12-channel compressed features (else the 320-channel ones);
    channels: the volume's channel count, the input width of its stem.
    """

    name: str
    op: str
    grouped: bool
    compressed: bool
    channels: int

    def build(self, ops: OpSet, left: Features, right: Features, levels: int) -> torch.Tensor:
        """-> Tensor[B, channels, levels, H/4, W/4]"""
        fl, fr = (left.compressed, right.compressed) if self.compressed else (left.full, right.full)
        if fl.device.type == "cpu" and fl.dtype in (torch.bfloat16, torch.float16):
            fl, fr = fl.float(), fr.float()  # the CPU kernels take float32/float64 (autocast hands them bf16)
        build = getattr(ops, self.op)
        return build(fl, fr, levels, NUM_GROUPS) if self.grouped else build(fl, fr, levels)


COST_VOLUMES = {
    v.name: v
    for v in (
        CostVolume("gwc", "gwc_volume", grouped=True, compressed=False, channels=NUM_GROUPS),
        CostVolume("gwc_subtract", "gwc_subtract_volume", grouped=True, compressed=False, channels=NUM_GROUPS),
        CostVolume("norm_correlation", "norm_correlation_volume", grouped=False, compressed=True, channels=1),
        CostVolume("concat", "concat_volume", grouped=False, compressed=True, channels=2 * COMPRESSED_CHANNELS),
    )
}
