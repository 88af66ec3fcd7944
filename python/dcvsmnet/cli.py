"""The `dcvsm` command (also `python -m dcvsmnet`): `demo` and `infer`.

Every user error (a missing or corrupt file, mismatched images, a bad option) exits with status 2 and
a one-line message on stderr, without a traceback. Outputs are written atomically and an existing
output is kept unless --overwrite is given.
"""

from __future__ import annotations

import argparse
import glob
import pathlib
import sys
import time

import numpy as np
import torch

from . import io
from .checkpoint import load_checkpoint
from .config import DCVSMNetConfig
from .inference import predict
from .metrics import bad_pixel_rate, d1_error, end_point_error
from .model import DCVSMNet

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff"}


class UsageError(ValueError):
    """A mistake in the command line or its files: reported in one line, exit status 2."""


# ---- the model -------------------------------------------------------------------------------------

def build_model(args) -> DCVSMNet:
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA GPU is available")
    # --cost-volumes / --max-disp name the variant: of a random network, or the one the checkpoint must hold.
    config = DCVSMNetConfig(tuple((args.cost_volumes or "gwc,norm_correlation").split(",")), args.max_disp)
    if args.checkpoint:
        model = load_checkpoint(args.checkpoint, variant=config if args.cost_volumes else None)
    else:
        print("dcvsm: no pretrained weights are shipped yet: running a randomly initialised network "
              f"({config.name}, seed 0); its disparities are not meaningful", file=sys.stderr)
        torch.manual_seed(0)
        model = DCVSMNet.from_config(config)
    model = model.eval().to(device)
    if args.half:
        if device.type != "cuda":
            raise UsageError("--half needs --device cuda")
        model = model.half()
    return model


def add_model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="weights: ours or the authors' .ckpt (default: none shipped yet)")
    parser.add_argument("--cost-volumes",
                        help="two (or one) of gwc, gwc_subtract, norm_correlation, concat, comma separated "
                             "(default gwc,norm_correlation; with --checkpoint: the variant it must hold)")
    parser.add_argument("--max-disp", type=int, default=192, help="disparity range, a multiple of 32")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--half", action="store_true", help="run in float16 (CUDA only)")


# ---- pictures ----------------------------------------------------------------------------------------

def colorize(values: np.ndarray, vmax: float, colormap: int | None = None) -> np.ndarray:
    """float [H, W] -> uint8 [H, W, 3] RGB on a fixed scale 0..vmax; NaN and inf are black."""
    import cv2

    finite = np.isfinite(values)
    scaled = np.clip(np.where(finite, values, 0) / max(vmax, 1e-6), 0, 1)
    color = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO if colormap is None else colormap)
    color[~finite] = 0
    return color[:, :, ::-1]


def write_png(path, rgb: np.ndarray) -> None:
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise UsageError(f"{path}: PNG encoding failed")
    with io.atomic_output(path) as f:
        f.write(data.tobytes())


