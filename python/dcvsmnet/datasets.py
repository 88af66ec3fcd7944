"""Stereo datasets in their official directory layouts: list the samples, load one.

    samples = list_samples("kitti2015", "/data/kitti2015")        # -> [StereoSample, ...], sorted
    sample = load_sample(samples[0])                                # -> {"left", "right", "disparity", ...}

Supported layouts (root is the folder named first; the split folder itself is accepted as root too):

  kitti2015       training|testing/ image_2, image_3 [, disp_occ_0, disp_noc_0, obj_map] / *_10.png
  kitti2012       training|testing/ colored_0, colored_1 [, disp_occ, disp_noc] / *_10.png
  middlebury2014  training[FHQ]|test[FHQ]/<scene>/ im0.png, im1.png [, disp0GT.pfm, mask0nocc.png, calib.txt]
                  (MiddEval3 with its GT archive unpacked in place, or in Eval3_GT/training[FHQ]/ as the
                  authors' loader has it; a folder of full Middlebury 2014 scenes with disp0.pfm also
                  works). With several resolutions, pass one as root.
  eth3d           two_view_training|two_view_test/<scene>/ im0.png, im1.png [, calib.txt], ground truth
                  (disp0GT.pfm, mask0nocc.png) in the scene folder or in two_view_training_gt/<scene>/
  sceneflow       frames_finalpass/{TRAIN,TEST}/.../left/*.png, .../right/*.png and
                  disparity/{TRAIN,TEST}/.../left/*.pfm (FlyingThings3D); Monkaa and Driving, which have no
                  TRAIN/TEST level, count as train; a root holding several of these folders
                  (FlyingThings3D/, Monkaa/, Driving/) lists them all. The final pass only. TEST
                  leaves out the 13 sequences the authors' test list does (SCENEFLOW_TEST_LEFT_OUT).
  filelist        your own pairs: root is a text file with one pair per line, LEFT RIGHT [DISPARITY]
                  (whitespace-separated, quoted as in a shell where a path holds a space, a quote or a
                  backslash; relative paths start at the list file's folder; lines starting with # are
                  comments). DISPARITY is .pfm, .png (16-bit, disparity x 256) or .npy; 0, inf and NaN
                  mean unknown. A GwcNet-style list (the authors' filenames/*.txt) reads as it is from a
                  copy in its dataset's root. Both splits are the whole list ("train" needs a DISPARITY
                  on every line); a sample is named by its left path without the suffix.

The "train" split must have ground truth for every sample; on "test" it is used where present
(SceneFlow's TEST has it, the benchmarks' test sets do not).
"""

from __future__ import annotations

import fnmatch
import math
import pathlib
import shlex
from dataclasses import dataclass, field

import numpy as np

from . import io

SPLITS = ("train", "test")


@dataclass(frozen=True)
class StereoSample:
    """One rectified pair and where its ground truth lives.

    disparity: the left view's ground truth, or None. nonoccluded: a mask file (255 = non-occluded)
    or the KITTI noc disparity (valid = non-occluded), or None. extra: other files or values, e.g.
    "obj_map" (KITTI 2015) or "calib" (Middlebury, ETH3D).
    """

    name: str
    left: pathlib.Path
    right: pathlib.Path
    disparity: pathlib.Path | None = None
    nonoccluded: pathlib.Path | None = None
    extra: dict = field(default_factory=dict, hash=False)  # a dict: left out of the hash


@dataclass(frozen=True)
class _Layout:
    """Where one dataset keeps its files.

    kind "kitti": left, right, disparity, nonoccluded and extra name folders of equally named files;
    kind "scenes": they name files inside one folder per scene (ground truth may sit in a sibling
    "<split folder>_gt" tree); kind "sceneflow": left and right name the view folders and disparity
    the tree that mirrors frames_finalpass. splits: split -> folder name pattern.
    disparity: candidate names, the first that exists is used.
    """

    kind: str
    splits: dict
    left: str
    right: str
    disparity: tuple[str, ...]
    nonoccluded: str | None = None
    extra: dict = field(default_factory=dict)


