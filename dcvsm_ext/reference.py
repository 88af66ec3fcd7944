"""Pure-PyTorch definitions of the fused ops: slow, obviously correct, and the meaning of each op.

Each function computes exactly what the DCVSMNet authors' code computes (github M2219/DCVSMNet,
`models/submodule.py`: a Python loop over disparities, a full sort, unfold + interpolate), so the
network run on these functions reproduces the authors' numbers. The fused ops in `dcvsm_ext.ops`
must agree with them; `tests/` checks that they do.

Shapes: `left`, `right` are feature maps `[B, C, H, W]`; `max_disp` is the number of disparity levels
at feature resolution (D). Where x < d the right image has no pixel and the volume is 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from . import _checks

__all__ = [
    "gwc_volume",
    "gwc_subtract_volume",
    "norm_correlation_volume",
    "concat_volume",
    "topk_regression",
    "context_upsample",
    "conv_epilogue",
    "conv3x3_winograd",
]


def _shifted_volume(left, right, max_disp, channels, cost):
    """volume[:, :, d, :, x] = cost(left[..., x], right[..., x - d]) for x >= d, else 0."""
    b, _, h, w = left.shape
    volume = left.new_zeros([b, channels, max_disp, h, w])
    for d in range(max_disp):
        if d == 0:
            volume[:, :, 0] = cost(left, right)
        elif d < w:
            volume[:, :, d, :, d:] = cost(left[..., d:], right[..., :-d])
    return volume


def gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """Group-wise correlation: the MEAN over each group's channels of left * shifted right.

    left, right: Tensor[B, C, H, W], C divisible by num_groups -> Tensor[B, G, D, H, W]
    """
    _checks.check_feature_pair(left, right, max_disp)
    _checks.check_groups(left.shape[1], num_groups)

    def cost(l, r):
        b, c, h, w = l.shape
        return (l * r).view(b, num_groups, c // num_groups, h, w).mean(dim=2)

    return _shifted_volume(left, right, max_disp, num_groups, cost)


def gwc_subtract_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """Group-wise subtraction: the SUM over each group's channels of (left - shifted right)^2.

    left, right: Tensor[B, C, H, W], C divisible by num_groups -> Tensor[B, G, D, H, W]
    """
    _checks.check_feature_pair(left, right, max_disp)
    _checks.check_groups(left.shape[1], num_groups)

    def cost(l, r):
        b, c, h, w = l.shape
        return (l - r).pow(2).view(b, num_groups, c // num_groups, h, w).sum(dim=2)

    return _shifted_volume(left, right, max_disp, num_groups, cost)


def norm_correlation_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Norm correlation: the MEAN over channels of the product of the two feature vectors, each
    divided by its L2 norm plus 1e-5.

    left, right: Tensor[B, C, H, W] -> Tensor[B, 1, D, H, W]
    """
    _checks.check_feature_pair(left, right, max_disp)

    def cost(l, r):
        ln = l / (torch.norm(l, 2, 1, True) + 1e-05)
        rn = r / (torch.norm(r, 2, 1, True) + 1e-05)
        return torch.mean(ln * rn, dim=1, keepdim=True)

    return _shifted_volume(left, right, max_disp, 1, cost)


