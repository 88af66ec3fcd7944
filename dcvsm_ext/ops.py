"""The fused ops: typed wrappers around torch.ops.dcvsm_ext.* that check their arguments.

Each computes the same numbers as its namesake in `dcvsm_ext.reference` (up to float rounding), in one
pass and without a Python loop, with a fused backward (conv_epilogue's backward is an element-wise
mask and a sum, in torch ops). They work under autograd, torch.compile (fullgraph) and
torch.library.opcheck. CPU: float32 and float64; CUDA: also float16 and bfloat16. The ops are not on
autocast's lists: under CPU autocast pass float32 (`x.float()`); bfloat16 is refused there, not cast.
"""

from __future__ import annotations

import torch

from . import _checks

_ops = torch.ops.dcvsm_ext

# Whether this build has CUDA kernels (a build against a CPU torch has none). A constant, read once the
# library is loaded, so that torch.compile traces the check below without a graph break.
CUDA_BUILT = torch._C._dispatch_has_kernel_for_dispatch_key("dcvsm_ext::gwc_volume", "CUDA")


def _check_kernels(t: torch.Tensor) -> None:
    """A CUDA tensor and a CPU-only build: say so, rather than the dispatcher's "Could not run ...
    with arguments from the 'CUDA' backend" and its list of backends."""
    if t.is_cuda and not CUDA_BUILT:
        raise RuntimeError(
            "dcvsm_ext was built without CUDA kernels (against a CPU torch), so its ops take CPU tensors "
            "only: rebuild it against a CUDA torch (see the README), or use the reference ops "
            "(dcvsm_ext.reference; for the network, ops=\"reference\")"
        )


def gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """Group-wise correlation volume (mean over each group's channels of left * shifted right).

    left, right: Tensor[B, C, H, W] with C divisible by num_groups; max_disp: D >= 1 (may exceed W)
    -> Tensor[B, num_groups, D, H, W], 0 where x < d. On the CPU, channels-last inputs (both NHWC in
    memory, C > 1, H * W > 1) give a channels_last_3d volume, computed without layout copies; the
    values are the same, bit for bit.
    """
    _checks.check_feature_pair(left, right, max_disp)
    _check_kernels(left)
    _checks.check_groups(left.shape[1], num_groups)
    return _ops.gwc_volume(left, right, max_disp, num_groups)


def gwc_subtract_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """Group-wise subtraction volume (sum over each group's channels of (left - shifted right)^2).

    left, right: Tensor[B, C, H, W] with C divisible by num_groups; max_disp: D >= 1
    -> Tensor[B, num_groups, D, H, W], 0 where x < d. Memory layout as for gwc_volume: channels-last
    inputs on the CPU give a channels_last_3d volume with the same values.
    """
    _checks.check_feature_pair(left, right, max_disp)
    _check_kernels(left)
    _checks.check_groups(left.shape[1], num_groups)
    return _ops.gwc_subtract_volume(left, right, max_disp, num_groups)


def norm_correlation_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Norm correlation volume (mean over channels of the product of the L2-normalised features,
    each norm plus 1e-5).

    left, right: Tensor[B, C, H, W]; max_disp: D >= 1 -> Tensor[B, 1, D, H, W], 0 where x < d.
    """
    _checks.check_feature_pair(left, right, max_disp)
    _check_kernels(left)
    return _ops.norm_correlation_volume(left, right, max_disp)


def concat_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Concatenation volume: left features at every disparity, then the right features shifted by d.

    left, right: Tensor[B, C, H, W]; max_disp: D >= 1 -> Tensor[B, 2C, D, H, W].
    """
    _checks.check_feature_pair(left, right, max_disp)
    _check_kernels(left)
    return _ops.concat_volume(left, right, max_disp)


def topk_regression(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    """Soft regression over the k largest costs of each pixel (disparity samples 0..D-1).

    cost: Tensor[B, D, H, W]; 1 <= k <= D -> Tensor[B, 1, H, W]. Among equal costs the smaller
    disparity is taken first. The raw op, torch.ops.dcvsm_ext.topk_regression, also returns the k
    disparities chosen and their softmax weights; neither carries a gradient (a loss on the weights
    needs torch ops: torch.topk, then softmax).
    """
    _checks.check_topk(cost, k)
    _check_kernels(cost)
    return _ops.topk_regression(cost, k)[0]


def context_upsample(disparity: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Superpixel upsampling by 4: each output pixel is the weighted sum of the 3x3 neighbourhood
    (zero padded) of its parent; the weights are usually a softmax over their 9 channels.

    disparity: Tensor[B, 1, h, w], weights: Tensor[B, 9, 4h, 4w] -> Tensor[B, 4h, 4w].
    """
    _checks.check_upsample(disparity, weights)
    _check_kernels(disparity)
    return _ops.context_upsample(disparity, weights)


def conv_epilogue(x: torch.Tensor, bias: torch.Tensor, residual: torch.Tensor | None = None,
                  negative_slope: float | None = None) -> torch.Tensor:
    """What follows a convolution, in one pass: act(x + bias[c] + residual), where act is
    LeakyReLU(negative_slope) (0 gives ReLU) or none when negative_slope is None. For networks whose
    BatchNorm is folded into the convolutions (the bias) at inference.

    x: Tensor[B, C, ...]; bias: Tensor[C]; residual: None or shaped like x -> Tensor shaped like x, in
    x's layout if x is dense channels-last (NHWC, NDHWC), else contiguous. CPU: float32, float64;
    CUDA: also float16 and bfloat16 (summed in float32, rounded once).
    """
    _checks.check_epilogue(x, bias, residual, negative_slope)
    _check_kernels(x)
    return _ops.conv_epilogue(x, bias, residual, None if negative_slope is None else float(negative_slope))


def conv3x3_winograd(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, residual: torch.Tensor | None = None,
                     negative_slope: float | None = None, dilation: int = 1) -> torch.Tensor:
    """A 3x3 convolution (stride 1, padding = dilation, so the output is x's size) and its epilogue, by
    Winograd's F(4x4, 3x3), which does a quarter of direct convolution's multiply-adds:
    act(conv2d(x, weight, padding=dilation, dilation=dilation) + bias[k] + residual), act as in
    `conv_epilogue`. CPU and CUDA, float32 and float64; on CUDA its products are IEEE float32 whatever the
    TF32 switches say (it is for float32 at full precision: with TF32 on, cuDNN is faster). Made for
    inference, but differentiable (its backward is PyTorch's convolution backward). The transforms round
    differently from direct convolution: float32 results are ~5e-6 relative from exact (direct
    convolution's ~1e-6; float64: ~1e-14). They also scale values by up to ~100 and mix a tile's 6x6
    inputs: a NaN or inf input makes its whole 4x4 output tiles NaN (direct convolution: the 3x3 around
    it), and float32 inputs near 1e36 may overflow where direct convolution would not.

    x: Tensor[B, C, H, W]; weight: Tensor[K, C, 3, 3]; bias: Tensor[K]; residual: None or Tensor[B, K, H, W]
    -> Tensor[B, K, H, W], channels-last (NHWC; an NHWC x is read without a copy).
    """
    _checks.check_conv3x3(x, weight, bias, residual, negative_slope, dilation)
    _check_kernels(x)
    return _ops.conv3x3_winograd(x, weight, bias, residual, None if negative_slope is None else float(negative_slope),
                                 dilation)
