"""The CUDA kernels on shapes that stress their tiling, against the CPU kernels and the references.

tests/test_ops.py runs its parity, gradcheck, opcheck and compile tests on CUDA too (random shapes up to
40 x 40); this file adds what is particular to the GPU: W < D, W = 1, widths over one 128-column tile
and not a multiple of 4, more than 16 channels per group, more than 64 disparities, k > 8, large B,
float16 and bfloat16, the KITTI working size, every output element written, bitwise-deterministic
backward, streams, CUDA graphs and the device checks. Every test here needs a GPU and the CUDA kernels.
"""

import functools

import pytest
import torch

import dcvsm_ext
from dcvsm_ext import reference
from dcvsm_ext.testing import KITTI_SHAPES, OPS, make_inputs

from test_ops import TOLERANCE, as_tuple, assert_matches, forward_and_grads, raw_calls, upcast

CUDA_OK = torch.cuda.is_available() and dcvsm_ext.has_cuda()
pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not CUDA_OK, reason="needs a CUDA build and GPU")]

VOLUME_SHAPES = [
    dict(b=1, c=4, g=2, d=9, h=2, w=5),  # D > W
    dict(b=2, c=6, g=3, d=7, h=3, w=1),  # W = 1
    dict(b=1, c=8, g=1, d=70, h=2, w=150),  # two disparity blocks (64 + 6), two column tiles
    dict(b=1, c=40, g=2, d=20, h=2, w=261),  # 20 channels a group: two channel chunks; W % 4 != 0
    dict(b=64, c=4, g=4, d=3, h=2, w=12),  # large B, one channel a group
    dict(b=1, c=12, g=1, d=48, h=3, w=312),  # a KITTI row
]
SHAPES = {
    "gwc_volume": VOLUME_SHAPES,
    "gwc_subtract_volume": VOLUME_SHAPES,
    "norm_correlation_volume": [dict(s, g=1) for s in VOLUME_SHAPES],
    "concat_volume": [dict(s, g=1) for s in VOLUME_SHAPES],
    "topk_regression": [
        dict(b=1, d=9, h=1, w=1, k=9),  # k > 8: the selection path
        dict(b=2, d=20, h=3, w=7, k=12),
        dict(b=64, d=3, h=2, w=5, k=2),
        dict(b=1, d=48, h=3, w=312, k=2),
        dict(b=1, d=1, h=2, w=3, k=1),
    ],
    "context_upsample": [
        dict(b=1, h=1, w=1),
        dict(b=64, h=2, w=3),
        dict(b=2, h=5, w=33),  # two 32-parent tiles
        dict(b=1, h=3, w=78),
    ],
}
CASES = [(op, shape) for op in OPS for shape in SHAPES[op]]
CASE_IDS = [f"{op}-" + "-".join(f"{k}{v}" for k, v in shape.items()) for op, shape in CASES]

# float16 / bfloat16 inputs against the float64 reference on the same (rounded) inputs, relative to
# max(1, max |expected|): about 4 and 8 roundings of the output's precision.
HALF_TOLERANCE = {torch.float16: 4e-3, torch.bfloat16: 3e-2}


def call(op, args, differentiable, grad_out):
    return forward_and_grads(getattr(dcvsm_ext, op), args, differentiable, grad_out)


