"""Bad input gets a clear error naming the argument, from the fused ops and the references alike, and
a direct call of a raw op with bad input raises instead of crashing the process."""

import subprocess
import sys

import pytest
import torch

import dcvsm_ext
from dcvsm_ext import reference

IMPLS = [pytest.param(dcvsm_ext, id="ext"), pytest.param(reference, id="reference")]


def feats(*shape, dtype=torch.float32, device="cpu"):
    return torch.randn(*shape, dtype=torch.float64).to(dtype=dtype, device=device)


L, R = feats(1, 8, 4, 6), feats(1, 8, 4, 6)

# (op, args, error type, message fragment)
VOLUME_ERRORS = [
    ("gwc_volume", (feats(8, 4, 6), feats(8, 4, 6), 4, 2), ValueError, "left must be a 4-D tensor"),
    ("gwc_volume", (L, feats(1, 8, 4, 7), 4, 2), ValueError, "left and right must have the same shape"),
    ("gwc_volume", (L, R.double(), 4, 2), TypeError, "left and right must have the same dtype"),
    ("gwc_volume", (L, R.to("meta"), 4, 2), ValueError, "left and right must be on the same device"),
    ("gwc_volume", (L.to(torch.int32), R.to(torch.int32), 4, 2), TypeError, "left must be a floating tensor"),
    ("gwc_volume", (L, R, 4, 3), ValueError, "num_groups (3) must divide the channel count C (8)"),
    ("gwc_volume", (L, R, 4, 0), ValueError, "num_groups must be >= 1, got 0"),
    ("gwc_volume", (L, R, 0, 2), ValueError, "max_disp must be >= 1, got 0"),
    ("gwc_volume", (L, R, 4.0, 2), TypeError, "max_disp must be an int"),
    ("gwc_volume", (L, R, 2**70, 2), ValueError, "max_disp must be < 2**63, got 1180591620717411303424"),
    ("gwc_volume", (L.numpy(), R, 4, 2), TypeError, "left must be a torch.Tensor"),
    ("gwc_subtract_volume", (L, R, 4, 5), ValueError, "num_groups (5) must divide the channel count C (8)"),
    ("gwc_subtract_volume", (L, feats(2, 8, 4, 6), 4, 2), ValueError, "left and right must have the same shape"),
    ("gwc_subtract_volume", (L, R, -1, 2), ValueError, "max_disp must be >= 1, got -1"),
    ("norm_correlation_volume", (L, R.double(), 4), TypeError, "left and right must have the same dtype"),
    ("norm_correlation_volume", (L, feats(1, 8, 4), 4), ValueError, "right must be a 4-D tensor"),
    ("norm_correlation_volume", (L, R, 0), ValueError, "max_disp must be >= 1"),
    ("concat_volume", (L.long(), R.long(), 4), TypeError, "left must be a floating tensor"),
    ("gwc_volume", (feats(1, 0, 4, 6), feats(1, 0, 4, 6), 4, 1), ValueError, "at least one channel (C = 0)"),
    ("norm_correlation_volume", (feats(1, 0, 4, 6), feats(1, 0, 4, 6), 4), ValueError, "at least one channel"),
    ("concat_volume", (L, feats(1, 4, 4, 6), 4), ValueError, "left and right must have the same shape"),
    ("topk_regression", (feats(1, 5, 4, 6), 0), ValueError, "k must be >= 1, got 0"),
    ("topk_regression", (feats(1, 5, 4, 6), 6), ValueError, "k (6) must be at most the number of disparities D (5)"),
    ("topk_regression", (feats(5, 4, 6), 2), ValueError, "cost must be a 4-D tensor"),
    ("topk_regression", (feats(1, 5, 4, 6).long(), 2), TypeError, "cost must be a floating tensor"),
    ("context_upsample", (feats(1, 1, 3, 4), feats(1, 9, 12, 15)), ValueError, "weights must be [B, 9, 4h, 4w]"),
    ("context_upsample", (feats(1, 1, 3, 4), feats(1, 8, 12, 16)), ValueError, "weights must be [B, 9, 4h, 4w]"),
    ("context_upsample", (feats(1, 2, 3, 4), feats(1, 9, 12, 16)), ValueError, "disparity must be [B, 1, h, w]"),
    ("context_upsample", (feats(1, 1, 3, 4), feats(1, 9, 12, 16).double()), TypeError, "same dtype"),
    ("context_upsample", (feats(1, 1, 3, 4), feats(9, 12, 16)), ValueError, "weights must be a 4-D tensor"),
]


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("op,args,error,message", VOLUME_ERRORS,
                         ids=[f"{c[0]}-{c[3][:30]}" for c in VOLUME_ERRORS])
def test_bad_input_is_rejected_with_a_clear_message(impl, op, args, error, message):
    with pytest.raises(error) as info:
        getattr(impl, op)(*args)
    assert message in str(info.value)


@pytest.mark.parametrize("impl", IMPLS)
def test_numpy_numbers_count_as_python_numbers(impl):
    """A max_disp or slope computed with numpy (np.int64, np.float32) is taken as its Python value."""
    import numpy as np

    assert torch.equal(impl.gwc_volume(L, R, np.int64(4), np.int32(2)), impl.gwc_volume(L, R, 4, 2))
    assert torch.equal(impl.topk_regression(L, np.int64(2)), impl.topk_regression(L, 2))
    bias = torch.zeros(8)
    assert torch.equal(impl.conv_epilogue(L, bias, None, np.float32(0.25)), impl.conv_epilogue(L, bias, None, 0.25))
    with pytest.raises(TypeError, match="max_disp must be an int, got bool"):
        impl.gwc_volume(L, R, np.bool_(True), 2)


