"""The shipped weights against OpenCV's StereoSGBM on the Middlebury Motorcycle pair that scikit-image ships.

    python benchmarks/motorcycle_vs_sgbm.py [--json OUT.json] [--device cuda] [--pair PAIR.npz] [--pad replicate]

--pair reads the pair from an .npz with arrays left, right (uint8 [H, W, 3]) and gt (float [H, W]),
for a machine without scikit-image's data (a GPU box without internet), written elsewhere with
`np.savez(PAIR, **dict(zip(("left", "right", "gt"), skimage.data.stereo_motorcycle())))`.

The rule: every pixel with a finite ground truth > 0 counts, and a missing or invalid estimate
(SGBM's "no match") counts as wrong: its disparity is taken as 0, so its error is the ground truth.
SGBM's parameters are the issue's: numDisparities 64, blockSize 5, P1 = 8*3*25, P2 = 32*3*25,
uniquenessRatio 10, speckleWindowSize 100, speckleRange 2, disp12MaxDiff 1, 3-way mode. This pair is
never used for training, tuning or model selection. --pad: how `predict` pads the 500x741 pair to
512x768 (default zeros, the authors' KITTI test; the README says why replicate's figure here does not
count).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from dcvsmnet.cli import add_pad_option
from dcvsmnet.io import atomic_output


def score(estimate: np.ndarray, gt: np.ndarray) -> dict:
    counted = np.isfinite(gt) & (gt > 0)
    estimate = np.where(np.isfinite(estimate) & (estimate >= 0), estimate, 0.0)  # invalid: wrong
    error = np.abs(estimate - gt)[counted]
    return {"bad-2.0": 100 * float((error > 2).mean()), "EPE": float(error.mean()),
            "bad-1.0": 100 * float((error > 1).mean()), "pixels": int(counted.sum())}


def sgbm(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    import cv2

    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=5, P1=8 * 3 * 25,
                                    P2=32 * 3 * 25, disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100,
                                    speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disparity = matcher.compute(left[:, :, ::-1].copy(), right[:, :, ::-1].copy()).astype(np.float32) / 16
    return np.where(disparity < 0, np.nan, disparity)  # below minDisparity: no match


def _read_pair(path: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if path is None:
        from skimage.data import stereo_motorcycle

        return stereo_motorcycle()
    try:
        with np.load(path) as data:
            return data["left"], data["right"], data["gt"]
    except (OSError, KeyError, ValueError) as error:
        raise SystemExit(f"--pair {path}: not an .npz with arrays left, right and gt ({error})") from None


def main() -> None:
    import dcvsmnet

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="also write the rows here")
    parser.add_argument("--device", default="cpu", help="where the networks run (default: cpu); SGBM runs on the CPU")
    parser.add_argument("--pair", help="read the pair from this .npz instead of scikit-image's data")
    add_pad_option(parser)  # the same --pad as dcvsm infer and eval
    args = parser.parse_args()
    try:
        device = torch.device(args.device)
    except RuntimeError as error:
        parser.error(f"--device: {error}")
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device")
    left, right, gt = _read_pair(args.pair)
    model = dcvsmnet.load_pretrained(device=device)
    # Built once, outside the timing.
    precisions = {"fp32": torch.float32, "bf16": torch.bfloat16}
    if not dcvsmnet.bfloat16_supported(device):
        print(f"{device}: no bfloat16 convolutions here (dcvsmnet.bfloat16_supported): no bf16 row")
        del precisions["bf16"]
    fast = {name: dcvsmnet.optimize_for_inference(model, dtype=dtype) for name, dtype in precisions.items()}
    where = "CPU" if device.type == "cpu" else torch.cuda.get_device_name(device)
    padding = "" if args.pad == "zeros" else f", {args.pad} padding"
    methods = {f"DCVSMNet, shipped weights (fp32{padding})": lambda: dcvsmnet.predict(model, left, right, pad=args.pad)}
    for name, net in fast.items():
        methods[f"DCVSMNet, fast path {name} ({where}{padding})"] = \
            lambda net=net: dcvsmnet.predict(net, left, right, pad=args.pad)
    try:
        import cv2  # noqa: F401  (a GPU box may lack OpenCV: the networks' rows still come)
        methods["OpenCV StereoSGBM (3-way, CPU)"] = lambda: sgbm(left, right)
    except ImportError:
        print("OpenCV is not installed: no SGBM row")
    rows = []
    for name, run in methods.items():
        run()  # warm-up (oneDNN primitive creation and the like)
        start = time.perf_counter()
        estimate = run()
        rows.append({"method": name, **score(estimate, gt), "seconds": time.perf_counter() - start})
    print(f"Middlebury Motorcycle (scikit-image), {left.shape[1]}x{left.shape[0]}, {rows[0]['pixels']} pixels "
          f"with ground truth; networks on {where}; {torch.get_num_threads()} CPU threads")
    print("| method | bad-2.0 (%) | EPE (px) | bad-1.0 (%) | time (s) |\n|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['method']} | {r['bad-2.0']:.2f} | {r['EPE']:.2f} | {r['bad-1.0']:.2f} | {r['seconds']:.2f} |")
    if args.json:
        with atomic_output(args.json) as f:
            f.write(json.dumps(rows, indent=1).encode())


if __name__ == "__main__":
    main()
