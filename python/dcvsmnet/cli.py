"""The `dcvsm` command (also `python -m dcvsmnet`): `demo`, `infer`, `eval`, `bench`, `export`, `train`.

Every user error (a missing or corrupt file, mismatched images, a bad option) exits with status 2 and
a one-line message on stderr, without a traceback. Outputs are written atomically and an existing
output is kept unless --overwrite is given.
"""

from __future__ import annotations

import argparse
import copy
import glob
import math
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

from . import io
from .backend import get_ops
from .checkpoint import load_checkpoint
from .config import DISPARITY_STRIDE, DCVSMNetConfig, check_max_disp_fits
from .datasets import DATASETS, FILE_LIST, SPLITS, check_calib_size, is_hidden, list_samples, read_calib
from .depth import StereoGeometry, disparity_to_depth, point_cloud
from .evaluate import evaluate, get_protocol, output_paths, require_ground_truth
from .export import INSTALL_HINT as EXPORT_INSTALL_HINT
from .inference import PADDINGS, parse_device, predict
from .metrics import bad_pixel_rate, d1_error, end_point_error
from .model import INPUT_STRIDE, DCVSMNet
from .pretrained import has_pretrained, load_pretrained

# The images of an input folder: what io.read_image decodes.
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".webp", ".ppm", ".pgm", ".pnm", ".bmp", ".tif", ".tiff"}


class UsageError(ValueError):
    """A mistake in the command line or its files: reported in one line, exit status 2."""


# ---- the model -------------------------------------------------------------------------------------

def build_model(args) -> DCVSMNet:
    """The network the options name: `load_model`, then the fast path (--fast) or float16 (--half)."""
    dtype = fast_dtype(args)  # option errors before the model is built
    model = load_model(args)
    if dtype is not None:
        from .fast import optimize_for_inference

        return optimize_for_inference(model, dtype=dtype)
    return model.half() if args.half else model


def fast_dtype(args) -> torch.dtype | None:
    """The fast path's precision (--fast, with --bf16 or --half), or None without --fast."""
    if not getattr(args, "fast", False):
        if getattr(args, "bf16", False):
            raise UsageError("--bf16 needs --fast")
        return None
    if args.bf16 and getattr(args, "half", False):
        raise UsageError("--bf16 and --half name two precisions: give one")
    if args.bf16:
        from .fast import no_bfloat16_reason

        if reason := no_bfloat16_reason(parse_device(args.device)):
            raise UsageError(f"--bf16: {reason}; leave --bf16 out for float32")
    return torch.bfloat16 if args.bf16 else torch.float16 if args.half else torch.float32


def cost_volumes(args) -> tuple[str, ...]:
    return tuple(args.cost_volumes.split(",")) if args.cost_volumes else DCVSMNetConfig().cost_volumes


def load_model(args) -> DCVSMNet:
    """The float32 network in eval mode on --device: --checkpoint, else the shipped weights, else a
    random one (said on stderr). Sets args.weights to say which."""
    device = parse_device(args.device)
    if args.half and device.type != "cuda":
        raise UsageError("--half needs --device cuda")
    # --cost-volumes names the variant: of a random network, or the one the checkpoint must hold.
    # --max-disp is the range searched, whatever the weights (they do not depend on it).
    config = DCVSMNetConfig(cost_volumes(args), DCVSMNetConfig().max_disp if args.max_disp is None else args.max_disp)
    args.weights = args.checkpoint or "the shipped weights (trained on procedural scenes only)"
    shipped = DCVSMNetConfig().cost_volumes
    if (getattr(args, "wants_disparities", False) and has_pretrained() and not args.checkpoint
            and config.cost_volumes != shipped):
        # A variant without weights gives random disparities: timing or exporting it (bench, export) is
        # fine, writing or scoring its disparities is not. The order matters (upper, lower branch): the
        # swapped pair is another network.
        order = " (upper, lower branch), in that order" if set(config.cost_volumes) == set(shipped) else ""
        raise UsageError(f"--cost-volumes {','.join(config.cost_volumes)}: the shipped weights are "
                         f"{','.join(shipped)}{order}; give --checkpoint with weights of this variant")
    if args.checkpoint and not pathlib.Path(args.checkpoint).exists():
        raise UsageError(f"--checkpoint {args.checkpoint}: no such file")
    if args.checkpoint:
        model = load_checkpoint(args.checkpoint, variant=config if args.cost_volumes else None, max_disp=args.max_disp)
    elif has_pretrained() and config.cost_volumes == shipped:
        model = load_pretrained(max_disp=config.max_disp)
    else:
        args.weights = "random"
        why = ("no pretrained weights are shipped yet" if not has_pretrained()
               else "the shipped weights are for gwc,norm_correlation")
        print(f"dcvsm: {why}: running a randomly initialised network ({config.name}, seed 0); "
              "its disparities are not meaningful", file=sys.stderr)
        torch.manual_seed(0)
        model = DCVSMNet.from_config(config)
    return model.eval().to(device)