LAYOUTS: dict[str, _Layout] = {
    "kitti2015": _Layout("kitti", {"train": "training", "test": "testing"}, "image_2", "image_3",
                         ("disp_occ_0",), "disp_noc_0", {"obj_map": "obj_map"}),
    "kitti2012": _Layout("kitti", {"train": "training", "test": "testing"}, "colored_0", "colored_1",
                         ("disp_occ",), "disp_noc"),
    "middlebury2014": _Layout("scenes", {"train": "training[FHQ]", "test": "test[FHQ]"}, "im0.png", "im1.png",
                              ("disp0GT.pfm", "disp0.pfm"), "mask0nocc.png", {"calib": "calib.txt"}),
    "eth3d": _Layout("scenes", {"train": "two_view_training", "test": "two_view_test"}, "im0.png", "im1.png",
                     ("disp0GT.pfm",), "mask0nocc.png", {"calib": "calib.txt"}),
    "sceneflow": _Layout("sceneflow", {"train": "TRAIN", "test": "TEST"}, "left", "right", ("disparity",)),
}
FILE_LIST = "filelist"  # a text file naming the pairs (_listed_samples), not a folder layout
DATASETS = (*LAYOUTS, FILE_LIST)
KITTI_FRAME = "*_10.png"  # the reference frame of each KITTI pair (the _11 frames have no ground truth)
SCENEFLOW_FRAMES = "frames_finalpass"
# FlyingThings3D TEST sequences that the authors' filenames/sceneflow_test.txt (4370 of the 4500
# images, as in GwcNet's list) leaves out; the test split leaves them out too, so that SceneFlow
# figures compare with the paper's.
SCENEFLOW_TEST_LEFT_OUT = frozenset(
    "TEST/" + s for s in ("A/0004", "A/0072", "A/0084", "A/0096", "A/0139", "A/0142", "B/0031", "B/0115",
                          "B/0132", "C/0018", "C/0043", "C/0074", "C/0142"))


# ---- listing -----------------------------------------------------------------------------------------

