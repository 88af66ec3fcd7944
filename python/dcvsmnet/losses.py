"""The training objective (Eq. 4): smooth-L1 on the full and the quarter-resolution disparity."""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F

from .metrics import valid_mask

FULL_WEIGHT = 1.0  # lambda_1
QUARTER_WEIGHT = 0.3  # lambda_0


def quarter_ground_truth(gt: torch.Tensor) -> torch.Tensor:
    """The authors' quarter-resolution ground truth: cv2.resize(INTER_NEAREST) to 1/4, which picks
    every 4th pixel; still in full-resolution pixels. gt: Tensor[B, H, W] -> Tensor[B, H/4, W/4]."""
    return gt[..., ::4, ::4]


def _smooth_l1(est: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, scale: float | None) -> torch.Tensor:
    """The mean over mask (scale None), else the sum times scale; 0 with a graph where mask is empty
    (with NaN and inf estimates zeroed first, which would make that 0 a NaN)."""
    if not mask.any():
        return est.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0).sum() * 0
    if scale is None:
        return F.smooth_l1_loss(est[mask], gt[mask])
    return F.smooth_l1_loss(est[mask], gt[mask], reduction="sum") * scale


def disparity_loss(full: torch.Tensor, quarter: torch.Tensor, gt: torch.Tensor,
                   gt_quarter: torch.Tensor | None = None, max_disp: int = 192, *,
                   distributed: bool = False) -> torch.Tensor:
    """1.0 * smooth_l1(full, gt) + 0.3 * smooth_l1(quarter, gt_quarter), each the mean over the
    valid pixels (0 < gt < max_disp) of the batch.

    full, gt: Tensor[B, H, W]; quarter, gt_quarter: Tensor[B, H/4, W/4] (gt_quarter defaults to
    `quarter_ground_truth(gt)`), all in full-resolution pixels (the train-mode model outputs).
    distributed: each process holds a share of the batch (DDP, torch.distributed initialised). The
    valid pixels are counted over all the shares (one collective), so that the mean over the processes
    of the losses returned, and of their gradients (which DDP takes), is the whole batch's. Without it
    each process would weigh its pixels by its own count, which differ where ground truth is sparse
    (KITTI).
    """
    if isinstance(max_disp, bool) or not isinstance(max_disp, (int, float)) or not max_disp > 0:
        raise ValueError(f"max_disp must be a positive number, got {max_disp!r}")
    for name, t in (("full", full), ("quarter", quarter), ("gt", gt), ("gt_quarter", gt_quarter)):
        if not isinstance(t, torch.Tensor) and not (name == "gt_quarter" and t is None):
            raise ValueError(f"{name} must be a torch.Tensor (the loss is differentiated), got {type(t).__name__}")
    if gt_quarter is None:
        gt_quarter = quarter_ground_truth(gt)
    for name, est, ref in (("full", full, gt), ("quarter", quarter, gt_quarter)):
        if est.shape != ref.shape:
            raise ValueError(f"{name} {tuple(est.shape)} and its ground truth {tuple(ref.shape)} differ in shape")
    masks = valid_mask(gt, max_disp), valid_mask(gt_quarter, max_disp)
    scales = None, None
    if distributed:
        if not (dist.is_available() and dist.is_initialized()):
            raise ValueError("distributed=True needs an initialised torch.distributed process group")
        # This process's share of the mean over all processes' valid pixels, times the process count:
        # DDP averages the gradients, so theirs is the whole batch's mean, as one process (or the
        # authors' DataParallel, which gathers the outputs) would compute it.
        counts = torch.stack([m.sum() for m in masks]).to(torch.float64)
        dist.all_reduce(counts)
        scales = tuple(dist.get_world_size() / c if c else 0.0 for c in counts.tolist())
    return (FULL_WEIGHT * _smooth_l1(full, gt, masks[0], scales[0])
            + QUARTER_WEIGHT * _smooth_l1(quarter, gt_quarter, masks[1], scales[1]))
