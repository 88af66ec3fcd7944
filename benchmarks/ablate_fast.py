"""What each rewrite of the fast path buys on this GPU: the fast path with all of them, then with
each one left out in turn, then with all of them again (drift), in one process, batch 1, 192
disparities, the shipped weights, random images, for float32 and bfloat16 at PyTorch's default
precision settings and float32 with TF32 off ("fp32-ieee"); each rewrite is left out only in the
precisions where it changes the model. Medians of synchronised calls after a warm-up (which captures
the CUDA graph). A rewrite that does not pay on a card shows here first; the disparity differences to
the all-rewrites model are rounding. (`_use_winograd_on_cuda` and `_unroll_depths_on_cuda` take effect
unless DCVSM_CUDA_WINOGRAD=0.)

    python benchmarks/ablate_fast.py --out DIR [--rounds 30] [--height 384 --width 1248] [--device cuda]

Writes DIR/ablate_fast.md (a table) and DIR/ablate_fast.json. The rewrites are the functions of
`dcvsmnet.fast` named in REWRITES; leaving one out replaces it by a no-op while the model is built.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import sys
from unittest import mock

import torch

from dcvsmnet import fast, load_pretrained
from dcvsmnet.io import atomic_output
from latency_vs_resolution import PRECISIONS, median_ms, precision  # beside this file

# name of the function in dcvsmnet.fast -> (its no-op, the precisions in which it changes the model)
REWRITES = {
    "_rewrite_transposed_convolutions": (lambda net: None, {"fp32", "bf16", "fp32-ieee"}),
    "_keep_in_float32": (lambda net: [], {"bf16"}),
    "_use_winograd_on_cuda": (lambda net: None, {"fp32-ieee"}),
    "_unroll_depths_on_cuda": (lambda net: None, {"fp32-ieee"}),
    "_pack_widths": (lambda net: None, {"fp32", "bf16", "fp32-ieee"}),
}
MEASURED = ("fp32", "bf16", "fp32-ieee")  # names of latency_vs_resolution.PRECISIONS


def measure(height: int, width: int, rounds: int, device: torch.device) -> list[dict]:
    torch.manual_seed(0)
    model = load_pretrained(device=device)
    left, right = (torch.randn(1, 3, height, width, device=device) for _ in range(2))
    rows = []
    for dtype_name in MEASURED:
        dtype, settings = PRECISIONS[dtype_name]
        if not fast.bfloat16_supported(device) and dtype == torch.bfloat16:
            print(f"{device}: no bfloat16 convolutions, no bf16 rows", file=sys.stderr)
            continue
        baseline = None
        left_outs = [name for name, (_, used) in REWRITES.items() if dtype_name in used]
        for left_out in (None, *left_outs, None):
            patch = mock.patch.object(fast, left_out, REWRITES[left_out][0]) if left_out else contextlib.nullcontext()
            with patch:
                model_fast = fast.optimize_for_inference(model, dtype=dtype)
            with torch.inference_mode(), precision(settings):
                ms = median_ms(lambda: model_fast(left, right), rounds, warmup=5, device=device)
                out = model_fast(left, right)
            baseline = out if baseline is None else baseline
            diff = (out - baseline).abs()
            rows.append({"dtype": dtype_name, "left_out": left_out or "(none)", "median_ms": ms,
                         "max_abs_diff_vs_all": diff.max().item(),
                         "frac_over_1px_vs_all": (diff > 1).float().mean().item()})
            print(f"{dtype_name} without {left_out}: {ms:.3f} ms", file=sys.stderr, flush=True)
            del model_fast
    return rows


def markdown(rows: list[dict], header: str) -> str:
    lines = [header, "", "| dtype | left out | median (ms) | vs all rewrites | max abs diff vs all (px) "
             "| share > 1 px |", "|---|---|---:|---:|---:|---:|"]
    for row in rows:
        all_on = next(r for r in rows if r["dtype"] == row["dtype"] and r["left_out"] == "(none)")
        lines.append(f"| {row['dtype']} | {row['left_out']} | {row['median_ms']:.3f} | "
                     f"{row['median_ms'] / all_on['median_ms']:.2f}x | {row['max_abs_diff_vs_all']:.3g} | "
                     f"{100 * row['frac_over_1px_vs_all']:.3f} % |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--width", type=int, default=1248)
    parser.add_argument("--device", default="cuda", help="cuda (what it is for) or cpu (a smoke run)")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("no CUDA device")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = measure(args.height, args.width, args.rounds, device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    header = (f"{card}, torch {torch.__version__}, {args.height}x{args.width}, batch 1, "
              f"192 disparities, shipped weights (fp32-ieee: TF32 off, else default precision); "
              f"medians of {args.rounds} synchronised calls")
    with atomic_output(args.out / "ablate_fast.json") as f:
        f.write(json.dumps({"header": header, "rows": rows}, indent=1).encode())
    table = markdown(rows, header)
    with atomic_output(args.out / "ablate_fast.md") as f:
        f.write(table.encode())
    print(table)


if __name__ == "__main__":
    main()