def _max_disp(text: str) -> int:
    """--max-disp: what DCVSMNetConfig takes (a positive multiple of DISPARITY_STRIDE), else argparse's
    one-line error naming the option."""
    try:
        return DCVSMNetConfig(max_disp=int(text)).max_disp
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive multiple of {DISPARITY_STRIDE} such as 192, "
                                         f"got {text!r}") from None


def add_model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="weights: ours or the authors' .ckpt (default: the shipped weights)")
    parser.add_argument("--cost-volumes",
                        help="two (or one) of gwc, gwc_subtract, norm_correlation, concat, comma separated "
                             "(default gwc,norm_correlation; with --checkpoint: the variant it must hold)")
    parser.add_argument("--max-disp", type=_max_disp,
                        help="disparity range searched, a multiple of 32 (default: the checkpoint's; 192)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--half", action="store_true", help="run in float16 (CUDA only)")


def add_fast_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fast", action="store_true",
                        help="the fast inference path (dcvsmnet.optimize_for_inference): BatchNorm folded, "
                             "channels-last, CUDA graphs on the GPU, oneDNN on the CPU; same disparities up to rounding")
    parser.add_argument("--bf16", action="store_true", help="with --fast: bfloat16 convolutions (GPU, or a CPU "
                                                            "with AMX, AVX-512 BW/VL/DQ or AVX-NE-CONVERT); "
                                                            "much faster, less exact")


def add_pad_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pad", choices=PADDINGS, default="zeros",
                        help="how images are padded to multiples of 32 at the top and right: zeros (the "
                             "authors' KITTI test, the default) or replicate (edge pixels; a little better with the "
                             "shipped weights on held-out generated scenes)")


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
    io.write_png(path, rgb[:, :, ::-1])  # OpenCV's channel order


def check_writable(path: pathlib.Path, overwrite: bool) -> None:
    """Refuses, before any work, an output that exists (without --overwrite), is a folder, lies under
    a file, or whose folder takes no new file (read-only, no permission)."""
    if path.is_dir():
        raise UsageError(f"{path} is a folder")
    if path.exists() and not overwrite:
        raise UsageError(f"{path} exists (use --overwrite to replace it)")
    io.check_parent_folders(path)
    folder = next(p for p in path.absolute().parents if p.exists())  # where the first new entry goes
    try:  # a file made and removed: os.access cannot see a read-only mount or an immutable folder as root
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise UsageError(f"{path}: cannot write in {folder} ({error.strerror})") from None


def check_distinct(outputs: list[pathlib.Path], pairs: list[tuple[pathlib.Path, pathlib.Path]]) -> None:
    """Refuses, before any work, two outputs of one path (-o and --color) and an output onto an input
    image (--overwrite is for earlier outputs)."""
    input_files = {_file_id(p) for pair in pairs for p in pair}  # every name of them: links, hard links
    seen = set()
    for output in outputs:
        if output.is_file() and _file_id(output) in input_files:
            raise UsageError(f"{output}: is an input image; write the outputs elsewhere")
        where = output.resolve()  # through links and "..": the file that would be written
        if where in seen:
            raise UsageError(f"{output}: named as two outputs (-o and --color)")
        seen.add(where)


def _file_id(path: pathlib.Path) -> tuple[int, int]:
    """(device, inode): the same for every name of one file."""
    stat = path.stat()
    return stat.st_dev, stat.st_ino


def check_max_disp(args, widths) -> None:
    """An explicit --max-disp that the widest image cannot use: see `check_max_disp_fits`."""
    if args.max_disp is not None:
        check_max_disp_fits(args.max_disp, max(widths), "--max-disp", "the image width")


# ---- demo --------------------------------------------------------------------------------------------

def demo(args) -> int:
    """The Middlebury Motorcycle pair that scikit-image ships: prediction, metrics, one picture."""
    import cv2
    try:
        from skimage.data import stereo_motorcycle
    except ImportError:
        raise UsageError("the demo's stereo pair comes with scikit-image: pip install scikit-image") from None

    out = pathlib.Path(args.output) / "dcvsm_demo.png"
    check_writable(out, args.overwrite)
    left, right, gt = stereo_motorcycle()
    check_max_disp(args, [left.shape[1]])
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

    print(f"Middlebury Motorcycle {left.shape[1]}x{left.shape[0]} on {args.device}: {seconds:.2f} s; "
          f"weights: {args.weights}")
    print("  " + "  ".join(f"{k} {v:.2f}{' px' if k == 'EPE' else ' %'}" for k, v in metrics.items()))
    print(f"  wrote {out} (left | ground truth; prediction | error 0-5 px; disparities on one scale 0-{vmax:.0f} px)")
    return 0


