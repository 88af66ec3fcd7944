"""How fast the network could run if every convolution ran at this machine's matrix-multiply rate.

    python benchmarks/arithmetic_floor.py [--device cuda] [--height 384 --width 1248] [--json FILE]

Counts the network's FLOPs (torch.utils.flop_counter, one eval forward of the authors' network, batch
1, 192 disparities) per part, measures the rate of a 4096^3 matrix multiply on the device (float32;
on CUDA also TF32; bfloat16), and prints each part's time at those rates. This is a floor for direct
convolution, which does that many multiply-adds: only an algorithm that does fewer (Winograd, FFT)
can go under it. Set against the reference path's time from benchmarks/bench_fast.py, it says what
share of the machine's rate a speed-up target asks of the convolutions.
"""

from __future__ import annotations

import argparse
import functools
import json

import torch
from dcvsmnet import DCVSMNet, bfloat16_supported
from dcvsmnet.io import atomic_output
from latency_vs_resolution import median_ms  # beside this file
from torch.utils.flop_counter import FlopCounterMode

GEMM_SIZE = 4096


def flops_by_part(height: int, width: int, device: torch.device) -> dict[str, int]:
    """FLOPs of one forward (convolutions and matrix products; the cost volumes' element-wise
    products are not counted), keyed by the network's top-level parts and "total"."""
    model = DCVSMNet(ops="reference").eval().to(device)
    left, right = (torch.randn(1, 3, height, width, device=device) for _ in range(2))
    with torch.no_grad(), FlopCounterMode(display=False, depth=2) as counter:
        model(left, right)
    counts = counter.get_flop_counts()

    def flops(*names: str) -> int:
        return sum(sum(counts.get(f"DCVSMNet.{name}", {}).values()) for name in names)

    return {"features": flops("features"),
            "cost branches": flops(*(f"branches.{i}" for i in range(len(model.branches)))),
            "cost_agg": flops("cost_agg"), "context": flops("context"), "total": counter.get_total_flops()}


def gemm_rates(device: torch.device) -> dict[str, float]:
    """FLOP/s of a square matrix multiply in each precision the device runs fast."""
    precisions = {"fp32": (torch.float32, False), "bf16": (torch.bfloat16, False)}
    if not bfloat16_supported(device):  # an AVX2-only CPU: PyTorch's fallback bf16 matmul is very slow
        del precisions["bf16"]
    if device.type == "cuda":
        precisions["tf32"] = (torch.float32, True)
    rates = {}
    saved = torch.backends.cuda.matmul.allow_tf32
    try:
        for name, (dtype, tf32) in precisions.items():
            torch.backends.cuda.matmul.allow_tf32 = tf32
            a, b = (torch.randn(GEMM_SIZE, GEMM_SIZE, device=device, dtype=dtype) for _ in range(2))
            ms = median_ms(functools.partial(torch.matmul, a, b), rounds=10, warmup=3, device=device)
            rates[name] = 2 * GEMM_SIZE**3 / (ms / 1e3)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = saved
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--width", type=int, default=1248)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"

    flops = flops_by_part(args.height, args.width, device)
    rates = gemm_rates(device)
    print(f"{args.height}x{args.width}, batch 1, 192 disparities; {name}; torch {torch.__version__}")
    print("matrix-multiply rate: " + ", ".join(f"{k} {v / 1e12:.2f} TFLOP/s" for k, v in rates.items()))
    print("| part | GFLOP | " + " | ".join(f"at the {k} rate (ms)" for k in rates) + " |")
    print("|---|---:|" + "---:|" * len(rates))
    for part, count in flops.items():
        print(f"| {part} | {count / 1e9:.1f} | " + " | ".join(f"{count / r * 1e3:.2f}" for r in rates.values()) + " |")
    if args.json:
        with atomic_output(args.json) as f:
            f.write(json.dumps({"device": name, "size": [args.height, args.width], "flops": flops,
                                "gemm_flop_per_s": rates}, indent=1).encode())


if __name__ == "__main__":
    main()