def random_like_output(op, args, dtype, seed):
    shape = getattr(dcvsm_ext, op)(*args).shape
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("contiguous", [True, False], ids=["contiguous", "strided"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("op,shape", CASES, ids=CASE_IDS)
def test_matches_cpu_kernel_and_reference(op, shape, dtype, contiguous):
    args, differentiable = make_inputs(op, shape, dtype, "cuda", seed=11, contiguous=contiguous)
    grad_out = random_like_output(op, args, dtype, seed=12)
    out, grads = call(op, args, differentiable, grad_out.cuda())
    cpu_args = [a.cpu() if torch.is_tensor(a) else a for a in args]
    cpu_out, cpu_grads = call(op, cpu_args, differentiable, grad_out)
    ref_out, ref_grads = forward_and_grads(getattr(reference, op), upcast(cpu_args), differentiable, grad_out.double())
    tol = TOLERANCE[dtype]
    assert_matches(out.cpu(), cpu_out, tol, f"{op} {dtype} forward vs CPU kernel")
    assert_matches(out.cpu().double(), ref_out, tol, f"{op} {dtype} forward vs reference")
    for i, g, c, r in zip(differentiable, grads, cpu_grads, ref_grads):
        assert_matches(g.cpu(), c, tol, f"{op} {dtype} grad of argument {i} vs CPU kernel")
        assert_matches(g.cpu().double(), r, tol, f"{op} {dtype} grad of argument {i} vs reference")


@pytest.mark.parametrize("op,shape", [c for c in CASES if c[0] == "topk_regression"],
                         ids=[i for c, i in zip(CASES, CASE_IDS) if c[0] == "topk_regression"])
def test_topk_extra_outputs_match_cpu_kernel(op, shape):
    (cost, k), _ = make_inputs(op, shape, torch.float64, "cuda", seed=13)
    disparity, indices, probs = torch.ops.dcvsm_ext.topk_regression(cost, k)
    cpu_disparity, cpu_indices, cpu_probs = torch.ops.dcvsm_ext.topk_regression(cost.cpu(), k)
    assert torch.equal(indices.cpu(), cpu_indices)
    assert_matches(probs.cpu(), cpu_probs, 1e-12, "probs")
    assert_matches(disparity.cpu(), cpu_disparity, 1e-12, "disparity")


@pytest.mark.parametrize("k", [1, 3, 9])
def test_topk_prefers_smaller_disparity_at_ties(k):
    cost = torch.zeros(2, 12, 3, 5, dtype=torch.float32, device="cuda")
    cost[:, [2, 5, 7, 8, 11]] = 1.0  # five equal maxima, then ties at 0
    _, indices, _ = torch.ops.dcvsm_ext.topk_regression(cost, k)
    expected = [2, 5, 7, 8, 11, 0, 1, 3, 4][:k]
    assert indices[:, :, 1, 2].tolist() == [expected, expected]


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["f16", "bf16"])
@pytest.mark.parametrize("op", [op for op in OPS if op != "norm_correlation_volume"])
def test_half_precision_forward_is_summed_in_float32_and_rounded_once(op, dtype):
    """Element by element, within one rounding of the exact result on the same 16-bit inputs (plus
    float32's own summation error): a kernel summing in 16 bits is several roundings off and fails
    here, while the relative-to-the-maximum bound below lets it pass. (norm_correlation_volume
    stores its normalised features in the input dtype first, as the reference does in that dtype.)"""
    args, _ = make_inputs(op, KITTI_SHAPES[op], dtype, "cuda", seed=16)
    out = getattr(dcvsm_ext, op)(*args).double()
    exact = getattr(reference, op)(*upcast(args))
    bound = torch.finfo(dtype).eps * exact.abs() + 1e-5 * max(1.0, exact.abs().max().item())
    excess = (out - exact).abs() - bound
    beyond = int((excess > 0).sum())
    assert beyond == 0, f"{op}: {beyond} elements beyond one rounding, worst {excess.max():.3g}"


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["f16", "bf16"])
@pytest.mark.parametrize("op", OPS)
def test_half_precision_against_reference(op, dtype):
    for shape in (SHAPES[op][0], KITTI_SHAPES[op]):
        args, differentiable = make_inputs(op, shape, dtype, "cuda", seed=14)
        grad_out = random_like_output(op, args, dtype, seed=15).cuda()
        out, grads = call(op, args, differentiable, grad_out)
        ref_out, ref_grads = forward_and_grads(getattr(reference, op), upcast(args), differentiable, grad_out.double())
        tol = HALF_TOLERANCE[dtype]
        assert out.dtype == dtype and all(g.dtype == dtype for g in grads)
        assert_matches(out.double(), ref_out, tol, f"{op} {dtype} forward {shape}")
        for i, g, r in zip(differentiable, grads, ref_grads):
            assert_matches(g.double(), r, tol, f"{op} {dtype} grad of argument {i} {shape}")