# ---- infer -------------------------------------------------------------------------------------------

def find_pairs(left: str, right: str) -> list[tuple[pathlib.Path, pathlib.Path]]:
    """Two files, two directories or two globs; directories and globs are matched by file name."""
    lp, rp = pathlib.Path(left), pathlib.Path(right)
    if lp.is_dir() != rp.is_dir() and (lp.is_file() or rp.is_file()):
        raise UsageError(f"{left} and {right}: give two files, two folders or two globs, not a file and a folder")
    if lp.is_file() or rp.is_file() or not any(p.is_dir() or glob.has_magic(str(p)) for p in (lp, rp)):
        for p in (lp, rp):
            if not p.is_file():
                raise UsageError(f"{p}: no such file")
        return [(lp, rp)]

    def listing(spec: str, path: pathlib.Path) -> dict[str, pathlib.Path]:
        if not path.is_dir() and not glob.has_magic(spec):
            raise UsageError(f"{spec}: no such folder")
        files = sorted(path.iterdir()) if path.is_dir() else [pathlib.Path(f) for f in sorted(glob.glob(spec))]
        by_name: dict[str, pathlib.Path] = {}
        # Links too, broken or not: a broken one is an error only where it has a namesake.
        for f in files:
            if is_hidden(f):
                continue
            if f.suffix.lower() in IMAGE_SUFFIXES and (f.is_file() or f.is_symlink()):
                if f.name in by_name:  # a glob over several folders: which one pairs with the other side?
                    raise UsageError(f"{spec}: two images named {f.name} ({by_name[f.name]} and {f}); pairs "
                                     "are matched by file name: give one folder per side")
                by_name[f.name] = f
        return by_name

    lefts, rights = listing(left, lp), listing(right, rp)
    pairs = [(lefts[name], rights[name]) for name in sorted(lefts.keys() & rights.keys())]
    broken = next((p for pair in pairs for p in pair if not p.exists()), None)
    if broken is not None:
        raise UsageError(f"{broken}: a link to {os.readlink(broken)}, which does not exist")
    if not pairs:
        raise UsageError(f"no pairs: no image name is in both {left} ({len(lefts)} images) and {right} "
                         f"({len(rights)} images)")
    for side, these, other in (("left", lefts, rights), ("right", rights, lefts)):
        alone = sorted(these.keys() - other.keys())
        if alone:
            print(f"dcvsm: {len(alone)} {side} image(s) without a namesake on the other side, left out "
                  f"(first: {alone[0]})", file=sys.stderr)
    return pairs


def stereo_geometry(args) -> StereoGeometry | None:
    """--calib, or --focal and --baseline (with --doffs, --cx, --cy): the geometry for depth output; None: disparity."""
    given = [name for name in ("focal", "baseline", "doffs", "cx", "cy") if getattr(args, name) is not None]
    if args.calib is not None:
        if given:
            raise UsageError(f"--calib gives the geometry: leave out --{', --'.join(given)}")
        return StereoGeometry.from_calib(args.calib)
    if not given:
        return None
    if args.focal is None or args.baseline is None:
        raise UsageError("depth needs --focal and --baseline (or --calib)")
    try:
        return StereoGeometry(args.focal, args.baseline, args.doffs or 0.0, args.cx, args.cy)
    except ValueError as error:
        raise UsageError(f"--{error}") from None


OUTPUT_SUFFIXES = (*io.DISPARITY_WRITERS, io.POINT_CLOUD_SUFFIX)


def write_output(target: pathlib.Path, disparity: np.ndarray, geometry: StereoGeometry | None,
                 left: np.ndarray) -> None:
    """infer's output: the disparity, its depth (with a geometry) or its points coloured by the left image (.ply)."""
    if target.suffix.lower() == io.POINT_CLOUD_SUFFIX:
        points, colors = point_cloud(disparity, geometry, left)
        if not len(points):
            print(f"dcvsm: {target}: no pixel has a depth (disparity + doffs <= 0 everywhere); the cloud is empty",
                  file=sys.stderr)
        io.write_ply(target, points, colors)
    else:
        io.write_disparity(target, disparity if geometry is None else disparity_to_depth(disparity, geometry))


