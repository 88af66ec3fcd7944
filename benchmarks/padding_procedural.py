"""predict's two paddings, zeros (the authors') and replicate, on held-out generated scenes.

    python benchmarks/padding_procedural.py [--scenes 32] [--sizes 375x1242,540x960] [--device cuda]

Images whose sides are no multiples of 32 are padded at the top and right before the network; this
scores the shipped weights both ways on scenes of such sizes. The scenes are `ProceduralStereo`'s
(`procedural.dataset_seed(7, i)`: a range that no training or validation run of `dcvsmnet.train`
draws), every pixel with 0 < gt < 192 counts, and the network runs on the fast fp32 path (the eager
network's result up to rounding). Prints one markdown row per size and padding.
"""

from __future__ import annotations

import argparse

import torch

import dcvsmnet
from dcvsmnet import bad_pixel_rate, end_point_error, procedural, valid_mask
from dcvsmnet.inference import PADDINGS

SEED = 7


def size(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.lower().split("x"))
    return height, width


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--sizes", default="375x1242,540x960", help="HEIGHTxWIDTH, comma separated")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    model = dcvsmnet.optimize_for_inference(dcvsmnet.load_pretrained().to(args.device))
    print("| size | scenes | padding | EPE (px) | bad-2.0 (%) | bad-3.0 (%) |")
    print("|---|---:|---|---:|---:|---:|")
    for height, width in map(size, args.sizes.split(",")):
        sums = {pad: torch.zeros(3, dtype=torch.float64) for pad in PADDINGS}
        for i in range(args.scenes):
            scene = procedural.generate([procedural.dataset_seed(SEED, i)], height, width, device=args.device)
            gt = scene["disparity"][0]
            counted = valid_mask(gt)
            for pad in PADDINGS:
                estimate = dcvsmnet.predict(model, scene["left"], scene["right"], pad=pad)[0]
                # Per-scene means, averaged over the scenes (as the training log's validation).
                sums[pad] += torch.stack([end_point_error(estimate, gt, counted),
                                          100 * bad_pixel_rate(estimate, gt, counted, 2),
                                          100 * bad_pixel_rate(estimate, gt, counted, 3)]).double().cpu()
        for pad, total in sums.items():
            epe, bad2, bad3 = (total / args.scenes).tolist()
            print(f"| {height}x{width} | {args.scenes} | {pad} | {epe:.3f} | {bad2:.2f} | {bad3:.2f} |", flush=True)


if __name__ == "__main__":
    main()
