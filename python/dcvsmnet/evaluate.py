"""Benchmark evaluation: the metrics each paper table reports, per image and for the set.

    result = evaluate(model, "kitti2015", "/data/kitti2015", output_dir="eval/")
    result.summary["metrics"]   # {"D1-bg": ..., "D1-fg": ..., "D1-all": ..., "EPE": ...}

The predictor is a DCVSMNet (run through `dcvsmnet.predict`) or any callable
(left uint8 [H, W, 3], right uint8 [H, W, 3]) -> disparity float32 [H, W].

Definitions (the per-image values come from `dcvsmnet.metrics`): EPE = mean |e| in px;
D1 = |e| > 3 px and |e| > 5 % of the ground truth; bad-x and KITTI 2012's Out-x = |e| > x px.
Rates are in percent. Pixels counted: every pixel with a ground truth ("all"), those of them that
are non-occluded ("noc"), KITTI 2015's foreground (obj_map > 0) and background. Each dataset's
`Protocol` says how the set's value is formed, following its official evaluation code where there
is one, and where the convention comes from; the summary also gives the other averaging.
"""

from __future__ import annotations

import csv
import io as _stdio
import json
import math
import pathlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from . import io
from .datasets import DATASETS, FILE_LIST, StereoSample, list_samples, load_sample
from .inference import check_padding, predict
from .metrics import bad_pixel_rate, d1_error, end_point_error

REGIONS = ("all", "noc", "fg", "bg")


