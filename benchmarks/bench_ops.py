"""Each op at the KITTI working size (B=1, 384x1248 input: 96x312 features, 48 disparities), forward
and forward+backward, three implementations side by side in one run: the reference loop
(`dcvsm_ext.reference`, the authors' formulation), the best pure-PyTorch formulation we could write
(`torch_formulations.py`) and the fused op (`dcvsm_ext`). Each result, and each gradient, is checked
after timing against the float64 reference.

    pytest benchmarks/bench_ops.py --benchmark-json=ops.json && python benchmarks/speedup_table.py ops.json
"""

import functools

import pytest
import torch

import dcvsm_ext
import torch_formulations
from conftest import devices, synchronized
from dcvsm_ext.testing import KITTI_SHAPES, OPS, make_inputs

IMPLS = {"reference": dcvsm_ext.reference, "torch": torch_formulations, "ext": dcvsm_ext}


@functools.cache
def inputs(op, device):
    return make_inputs(op, KITTI_SHAPES[op], torch.float32, device, seed=0)


@functools.cache
def expected(op, device):
    args, _ = inputs(op, device)
    return getattr(dcvsm_ext.reference, op)(*[a.double() if torch.is_tensor(a) else a for a in args]).float()


@functools.cache
def expected_grads(op, device):
    """The float64 reference's gradients for a grad_output of ones."""
    args, differentiable = inputs(op, device)
    args = [a.double().requires_grad_(i in differentiable) if torch.is_tensor(a) else a for i, a in enumerate(args)]
    out = getattr(dcvsm_ext.reference, op)(*args)
    return [g.float() for g in torch.autograd.grad(out, [args[i] for i in differentiable], torch.ones_like(out))]


def check(out, want, what):
    error = (out.detach() - want).abs().max().item()
    assert error <= 1e-4 * max(1.0, want.abs().max().item()), f"{what}: max error {error}"


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("op", OPS)
def test_forward(benchmark, rounds, op, device, impl):
    benchmark.group = f"{op} forward {device}"
    args, _ = inputs(op, device)
    fn = getattr(IMPLS[impl], op)
    with torch.no_grad():
        out = benchmark.pedantic(synchronized(lambda: fn(*args), device), rounds=rounds, warmup_rounds=1)
    check(out, expected(op, device), op)


@pytest.mark.parametrize("impl", list(IMPLS))
@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("op", OPS)
def test_forward_backward(benchmark, rounds, op, device, impl):
    benchmark.group = f"{op} forward+backward {device}"
    args, differentiable = inputs(op, device)
    args = [a.detach().requires_grad_(True) if i in differentiable else a for i, a in enumerate(args)]
    fn = getattr(IMPLS[impl], op)
    grad_out = torch.ones_like(fn(*args))

    def step():
        out = fn(*args)
        grads = torch.autograd.grad(out, [args[i] for i in differentiable], grad_out)
        return out, grads

    out, grads = benchmark.pedantic(synchronized(step, device), rounds=rounds, warmup_rounds=1)
    check(out, expected(op, device), op)
    for i, grad, want in zip(differentiable, grads, expected_grads(op, device)):
        check(grad, want, f"{op} gradient of argument {i}")


@pytest.mark.parametrize("memory", ["fresh", "touched"])
def test_first_touch_cpu(benchmark, rounds, memory):
    """Why the CPU ops ask for huge pages for large outputs (csrc/cpu/cpu_utils.h): filling a fresh
    float32 tensor of the gwc volume's size (its pages faulted in 4 KiB at a time) against filling one
    already touched. Compare with gwc_volume's own forward in the same run."""
    s = KITTI_SHAPES["gwc_volume"]
    numel = s["b"] * s["g"] * s["d"] * s["h"] * s["w"]
    benchmark.group = f"first touch of {numel * 4 / 1e6:.0f} MB cpu"
    touched = torch.zeros(numel)
    fill = (lambda: torch.empty(numel).fill_(1)) if memory == "fresh" else (lambda: touched.fill_(1))
    out = benchmark.pedantic(fill, rounds=rounds, warmup_rounds=1)
    assert out.numel() == numel and out[-1].item() == 1
