"""Evaluation metrics, per image over its valid pixels as the authors compute them, then the mean
over the images of the batch. Rates are fractions (0..1), not percent.

est, gt: Tensor[B, H, W] (or [H, W]); mask: bool Tensor of the same shape, usually `valid_mask(gt)`
(numpy arrays are taken too; the result is a 0-d tensor either way).
Images whose mask is empty are left out of the mean; NaN if all are (the authors' scripts return 0).
Their scripts also leave out images with under 10 % of their valid pixels in range: that is a rule of
the evaluation protocol, applied by `dcvsmnet.evaluate`, not here. Results are in est's dtype, at
least float32. A NaN estimate counts as wrong in the rates (written `~(error <= t)`: NaN fails every
comparison) and makes the EPE NaN.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch

from . import io


def valid_mask(gt: torch.Tensor, max_disp: int = 192) -> torch.Tensor:
    """Pixels with a ground truth inside the range: 0 < gt < max_disp."""
    return (gt > 0) & (gt < max_disp)


@torch.no_grad()
def _per_image_mean(est, gt, mask, error_fn) -> torch.Tensor:
    est, gt, mask = (_as_tensor(name, a) for name, a in (("est", est), ("gt", gt), ("mask", mask)))
    if not (est.shape == gt.shape == mask.shape) or est.dim() not in (2, 3):
        raise ValueError(f"est, gt and mask must share one [B, H, W] or [H, W] shape, got "
                         f"{tuple(est.shape)}, {tuple(gt.shape)}, {tuple(mask.shape)}")
    if mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor, got {mask.dtype}")
    if est.dim() == 2:
        est, gt, mask = est[None], gt[None], mask[None]
    dtype = torch.promote_types(est.dtype, torch.float32)
    est, gt = est.to(dtype), gt.to(dtype)  # before subtracting: integer disparities would wrap around
    values = [error_fn(e[m], g[m]).to(dtype).mean() for e, g, m in zip(est, gt, mask) if m.any()]
    return torch.stack(values).mean() if values else est.new_tensor(float("nan"), dtype=dtype)


def _as_tensor(name: str, array) -> torch.Tensor:
    if isinstance(array, np.ndarray):
        return torch.from_numpy(io.torch_ready(array))
    if not isinstance(array, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor or a numpy array, got {type(array).__name__}")
    return array


def end_point_error(est, gt, mask) -> torch.Tensor:
    """EPE: mean absolute disparity error, in pixels."""
    return _per_image_mean(est, gt, mask, lambda e, g: (e - g).abs())


def d1_error(est, gt, mask) -> torch.Tensor:
    """D1: fraction of pixels whose error exceeds both 3 px and 5 % of the ground truth."""
    return _per_image_mean(est, gt, mask, lambda e, g: ~((e - g).abs() <= 3) & ~((e - g).abs() / g.abs() <= 0.05))


def bad_pixel_rate(est, gt, mask, threshold: float) -> torch.Tensor:
    """bad-threshold (bad-1, bad-2, bad-3 ...): fraction of pixels whose error exceeds `threshold` px."""
    if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real) or not 0 <= threshold < math.inf:
        raise ValueError(f"threshold must be a finite number >= 0 (pixels), got {threshold!r}")
    return _per_image_mean(est, gt, mask, lambda e, g: ~((e - g).abs() <= threshold))