@dataclass(frozen=True)
class Metric:
    """name: the column; kind: "epe", "d1" or "bad" (|e| > threshold px); region: one of REGIONS."""

    name: str
    kind: str
    region: str
    threshold: float = 0.0

    @property
    def unit(self) -> str:
        return "px" if self.kind == "epe" else "%"

    def per_image(self, est: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float:
        if self.kind == "epe":
            return end_point_error(est, gt, mask).item()
        if self.kind == "d1":
            return 100 * d1_error(est, gt, mask).item()
        return 100 * bad_pixel_rate(est, gt, mask, self.threshold).item()


@dataclass(frozen=True)
class Protocol:
    """How one benchmark is scored.

    pooled: the set's value is pixel-pooled (errors summed over all images / pixels summed), else
      the mean of the per-image values. split: the split papers report (the one with ground truth).
    in_range: count only pixels with 0 < gt < max_disp. min_in_range: leave an image out of the
      set when fewer than this fraction of its valid pixels are in range. crop: (height, width); an
      image larger than that is cut to its bottom-right part of that size (in each dimension where it
      is larger) before prediction and scoring. source: the convention's origin.
    """

    metrics: tuple[Metric, ...]
    pooled: bool
    split: str
    source: str
    in_range: bool = False
    min_in_range: float = 0.0
    crop: tuple[int, int] | None = None


def _bad(threshold: float, region: str, name: str | None = None) -> Metric:
    return Metric(name or f"bad-{threshold:.1f}-{region}", "bad", region, threshold)


PROTOCOLS: dict[str, Protocol] = {
    "kitti2015": Protocol(
        (Metric("D1-bg", "d1", "bg"), Metric("D1-fg", "d1", "fg"), Metric("D1-all", "d1", "all"),
         Metric("EPE", "epe", "all")),
        pooled=True, split="train",
        source="KITTI 2015 devkit (evaluate_scene_flow.cpp): error and pixel counts summed over the set; "
               "disp_occ_0 (all pixels with ground truth); foreground = obj_map > 0"),
    "kitti2012": Protocol(
        (_bad(3, "noc", "Out-Noc-3"), _bad(3, "all", "Out-All-3"), _bad(4, "noc", "Out-Noc-4"),
         _bad(4, "all", "Out-All-4"), Metric("EPE-Noc", "epe", "noc"), Metric("EPE-All", "epe", "all")),
        pooled=False, split="train",
        source="KITTI 2012 devkit (evaluate_stereo.cpp): per-image rates and EPE on disp_noc and disp_occ, "
               "then their mean over the images"),
    "middlebury2014": Protocol(
        (_bad(2, "noc"), _bad(2, "all"), Metric("EPE-noc", "epe", "noc"), Metric("EPE-all", "epe", "all")),
        pooled=False, split="train",
        source="the authors' test_mid.py: per-image values, then their plain mean (the Middlebury site "
               "weights images instead); noc = mask0nocc == 255; every pixel with a finite ground truth "
               "counts (the authors also drop gt >= max_disp); thresholds at the resolution evaluated"),
    "eth3d": Protocol(
        (_bad(1, "noc"), _bad(1, "all"), Metric("EPE-noc", "epe", "noc"), Metric("EPE-all", "epe", "all")),
        pooled=False, split="train",
        source="the authors' test_eth3d.py: per-image values, then their mean; noc = mask0nocc == 255"),
    "sceneflow": Protocol(
        (Metric("EPE", "epe", "all"), Metric("D1", "d1", "all")),
        pooled=False, split="test", in_range=True, min_in_range=0.1, crop=(512, 960),
        source="the authors' train_sceneflow.py / utils/metrics.py / sceneflow_dataset.py: each 960x540 "
               "image cut to its bottom 512 rows (the network sees 960x512); pixels with 0 < gt < max_disp; "
               "per-image values, then their mean; images with in-range pixels under 10 % of their "
               "valid pixels are left out; FlyingThings3D TEST without the 13 sequences their "
               "filenames/sceneflow_test.txt leaves out (4370 images)"),
    "filelist": Protocol(
        (Metric("EPE-all", "epe", "all"), _bad(1, "all"), _bad(2, "all"), _bad(3, "all"),
         Metric("D1-all", "d1", "all")),
        pooled=False, split="train",
        source="ours, for a list of your own pairs: every pixel with ground truth counts; per-image values, "
               "then their mean"),
}
assert set(PROTOCOLS) == set(DATASETS)

POOLED = "pixels pooled over the set (errors summed over all images / pixels summed)"
MEAN = "mean of the per-image values"


@dataclass
class Evaluation:
    """rows: one dict per image (name, each metric, pixels per region, counted); summary: the JSON."""

    summary: dict
    rows: list[dict] = field(default_factory=list)

    @property
    def metrics(self) -> dict[str, float]:
        return self.summary["metrics"]


def get_protocol(dataset: str) -> Protocol:
    if dataset not in PROTOCOLS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {', '.join(DATASETS)}")
    return PROTOCOLS[dataset]


def output_paths(output_dir, dataset: str, split: str, root=None) -> tuple[pathlib.Path, pathlib.Path]:
    """(per-image CSV, summary JSON) that `evaluate` writes into output_dir: <dataset>_<split>_per_image.csv
    and _summary.json; for a file list (root) filelist_<its name without the suffix>_..."""
    listed = dataset == FILE_LIST and root is not None  # its splits are the whole list
    stem = pathlib.Path(output_dir) / f"{dataset}_{pathlib.Path(root).stem if listed else split}"
    return stem.with_name(stem.name + "_per_image.csv"), stem.with_name(stem.name + "_summary.json")


def require_ground_truth(samples: Sequence[StereoSample], dataset: str, split: str) -> None:
    """ValueError unless every sample has a ground-truth disparity."""
    missing = [s.name for s in samples if s.disparity is None]
    if missing:
        raise ValueError(f"{dataset} {split}: no ground truth for {len(missing)} of {len(samples)} samples "
                         f"(first: {missing[0]}); evaluate a split with ground truth")


def _as_predictor(predictor, pad: str = "zeros") -> tuple[Callable, int | None]:
    check_padding(pad)  # before any image is read
    if isinstance(predictor, torch.nn.Module):
        config = getattr(predictor, "config", None)
        return (lambda left, right: predict(predictor, left, right, pad=pad)), getattr(config, "max_disp", None)
    if not callable(predictor):
        raise TypeError(f"predictor must be a DCVSMNet or a callable (left, right) -> disparity, "
                         f"got {type(predictor).__name__}")
    if pad != "zeros":
        raise ValueError(f"pad={pad!r} is for a network; a callable predictor pads its images itself")
    return predictor, None


def evaluate(predictor, dataset: str, root=None, split: str | None = None, *,
             samples: Sequence[StereoSample] | None = None, limit: int | None = None,
             output_dir=None, max_disp: int | None = None, progress: Callable[[str], None] | None = None,
             description: str | None = None, pad: str = "zeros") -> Evaluation:
    """Score `predictor` on `dataset` and (with output_dir) write the per-image CSV and summary JSON.

    root/split: where to list the samples (split defaults to the protocol's); or pass `samples`
    already listed. limit: the first N samples. max_disp: the range of in-range protocols
    (SceneFlow); default the model's, else 192. progress(name) is called after each image;
    description goes into the summary (e.g. the model). pad: how `predict` pads a network's images
    (`PADDINGS`; a callable predictor pads its own). Writes are atomic; existing files are replaced.
    """
    protocol = get_protocol(dataset)
    predict_fn, model_max_disp = _as_predictor(predictor, pad)
    split = protocol.split if split is None else split
    if max_disp is None:
        max_disp = model_max_disp or 192
    if isinstance(max_disp, bool) or not isinstance(max_disp, int) or max_disp <= 0:
        raise ValueError(f"max_disp must be a positive int, got {max_disp!r}")
    if description is not None and not isinstance(description, str):  # it goes into the JSON
        raise ValueError(f"description must be a str or None, got {type(description).__name__}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit must be a positive int or None, got {limit!r}")
    if samples is None:
        if root is None:
            raise ValueError("pass root (the dataset folder) or samples")
        samples = list_samples(dataset, root, split)
    samples = list(samples)[:limit]
    if not samples:
        raise ValueError("no samples to evaluate")
    require_ground_truth(samples, dataset, split)

    rows, seconds = [], 0.0
    for sample in samples:
        data = crop_sample(load_sample(sample), protocol.crop)
        start = time.perf_counter()
        estimate = np.asarray(predict_fn(data["left"], data["right"]), dtype=np.float32)
        seconds += time.perf_counter() - start
        if estimate.shape != data["disparity"].shape:
            raise ValueError(f"the predictor returned shape {estimate.shape} for {sample.left}, "
                             f"expected {data['disparity'].shape}")
        if not np.isfinite(estimate).all():  # NaN compares False: it would pass every threshold
            raise ValueError(f"the predictor returned {int((~np.isfinite(estimate)).sum())} non-finite "
                             f"disparities for {sample.left}")
        rows.append(score_image(protocol, sample, data, estimate, max_disp))
        if progress is not None:
            progress(sample.name)

    summary = summarize(protocol, rows)
    summary = {"dataset": dataset, "split": split,
               "root": str(pathlib.Path(root).resolve()) if root is not None else None,
               **({"max_disp": max_disp} if protocol.in_range else {}),
               "description": description, "padding": pad if isinstance(predictor, torch.nn.Module) else None,
               "seconds_per_image": seconds / len(samples), **summary}
    result = Evaluation(summary, rows)
    if output_dir is not None:
        write_outputs(result, *output_paths(output_dir, dataset, split, root))
    return result


def crop_sample(data: dict, size: tuple[int, int] | None) -> dict:
    """`load_sample`'s arrays cut to their bottom-right `size` where they are larger (see Protocol.crop)."""
    if size is None:
        return data
    height, width = data["left"].shape[:2]
    top, left = max(height - size[0], 0), max(width - size[1], 0)
    return {key: value[top:, left:] if isinstance(value, np.ndarray) else value for key, value in data.items()}


def score_image(protocol: Protocol, sample: StereoSample, data: dict, estimate: np.ndarray,
                max_disp: int) -> dict:
    """One row: each metric of the protocol on this image, the pixels of each region used, and
    whether the image counts in the set. estimate: float32 [H, W]; data: `load_sample`'s dict."""
    gt = data["disparity"]
    valid = gt > 0
    counted = bool(valid.any())  # an image without a ground-truth pixel says nothing: left out, and listed
    if protocol.in_range:
        in_range = valid & (gt < max_disp)
        # The authors' rule: skip images whose in-range share of the valid pixels is too small.
        counted = bool(in_range.sum() >= protocol.min_in_range * max(valid.sum(), 1) and in_range.any())
        valid = in_range
    regions = {"all": valid,
               "noc": valid & data["nonoccluded"] if sample.nonoccluded is not None else None}
    if "foreground" in data:
        regions["fg"], regions["bg"] = valid & data["foreground"], valid & ~data["foreground"]
    est_t, gt_t = torch.from_numpy(estimate), torch.from_numpy(gt)
    row: dict = {"name": sample.name}
    pixels: dict = {}
    for metric in protocol.metrics:
        mask = regions.get(metric.region)
        if mask is None:  # unknown for this image (no mask / obj_map file): left out, not guessed
            row[metric.name], pixels[metric.region] = math.nan, 0
            continue
        pixels[metric.region] = int(mask.sum())
        row[metric.name] = metric.per_image(est_t, gt_t, torch.from_numpy(mask)) if mask.any() else math.nan
    row.update({f"pixels-{region}": pixels[region] for region in REGIONS if region in pixels})
    row["counted"] = counted
    return row


def summarize(protocol: Protocol, rows: list[dict]) -> dict:
    """The set's values in both conventions, the protocol's first; NaN (null in JSON) where no image has
    pixels for a metric."""
    counted = [r for r in rows if r["counted"]]
    both = {}
    for pooled in (True, False):
        values = {}
        for metric in protocol.metrics:
            pairs = [(r[metric.name], r[f"pixels-{metric.region}"]) for r in counted
                     if r[f"pixels-{metric.region}"] > 0 and math.isfinite(r[metric.name])]
            if not pairs:
                values[metric.name] = math.nan
            elif pooled:  # a per-image rate times its pixels is its count of bad pixels (or summed error)
                values[metric.name] = sum(v * n for v, n in pairs) / sum(n for _, n in pairs)
            else:
                values[metric.name] = sum(v for v, _ in pairs) / len(pairs)
        both[pooled] = values
    return {
        "images": len(counted),
        "images_left_out": [r["name"] for r in rows if not r["counted"]],
        "metrics": both[protocol.pooled],
        "units": {m.name: m.unit for m in protocol.metrics},
        "averaging": POOLED if protocol.pooled else MEAN,
        "convention": protocol.source,
        "other_averaging": {"averaging": MEAN if protocol.pooled else POOLED, "metrics": both[not protocol.pooled]},
    }


def _json_ready(value):
    """NaN -> None, so the file is standard JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value


def write_outputs(result: Evaluation, csv_path, json_path) -> None:
    """The per-image rows as CSV (empty cells for unknown values) and the summary as JSON, each atomic.
    Both are formed before either is written, so a summary that JSON cannot hold replaces neither file."""
    summary = json.dumps(_json_ready(result.summary), indent=2, allow_nan=False) + "\n"
    text = _stdio.StringIO()
    columns = list(result.rows[0]) if result.rows else ["name"]
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in result.rows:
        writer.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else
                             f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    with io.atomic_output(csv_path) as f:
        f.write(text.getvalue().encode(errors="surrogateescape"))  # a file name's bytes that are not UTF-8
    with io.atomic_output(json_path) as f:
        f.write(summary.encode())