def list_samples(dataset: str, root, split: str = "train") -> list[StereoSample]:
    """The samples of `dataset` under `root`, sorted by name.

    Raises ValueError naming the problem: an unknown dataset or split, a missing root, no samples
    (saying which folder was searched), a missing right image or (on "train") ground truth.
    """
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {', '.join(DATASETS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    root = pathlib.Path(root)
    if dataset == FILE_LIST:
        return sorted(_listed_samples(root, split), key=lambda s: s.name)
    if not root.is_dir():
        raise ValueError(f"dataset root {root}: no such folder")
    layout = LAYOUTS[dataset]
    if layout.kind == "sceneflow":
        samples = _sceneflow_samples(layout, root, split)
    else:
        folder = _split_folder(layout, root, split)
        samples = (_kitti_samples if layout.kind == "kitti" else _scene_samples)(layout, folder, split)
    return sorted(samples, key=lambda s: s.name)


def kitti_layout(root) -> str:
    """Which KITTI a root holds: "kitti2015" (image_2/) or "kitti2012" (colored_0/), in it or in its training/."""
    root = pathlib.Path(root)
    for name in ("kitti2015", "kitti2012"):
        layout = LAYOUTS[name]
        if any((folder / layout.left).is_dir() for folder in (root, root / layout.splits["train"])):
            return name
    raise ValueError(f"{root}: neither a KITTI 2015 (training/image_2) nor a KITTI 2012 (training/colored_0) folder")


def _holds_samples(layout: _Layout, folder: pathlib.Path) -> bool:
    if layout.kind == "kitti":
        return (folder / layout.left).is_dir()
    return any((d / layout.left).is_file() for d in folder.iterdir() if d.is_dir())


def _split_folder(layout: _Layout, root: pathlib.Path, split: str) -> pathlib.Path:
    """root/<split folder>, or root itself when it is a split folder (KITTI's training/, trainingH/)."""
    pattern = layout.splits[split]
    if _holds_samples(layout, root):
        others = [s for s, p in layout.splits.items() if s != split and fnmatch.fnmatchcase(root.name, p)]
        if others:
            raise ValueError(f"{root} is the {others[0]} split; for split {split!r} pass its parent as root")
        return root
    found = sorted(d for d in root.iterdir() if d.is_dir() and fnmatch.fnmatchcase(d.name, pattern))
    if not found:
        what = f"{layout.left}/" if layout.kind == "kitti" else f"scene folders with {layout.left}"
        raise ValueError(f"no samples: {root} has no {pattern} folder and no {what} of its own")
    if len(found) > 1:
        raise ValueError(f"{root} holds {', '.join(d.name for d in found)}: pass one of them as the root")
    return found[0]


def _required(path: pathlib.Path, what: str) -> pathlib.Path:
    if not path.is_file():
        raise ValueError(f"{path}: no such file ({what})")
    return path


def _ground_truth(candidates, split: str, what: str) -> pathlib.Path | None:
    """The first existing candidate; on "train" one must exist."""
    candidates = list(candidates)
    for path in candidates:
        if path.is_file():
            return path
    if split == "train":
        raise ValueError(f"{candidates[0]}: no such file ({what}; the train split needs ground truth)")
    return None


def _optional(path: pathlib.Path) -> pathlib.Path | None:
    return path if path.is_file() else None


def _first(folders: list[pathlib.Path], name: str) -> pathlib.Path | None:
    return next((f / name for f in folders if (f / name).is_file()), None)


def is_hidden(path: pathlib.Path) -> bool:
    """A dot file, such as the "._<name>" AppleDouble files macOS archives put beside every file."""
    return path.name.startswith(".")


def _kitti_samples(layout: _Layout, folder: pathlib.Path, split: str) -> list[StereoSample]:
    left_dir = folder / layout.left
    lefts = sorted(p for p in left_dir.glob(KITTI_FRAME) if not is_hidden(p) and p.is_file())
    if not lefts:
        raise ValueError(f"no samples: no {KITTI_FRAME} files in {left_dir}")
    samples = []
    for left in lefts:
        name = left.name
        samples.append(StereoSample(
            name=left.stem,
            left=left,
            right=_required(folder / layout.right / name, f"the right image of {left}"),
            disparity=_ground_truth([folder / d / name for d in layout.disparity], split,
                                    f"the ground truth of {left}"),
            nonoccluded=_optional(folder / layout.nonoccluded / name) if layout.nonoccluded else None,
            extra={key: p for key, d in layout.extra.items() if (p := _optional(folder / d / name))},
        ))
    return samples


def _scene_samples(layout: _Layout, folder: pathlib.Path, split: str) -> list[StereoSample]:
    scenes = sorted(d for d in folder.iterdir() if d.is_dir() and (d / layout.left).is_file())
    if not scenes:
        raise ValueError(f"no samples: no <scene>/{layout.left} in {folder}")
    # Ground truth beside the images, or in a sibling tree: ETH3D ships <split>_gt/; the authors'
    # Middlebury loader reads Eval3_GT/<split>/.
    gt_trees = [folder.parent / f"{folder.name}_gt", folder.parent / "Eval3_GT" / folder.name]
    samples = []
    for scene in scenes:
        homes = [scene] + [tree / scene.name for tree in gt_trees]
        samples.append(StereoSample(
            name=scene.name,
            left=scene / layout.left,
            right=_required(scene / layout.right, f"the right image of scene {scene.name}"),
            disparity=_ground_truth([h / n for n in layout.disparity for h in homes], split,
                                    f"the ground truth of scene {scene.name}"),
            nonoccluded=_first(homes, layout.nonoccluded) if layout.nonoccluded else None,
            extra={key: p for key, name in layout.extra.items() if (p := _first(homes, name))},
        ))
    return samples


def _sceneflow_samples(layout: _Layout, root: pathlib.Path, split: str) -> list[StereoSample]:
    if (root / SCENEFLOW_FRAMES).is_dir():
        bases = [(root, "")]
    else:  # a folder of sub-datasets: FlyingThings3D/, Monkaa/, Driving/
        bases = [(d, f"{d.name}/") for d in sorted(root.iterdir()) if (d / SCENEFLOW_FRAMES).is_dir()]
        if not bases:
            raise ValueError(f"no samples: {root} has no {SCENEFLOW_FRAMES} folder (nor sub-folders with one)")
    searched, samples = [], []
    for base, prefix in bases:
        frames = base / SCENEFLOW_FRAMES
        split_dirs = [frames / p for p in layout.splits.values() if (frames / p).is_dir()]
        if split_dirs:  # FlyingThings3D: TRAIN/ and TEST/
            top = frames / layout.splits[split]
            if not top.is_dir():
                continue
        elif split == "train":  # Monkaa, Driving: every sequence is training data
            top = frames
        else:
            continue
        searched.append(str(top))
        for left in sorted(top.rglob("*.png")):
            if left.parent.name != layout.left or any(is_hidden(pathlib.Path(p)) for p in left.relative_to(top).parts):
                continue  # also files in hidden folders (.ipynb_checkpoints/left/...)
            rel = left.relative_to(frames)
            sequence = rel.parent.parent
            if split_dirs and sequence.as_posix() in SCENEFLOW_TEST_LEFT_OUT:
                continue
            samples.append(StereoSample(
                name=prefix + (sequence / left.stem).as_posix(),
                left=left,
                right=_required(frames / sequence / layout.right / left.name, f"the right image of {left}"),
                disparity=_ground_truth([base / layout.disparity[0] / rel.with_suffix(".pfm")], split,
                                        f"the ground truth of {left}"),
            ))
    if not samples:
        where = ", ".join(searched) if searched else f"{root} (no {layout.splits[split]} folder)"
        raise ValueError(f"no samples: no {layout.left}/*.png under {where}")
    return samples


def _listed_samples(list_file: pathlib.Path, split: str) -> list[StereoSample]:
    if list_file.is_dir():
        raise ValueError(f"{list_file} is a folder; the filelist dataset reads a text file of "
                         "LEFT RIGHT [DISPARITY] lines (see dcvsmnet.datasets)")
    if not list_file.is_file():
        raise ValueError(f"file list {list_file}: no such file")
    # _read_bytes: the readers' errors for an unreadable file; utf-8-sig: a BOM; surrogateescape: any bytes.
    text = io._read_bytes(list_file).decode("utf-8-sig", errors="surrogateescape")
    samples, line_of = [], {}  # line_of: resolved left image, and pair name -> the line that gave it
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"line {number} of {list_file}"
        try:
            fields = shlex.split(line)  # not comments=True: that cuts a name such as "a#1.png"
        except ValueError as error:  # "No closing quotation"
            raise ValueError(f"{where}: {error} (quote a path that holds a quote, a space or a backslash, "
                             "as in a shell)") from None
        if len(fields) not in (2, 3):
            raise ValueError(f"{where}: expected LEFT RIGHT [DISPARITY], got {len(fields)} "
                             f"field{'s' * (len(fields) > 1)}: {line.strip()[:80]!r}")
        if len(fields) == 2 and split == "train":
            raise ValueError(f"{where} gives no DISPARITY, which training and evaluation need on every line")
        if len(fields) == 3 and pathlib.PurePath(fields[2]).suffix.lower() not in io.DISPARITY_READERS:
            raise ValueError(f"{where}: {fields[2]} is not a disparity file (.pfm, .png or .npy)")
        # A relative path starts at the list's folder; an absolute one stays as it is.
        left = _required(list_file.parent / fields[0], f"the left image on {where}")
        right = _required(list_file.parent / fields[1], f"the right image on {where}")
        disparity = _required(list_file.parent / fields[2], f"the ground truth on {where}") if fields[2:] else None
        name, image = pathlib.PurePath(fields[0]).with_suffix("").as_posix(), left.resolve()
        if image in line_of:
            raise ValueError(f"{where} lists the left image of line {line_of[image]} again: {fields[0]}")
        if name in line_of:
            raise ValueError(f"{where} repeats the pair name {name!r} of line {line_of[name]} (a pair is named "
                             "by its left path without the suffix)")
        line_of[image] = line_of[name] = number
        samples.append(StereoSample(name, left, right, disparity))
    if not samples:
        raise ValueError(f"no samples: {list_file} lists no pairs")
    return samples


# ---- loading -----------------------------------------------------------------------------------------

def load_sample(sample: StereoSample) -> dict:
    """Read one sample.

    Returns "left", "right": uint8 [H, W, 3] RGB (grayscale repeated); "disparity": float32 [H, W]
    with invalid pixels 0 (KITTI's 0, Middlebury's and ETH3D's inf, any NaN or negative value), or
    None; "nonoccluded": bool [H, W] (all True where unknown); and, where the sample has them,
    "foreground": bool [H, W] (KITTI 2015 obj_map > 0) and "ndisp": int (calib.txt).
    Raises ValueError (io.UnreadableFileError for a bad file) naming the file; images or maps of
    different sizes are refused.
    """
    if not isinstance(sample, StereoSample):
        raise TypeError(f"sample must be a StereoSample, got {type(sample).__name__}")
    left, right = io.read_image(sample.left), io.read_image(sample.right)
    if left.shape != right.shape:
        raise ValueError(f"{sample.left} is {_size(left)} but {sample.right} is {_size(right)}")
    out = {"left": left, "right": right, "disparity": None,
           "nonoccluded": np.ones(left.shape[:2], dtype=bool)}

    def same_size(array: np.ndarray, path) -> np.ndarray:
        if array.shape[:2] != left.shape[:2]:
            raise ValueError(f"{path} is {_size(array)} but {sample.left} is {_size(left)}")
        return array

    if sample.disparity is not None:
        disparity = same_size(io.read_disparity(sample.disparity), sample.disparity)
        out["disparity"] = np.where(np.isfinite(disparity) & (disparity > 0), disparity, 0).astype(np.float32)
    if sample.nonoccluded is not None:
        values = same_size(_read_map(sample.nonoccluded), sample.nonoccluded)
        # A KITTI noc disparity is 16-bit (valid = non-occluded); a mask is 8-bit (255 = non-occluded).
        out["nonoccluded"] = values > 0 if values.dtype == np.uint16 else values == 255
    if "obj_map" in sample.extra:
        out["foreground"] = same_size(_read_map(sample.extra["obj_map"]), sample.extra["obj_map"]) > 0
    if "calib" in sample.extra:
        calib = read_calib(sample.extra["calib"])
        if "ndisp" in calib:
            out["ndisp"] = int(calib["ndisp"])
        check_calib_size(calib, sample.extra["calib"], left.shape[:2], sample.left)
    return out


def read_calib(path) -> dict[str, float | str]:
    """Middlebury / ETH3D calib.txt -> {key: value}: numbers as float, camera matrices as text."""
    # _read_bytes: the readers' errors for a missing or unreadable file; utf-8-sig: the BOM Notepad writes.
    text = io._read_bytes(path).decode("utf-8-sig", errors="replace")
    values: dict[str, float | str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise io.UnreadableFileError(f"{path}: line {number} is not key=value: {line.strip()[:40]!r}")
        try:
            values[key.strip()] = float(value)
        except ValueError:
            values[key.strip()] = value.strip()  # cam0=[...]
    for key in ("ndisp", "width", "height"):
        value = values.get(key, 0.0)
        if not isinstance(value, float) or not math.isfinite(value) or value < 0 or value != int(value):
            raise io.UnreadableFileError(f"{path}: {key}={value!r} is not a whole number")
    return values


def check_calib_size(calib: dict, calib_path, size: tuple[int, int], image_path) -> None:
    """A calib.txt's width and height (when it has them) must be the image's (height, width) `size`."""
    if {"width", "height"} <= calib.keys() and (int(calib["height"]), int(calib["width"])) != tuple(size):
        raise ValueError(f"{calib_path} gives {int(calib['width'])}x{int(calib['height'])} "
                         f"but {image_path} is {size[1]}x{size[0]} (calib.txt of another resolution?)")


def _read_map(path) -> np.ndarray:
    """A one-channel PNG as stored (uint8 or uint16 [H, W]); a gray image saved as RGB is accepted."""
    values = io._decode(path)
    if values.ndim == 3:
        if not (values == values[:, :, :1]).all():
            raise io.UnreadableFileError(f"{path}: expected a one-channel map, got {values.shape[2]} unequal channels")
        values = values[:, :, 0]
    if values.dtype not in (np.uint8, np.uint16):
        raise io.UnreadableFileError(f"{path}: expected an 8- or 16-bit map, got {values.dtype}")
    return values


def _size(array: np.ndarray) -> str:
    return f"{array.shape[1]}x{array.shape[0]}"