def infer(args) -> int:
    pairs = find_pairs(args.left, args.right)
    geometry = stereo_geometry(args)
    output = pathlib.Path(args.output)
    names_folder = args.output.endswith(("/", os.sep))  # "results.v2/" is a folder, whatever its suffix
    many = len(pairs) > 1 or output.is_dir() or not output.suffix or names_folder
    if many and not names_folder and not output.is_dir() and output.suffix.lower() in OUTPUT_SUFFIXES:
        raise UsageError(f"{output}: {len(pairs)} pairs need an output folder, not a {output.suffix} file")
    if not many and args.format is not None and output.suffix.lower() != f".{args.format}":
        raise UsageError(f"--format is the file type in an output folder; {output} names the file (and type)")
    if many:
        targets = [output / f"{lp.stem}.{args.format or 'pfm'}" for lp, _ in pairs]
        clashes = sorted({t.name for t in targets if targets.count(t) > 1})
        if clashes:
            raise UsageError(f"pairs of the same name but another suffix would both write {output / clashes[0]}: "
                             "rename one of them")
    else:
        if output.suffix.lower() not in OUTPUT_SUFFIXES:
            raise UsageError(f"{output}: unknown output format {output.suffix!r} (use .pfm, .png, .npy or .ply)")
        targets = [output]
    kind = targets[0].suffix.lower()  # every target's: one file, or a folder of one --format
    if geometry is not None and kind == ".png":
        raise UsageError("depth goes to .pfm or .npy files (float maps) or .ply point clouds; .png holds KITTI "
                         "disparities")
    if geometry is None and kind == io.POINT_CLOUD_SUFFIX:
        raise UsageError("a .ply point cloud needs the cameras' geometry: --calib, or --focal and --baseline "
                         "(with --cx, --cy)")
    if (args.cx, args.cy) != (None, None) and kind != io.POINT_CLOUD_SUFFIX:
        raise UsageError(f"--cx and --cy place the points of a .ply output; {targets[0].suffix} files hold maps")
    if args.color:
        if many:
            raise UsageError("--color makes one picture: use it with one pair and an output file "
                             f"(.pfm, .png, .npy or .ply; {output} names a folder)")
        if pathlib.Path(args.color).suffix.lower() != ".png":
            raise UsageError(f"--color {args.color}: the picture is a .png file")
        targets_and_picture = targets + [pathlib.Path(args.color)]
    else:
        targets_and_picture = targets
    for target in targets_and_picture:
        check_writable(target, args.overwrite)
    check_distinct(targets_and_picture, pairs)

    calib = read_calib(args.calib) if args.calib else None
    # Every pair's sizes are checked before any work, from the files' headers: the images themselves are
    # read one batch at a time, so that a long sequence needs no more memory than one batch.
    widths = []
    for lp, rp in pairs:
        size, right_size = io.image_size(lp), io.image_size(rp)
        if size != right_size:
            raise UsageError(f"{lp} is {size[1]}x{size[0]} but {rp} is {right_size[1]}x{right_size[0]}")
        if calib is not None:  # its focal length is in pixels of that resolution
            check_calib_size(calib, args.calib, size, lp)
        widths.append(size[1])
    check_max_disp(args, widths)
    model = build_model(args)
    max_disp = getattr(getattr(model, "config", None), "max_disp", 0)
    if kind == ".png" and max_disp > io.KITTI_MAX_DISPARITY:
        named = "--max-disp" if args.max_disp is not None else "the checkpoint's max_disp"
        raise UsageError(f"{named} {max_disp}: a KITTI 16-bit .png holds disparities up to "
                         f"{io.KITTI_MAX_DISPARITY:.3f} px; write .pfm or .npy")
    progress, written = _progress(len(pairs)), 0
    try:
        for start in range(0, len(pairs), args.batch_size):
            batch = [(io.read_image(lp), io.read_image(rp)) for lp, rp in pairs[start:start + args.batch_size]]
            if len({im[0].shape for im in batch}) == 1:  # one size: one batched call
                disparities = list(predict(model, np.stack([l for l, _ in batch]), np.stack([r for _, r in batch]),
                                           pad=args.pad))
            else:
                disparities = [predict(model, l, r, pad=args.pad) for l, r in batch]
            for disparity, (left, _) in zip(disparities, batch):
                target = targets[written]
                write_output(target, disparity, geometry, left)
                written += 1
                progress(target)
    except (ValueError, OSError, RuntimeError):  # main prints the error: say where the run stopped
        if len(pairs) > 1:
            at = min(written, len(pairs) - 1)
            print(f"dcvsm: stopped at pair {pairs[at][0].name} ({at + 1} of {len(pairs)}); "
                  f"{written} outputs written", file=sys.stderr)
        raise
    if args.color:
        write_png(args.color, colorize(disparities[0], float(np.nanmax(disparities[0]))))
    return 0


# ---- eval --------------------------------------------------------------------------------------------