@pytest.mark.parametrize("op", OPS)
def test_kitti_size_matches_cpu_kernel(op):
    args, differentiable = make_inputs(op, KITTI_SHAPES[op], torch.float32, "cuda", seed=16)
    grad_out = random_like_output(op, args, torch.float32, seed=17)
    out, grads = call(op, args, differentiable, grad_out.cuda())
    cpu_out, cpu_grads = call(op, [a.cpu() if torch.is_tensor(a) else a for a in args], differentiable, grad_out)
    assert_matches(out.cpu(), cpu_out, 1e-5, f"{op} forward")
    for i, g, c in zip(differentiable, grads, cpu_grads):
        assert_matches(g.cpu(), c, 1e-5, f"{op} grad of argument {i}")


def poisoned(thunk):
    """Runs thunk once for its output sizes, fills freed blocks of those sizes with NaN (or -1 for
    integers), then runs it again: the caching allocator hands the poisoned blocks back, so an element
    the kernel does not write keeps the poison."""
    sizes = [(t.shape, t.dtype) for t in as_tuple(thunk())]
    poison = [torch.full(s, -1 if not d.is_floating_point else float("nan"), dtype=d, device="cuda") for s, d in sizes]
    del poison
    return thunk()


@pytest.mark.parametrize("op,shape", CASES, ids=CASE_IDS)
def test_every_output_element_is_written(op, shape):
    args, _ = make_inputs(op, shape, torch.float32, "cuda", seed=18)
    forward, backward = raw_calls(op, args)
    out = poisoned(forward)
    for t in as_tuple(out):
        assert not (t.isnan().any() if t.is_floating_point() else (t < 0).any()), f"{op}: unwritten forward output"
    grad = torch.randn_like(as_tuple(out)[0])
    for t in as_tuple(poisoned(lambda: backward(out, grad))):
        assert not t.isnan().any(), f"{op}: unwritten gradient"


@pytest.mark.parametrize("op", OPS)
def test_backward_is_deterministic(op):
    args, differentiable = make_inputs(op, KITTI_SHAPES[op], torch.float32, "cuda", seed=19)
    grad_out = random_like_output(op, args, torch.float32, seed=20).cuda()
    first = call(op, args, differentiable, grad_out)[1]
    second = call(op, args, differentiable, grad_out)[1]
    for a, b in zip(first, second):
        assert torch.equal(a, b)


GRADCHECK_SHAPES = {
    "gwc_volume": [dict(b=1, c=2, g=1, d=6, h=1, w=4), dict(b=2, c=4, g=2, d=3, h=1, w=1)],
    "gwc_subtract_volume": [dict(b=1, c=2, g=1, d=6, h=1, w=4), dict(b=2, c=4, g=2, d=3, h=1, w=1)],
    "norm_correlation_volume": [dict(b=1, c=3, d=6, h=1, w=4), dict(b=2, c=1, d=3, h=1, w=1)],
    "concat_volume": [dict(b=1, c=2, d=6, h=1, w=4), dict(b=2, c=1, d=3, h=1, w=1)],
    "topk_regression": [dict(b=1, d=10, h=1, w=2, k=9), dict(b=2, d=3, h=1, w=1, k=3)],
    "context_upsample": [dict(b=1, h=1, w=1), dict(b=1, h=2, w=2)],
}


@pytest.mark.parametrize("which", [0, 1])
@pytest.mark.parametrize("op", OPS)
def test_gradcheck_odd_shapes(op, which):
    args, differentiable = make_inputs(op, GRADCHECK_SHAPES[op][which], torch.float64, "cuda", seed=21)
    args = [a.requires_grad_(True) if i in differentiable else a for i, a in enumerate(args)]
    assert torch.autograd.gradcheck(getattr(dcvsm_ext, op), args, eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16], ids=["f32", "f16"])
@pytest.mark.parametrize("op", OPS)
def test_opcheck_odd_shapes(op, dtype):
    for shape in GRADCHECK_SHAPES[op]:
        args, differentiable = make_inputs(op, shape, dtype, "cuda", seed=22)
        args = [a.requires_grad_(True) if i in differentiable else a for i, a in enumerate(args)]
        torch.library.opcheck(getattr(torch.ops.dcvsm_ext, op).default, tuple(args))


