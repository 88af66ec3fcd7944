"""The fastest pure-PyTorch formulations of the six ops we could write, timed beside the reference and
the fused ops (impl = "torch"). No Python loop over disparities: the correlation-like volumes come from
one batched matrix product per row (all x against all x'), from which the band x' = x - d is read
through a strided view; top-k uses torch.topk; the upsampling contracts the 9 weights with einsum.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _band(full: torch.Tensor, max_disp: int) -> torch.Tensor:
    """full: [N, W, W] with full[n, x, x'] -> [N, D, W] with out[n, d, x] = full[n, x, x - d], 0 if x < d."""
    n, w, _ = full.shape
    padded = F.pad(full, (max_disp, 0)).contiguous()  # padded[n, x, j] = full[n, x, j - D]
    row = w + max_disp
    # Element (n, x, e) at n * w * row + x * (row + 1) + e + 1 is full[n, x, x - (D - 1 - e)].
    band = padded.as_strided((n, w, max_disp), (w * row, row + 1, 1), padded.storage_offset() + 1)
    return band.flip(2).transpose(1, 2)


def _grouped_rows(features: torch.Tensor, num_groups: int) -> torch.Tensor:
    """[B, C, H, W] -> [B * G * H, W, C / G]."""
    b, c, h, w = features.shape
    return features.view(b, num_groups, c // num_groups, h, w).permute(0, 1, 3, 4, 2).reshape(-1, w, c // num_groups)


def _volume_from_rows(rows: torch.Tensor, b: int, g: int, h: int) -> torch.Tensor:
    """[B * G * H, D, W] -> [B, G, D, H, W]."""
    _, d, w = rows.shape
    return rows.reshape(b, g, h, d, w).transpose(2, 3).contiguous()


def gwc_volume(left, right, max_disp, num_groups):
    b, c, h, w = left.shape
    lr, rr = _grouped_rows(left, num_groups), _grouped_rows(right, num_groups)
    full = torch.bmm(lr, rr.transpose(1, 2)).div_(c // num_groups)
    return _pad_disp(_volume_from_rows(_band(full, min(max_disp, w)), b, num_groups, h), max_disp)


def gwc_subtract_volume(left, right, max_disp, num_groups):
    # sum (l - r)^2 = sum l^2 + sum r^2 - 2 sum l r, with the cross term from the same matrix product.
    b, c, h, w = left.shape
    lr, rr = _grouped_rows(left, num_groups), _grouped_rows(right, num_groups)
    full = torch.baddbmm(lr.pow(2).sum(2, keepdim=True) + rr.pow(2).sum(2).unsqueeze(1), lr, rr.transpose(1, 2),
                         alpha=-2.0)
    return _pad_disp(_volume_from_rows(_band(full, min(max_disp, w)), b, num_groups, h), max_disp)


def norm_correlation_volume(left, right, max_disp):
    ln = left / (torch.norm(left, 2, 1, True) + 1e-05)
    rn = right / (torch.norm(right, 2, 1, True) + 1e-05)
    return gwc_volume(ln, rn, max_disp, 1)


def concat_volume(left, right, max_disp):
    b, c, h, w = left.shape
    shifted = F.pad(right, (max_disp - 1, 0)).unfold(3, w, 1).flip(3)  # [B, C, H, D, W]: right[x - d]
    return torch.cat([left.unsqueeze(2).expand(b, c, max_disp, h, w), shifted.permute(0, 1, 3, 2, 4)], 1).contiguous()


def topk_regression(cost, k=2):
    values, indices = cost.topk(k, dim=1)
    return (values.softmax(1) * indices.to(cost.dtype)).sum(1, keepdim=True)


def context_upsample(disparity, weights):
    b, _, h, w = disparity.shape
    neighbours = F.unfold(disparity, 3, 1, 1).view(b, 9, h, w)
    return torch.einsum("bkyixj,bkyx->byixj", weights.view(b, 9, h, 4, w, 4), neighbours).reshape(b, 4 * h, 4 * w)


def _pad_disp(volume, max_disp):
    """Disparities past the width are all zero: append them."""
    missing = max_disp - volume.shape[2]
    return volume if missing <= 0 else F.pad(volume, (0, 0, 0, 0, 0, missing))