def evaluate_command(args) -> int:
    """The paper's metrics on one benchmark: a table here, a per-image CSV and a summary JSON."""
    protocol = get_protocol(args.dataset)
    split = args.split or protocol.split
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be >= 1, got {args.limit}")
    outputs = output_paths(args.output_dir, args.dataset, split, args.root)
    for path in outputs:
        check_writable(path, args.overwrite)
    # The data is checked before the model is built: a wrong --root fails at once, in one line.
    samples = list_samples(args.dataset, args.root, split)[:args.limit]
    require_ground_truth(samples, args.dataset, split)
    if args.max_disp is not None:
        check_max_disp(args, [io.image_size(s.left)[1] for s in samples])
    model = build_model(args)
    config = getattr(model, "config", None)  # None for a stand-in predictor (the tests' stub)
    weights = getattr(args, "weights", "a stand-in predictor")  # load_model says which weights it used
    # The fast path's precision as built (FastDCVSMNet.dtype), not worked out again from the options.
    precision = [f"fast path {str(model.dtype).removeprefix('torch.')}"] if args.fast else ["float16"] * args.half
    options = [args.device] + precision + [f"{args.pad} padding"] * (args.pad != "zeros")
    description = f"DCVSMNet {config.name} ({weights}, {', '.join(options)})" if config else None
    result = evaluate(model, args.dataset, args.root, split, samples=samples, output_dir=args.output_dir,
                      max_disp=getattr(config, "max_disp", args.max_disp), progress=_progress(len(samples)),
                      description=description, pad=args.pad)
    summary = result.summary
    left_out = f", {len(summary['images_left_out'])} left out" if summary["images_left_out"] else ""
    scored = args.root if args.dataset == FILE_LIST else split  # a list's splits are the whole list
    print(f"{args.dataset} {scored}: {summary['images']} images{left_out}; {summary['averaging']}")
    print(_table(["metric", "value"], [[name, _value(v, summary["units"][name])]
                                       for name, v in summary["metrics"].items()], align="lr"))
    print(f"wrote {outputs[0]} and {outputs[1]}")
    return 0


def _value(value: float, unit: str) -> str:
    return "n/a" if math.isnan(value) else f"{value:.3f} px" if unit == "px" else f"{value:.2f} %"


def _table(header: list[str], rows: list[list[str]], align: str) -> str:
    """A Markdown table (pastes into the README); align: one 'l' or 'r' per column."""
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(str(c).ljust(w) if a == "l" else str(c).rjust(w)
                                 for c, w, a in zip(cells, widths, align)) + " |"

    rule = "|" + "|".join("-" * (w + 1) + ":" if a == "r" else "-" * (w + 2) for w, a in zip(widths, align)) + "|"
    return "\n".join([line(header), rule] + [line(r) for r in rows])


def require_input_size(args, why: str) -> None:
    """--height and --width: positive multiples of the network's input stride."""
    for option, value in (("--height", args.height), ("--width", args.width)):
        if value < INPUT_STRIDE or value % INPUT_STRIDE:
            raise UsageError(f"{option} must be a positive multiple of {INPUT_STRIDE}, got {value} ({why})")


# ---- bench -------------------------------------------------------------------------------------------

def bench(args) -> int:
    """Time the network's forward (eval, no_grad, CUDA synchronised) on random inputs of one size."""
    require_input_size(args, "the network's input stride; dcvsm infer pads any size")
    check_max_disp(args, [args.width])
    device = parse_device(args.device)
    repeats = args.repeats if args.repeats is not None else (20 if device.type == "cuda" else 5)
    warmup = args.warmup if args.warmup is not None else (5 if device.type == "cuda" else 1)
    if repeats < 1 or warmup < 0:
        raise UsageError(f"--repeats must be >= 1 and --warmup >= 0, got {repeats} and {warmup}")
    implementations = args.ops.split(",")
    if not implementations or len(set(implementations)) != len(implementations) \
            or not set(implementations) <= {"ext", "reference"}:
        raise UsageError(f"--ops takes ext, reference or both, comma separated, got {args.ops!r}")
    try:
        op_sets = [get_ops(name) for name in implementations]
    except ImportError as error:
        raise UsageError(str(error)) from None

    dtype = fast_dtype(args)
    model = load_model(args)
    fast = None
    if dtype is not None:
        from .fast import optimize_for_inference

        fast = optimize_for_inference(model, dtype=dtype)  # a copy, taken before any .half()
    if args.half:
        model = model.half()
    param = next(model.parameters())
    generator = torch.Generator().manual_seed(0)
    left, right = (torch.randn(args.batch_size, 3, args.height, args.width, generator=generator)
                   .to(param.device, param.dtype) for _ in range(2))
    candidates = []  # (label, network, its inputs)
    for ops in op_sets:
        variant = copy.copy(model)  # the same weights on another implementation of the six fused ops
        variant.ops = ops
        candidates.append((ops.name, variant, left, right))
    if fast is not None:  # it takes float32 images whatever its precision
        candidates.append((f"fast {str(dtype).removeprefix('torch.')}", fast, left.float(), right.float()))
    rows = []
    for name, candidate, candidate_left, candidate_right in candidates:
        seconds = _time_forward(candidate, candidate_left, candidate_right, repeats, warmup)
        median = statistics.median(seconds)
        rows.append([name, f"{1000 * median:.1f}", f"{1000 * min(seconds):.1f}",
                     f"{args.batch_size / median:.2f}"])
    print(f"DCVSMNet {model.config.name}: forward (eval, no_grad), batch {args.batch_size} at "
          f"{args.height}x{args.width}, {str(param.dtype).removeprefix('torch.')}, "
          f"{warmup} warm-up + {repeats} timed runs")
    print(f"device: {_device_name(param.device)}; torch {torch.__version__}; CPU: {_cpu_name()}, "
          f"{torch.get_num_threads()} threads")
    print(_table(["ops", "median (ms)", "min (ms)", "pairs/s"], rows, align="lrrr"))
    return 0


