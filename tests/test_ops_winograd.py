"""conv3x3_winograd (a 3x3 convolution by Winograd's F(4x4, 3x3), with conv_epilogue's bias, residual and
activation) against its reference, direct convolution: float64 to ~1e-12, float32 to the transforms'
rounding; tiles cut by the image edge, dilation, the layouts it takes and returns, threads, gradients,
opcheck, torch.compile, and its argument checks; on CUDA also IEEE float32 with the TF32 switches on, and
CUDA-graph capture."""

import pytest
import torch
from hypothesis import given, settings, strategies as st

import dcvsm_ext
from dcvsm_ext import reference

from conftest import devices

CUDA = devices()[1:]  # the "cuda" parameter, which skips itself without a GPU


def inputs(shape, out_channels, dtype, seed, residual=True, layout="contiguous", device="cpu"):
    b, c, h, w = shape
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, dtype=torch.float64, generator=gen)
    weight = torch.randn(out_channels, c, 3, 3, dtype=torch.float64, generator=gen) * (2 / (9 * c)) ** 0.5
    bias = torch.randn(out_channels, dtype=torch.float64, generator=gen)
    res = torch.randn(b, out_channels, h, w, dtype=torch.float64, generator=gen) if residual else None
    x, weight, bias = x.to(dtype), weight.to(dtype), bias.to(dtype)
    res = None if res is None else res.to(dtype)
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    elif layout == "strided":  # every other column of a wider tensor: neither layout
        x = torch.cat((x, x), dim=-1)[..., ::2]
    return tuple(None if t is None else t.to(device) for t in (x, weight, bias, res))


@st.composite
def cases(draw):
    shape = [draw(st.integers(1, 2)), draw(st.integers(1, 9)), draw(st.integers(1, 13)), draw(st.integers(1, 13))]
    return (shape, draw(st.integers(1, 9)), draw(st.sampled_from([1, 2, 3])),
            draw(st.sampled_from(["contiguous", "channels_last", "strided"])), draw(st.sampled_from([None, 0.0, 0.1])),
            draw(st.booleans()), draw(st.integers(0, 2**31 - 1)))


@pytest.mark.parametrize("device", devices())
@settings(max_examples=80, deadline=None, database=None)
@given(case=cases())
def test_matches_direct_convolution(device, case):
    """Any size (tiles cut by the edges, images smaller than a tile), dilation 1-3, any layout."""
    shape, out_channels, dilation, layout, slope, with_residual, seed = case
    x, weight, bias, residual = inputs(shape, out_channels, torch.float64, seed, with_residual, layout, device)
    out = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, slope, dilation)
    expected = reference.conv3x3_winograd(x, weight, bias, residual, slope, dilation)
    assert out.shape == expected.shape and out.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


LAYERS = [(32, 32, (37, 61), 1), (64, 64, (24, 78), 1), (128, 128, (24, 78), 2), (320, 128, (12, 40), 1)]


def float32_relative_error(channels, out_channels, size, dilation, device):
    x, weight, bias, residual = inputs((2, channels, *size), out_channels, torch.float64, channels, device=device)
    expected = reference.conv3x3_winograd(x, weight, bias, residual, 0.01, dilation)
    out = dcvsm_ext.conv3x3_winograd(x.float(), weight.float(), bias.float(), residual.float(), 0.01, dilation)
    return ((out.double() - expected).abs().max() / expected.abs().max()).item()


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("channels, out_channels, size, dilation", LAYERS)
def test_float32_error_is_the_transforms_rounding(channels, out_channels, size, dilation, device):
    """The feature extractor's layer shapes, against float64: the transforms scale values by up to ~100,
    so float32 results are a few ulps of that further off than direct convolution's (measured: a
    relative error of 4-7e-6 against oneDNN's 0.5-1.2e-6 on an AVX2 EPYC)."""
    relative = float32_relative_error(channels, out_channels, size, dilation, device)
    assert relative < 2e-5, relative


@pytest.mark.parametrize("device", CUDA)
@pytest.mark.parametrize("blas", ["cublas", "cublaslt"])
def test_cuda_products_stay_ieee_with_tf32_on(device, blas):
    """With TF32 allowed for matmuls and convolutions the op's products still run in IEEE float32 (TF32
    would be ~1e-3 relative off here), whichever BLAS library PyTorch prefers: cuBLASLt's batched GEMM
    reads the matmul precision by a path of its own, so it is tried too."""
    before = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
              torch.backends.cuda.preferred_blas_library())
    try:
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
        torch.backends.cuda.preferred_blas_library(blas)
        relative = float32_relative_error(*LAYERS[2], device)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before[:2]
        torch.backends.cuda.preferred_blas_library(before[2])
    assert relative < 2e-5, relative


