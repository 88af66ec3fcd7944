"""Argument checks shared by the fused ops (`dcvsm_ext.ops`) and their references.

Both paths call the same checks, so a bad input gives the same error from either: `TypeError` for a
wrong type or dtype, `ValueError` for a wrong shape or value, each naming the argument.
"""

from __future__ import annotations

import numbers

import torch

_FLOAT_DTYPES_CPU = (torch.float32, torch.float64)
# The CUDA kernels accumulate half and bfloat16 in float32.
_FLOAT_DTYPES_CUDA = (torch.float32, torch.float64, torch.float16, torch.bfloat16)


def check_tensor(name: str, t, ndim: int) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    allowed = _FLOAT_DTYPES_CUDA if t.device.type == "cuda" else _FLOAT_DTYPES_CPU
    if t.dtype not in allowed:
        names = ", ".join(str(d).replace("torch.", "") for d in allowed)
        raise TypeError(f"{name} must be a floating tensor ({names}) on {t.device.type}, got {t.dtype}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must be a {ndim}-D tensor, got shape {tuple(t.shape)}")


def check_same(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    if a.device != b.device:
        raise ValueError(f"{name_a} and {name_b} must be on the same device, got {a.device} and {b.device}")
    if a.dtype != b.dtype:
        raise TypeError(f"{name_a} and {name_b} must have the same dtype, got {a.dtype} and {b.dtype}")


def check_positive_int(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):  # numpy's integers are Integral
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    if value >= 2**63:  # the ops' schemas take int64
        raise ValueError(f"{name} must be < 2**63, got {value}")


def check_feature_pair(left, right, max_disp) -> None:
    """left, right: Tensor[B, C, H, W] of equal shape, C >= 1; max_disp >= 1 (it may exceed W)."""
    check_tensor("left", left, 4)
    check_tensor("right", right, 4)
    check_same("left", left, "right", right)
    if left.shape != right.shape:
        raise ValueError(f"left and right must have the same shape, got {tuple(left.shape)} and {tuple(right.shape)}")
    check_positive_int("max_disp", max_disp)
    if left.shape[1] == 0:
        raise ValueError("left and right must have at least one channel (C = 0)")


def check_groups(channels: int, num_groups) -> None:
    check_positive_int("num_groups", num_groups)
    if channels % num_groups != 0:
        raise ValueError(f"num_groups ({num_groups}) must divide the channel count C ({channels})")


def check_topk(cost, k) -> None:
    """cost: Tensor[B, D, H, W]; 1 <= k <= D."""
    check_tensor("cost", cost, 4)
    check_positive_int("k", k)
    if k > cost.shape[1]:
        raise ValueError(f"k ({k}) must be at most the number of disparities D ({cost.shape[1]})")


def check_upsample(disparity, weights) -> None:
    """disparity: Tensor[B, 1, h, w]; weights: Tensor[B, 9, 4h, 4w]."""
    check_tensor("disparity", disparity, 4)
    check_tensor("weights", weights, 4)
    check_same("disparity", disparity, "weights", weights)
    b, c, h, w = disparity.shape
    if c != 1:
        raise ValueError(f"disparity must be [B, 1, h, w], got shape {tuple(disparity.shape)}")
    expected = (b, 9, 4 * h, 4 * w)
    if tuple(weights.shape) != expected:
        raise ValueError(f"weights must be [B, 9, 4h, 4w] = {list(expected)} for disparity of shape "
                         f"{tuple(disparity.shape)}, got {tuple(weights.shape)}")


def check_epilogue(x, bias, residual, negative_slope) -> None:
    """x: Tensor[B, C, ...]; bias: Tensor[C]; residual: None or shaped like x; negative_slope: None or >= 0."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}")
    check_tensor("x", x, x.dim())
    if x.dim() < 2:
        raise ValueError(f"x must be [B, C, ...] (at least 2-D), got shape {tuple(x.shape)}")
    check_tensor("bias", bias, 1)
    check_same("x", x, "bias", bias)
    if bias.shape[0] != x.shape[1]:
        raise ValueError(f"bias must have one value per channel of x ({x.shape[1]}), got shape {tuple(bias.shape)}")
    if residual is not None:
        check_tensor("residual", residual, x.dim())
        check_same("x", x, "residual", residual)
        if residual.shape != x.shape:
            raise ValueError(f"residual must be shaped like x {tuple(x.shape)}, got {tuple(residual.shape)}")
    check_slope(negative_slope, x.dtype)


def check_slope(negative_slope, dtype: torch.dtype) -> None:
    """None, 0 (ReLU) or a slope > 0 in the normal range of the kernels' arithmetic (float32, or
    float64 for float64 x): outside it the slope would round to 0 (taken for ReLU) or to inf."""
    if negative_slope is not None:
        if isinstance(negative_slope, bool) or not isinstance(negative_slope, numbers.Real):
            raise TypeError(f"negative_slope must be a float or None, got {type(negative_slope).__name__}")
        slope = float(negative_slope)  # a numpy float32 compared with float64's limits would overflow
        if not slope >= 0:  # the backward reads the sign of the input from the output
            raise ValueError(f"negative_slope must be >= 0, got {negative_slope}")
        arithmetic = torch.promote_types(dtype, torch.float32)
        info = torch.finfo(arithmetic)
        if slope != 0 and not info.tiny <= slope <= info.max:
            raise ValueError(f"negative_slope {negative_slope} is outside {str(arithmetic).removeprefix('torch.')}'s "
                             "normal range (0 means ReLU)")


def check_conv3x3(x, weight, bias, residual, negative_slope, dilation) -> None:
    """x: Tensor[B, C, H, W], float32 or float64, on the CPU or a CUDA device; weight: Tensor[K, C, 3, 3];
    bias: Tensor[K]; residual: None or Tensor[B, K, H, W]; negative_slope: None or >= 0; dilation >= 1."""
    check_tensor("x", x, 4)
    if x.device.type not in ("cpu", "cuda"):
        raise ValueError(f"conv3x3_winograd runs on the CPU and on CUDA devices, got x on {x.device}")
    if x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"conv3x3_winograd takes float32 or float64 (16-bit types lose too much in the "
                        f"transforms), got x of {x.dtype}")
    check_tensor("weight", weight, 4)
    check_same("x", x, "weight", weight)
    if x.shape[1] < 1 or tuple(weight.shape[1:]) != (x.shape[1], 3, 3):
        raise ValueError(f"weight must be [K, C, 3, 3] with C = x's {x.shape[1]} channels (C >= 1), "
                         f"got shape {tuple(weight.shape)}")
    check_positive_int("dilation", dilation)
    check_tensor("bias", bias, 1)
    check_same("x", x, "bias", bias)
    out_shape = (x.shape[0], weight.shape[0], *x.shape[2:])
    if bias.shape[0] != out_shape[1]:
        raise ValueError(f"bias must have one value per output channel ({out_shape[1]}), got shape {tuple(bias.shape)}")
    if residual is not None:
        check_tensor("residual", residual, 4)
        check_same("x", x, "residual", residual)
        if tuple(residual.shape) != out_shape:
            raise ValueError(f"residual must be shaped like the output {out_shape}, got {tuple(residual.shape)}")
    check_slope(negative_slope, x.dtype)