def test_max_disp_larger_than_width_is_valid():
    for impl in (dcvsm_ext, reference):
        assert impl.gwc_volume(L, R, 10, 2).shape == (1, 2, 10, 4, 6)


RAW_ERRORS = [
    ("gwc_volume", (L, R, 4, 3), "num_groups (3) must be >= 1 and divide C (8)"),
    ("gwc_volume", (L, feats(1, 8, 4, 7), 4, 2), "left and right must have one shape"),
    ("gwc_volume", (L, R, 0, 2), "max_disp must be >= 1"),
    ("gwc_subtract_volume", (L.int(), R.int(), 4, 2), "left must be a floating tensor"),
    ("norm_correlation_volume", (L, R.double(), 4), "inputs must have one dtype"),
    ("concat_volume", (L, feats(1, 8, 4), 4), "right must be 4-D"),
    ("topk_regression", (feats(1, 5, 4, 6), 7), "k must be in [1, D=5]"),
    ("context_upsample", (feats(1, 1, 3, 4), feats(1, 9, 12, 15)), "weights must be [B, 9, 4h, 4w]"),
    ("gwc_volume_backward", (feats(1, 2, 4, 4, 5), L, R, 4, 2), "grad_volume has shape"),
    ("topk_regression_backward", (feats(1, 1, 4, 6), torch.full((1, 2, 4, 6), 9), feats(1, 2, 4, 6), 5),
     "index 9 outside [0, 5)"),
    # a grad smaller than probs would be read past its end
    ("topk_regression_backward", (feats(1, 1, 1, 1), torch.zeros(1, 2, 64, 64, dtype=torch.long),
                                  feats(1, 2, 64, 64), 5), "grad_disparity must be [B, 1, H, W] = [1, 1, 64, 64]"),
    ("topk_regression_backward", (feats(1, 1, 4, 6).double(), torch.zeros(1, 2, 4, 6, dtype=torch.long),
                                  feats(1, 2, 4, 6), 5), "inputs must have one dtype"),
    ("topk_regression_backward", (feats(1, 1, 4, 6), torch.zeros(1, 2, 4, 6, dtype=torch.long),
                                  feats(1, 2, 4, 6), -1), "max_disp must be >= 0"),
    ("gwc_volume", (feats(1, 0, 4, 6), feats(1, 0, 4, 6), 4, 1), "at least one channel"),
    ("context_upsample_backward", (feats(1, 12, 16).double(), feats(1, 1, 3, 4), feats(1, 9, 12, 16)),
     "inputs must have one dtype"),
    ("context_upsample_backward", (feats(1, 12, 15), feats(1, 1, 3, 4), feats(1, 9, 12, 16)),
     "grad_upsampled must be [B, 4h, 4w]"),
]


@pytest.mark.parametrize("op,args,message", RAW_ERRORS, ids=[f"{c[0]}-{c[2][:30]}" for c in RAW_ERRORS])
def test_raw_ops_check_their_arguments(op, args, message):
    with pytest.raises((ValueError, TypeError, RuntimeError)) as info:
        getattr(torch.ops.dcvsm_ext, op)(*args)
    assert message in str(info.value)


@pytest.mark.parametrize("op, args", [
    ("gwc_volume", (feats(1, 4, 2, 6), feats(1, 4, 2, 6), 3, 2)),
    ("gwc_subtract_volume", (feats(1, 4, 2, 6), feats(1, 4, 2, 6), 3, 2)),
    ("norm_correlation_volume", (feats(1, 4, 2, 6), feats(1, 4, 2, 6), 3)),
    ("concat_volume", (feats(1, 4, 2, 6), feats(1, 4, 2, 6), 3)),
    ("topk_regression", (feats(1, 5, 2, 3), 2)),
    ("context_upsample", (feats(1, 1, 2, 3), feats(1, 9, 8, 12))),
])
def test_double_backward_raises_instead_of_giving_zeros(op, args):
    """A gradient of a gradient is the reference's job: the fused op says so rather than returning zeros."""
    args = tuple(a.double().requires_grad_() if isinstance(a, torch.Tensor) else a for a in args)
    out = getattr(dcvsm_ext, op)(*args)
    first = out[0] if isinstance(out, tuple) else out
    (grad,) = torch.autograd.grad(first.pow(2).sum(), args[0], create_graph=True)
    with pytest.raises(RuntimeError, match=f"dcvsm_ext.{op}: the gradient of its gradient .* not implemented"):
        torch.autograd.grad(grad.pow(2).sum(), [a for a in args if isinstance(a, torch.Tensor)])
    reference_out = getattr(reference, op)(*args)  # which has it
    first = reference_out[0] if isinstance(reference_out, tuple) else reference_out
    (grad,) = torch.autograd.grad(first.pow(2).sum(), args[0], create_graph=True)
    (second,) = torch.autograd.grad(grad.pow(2).sum(), args[0])
    assert second.abs().sum() > 0


@pytest.mark.parametrize("flags, args, code, text", [
    ([], ["--repeats", "0"], 2, "--repeats must be >= 1, got 0"),
    (["-OO"], ["--help"], 0, "Each fused op against its reference"),  # -OO strips the docstrings
])
def test_module_entry_point_arguments(tmp_path, flags, args, code, text):
    # From tmp_path: `-m` puts the working folder first on sys.path, and the source tree's dcvsm_ext has no build.
    run = subprocess.run([sys.executable, *flags, "-m", "dcvsm_ext", *args], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == code, run.stderr
    assert text in run.stdout + run.stderr