@pytest.mark.parametrize("device", CUDA)
def test_cuda_graph_replays_the_op(device):
    x, weight, bias, residual = inputs((2, 8, 20, 30), 16, torch.float32, seed=8, device=device)
    eager = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.1, 2)
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):  # warm-up (cuBLAS's first call) off the capture
        dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.1, 2)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.1, 2)
    x.mul_(-1)
    graph.replay()
    # cuBLAS may pick another split of the sums inside a capture: rounding only.
    torch.testing.assert_close(out, dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.1, 2), rtol=1e-5, atol=1e-5)
    assert not torch.equal(out, eager)


def test_threads_split_the_tiles():
    """More tiles than one block (96) per thread, with several threads: the same numbers as one thread."""
    x, weight, bias, residual = inputs((2, 5, 50, 70), 6, torch.float32, seed=3, layout="channels_last")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.2, 1)
        torch.set_num_threads(3)
        assert torch.equal(dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.2, 1), single)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("device", devices())
def test_activation_edge_values(device):
    """ReLU gives 0 at -inf and keeps NaN, as conv_epilogue and torch do; the residual is added before it."""
    x = torch.zeros(1, 1, 4, 4, device=device)
    weight, bias = torch.zeros(3, 1, 3, 3, device=device), torch.zeros(3, device=device)
    residual = torch.tensor([-float("inf"), float("nan"), -2.0], device=device).view(1, 3, 1, 1).expand(1, 3, 4, 4)
    residual = residual.contiguous()
    relu = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.0)
    assert (relu[0, 0] == 0).all() and relu[0, 1].isnan().all() and (relu[0, 2] == 0).all()
    leaky = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.5)
    assert (leaky[0, 0] == -float("inf")).all() and leaky[0, 1].isnan().all() and (leaky[0, 2] == -1).all()
    torch.testing.assert_close(dcvsm_ext.conv3x3_winograd(x, weight, bias, residual), residual, rtol=0, atol=0,
                               equal_nan=True)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("slope", [None, 0.1])
@pytest.mark.parametrize("with_residual", [False, True])
def test_gradients(slope, with_residual, device):
    x, weight, bias, residual = inputs((1, 3, 6, 7), 2, torch.float64, seed=4, residual=with_residual, device=device)
    args = [t.requires_grad_() for t in (x, weight, bias)] + [residual.requires_grad_() if with_residual else None]
    assert torch.autograd.gradcheck(lambda *a: dcvsm_ext.conv3x3_winograd(*a, slope, 2), args)


@pytest.mark.parametrize("device", devices())
def test_opcheck_and_compile(device):
    x, weight, bias, residual = inputs((1, 4, 9, 10), 3, torch.float32, seed=5, device=device)
    torch.library.opcheck(torch.ops.dcvsm_ext.conv3x3_winograd.default, (x, weight, bias, residual, 0.1, 1))
    torch.library.opcheck(torch.ops.dcvsm_ext.conv3x3_winograd.default, (x.double(), weight.double(),
                                                                          bias.double(), None, None, 2))
    compiled = torch.compile(lambda *a: dcvsm_ext.conv3x3_winograd(*a, 0.1, 1), fullgraph=True, backend="eager")
    assert torch.equal(compiled(x, weight, bias, residual), dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.1))


x4, w4, b4, r4 = inputs((1, 4, 5, 6), 3, torch.float32, seed=6)


@pytest.mark.parametrize("args, error, match", [
    ((x4[0], w4, b4), ValueError, "x must be a 4-D tensor"),
    ((x4.int(), w4, b4), TypeError, "x must be a floating tensor"),
    ((x4, w4.double(), b4), TypeError, "x and weight must have the same dtype"),
    ((x4, w4[:, :2], b4), ValueError, r"weight must be \[K, C, 3, 3\] with C = x's 4 channels"),
    ((x4, torch.zeros(3, 4, 5, 5), b4), ValueError, r"weight must be \[K, C, 3, 3\]"),
    ((x4, w4, b4[:2]), ValueError, "bias must have one value per output channel"),
    ((x4, w4, b4, r4[:, :2]), ValueError, "residual must be shaped like the output"),
    ((x4, w4, b4, None, -0.1), ValueError, "negative_slope must be >= 0"),
    ((x4, w4, b4, None, 1e-50), ValueError, "negative_slope 1e-50 is outside float32's normal range"),
    ((x4, w4, b4, None, None, 0), ValueError, "dilation must be >= 1"),
    ((x4, w4, b4, None, None, 1.5), TypeError, "dilation must be an int"),
    ((x4.to("meta"), w4.to("meta"), b4.to("meta")), ValueError, "runs on the CPU and on CUDA devices"),
])
@pytest.mark.parametrize("impl", [dcvsm_ext, reference], ids=["ext", "reference"])
def test_bad_arguments_fail_clearly(impl, args, error, match):
    with pytest.raises(error, match=match):
        impl.conv3x3_winograd(*args)


