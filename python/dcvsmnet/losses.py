"""The training objective (Eq. 4): smooth-L1 on the full and the quarter-resolution disparity."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .metrics import valid_mask

FULL_WEIGHT = 1.0  # lambda_1
QUARTER_WEIGHT = 0.3  # lambda_0


def quarter_ground_truth(gt: torch.Tensor) -> torch.Tensor:
    """The authors' quarter-resolution ground truth: cv2.resize(INTER_NEAREST) to 1/4, which picks
    every 4th pixel; still in full-resolution pixels. gt: Tensor[B, H, W] -> Tensor[B, H/4, W/4]."""
    return gt[..., ::4, ::4]


def _smooth_l1(est: torch.Tensor, gt: torch.Tensor, max_disp: int) -> torch.Tensor:
    mask = valid_mask(gt, max_disp)
    # An all-invalid batch contributes 0 (not NaN) and keeps the graph.
    return F.smooth_l1_loss(est[mask], gt[mask]) if mask.any() else est.sum() * 0


def disparity_loss(full: torch.Tensor, quarter: torch.Tensor, gt: torch.Tensor,
                   gt_quarter: torch.Tensor | None = None, max_disp: int = 192) -> torch.Tensor:
    """1.0 * smooth_l1(full, gt) + 0.3 * smooth_l1(quarter, gt_quarter), each the mean over the
    valid pixels (0 < gt < max_disp) of the batch.

    full, gt: Tensor[B, H, W]; quarter, gt_quarter: Tensor[B, H/4, W/4] (gt_quarter defaults to
    `quarter_ground_truth(gt)`), all in full-resolution pixels (the train-mode model outputs).
    """
    if gt_quarter is None:
        gt_quarter = quarter_ground_truth(gt)
    for name, est, ref in (("full", full, gt), ("quarter", quarter, gt_quarter)):
        if est.shape != ref.shape:
            raise ValueError(f"{name} {tuple(est.shape)} and its ground truth {tuple(ref.shape)} differ in shape")
    return FULL_WEIGHT * _smooth_l1(full, gt, max_disp) + QUARTER_WEIGHT * _smooth_l1(quarter, gt_quarter, max_disp)
