"""Latency against image size: the reference network (`ops="reference"`, eager) and the fast path
(`optimize_for_inference`, float32 and bfloat16), batch 1, 192 disparities, eval, PyTorch's default
precision settings. Medians of synchronised calls after a warm-up (which captures the fast path's
CUDA graph of each size). Writes a markdown table, the figures as JSON and a PNG plot.

    python benchmarks/latency_vs_resolution.py --out DIR [--rounds 10] [--device cuda] [--sizes 256x512,...]

Files: DIR/latency_vs_resolution.{md,json,png}. The plot uses matplotlib when it is installed, else
OpenCV.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import statistics
import sys
import time

import torch

from dcvsmnet import DCVSMNet
from dcvsmnet.fast import bfloat16_supported, optimize_for_inference
from dcvsmnet.io import atomic_output

SIZES = ((256, 512), (384, 1248), (544, 960), (736, 1280))
IMPLS = {"reference": None, "fast-fp32": torch.float32, "fast-bf16": torch.bfloat16}
NAME = "latency_vs_resolution"


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size is HEIGHTxWIDTH, got {text!r}") from None
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise argparse.ArgumentTypeError(f"height and width must be positive multiples of 32, got {text!r}")
    return h, w


# The fast path's precisions as the benchmarks name them: name -> (dtype, settings for `precision`);
# "fp32-ieee" is float32 with TF32 off (convolutions and matmuls).
PRECISIONS = {"fp32": (torch.float32, "default"), "fp32-ieee": (torch.float32, "tf32-off"),
              "bf16": (torch.bfloat16, "default"), "fp16": (torch.float16, "default")}


@contextlib.contextmanager
def precision(name: str):
    """PyTorch's default float32 settings ("default": TF32 on for cuDNN's convolutions, off for matmuls),
    or "tf32-off": off for both."""
    if name not in ("default", "tf32-off"):
        raise ValueError(f"precision must be 'default' or 'tf32-off', got {name!r}")
    before = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = name == "default", False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = before


def median_ms(fn, rounds: int, warmup: int, device: torch.device) -> float:
    """Median wall time of fn() in ms, the device synchronised after each call."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    for i in range(warmup + rounds):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        if i >= warmup:
            times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def measure(sizes, rounds: int, device: torch.device) -> list[dict]:
    torch.manual_seed(0)
    reference = DCVSMNet(ops="reference").eval().to(device)
    impls = {n: d for n, d in IMPLS.items() if d != torch.bfloat16 or bfloat16_supported(device)}
    models = {name: reference if dtype is None else optimize_for_inference(reference, dtype=dtype,
                                                                           max_graphs=len(sizes))
              for name, dtype in impls.items()}
    rows = []
    for h, w in sizes:
        g = torch.Generator().manual_seed(h * w)
        left, right = (torch.randn(1, 3, h, w, generator=g).to(device) for _ in range(2))
        row = {"height": h, "width": w}
        for name, model in models.items():
            def forward(model=model):
                with torch.inference_mode():
                    return model(left, right)
            row[name] = median_ms(forward, rounds, warmup=3, device=device)
            print(f"{h}x{w} {name}: {row[name]:.2f} ms", file=sys.stderr, flush=True)
        rows.append(row)
    return rows


def _measured(rows: list[dict]) -> list[str]:
    """The implementations the rows hold, in IMPLS order (no bf16 on a CPU without it)."""
    return [n for n in IMPLS if n in rows[0]]


def markdown(rows: list[dict], header: str) -> str:
    names = _measured(rows)
    lines = [header, "",
             "| size | " + " | ".join(f"{n} (ms)" for n in names) + " | "
             + " | ".join(f"{n} speedup" for n in names[1:]) + " |",
             "|---|" + "---:|" * (2 * len(names) - 1)]
    for r in rows:
        lines.append(f"| {r['height']}x{r['width']} | " + " | ".join(f"{r[n]:.2f}" for n in names) + " | "
                     + " | ".join(f"{r['reference'] / r[n]:.1f}x" for n in names[1:]) + " |")
    return "\n".join(lines) + "\n"


