"""The exported ONNX file in onnxruntime (CPU) beside PyTorch eager, at 384x1248 with the shipped weights.

    pytest benchmarks/bench_export.py --benchmark-columns=min,median,max

Needs `pip install "dcvsmnet[onnx]"`. The export (about 20 s) happens once; each case then times one
forward on the same normalised inputs and checks the output against PyTorch's after timing.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import dcvsmnet

HEIGHT, WIDTH = 384, 1248


@functools.cache
def _inputs():
    g = torch.Generator().manual_seed(0)
    return torch.randn(1, 3, HEIGHT, WIDTH, generator=g), torch.randn(1, 3, HEIGHT, WIDTH, generator=g)


@functools.cache
def _model():
    return dcvsmnet.load_pretrained() if dcvsmnet.has_pretrained() else dcvsmnet.DCVSMNet().eval()


@functools.cache
def _expected():
    with torch.inference_mode():
        return _model()(*_inputs()).numpy()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    ort = pytest.importorskip("onnxruntime")
    path = tmp_path_factory.mktemp("onnx") / "dcvsmnet.onnx"
    dcvsmnet.export_onnx(_model(), path, HEIGHT, WIDTH)
    options = ort.SessionOptions()
    options.intra_op_num_threads = torch.get_num_threads()  # the same threads as PyTorch
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("runtime", ["pytorch", "onnxruntime"])
def test_forward_384x1248_cpu(benchmark, request, runtime):
    benchmark.group = f"DCVSMNet {HEIGHT}x{WIDTH} cpu: exported ONNX vs PyTorch eager"
    left, right = _inputs()
    if runtime == "pytorch":
        def forward():
            with torch.inference_mode():
                return _model()(left, right).numpy()
    else:
        ort_session = request.getfixturevalue("session")
        feeds = {"left": left.numpy(), "right": right.numpy()}

        def forward():
            return ort_session.run(None, feeds)[0]

    out = benchmark.pedantic(forward, rounds=3, warmup_rounds=1, iterations=1)
    difference = np.abs(out - _expected())
    benchmark.extra_info.update(runtime=runtime, threads=torch.get_num_threads(),
                                weights="shipped" if dcvsmnet.has_pretrained() else "random",
                                max_abs_diff=float(difference.max()),
                                frac_within_1e_3=float((difference <= 1e-3).mean()))
    assert out.shape == (1, HEIGHT, WIDTH)
    assert (difference <= 1e-3).mean() > 0.999, difference.max()