def _time_forward(model: DCVSMNet, left: torch.Tensor, right: torch.Tensor, repeats: int, warmup: int) -> list[float]:
    """Seconds of each timed forward; CUDA is synchronised before and after each."""
    sync = torch.cuda.synchronize if left.device.type == "cuda" else (lambda: None)
    seconds = []
    with torch.no_grad():
        for i in range(warmup + repeats):
            sync()
            start = time.perf_counter()
            model(left, right)
            sync()
            if i >= warmup:
                seconds.append(time.perf_counter() - start)
    return seconds


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA {torch.version.cuda})"
    return str(device)


def _cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _progress(total: int):
    """A tqdm bar on stderr when it is a terminal (none in logs and pipes, where errors stay one line)."""
    from tqdm import tqdm

    bar = tqdm(total=total, unit="pair", file=sys.stderr, disable=None)
    return lambda target: bar.update(1)


# ---- export ------------------------------------------------------------------------------------------

def export_command(args) -> int:
    from .export import export_onnx, require_onnx

    require_onnx()  # before the model is built: say how to install it and stop
    require_input_size(args, "the exported graph does no padding")
    if args.batch < 1:
        raise UsageError(f"--batch must be >= 1, got {args.batch}")
    output = pathlib.Path(args.onnx)
    check_writable(output, args.overwrite)
    check_max_disp(args, [args.width])
    model = build_model(args)
    export_onnx(model, output, args.height, args.width, batch=args.batch, opset=args.opset)
    print(f"dcvsm export: wrote {output} ({args.height}x{args.width}, batch {args.batch}, opset {args.opset}; "
          "inputs left, right: ImageNet-normalised float32 [B, 3, H, W]; output disparity [B, H, W])")
    return 0


# ---- train -------------------------------------------------------------------------------------------