def concat_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Concatenation volume: left features at every disparity (every x), then the right features
    shifted by d (0 where x < d).

    left, right: Tensor[B, C, H, W] -> Tensor[B, 2C, D, H, W]
    """
    _checks.check_feature_pair(left, right, max_disp)
    b, c, h, w = left.shape
    volume = left.new_zeros([b, 2 * c, max_disp, h, w])
    for d in range(max_disp):
        volume[:, :c, d] = left
        if d == 0:
            volume[:, c:, 0] = right
        elif d < w:
            volume[:, c:, d, :, d:] = right[..., :-d]
    return volume


def topk_regression(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    """Soft regression over the k largest costs of each pixel: softmax of those k costs, then the
    weighted sum of their disparity indices (samples 0..D-1).

    cost: Tensor[B, D, H, W] -> Tensor[B, 1, H, W]
    """
    _checks.check_topk(cost, k)
    b, d, h, w = cost.shape
    samples = torch.arange(d, dtype=cost.dtype, device=cost.device).view(1, d, 1, 1).expand(b, d, h, w)
    # Stable, so that among equal costs the smaller disparity ranks first, as in the fused op (an
    # unstable sort keeps index order only for short rows: from D = 17 on, flat costs picked others).
    _, order = cost.sort(dim=1, descending=True, stable=True)
    top = order[:, :k]
    prob = F.softmax(torch.gather(cost, 1, top), 1)
    return torch.sum(torch.gather(samples, 1, top) * prob, dim=1, keepdim=True)


def context_upsample(disparity: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Superpixel (context) upsampling by 4: each full-resolution pixel is the weighted sum of the
    3x3 neighbourhood (zero padded) of its quarter-resolution parent. The network multiplies the
    result by 4 to rescale the disparity; this op does not.

    disparity: Tensor[B, 1, h, w], weights: Tensor[B, 9, 4h, 4w] -> Tensor[B, 4h, 4w]
    """
    _checks.check_upsample(disparity, weights)
    b, c, h, w = disparity.shape
    if disparity.numel() == 0:  # unfold and reshape refuse empty tensors; 0 * sums keep the graph
        return weights.new_zeros(b, 4 * h, 4 * w) + 0 * (disparity.sum() + weights.sum())
    unfolded = F.unfold(disparity, 3, 1, 1).reshape(b, -1, h, w)
    unfolded = F.interpolate(unfolded, (h * 4, w * 4), mode="nearest").reshape(b, 9, h * 4, w * 4)
    return (unfolded * weights).sum(1)


def conv_epilogue(x: torch.Tensor, bias: torch.Tensor, residual: torch.Tensor | None = None,
                  negative_slope: float | None = None) -> torch.Tensor:
    """act(x + bias[c] + residual) as three torch ops: the bias add a convolution with bias does, the
    residual add, then LeakyReLU(negative_slope) (ReLU for 0, none when None).

    x: Tensor[B, C, ...]; bias: Tensor[C]; residual: None or shaped like x -> Tensor shaped like x.
    """
    _checks.check_epilogue(x, bias, residual, negative_slope)
    out = x + bias.view(1, -1, *(1,) * (x.dim() - 2))
    if residual is not None:
        out = out + residual
    if negative_slope is None:
        return out
    return F.relu(out) if negative_slope == 0 else F.leaky_relu(out, float(negative_slope))  # as the fused op


def conv3x3_winograd(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, residual: torch.Tensor | None = None,
                     negative_slope: float | None = None, dilation: int = 1) -> torch.Tensor:
    """The convolution the fused op computes by Winograd's algorithm, here direct: conv2d(x, weight,
    padding=dilation, dilation=dilation) without bias, then `conv_epilogue` (bias, residual, activation).

    x: Tensor[B, C, H, W]; weight: Tensor[K, C, 3, 3]; bias: Tensor[K]; residual: None or Tensor[B, K, H, W]
    -> Tensor[B, K, H, W].
    """
    _checks.check_conv3x3(x, weight, bias, residual, negative_slope, dilation)
    if 0 in x.shape[2:] or weight.shape[0] == 0:  # conv2d refuses empty images and outputs; 0 * sums keep the graph
        anchor = x.sum() + weight.sum() + bias.sum() + (0 if residual is None else residual.sum())
        return x.new_zeros(x.shape[0], weight.shape[0], *x.shape[2:]) + 0 * anchor
    # In x's dtype, as the fused op: under autocast conv2d would compute in 16 bits.
    with torch.autocast(x.device.type, enabled=False):
        y = F.conv2d(x, weight, None, 1, dilation, dilation)
    return conv_epilogue(y, bias, residual, negative_slope)