def plot_png(rows: list[dict], title: str) -> bytes:
    """Latency (ms, log scale) against megapixels, one line per implementation -> PNG bytes."""
    x = [r["height"] * r["width"] / 1e6 for r in rows]
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return _plot_cv2(rows, x, title)
    import io

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for name in _measured(rows):
        ax.plot(x, [r[name] for r in rows], marker="o", label=name)
    for xi, r in zip(x, rows):
        ax.annotate(f"{r['height']}x{r['width']}", (xi, r["reference"]), textcoords="offset points",
                    xytext=(0, 6), ha="center", fontsize=7)
    ax.set(xlabel="megapixels", ylabel="latency (ms, median)", yscale="log", title=title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def _plot_cv2(rows, x, title: str) -> bytes:
    import math

    import cv2
    import numpy as np

    width, height, margin = 840, 540, 70
    image = np.full((height, width, 3), 255, np.uint8)
    values = [r[n] for r in rows for n in _measured(rows)]
    lo, hi = math.log10(min(values)) - 0.1, math.log10(max(values)) + 0.1
    x0, x1 = 0.0, max(x) * 1.05

    def point(xv, yv):
        return (int(margin + (xv - x0) / (x1 - x0) * (width - 2 * margin)),
                int(height - margin - (math.log10(yv) - lo) / (hi - lo) * (height - 2 * margin)))

    cv2.rectangle(image, (margin, margin), (width - margin, height - margin), (0, 0, 0), 1)
    for decade in range(math.floor(lo), math.ceil(hi) + 1):
        for m in (1, 2, 5):
            v = m * 10.0 ** decade
            if lo <= math.log10(v) <= hi:
                _, py = point(x0, v)
                cv2.line(image, (margin, py), (width - margin, py), (220, 220, 220), 1)
                cv2.putText(image, f"{v:g}", (8, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    colours = [(180, 119, 31), (14, 127, 255), (44, 160, 44)]  # BGR
    for i, (name, colour) in enumerate(zip(_measured(rows), colours)):
        points = [point(xi, r[name]) for xi, r in zip(x, rows)]
        cv2.polylines(image, [np.array(points, np.int32)], False, colour, 2)
        for p in points:
            cv2.circle(image, p, 4, colour, -1)
        cv2.putText(image, name, (width - margin - 150, margin + 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    for xi, r in zip(x, rows):
        px, _ = point(xi, 1.0)
        cv2.putText(image, f"{r['height']}x{r['width']}", (px - 30, height - margin + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(image, title, (margin, margin - 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(image, "latency (ms, median, log scale) against megapixels", (margin, margin - 8),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    ok, encoded = cv2.imencode(".png", image)
    assert ok
    return encoded.tobytes()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=pathlib.Path, help="folder for the table, JSON and plot")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--sizes", type=lambda s: [_size(v) for v in s.split(",")], default=list(SIZES),
                        help="comma-separated HEIGHTxWIDTH (default: %(default)s)")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA GPU is available")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    rows = measure(args.sizes, args.rounds, device)
    header = (f"{card}, torch {torch.__version__}, batch 1, 192 disparities, eval, default precision; "
              f"medians of {args.rounds} synchronised calls after 3 warm-up calls")
    with atomic_output(args.out / f"{NAME}.md", "w") as f:
        f.write(markdown(rows, header))
    with atomic_output(args.out / f"{NAME}.json", "w") as f:
        json.dump({"card": card, "torch": torch.__version__, "rounds": args.rounds, "rows": rows}, f, indent=1)
    with atomic_output(args.out / f"{NAME}.png") as f:
        f.write(plot_png(rows, f"DCVSMNet on {card}"))
    print(markdown(rows, header))
    return 0


if __name__ == "__main__":
    sys.exit(main())