def test_any_dilation_costs_the_tiles_of_the_image():
    """A dilation beyond the image reaches only padding: the op answers at once, as the reference, instead of
    tiling dilation**2 empty phases (or overflowing their count into an unwritten output)."""
    x, weight, bias, residual = inputs((1, 2, 8, 5), 3, torch.float64, seed=9)
    for dilation in (7, 8, 9, 10**5, 2**32, 2**62):
        expected = reference.conv3x3_winograd(x, weight, bias, residual, 0.1, min(dilation, 8))
        got = dcvsm_ext.conv3x3_winograd(x, weight, bias, residual, 0.1, dilation)
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    args = [t.clone().requires_grad_() for t in (x, weight, bias)]
    assert torch.autograd.gradcheck(lambda *a: dcvsm_ext.conv3x3_winograd(*a, None, None, 2**40), args)


def test_empty_images_have_empty_gradients():
    for shape, out_channels in [((1, 2, 0, 4), 3), ((1, 2, 4, 4), 0), ((0, 2, 4, 4), 3)]:
        x, weight, bias, _ = inputs(shape, out_channels, torch.float64, seed=10, residual=False)
        args = [t.requires_grad_() for t in (x, weight, bias)]
        out = dcvsm_ext.conv3x3_winograd(*args)
        grads = torch.autograd.grad(out.sum(), args)
        assert [g.shape for g in grads] == [a.shape for a in args] and all((g == 0).all() for g in grads)


def test_relu_gradient_at_nan_is_torchs():
    """ReLU passes the gradient at a NaN output (torch.relu's rule), LeakyReLU scales it (torch's)."""
    x = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
    weight, bias = torch.zeros(2, 1, 3, 3, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    residual = torch.tensor([float("nan"), -1.0], dtype=torch.float64).view(1, 2, 1, 1).expand(1, 2, 4, 4).contiguous()
    for slope in (0.0, 0.5):
        for impl in (dcvsm_ext, reference):
            r = residual.clone().requires_grad_()
            (grad,) = torch.autograd.grad(impl.conv3x3_winograd(x, weight, bias, r, slope).sum(), r)
            assert (grad[0, 0] == (1.0 if slope == 0 else slope)).all(), (impl, slope)
            r = residual.clone().requires_grad_()
            out = impl.conv_epilogue(r, torch.zeros(2, dtype=torch.float64), None, slope)
            (grad,) = torch.autograd.grad(out.sum(), r)
            assert (grad[0, 0] == (1.0 if slope == 0 else slope)).all(), (impl, slope)


def test_raw_op_checks_its_arguments():
    """The C++ op checks too, so a direct call can never read out of bounds."""
    with pytest.raises(ValueError, match="weight must be"):
        torch.ops.dcvsm_ext.conv3x3_winograd(x4, w4[:, :2], b4, None, None, 1)
    with pytest.raises(ValueError, match="residual must be"):
        torch.ops.dcvsm_ext.conv3x3_winograd(x4, w4, b4, r4[:, :, :2], None, 1)
    with pytest.raises(ValueError, match="dilation must be >= 1"):
        torch.ops.dcvsm_ext.conv3x3_winograd(x4, w4, b4, None, None, 0)


@pytest.mark.parametrize("device", CUDA)
@pytest.mark.parametrize("impl", [dcvsm_ext, reference], ids=["ext", "reference"])
def test_bad_arguments_fail_clearly_on_cuda(impl, device):
    x, w, b = (t.to(device) for t in (x4, w4, b4))
    with pytest.raises(TypeError, match="takes float32 or float64"):
        impl.conv3x3_winograd(x.half(), w.half(), b.half())
    with pytest.raises(ValueError, match="x and weight must be on the same device"):
        impl.conv3x3_winograd(x, w.cpu(), b)
    with pytest.raises(ValueError, match="inputs must be on one device"):
        torch.ops.dcvsm_ext.conv3x3_winograd(x, w, b.cpu(), None, None, 1)