@functools.cache
def compiled(op):
    return torch.compile(getattr(dcvsm_ext, op), fullgraph=True, dynamic=False)


@pytest.mark.parametrize("op", OPS)
def test_compile_matches_eager_in_bfloat16(op):
    args, differentiable = make_inputs(op, SHAPES[op][0], torch.bfloat16, "cuda", seed=23)
    eager, eager_grads = forward_and_grads(getattr(dcvsm_ext, op), args, differentiable)
    out, grads = forward_and_grads(compiled(op), args, differentiable)
    torch.testing.assert_close(out, eager, rtol=0, atol=0)
    for g, e in zip(grads, eager_grads):
        torch.testing.assert_close(g, e, rtol=0, atol=0)


@pytest.mark.parametrize("op", OPS)
def test_runs_on_the_current_stream_and_in_a_cuda_graph(op):
    args, _ = make_inputs(op, SHAPES[op][2], torch.float32, "cuda", seed=24)
    forward, _ = raw_calls(op, args)
    expected = as_tuple(forward())
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        on_stream = as_tuple(forward())
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = as_tuple(forward())
    graph.replay()
    torch.cuda.synchronize()
    for e, s, c in zip(expected, on_stream, captured):
        assert torch.equal(e, s) and torch.equal(e, c)


@pytest.mark.parametrize("op", OPS)
def test_empty_batch(op):
    shape = dict(SHAPES[op][0], b=0)
    args, differentiable = make_inputs(op, shape, torch.float32, "cuda", seed=25)
    out, grads = call(op, args, differentiable, None)
    cpu_out = getattr(dcvsm_ext, op)(*[a.cpu() if torch.is_tensor(a) else a for a in args])
    assert out.shape == cpu_out.shape and out.numel() == 0
    assert all(g.numel() == 0 for g in grads)


def test_zero_channels_are_refused_as_on_the_cpu():
    left = torch.empty(1, 0, 2, 5, device="cuda")
    for op in ("gwc_volume", "gwc_subtract_volume"):
        with pytest.raises(ValueError, match="at least one channel"):
            getattr(torch.ops.dcvsm_ext, op)(left, left, 3, 1)


def test_inputs_on_two_devices_raise():
    left = torch.randn(1, 4, 2, 5, device="cuda")
    with pytest.raises(ValueError, match="one device"):
        torch.ops.dcvsm_ext.gwc_volume(left, left.cpu(), 3, 2)
    with pytest.raises(ValueError, match="same device"):
        dcvsm_ext.gwc_volume(left, left.cpu(), 3, 2)


def test_a_cpu_only_build_refuses_cuda_tensors_with_a_clear_message(monkeypatch):
    """A CPU-only build on a GPU machine, simulated: every wrapper names the cause and the way out."""
    monkeypatch.setattr(dcvsm_ext.ops, "CUDA_BUILT", False)
    x = torch.randn(1, 4, 2, 5, device="cuda")
    calls = {op: make_inputs(op, SHAPES[op][0], torch.float32, "cuda", seed=27)[0] for op in OPS}
    calls["conv_epilogue"] = (x, torch.zeros(4, device="cuda"))
    calls["conv3x3_winograd"] = (x, torch.zeros(4, 4, 3, 3, device="cuda"), torch.zeros(4, device="cuda"))
    for op, args in calls.items():
        with pytest.raises(RuntimeError, match=r"built without CUDA kernels .* ops=\"reference\""):
            getattr(dcvsm_ext, op)(*args)


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two GPUs")
def test_runs_on_a_second_gpu():
    args, differentiable = make_inputs("gwc_volume", SHAPES["gwc_volume"][2], torch.float32, "cuda:1", seed=26)
    out, grads = call("gwc_volume", args, differentiable, None)
    expected, expected_grads = call("gwc_volume", [a.cpu() if torch.is_tensor(a) else a for a in args],
                                    differentiable, None)
    assert out.device == torch.device("cuda:1")
    assert_matches(out.cpu(), expected, 1e-5, "forward on cuda:1")
    for g, e in zip(grads, expected_grads):
        assert g.device == out.device
        assert_matches(g.cpu(), e, 1e-5, "gradient on cuda:1")