def check_writable(path: pathlib.Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise UsageError(f"{path} exists (use --overwrite to replace it)")


# ---- demo --------------------------------------------------------------------------------------------

def demo(args) -> int:
    """The Middlebury Motorcycle pair that scikit-image ships: prediction, metrics, one picture."""
    import cv2
    from skimage.data import stereo_motorcycle

    out = pathlib.Path(args.output) / "dcvsm_demo.png"
    check_writable(out, args.overwrite)
    left, right, gt = stereo_motorcycle()
    model = build_model(args)
    start = time.perf_counter()
    disparity = predict(model, left, right)
    seconds = time.perf_counter() - start

    mask = np.isfinite(gt) & (gt > 0)  # every pixel with a ground truth counts
    est_t, gt_t, mask_t = (torch.from_numpy(np.nan_to_num(a, posinf=0)) for a in (disparity, gt, mask))
    metrics = {"EPE": end_point_error(est_t, gt_t, mask_t).item(),
               **{f"bad-{t}": 100 * bad_pixel_rate(est_t, gt_t, mask_t, t).item() for t in (1.0, 2.0, 3.0)},
               "D1": 100 * d1_error(est_t, gt_t, mask_t).item()}
    vmax = float(gt[mask].max())
    error = np.where(mask, np.abs(disparity - gt), np.nan)
    top = np.hstack([left, colorize(np.where(mask, gt, np.nan), vmax)])
    bottom = np.hstack([colorize(disparity, vmax), colorize(error, 5.0, cv2.COLORMAP_INFERNO)])
    write_png(out, np.vstack([top, bottom]))

    print(f"Middlebury Motorcycle {left.shape[1]}x{left.shape[0]} on {args.device}: {seconds:.2f} s")
    print("  " + "  ".join(f"{k} {v:.2f}{' px' if k == 'EPE' else ' %'}" for k, v in metrics.items()))
    print(f"  wrote {out} (left | ground truth; prediction | error 0-5 px; disparities on one scale 0-{vmax:.0f} px)")
    return 0


# ---- infer -------------------------------------------------------------------------------------------

def find_pairs(left: str, right: str) -> list[tuple[pathlib.Path, pathlib.Path]]:
    """Two files, two directories or two globs; directories and globs are matched by file name."""
    lp, rp = pathlib.Path(left), pathlib.Path(right)
    if lp.is_file() or rp.is_file() or not any(p.is_dir() or glob.has_magic(str(p)) for p in (lp, rp)):
        for p in (lp, rp):
            if not p.is_file():
                raise UsageError(f"{p}: no such file")
        return [(lp, rp)]

    def listing(spec: str, path: pathlib.Path) -> dict[str, pathlib.Path]:
        files = sorted(path.iterdir()) if path.is_dir() else [pathlib.Path(f) for f in sorted(glob.glob(spec))]
        return {f.name: f for f in files if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES}

    lefts, rights = listing(left, lp), listing(right, rp)
    pairs = [(lefts[name], rights[name]) for name in sorted(lefts.keys() & rights.keys())]
    if not pairs:
        raise UsageError(f"no pairs: no image name is in both {left} ({len(lefts)} images) and {right} "
                         f"({len(rights)} images)")
    return pairs


def infer(args) -> int:
    pairs = find_pairs(args.left, args.right)
    output = pathlib.Path(args.output)
    many = len(pairs) > 1 or output.is_dir() or not output.suffix
    if many:
        targets = [output / f"{lp.stem}.{args.format}" for lp, _ in pairs]
    else:
        if output.suffix.lower() not in io.DISPARITY_WRITERS:
            raise UsageError(f"{output}: unknown output format {output.suffix!r} (use .pfm, .png or .npy)")
        targets = [output]
    if args.color:
        if many:
            raise UsageError("--color names one file: use it with a single pair")
        targets_and_picture = targets + [pathlib.Path(args.color)]
    else:
        targets_and_picture = targets
    for target in targets_and_picture:
        check_writable(target, args.overwrite)

    model = build_model(args)
    images = []
    for lp, rp in pairs:
        left, right = io.read_image(lp), io.read_image(rp)
        if left.shape != right.shape:
            raise UsageError(f"{lp} is {left.shape[1]}x{left.shape[0]} but {rp} is {right.shape[1]}x{right.shape[0]}")
        images.append((left, right))
    progress = _progress(len(pairs))
    for start in range(0, len(pairs), args.batch_size):
        batch = images[start:start + args.batch_size]
        if len({im[0].shape for im in batch}) == 1:  # one size: one batched call
            disparities = list(predict(model, np.stack([l for l, _ in batch]), np.stack([r for _, r in batch])))
        else:
            disparities = [predict(model, l, r) for l, r in batch]
        for target, disparity in zip(targets[start:start + args.batch_size], disparities):
            io.write_disparity(target, disparity)
            progress(target)
    if args.color:
        write_png(args.color, colorize(disparities[0], float(np.nanmax(disparities[0]))))
    return 0


def _progress(total: int):
    """A tqdm bar where tqdm is installed, else a line per file."""
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="pair", file=sys.stderr)
        return lambda target: bar.update(1)
    except ImportError:
        count = iter(range(1, total + 1))
        return lambda target: print(f"[{next(count)}/{total}] {target}", file=sys.stderr)


# ---- the command -------------------------------------------------------------------------------------

def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcvsm", description="DCVSMNet stereo matching: depth from a rectified pair.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run on the Middlebury Motorcycle pair and write one picture")
    p.add_argument("-o", "--output", default=".", help="folder for dcvsm_demo.png (default: here)")
    p.add_argument("--overwrite", action="store_true")
    add_model_options(p)
    p.set_defaults(run=demo)

    p = sub.add_parser("infer", help="disparity maps for one pair or many")
    p.add_argument("left", help="left image, folder or glob")
    p.add_argument("right", help="right image, folder or glob (matched to the left by file name)")
    p.add_argument("-o", "--output", required=True,
                   help="output file (.pfm, .png = KITTI 16-bit x256, .npy), or a folder for many pairs")
    p.add_argument("--format", default="pfm", choices=["pfm", "png", "npy"], help="file type in a folder")
    p.add_argument("--color", help="also write a colourised PNG of the disparity (one pair)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    add_model_options(p)
    p.set_defaults(run=infer)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    if getattr(args, "batch_size", 1) < 1:
        print("dcvsm: error: --batch-size must be >= 1", file=sys.stderr)
        return 2
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"dcvsm: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dcvsm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