def _size(text: str) -> tuple[int, int]:
    """'256x512' -> (256, 512): height x width."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 256x512, got {text!r}") from None
    return h, w


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated epochs such as 20,32,40, got {text!r}") from None


def train_command(args) -> int:
    from .train import TrainConfig, train

    config = TrainConfig(
        dataset=args.dataset, output_dir=args.output_dir, roots=tuple(args.root or ()),
        cost_volumes=cost_volumes(args), max_disp=args.max_disp,
        epochs=args.epochs, lr=args.lr, milestones=args.milestones, lr_gamma=args.lr_gamma,
        batch_size=args.batch_size, crop=args.crop, epoch_size=args.epoch_size, holdout_every=args.holdout_every,
        val_size=args.val_size, val_crop=args.val_crop, val_every=args.val_every,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every, max_steps=args.max_steps, max_minutes=args.max_minutes, bf16=args.bf16,
        channels_last=args.channels_last, compile=args.compile,
        clip_grad=args.clip_grad, workers=args.workers, seed=args.seed, first_scene=args.first_scene,
        device=args.device, init=args.init, resume=args.resume)
    summary = train(config)
    if int(os.environ.get("RANK", "0")) == 0:
        steps = summary["step"]
        print(f"dcvsm train: {steps} step{'' if steps == 1 else 's'}, epoch {summary['epoch']}; "
              f"outputs in {args.output_dir}")
    return 0


def add_train_parser(sub) -> None:
    p = sub.add_parser("train", help="train or fine-tune (also under torchrun for DDP)",
                       description="Train DCVSMNet on SceneFlow, KITTI, a list of your own pairs or procedural "
                                   "scenes. Defaults follow the paper: Adam, lr 1e-3 halved at epochs 20,32,40,48,56 "
                                   "of 60 (SceneFlow, procedural) or 1e-3 then 1e-4 from epoch 300 of 600 (KITTI, "
                                   "filelist). Multi-GPU: "
                                   "torchrun --nproc_per_node N -m dcvsmnet train ...")
    p.add_argument("--dataset", required=True, choices=["sceneflow", "kitti", "filelist", "procedural"])
    p.add_argument("--root", action="append",
                   help="dataset folder (kitti: give a KITTI 2015 and/or a KITTI 2012 root, --root twice; "
                        "filelist: a text file of LEFT RIGHT DISPARITY lines, see dcvsmnet.datasets)")
    p.add_argument("--output-dir", required=True, help="checkpoints, log.jsonl and curves.png go here")
    p.add_argument("--cost-volumes", help="two (or one) of gwc, gwc_subtract, norm_correlation, concat "
                                          "(default gwc,norm_correlation)")
    p.add_argument("--max-disp", type=_max_disp, default=192, help="disparity range, a multiple of 32")
    p.add_argument("--epochs", type=int, help="default: the dataset's schedule")
    p.add_argument("--lr", type=float, help="initial learning rate (default 1e-3)")
    p.add_argument("--milestones", type=_ints, help="epochs at which the learning rate drops, e.g. 20,32,40")
    p.add_argument("--lr-gamma", type=float, help="the factor of each drop (default 0.5; KITTI, filelist 0.1)")
    p.add_argument("--batch-size", type=int, default=8, help="in all (split over the torchrun processes)")
    p.add_argument("--crop", type=_size, default=(256, 512), help="training crop HEIGHTxWIDTH")
    p.add_argument("--epoch-size", type=int, default=4000, help="procedural: scenes per epoch")
    p.add_argument("--holdout-every", type=int, default=10,
                   help="kitti, filelist: every Nth image is held out for validation; 0 trains on all (the "
                        "paper's setting)")
    p.add_argument("--val-size", type=int, default=32, help="procedural: held-out scenes")
    p.add_argument("--val-crop", type=_size, help="procedural: size of the held-out scenes (default --crop)")
    p.add_argument("--val-every", type=int, default=1, help="validate every N epochs")
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps")
    p.add_argument("--log-every", type=int, default=10, help="steps")
    p.add_argument("--max-steps", type=int, help="stop (with a checkpoint) after this many steps")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this much wall time")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast (mixed precision)")
    p.add_argument("--channels-last", action="store_true",
                   help="NHWC/NDHWC weights and activations (cuDNN's native layouts; the same model)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the training step's network (its first step compiles, for minutes; "
                        "a resumed run may switch it on or off)")
    p.add_argument("--clip-grad", type=float, help="clip the gradient norm to this value (default: no clipping)")
    p.add_argument("--workers", type=int, help="DataLoader workers (file datasets; default 4, or the CPUs "
                                                "this process may use where fewer)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--first-scene", type=int, default=0,
                   help="procedural: index of the first training scene; to continue earlier runs on new "
                        "scenes with the same validation scenes, pass where the furthest of them stopped "
                        "(its --first-scene + steps x batch size)")
    p.add_argument("--device", help="cpu or cuda (default: cuda if available)")
    p.add_argument("--init", help="start from these weights (e.g. a SceneFlow model for KITTI)")
    p.add_argument("--resume", action="store_true", help="continue the run in --output-dir exactly")
    p.set_defaults(run=train_command)


# ---- the command -------------------------------------------------------------------------------------

def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcvsm", description="DCVSMNet stereo matching: depth from a rectified pair.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run on the Middlebury Motorcycle pair and write one picture")
    p.add_argument("-o", "--output", default=".", help="folder for dcvsm_demo.png (default: here)")
    p.add_argument("--overwrite", action="store_true")
    add_model_options(p)
    add_fast_options(p)
    p.set_defaults(run=demo, wants_disparities=True)  # demo, infer, eval: see load_model

    p = sub.add_parser("infer", help="disparity maps for one pair or many")
    p.add_argument("left", help="left image, folder or glob")
    p.add_argument("right", help="right image, folder or glob (matched to the left by file name)")
    p.add_argument("-o", "--output", required=True,
                   help="output file (.pfm, .png = KITTI 16-bit x256, .npy; .ply = a point cloud coloured by the left "
                        "image, x right, y down, z forward, with the geometry below), or a folder for many pairs")
    p.add_argument("--format", choices=["pfm", "png", "npy", "ply"], help="file type in an output folder (default pfm)")
    p.add_argument("--color", help="also write a colourised PNG of the disparity (one pair)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    depth = p.add_argument_group("depth instead of disparity (.pfm or .npy): focal * baseline / (disparity + doffs); "
                                 "or points (.ply)")
    depth.add_argument("--calib", help="a Middlebury / ETH3D calib.txt (cam0, baseline, doffs) for the images' "
                                       "own resolution")
    depth.add_argument("--focal", type=float, help="focal length in pixels of the input images")
    depth.add_argument("--baseline", type=float, help="the cameras' distance; the depth comes in its unit")
    depth.add_argument("--doffs", type=float, help="x-difference of the principal points in pixels (default 0)")
    depth.add_argument("--cx", type=float, help="the left image's principal point, x in pixels (.ply; default: "
                                                "the image centre)")
    depth.add_argument("--cy", type=float, help="the left image's principal point, y in pixels (.ply; default: "
                                                "the image centre)")
    add_model_options(p)
    add_fast_options(p)
    add_pad_option(p)
    p.set_defaults(run=infer, wants_disparities=True)

    p = sub.add_parser("eval", help="the paper's metrics on a benchmark: a table, a per-image CSV, a summary JSON",
                       description="Score the network on a benchmark in its official layout. KITTI 2015: "
                                   "D1-bg/fg/all, EPE; KITTI 2012: Out-Noc/All at 3 and 4 px, EPE; Middlebury "
                                   "2014: bad-2.0, EPE; ETH3D: bad-1.0, EPE (non-occluded and all); SceneFlow: "
                                   "EPE, D1 over 0 < gt < max-disp; filelist (a text file of LEFT RIGHT DISPARITY "
                                   "lines, your own pairs): EPE, bad-1/2/3, D1. The summary JSON says how images are "
                                   "averaged (pooled pixels for KITTI 2015, as its devkit).")
    p.add_argument("--dataset", required=True, metavar="NAME", help=f"one of {', '.join(DATASETS)}")
    p.add_argument("--root", required=True,
                   help="the dataset folder, or filelist's list file (see dcvsmnet.datasets for the layouts)")
    p.add_argument("--split", metavar="SPLIT",
                   help=f"{' or '.join(SPLITS)} (default: the one with ground truth: test for sceneflow, else train)")
    p.add_argument("-o", "--output-dir", default=".",
                   help="folder for <dataset>_<split>_per_image.csv and _summary.json (filelist: "
                        "filelist_<list name>_...; default: here)")
    p.add_argument("--limit", type=int, help="only the first N samples (sorted by name)")
    p.add_argument("--overwrite", action="store_true")
    add_model_options(p)
    add_fast_options(p)
    add_pad_option(p)
    p.set_defaults(run=evaluate_command, wants_disparities=True)

    p = sub.add_parser("bench", help="time the network's forward at one size on this machine",
                       description="Times the eval forward (no_grad, CUDA synchronised) on random inputs and "
                                   "prints the median and fastest run per implementation of the fused ops.")
    p.add_argument("--height", type=int, default=384, help="input height, a multiple of 32 (default 384)")
    p.add_argument("--width", type=int, default=1248, help="input width, a multiple of 32 (default 1248)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--repeats", type=int, help="timed runs (default 20 on CUDA, 5 on the CPU)")
    p.add_argument("--warmup", type=int, help="untimed runs first (default 5 on CUDA, 1 on the CPU)")
    p.add_argument("--ops", default="ext,reference",
                   help="implementations of the fused ops to time, comma separated (default ext,reference)")
    add_model_options(p)
    add_fast_options(p)
    p.set_defaults(run=bench)

    p = sub.add_parser("export", help="write the network as an ONNX file for one input size",
                       description="Exports the network for a fixed input size with ONNX-friendly versions of the "
                                   f"fused ops; it needs this package's [onnx] extra ({EXPORT_INSTALL_HINT}). "
                                   "The file does no padding: height and width must be multiples of 32.")
    p.add_argument("--onnx", required=True, help="output .onnx file")
    p.add_argument("--height", type=int, required=True, help="input height, a multiple of 32")
    p.add_argument("--width", type=int, required=True, help="input width, a multiple of 32")
    p.add_argument("--batch", type=int, default=1, help="fixed batch size of the graph (default 1)")
    p.add_argument("--opset", type=int, default=18,
                   help="ONNX opset, 18 up to the newest onnx knows and onnxruntime loads (default 18)")
    p.add_argument("--overwrite", action="store_true")
    add_model_options(p)
    p.set_defaults(run=export_command)

    add_train_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    if getattr(args, "batch_size", 1) < 1:
        print("dcvsm: error: --batch-size must be >= 1", file=sys.stderr)
        return 2
    try:
        return args.run(args)
    except (ValueError, ImportError, OSError) as error:  # OSError: a missing file, a full disk, no permission
        lines = str(error).splitlines() or [type(error).__name__]
        # A DataLoader worker's error arrives as "Caught ValueError in DataLoader worker ..." with the
        # worker's traceback: its last line is the message.
        message = lines[-1] if lines[0].startswith("Caught ") and "DataLoader worker" in lines[0] else lines[0]
        print(f"dcvsm: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dcvsm: interrupted", file=sys.stderr)
        return 130
    except (RuntimeError, MemoryError) as error:
        text = str(error)
        if not isinstance(error, (MemoryError, torch.OutOfMemoryError)) and "can't allocate memory" not in text:
            raise  # anything else is a bug: its traceback helps
        print(f"dcvsm: error: out of memory ({text.splitlines()[0] if text else type(error).__name__}); "
              "try smaller images, a smaller --max-disp or --batch-size", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
