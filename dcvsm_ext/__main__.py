"""`python -m dcvsm_ext`: each fused op against its reference at the KITTI working size, on this machine.

A quick look (median of a few calls, forward only); benchmarks/ holds the measured comparison.
"""

import argparse
import time

import torch

import dcvsm_ext
from dcvsm_ext.testing import KITTI_SHAPES, OPS, make_inputs

_DESCRIPTION = "Each fused op against its reference at the KITTI working size, on this machine."  # also under -OO


def median_ms(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2] * 1e3


def main():
    parser = argparse.ArgumentParser(prog="python -m dcvsm_ext", description=_DESCRIPTION)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per op (>= 1; default 3)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    print(f"dcvsm_ext on {torch.get_num_threads()} CPU threads, torch {torch.__version__}, "
          f"CUDA kernels: {dcvsm_ext.has_cuda()}")
    print(f"{'op':<25}{'shape':<42}{'reference ms':>13}{'fused ms':>10}{'speedup':>9}  max |diff|")
    with torch.no_grad():
        for op in OPS:
            inputs, _ = make_inputs(op, KITTI_SHAPES[op], torch.float32)
            ref = median_ms(lambda: getattr(dcvsm_ext.reference, op)(*inputs), args.repeats)
            ext = median_ms(lambda: getattr(dcvsm_ext, op)(*inputs), args.repeats)
            diff = (getattr(dcvsm_ext, op)(*inputs) - getattr(dcvsm_ext.reference, op)(*inputs)).abs().max().item()
            shape = " ".join(f"{k}={v}" for k, v in KITTI_SHAPES[op].items())
            print(f"{op:<25}{shape:<42}{ref:>13.1f}{ext:>10.1f}{ref / ext:>8.1f}x  {diff:.1e}")


if __name__ == "__main__":
    main()
