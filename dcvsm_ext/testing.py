"""Random valid inputs for each op, for tests and benchmarks (ours and those of networks using the ops).

An input set is (args, differentiable): the positional arguments of the op, and the indices of the
tensors among them that take gradients.
"""

from __future__ import annotations

import torch


def features(b, c, h, w, dtype, device, generator, contiguous=True):
    """A random feature map [B, C, H, W]; non-contiguous (channels last in memory) on request."""
    if contiguous:
        return torch.randn(b, c, h, w, dtype=dtype, generator=generator).to(device)
    return torch.randn(b, h, w, c, dtype=dtype, generator=generator).to(device).permute(0, 3, 1, 2)


def distinct_cost(b, d, h, w, dtype, device, generator):
    """A cost [B, D, H, W] with no ties within a pixel (top-k is ambiguous at ties): a random permutation
    of evenly spaced values per pixel, plus jitter smaller than their spacing."""
    ranks = torch.rand(b, d, h, w, generator=generator).argsort(dim=1).to(torch.float64)
    jitter = 0.25 * torch.rand(b, d, h, w, generator=generator, dtype=torch.float64)
    return ((ranks + jitter) * (4.0 / max(d, 1))).to(dtype).to(device)


def upsample_inputs(b, h, w, dtype, device, generator, max_disp=48.0):
    disparity = max_disp * torch.rand(b, 1, h, w, dtype=dtype, generator=generator)
    weights = torch.randn(b, 9, 4 * h, 4 * w, dtype=dtype, generator=generator).softmax(1)
    return disparity.to(device), weights.to(device)


def make_inputs(op, shape, dtype=torch.float64, device="cpu", seed=0, contiguous=True):
    """shape: dict with b, c, g, d, h, w, k (the ones the op uses)."""
    gen = torch.Generator().manual_seed(seed)
    s = shape
    if op in ("gwc_volume", "gwc_subtract_volume"):
        left = features(s["b"], s["c"], s["h"], s["w"], dtype, device, gen, contiguous)
        right = features(s["b"], s["c"], s["h"], s["w"], dtype, device, gen, contiguous)
        return (left, right, s["d"], s["g"]), (0, 1)
    if op in ("norm_correlation_volume", "concat_volume"):
        left = features(s["b"], s["c"], s["h"], s["w"], dtype, device, gen, contiguous)
        right = features(s["b"], s["c"], s["h"], s["w"], dtype, device, gen, contiguous)
        return (left, right, s["d"]), (0, 1)
    if op == "topk_regression":
        cost = distinct_cost(s["b"], s["d"], s["h"], s["w"], dtype, device, gen)
        if not contiguous:
            cost = cost.transpose(2, 3).contiguous().transpose(2, 3)
        return (cost, s["k"]), (0,)
    if op == "context_upsample":
        disparity, weights = upsample_inputs(s["b"], s["h"], s["w"], dtype, device, gen)
        if not contiguous:
            weights = weights.transpose(2, 3).contiguous().transpose(2, 3)
        return (disparity, weights), (0, 1)
    raise KeyError(op)


OPS = ("gwc_volume", "gwc_subtract_volume", "norm_correlation_volume", "concat_volume", "topk_regression",
       "context_upsample")

# The KITTI working size: a 384x1248 input gives 96x312 features and 48 of 192 disparities.
KITTI_SHAPES = {
    "gwc_volume": dict(b=1, c=320, g=20, d=48, h=96, w=312),
    "gwc_subtract_volume": dict(b=1, c=320, g=20, d=48, h=96, w=312),
    "norm_correlation_volume": dict(b=1, c=12, d=48, h=96, w=312),
    "concat_volume": dict(b=1, c=12, d=48, h=96, w=312),
    "topk_regression": dict(b=1, d=48, h=96, w=312, k=2),
    "context_upsample": dict(b=1, h=96, w=312),
}
