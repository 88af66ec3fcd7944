"""Training: `dcvsm train` and `train(TrainConfig(...))`.

One loop for the data sources: SceneFlow, KITTI and a list of your own pairs (`datasets.list_samples`)
and the procedural generator (`procedural.generate`, rendered on the training device). The defaults are the
paper's: Adam (0.9, 0.999), lr 1e-3 halved at epochs 20, 32, 40, 48, 56 of 60 (SceneFlow; the
procedural schedule has the same shape over epochs of `epoch_size` scenes) or 1e-3 then 1e-4 from
epoch 300 of 600 (KITTI fine-tuning, and a list of your pairs), loss weights 1.0 / 0.3
(`losses.disparity_loss`), random crops of 256x512, the authors' asymmetric colour jitter and occluding
patch in the right view.

Runs are exactly resumable: what a step sees depends only on (seed, epoch, position) (the data order
is a seeded permutation per epoch, each sample's augmentation has its own seeded generator), and a
checkpoint holds the model, optimiser, scheduler, position and RNG states. Under `torchrun` each
process trains one replica (DistributedDataParallel; NCCL on GPUs, gloo on CPU); rank 0 alone logs
and writes checkpoints.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import pickle
import random
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from . import _numpy_state, io
# STATE_FILE: everything needed to resume
from .checkpoint import STATE_FILE, load_checkpoint, load_error, save_checkpoint
from .config import DCVSMNetConfig, check_max_disp_fits
from .datasets import FILE_LIST, kitti_layout, list_samples, load_sample
from .evaluate import PROTOCOLS, crop_sample
from .inference import normalize, parse_device, predict
from .losses import disparity_loss
from .metrics import bad_pixel_rate, d1_error, end_point_error, valid_mask
from .model import INPUT_STRIDE, DCVSMNet, check_size, to_channels_last
from .procedural import generate

BEST_FILE = "best.pt"  # the weights with the lowest validation EPE (our checkpoint format)
FINAL_FILE = "final.pt"
LOG_FILE = "log.jsonl"
CURVES_FILE = "curves.png"
RUN_FILES = (STATE_FILE, BEST_FILE, FINAL_FILE, LOG_FILE, CURVES_FILE)  # what a run writes


@dataclass(frozen=True)
class Schedule:
    epochs: int
    lr: float
    milestones: tuple[int, ...]  # epochs at which the learning rate is multiplied by gamma
    gamma: float
    occlusion_patch_probability: float  # of the authors' occluding patch in the right view


FINE_TUNING = Schedule(600, 1e-3, (300,), 0.1, 0.2)  # the authors' KITTI schedule
SCHEDULES = {
    "sceneflow": Schedule(60, 1e-3, (20, 32, 40, 48, 56), 0.5, 0.5),
    "kitti": FINE_TUNING,
    FILE_LIST: FINE_TUNING,  # your own pairs
    "procedural": Schedule(60, 1e-3, (20, 32, 40, 48, 56), 0.5, 0.5),
}
FILE_DATASETS = ("sceneflow", "kitti", FILE_LIST)
MAX_SEED = 2**20  # training and validation seeds of different runs stay apart (see _training_seed)
MAX_FIRST_SCENE = 2**39  # leaves a run 2**39 scenes below _training_seed's 2**40 per seed
# What a resumed run must share with the one it continues (epochs may grow; the rest is free). The
# validation set too: the best checkpoint is chosen by comparing its EPE across calls.
RUN_DEFINING = ("dataset", "roots", "cost_volumes", "max_disp", "lr", "milestones", "lr_gamma", "batch_size",
                "crop", "epoch_size", "holdout_every", "val_size", "val_crop", "bf16", "channels_last", "clip_grad",
                "seed", "first_scene", "ops", "init")


def default_workers() -> int:
    """DataLoader workers: 4, or fewer where this process may use fewer CPUs (more than that only
    makes torch warn and the loader slower)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return min(4, cpus)


@dataclass(frozen=True)
class TrainConfig:
    """A training run. None means the dataset's default from `SCHEDULES`."""

    dataset: str
    output_dir: str
    roots: tuple[str, ...] = ()  # sceneflow: one root; kitti: KITTI 2015 and/or 2012 roots; filelist: list files
    cost_volumes: tuple[str, ...] = ("gwc", "norm_correlation")
    max_disp: int = 192
    epochs: int | None = None
    lr: float | None = None
    milestones: tuple[int, ...] | None = None
    lr_gamma: float | None = None
    batch_size: int = 8  # in all: each of N processes takes batch_size / N (the authors' global batch)
    crop: tuple[int, int] = (256, 512)
    epoch_size: int = 4000  # procedural: scenes per epoch (the file datasets' epoch is the file list)
    val_size: int = 32  # procedural: held-out scenes (validation crop = `val_crop`)
    val_crop: tuple[int, int] | None = None  # procedural; default `crop`
    val_every: int = 1  # epochs
    holdout_every: int = 10  # kitti, filelist: every Nth image is held out for validation; 0: train on all (the paper)
    checkpoint_every: int = 500  # steps
    log_every: int = 10  # steps
    max_steps: int | None = None  # stop (with a checkpoint) after this many steps in all
    max_minutes: float | None = None  # stop (with a checkpoint) after this much wall time in this process
    bf16: bool = False
    channels_last: bool = False  # NHWC / NDHWC weights and activations (cuDNN's native layouts)
    compile: bool = False  # torch.compile the training forward and backward (not the validation)
    clip_grad: float | None = None  # max gradient norm; None: no clipping (the authors')
    workers: int | None = None  # DataLoader workers (file datasets); None: `default_workers()`
    seed: int = 0
    # procedural: the index of the first training scene. A run that continues earlier ones (--init)
    # passes where the furthest of them stopped (its first_scene + steps x batch_size), so that it
    # trains on new scenes while its validation scenes (which depend on `seed` alone) stay theirs and
    # its best EPE compares with theirs.
    first_scene: int = 0
    device: str | None = None  # default: cuda if available
    ops: str = "ext"
    init: str | None = None  # weights to start from (e.g. a SceneFlow model for KITTI fine-tuning)
    resume: bool = False

    def __post_init__(self) -> None:
        if self.dataset not in SCHEDULES:
            raise ValueError(f"dataset must be one of {sorted(SCHEDULES)}, got {self.dataset!r}")
        if not isinstance(self.roots, (tuple, list)) or not all(isinstance(r, str) for r in self.roots):
            raise ValueError(f"roots must be a tuple of folder paths (str), got {self.roots!r}")
        if self.dataset in FILE_DATASETS and not self.roots:
            what = "list file" if self.dataset == FILE_LIST else "folder"
            raise ValueError(f"dataset {self.dataset!r} needs a root {what} (--root)")
        if self.dataset == "sceneflow" and len(self.roots) > 1:
            raise ValueError(f"sceneflow takes one --root (a folder holding FlyingThings3D/, Monkaa/ and "
                             f"Driving/ lists them all), got {len(self.roots)}")
        for name in ("batch_size", "epoch_size", "val_size", "val_every", "checkpoint_every", "log_every"):
            check_size(name, getattr(self, name))
        for name in ("crop", "val_crop"):
            size = getattr(self, name)
            if size is not None and (len(size) != 2 or any(s <= 0 or s % INPUT_STRIDE for s in size)):
                raise ValueError(f"{name} must be (height, width), positive multiples of {INPUT_STRIDE}, got {size!r}")
        for name in ("max_steps", "max_minutes"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.clip_grad is not None and not self.clip_grad > 0:
            raise ValueError(f"clip_grad must be positive, got {self.clip_grad}")
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int)
                                         or self.workers < 0):
            raise ValueError(f"workers must be None or an int >= 0, got {self.workers!r}")
        for name, bound in (("seed", MAX_SEED), ("first_scene", MAX_FIRST_SCENE)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < bound:
                raise ValueError(f"{name} must be an int in [0, {bound}), got {value!r}")
        if self.first_scene and self.dataset in FILE_DATASETS:
            raise ValueError(f"first_scene picks generated scenes; dataset {self.dataset!r} reads files")
        if not isinstance(self.holdout_every, int) or self.holdout_every < 0 or self.holdout_every == 1:
            raise ValueError(f"holdout_every must be 0 or an int >= 2, got {self.holdout_every!r}")
        if self.epochs is not None:
            check_size("epochs", self.epochs)
        if self.lr is not None and not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr!r}")
        if self.lr_gamma is not None and not 0 < self.lr_gamma <= 1:
            raise ValueError(f"lr_gamma must be in (0, 1], got {self.lr_gamma!r}")
        if self.milestones is not None and not all(isinstance(m, int) and m > 0 for m in self.milestones):
            raise ValueError(f"milestones must be positive epochs, got {self.milestones!r}")
        DCVSMNetConfig(tuple(self.cost_volumes), self.max_disp)  # validates the variant
        if self.dataset not in FILE_DATASETS:  # generated scenes, of the crop's size (a file's crop sees wider)
            if self.roots:
                raise ValueError(f"dataset {self.dataset!r} generates its scenes: it takes no root folder (--root)")
            if self.crop is not None:
                check_max_disp_fits(self.max_disp, self.crop[1], "max_disp", "the generated scenes' width")

    @property
    def schedule(self) -> Schedule:
        base = SCHEDULES[self.dataset]
        def pick(value, default):
            return default if value is None else value

        return Schedule(pick(self.epochs, base.epochs), pick(self.lr, base.lr),
                        tuple(pick(self.milestones, base.milestones)), pick(self.lr_gamma, base.gamma),
                        base.occlusion_patch_probability)


# ---- augmentation (the authors' recipe, on tensors) -------------------------------------------------

_GRAY = (0.299, 0.587, 0.114)


def _blend(image: torch.Tensor, other: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    return (factor * image + (1 - factor) * other).clamp(0, 1)


def color_jitter(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The authors' per-view jitter, as torchvision's adjust_* do it: brightness U(0.5, 2), gamma
    U(0.8, 1.2), contrast U(0.8, 1.2), saturation U(0, 1.4), in that order.
    images: Tensor[N, 3, H, W] in [0, 1] (the views to jitter independently) -> same shape."""
    n = images.shape[0]

    def uniform(low, high):
        return (low + (high - low) * torch.rand(n, 1, 1, 1, generator=generator)).to(images)

    gray_weights = images.new_tensor(_GRAY).view(1, 3, 1, 1)
    images = (images * uniform(0.5, 2.0)).clamp(0, 1)
    images = images.clamp_min(0).pow(uniform(0.8, 1.2))
    mean_gray = (images * gray_weights).sum(1, keepdim=True).mean((2, 3), keepdim=True)
    images = _blend(images, mean_gray, uniform(0.8, 1.2))
    gray = (images * gray_weights).sum(1, keepdim=True)
    return _blend(images, gray, uniform(0.0, 1.4))


def occlusion_patch(right: torch.Tensor, generator: torch.Generator, probability: float) -> torch.Tensor:
    """With `probability`, the authors' occluder: a rectangle of half-size U(35, 100) rows x U(25, 75)
    columns filled with the image's mean colour. right: Tensor[3, H, W] -> a new tensor."""
    if torch.rand((), generator=generator) >= probability:
        return right
    h, w = right.shape[-2:]
    sy = min(int(35 + 65 * torch.rand((), generator=generator)), (h - 1) // 2)
    sx = min(int(25 + 50 * torch.rand((), generator=generator)), (w - 1) // 2)
    cy = sy + int((h - 2 * sy) * torch.rand((), generator=generator))
    cx = sx + int((w - 2 * sx) * torch.rand((), generator=generator))
    right = right.clone()
    right[:, cy - sy:cy + sy, cx - sx:cx + sx] = right.mean((1, 2), keepdim=True)
    return right


def augment(left, right, disparity, crop, generator, patch_probability):
    """One training sample, in the authors' order: per-view jitter of the whole images, a random crop
    (none if `crop` is None), the occluding patch, normalisation. left, right: Tensor[3, H, W] in
    [0, 1]; disparity: Tensor[H, W] -> the same at `crop` size, the images ImageNet-normalised. The
    random draws come from `generator` (a CPU one); the images stay on their device."""
    jittered = color_jitter(torch.stack([left, right]), generator)
    if crop is not None:
        h, w = disparity.shape
        ch, cw = crop
        if h < ch or w < cw:
            raise ValueError(f"--crop {ch}x{cw} is larger than a {h}x{w} training image")
        y = int(torch.randint(h - ch + 1, (), generator=generator))
        x = int(torch.randint(w - cw + 1, (), generator=generator))
        jittered, disparity = jittered[:, :, y:y + ch, x:x + cw], disparity[y:y + ch, x:x + cw]
    right_view = occlusion_patch(jittered[1], generator, patch_probability)
    left_view, right_view = normalize(torch.stack([jittered[0], right_view])).unbind(0)
    return left_view, right_view, disparity.contiguous()


def _sample_generator(seed: int, epoch: int, index: int) -> torch.Generator:
    return torch.Generator().manual_seed(hash((seed, epoch, index)) & (2**63 - 1))


class FileTrainingSet(torch.utils.data.Dataset):
    """Training samples read from files; item (epoch, index) -> augmented crop (deterministic)."""

    def __init__(self, samples, crop, seed: int, patch_probability: float) -> None:
        # Training reads the views and the disparity only: not the occlusion masks and object maps.
        self.samples = [dataclasses.replace(s, nonoccluded=None, extra={}) for s in samples]
        self.crop, self.seed, self.patch_probability = crop, seed, patch_probability

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key):
        epoch, index = key
        sample = self.samples[index]
        data = load_sample(sample)
        left, right = (torch.from_numpy(data[k]).permute(2, 0, 1).float() / 255 for k in ("left", "right"))
        disparity = torch.from_numpy(data["disparity"])
        generator = _sample_generator(self.seed, epoch, index)
        try:
            left, right, disparity = augment(left, right, disparity, self.crop, generator, self.patch_probability)
        except ValueError as error:  # a smaller image than the first, which the trainer checked
            raise ValueError(f"{error}: {sample.left}") from None
        return {"left": left, "right": right, "disparity": disparity}


# ---- distributed -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Process:
    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _start_process(device: str | None) -> Process:
    """Under torchrun (WORLD_SIZE > 1): join the process group, one device per process."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    parsed = parse_device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if world_size == 1:
        if parsed.type == "cuda" and parsed.index is not None:
            torch.cuda.set_device(parsed)  # the batch stream and any CUDA graph use the current device
        return Process(device=parsed)
    if parsed.type == "cuda" and parsed.index is not None:
        raise ValueError(f"--device {device}: under torchrun each process takes the GPU of its LOCAL_RANK; "
                         "pass --device cuda")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if parsed.type == "cuda":
        torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl")
        return Process(dist.get_rank(), world_size, torch.device("cuda", local_rank))
    dist.init_process_group("gloo")
    return Process(dist.get_rank(), world_size, torch.device("cpu"))


# ---- the loop ----------------------------------------------------------------------------------------

class Trainer:
    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.schedule = config.schedule
        self.process = _start_process(config.device)
        world = self.process.world_size
        if config.batch_size % world:
            raise ValueError(f"--batch-size {config.batch_size} is not divisible by the {world} processes")
        self.batch = config.batch_size // world  # this process's share of the batch
        self.output = pathlib.Path(config.output_dir)
        torch.manual_seed(config.seed)  # the same initial weights on every replica
        # A resumed run's weights come from its state: the --init file need not be there any more.
        resuming = config.resume and (self.output / STATE_FILE).is_file()
        if config.init and not resuming and not pathlib.Path(config.init).is_file():
            raise FileNotFoundError(f"init {config.init}: no such file")
        if config.init and not resuming:
            model = load_checkpoint(config.init, variant=DCVSMNetConfig(tuple(config.cost_volumes)),
                                    ops=config.ops, max_disp=config.max_disp)
        else:
            model = DCVSMNet(tuple(config.cost_volumes), config.max_disp, ops=config.ops)
        self.model = model.to(self.process.device).train()
        if config.channels_last:
            to_channels_last(self.model)  # before the optimiser: its state takes the parameters' layout
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.schedule.lr, betas=(0.9, 0.999))
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(self.optimizer, list(self.schedule.milestones),
                                                              self.schedule.gamma)
        self.step, self.epoch, self.position = 0, 0, 0  # position: batches done in this epoch
        self.best_epe = math.inf
        self.history: list[dict] = []
        self.pending_losses: list[float] = []  # since the last log line
        # BatchNorm's running statistics before a step, to undo a skipped step's (see train_step).
        # Grouped by dtype (float statistics, int64 counts): CUDA fuses a foreach copy of one dtype only.
        groups: dict[torch.dtype, list[torch.Tensor]] = {}
        for buffer in self.model.buffers():
            groups.setdefault(buffer.dtype, []).append(buffer)
        self._buffers = [(live, [torch.empty_like(b) for b in live]) for live in groups.values()]
        self.net = self.model
        if world > 1:
            ids = [self.process.device.index] if self.process.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        if config.compile:
            # Compiled on the first step (minutes), again if the shapes change; validation stays eager.
            self.net = torch.compile(self.net)
        self.data_files = None  # procedural data; for files, their counts and digest (_prepare_files)
        if config.dataset in FILE_DATASETS:
            self._prepare_files()
        # Where procedural batches are rendered ahead: one stream for the run (the caching allocator keeps
        # its blocks per stream, so a new stream each epoch could not reuse the last one's).
        self.batch_stream = None
        if self.process.device.type == "cuda":
            # Autotuned kernels: faster, but on a GPU a resumed run then matches only to rounding.
            torch.backends.cudnn.benchmark = True
            self.batch_stream = torch.cuda.Stream(self.process.device)

    # -- data
    def _prepare_files(self) -> None:
        c = self.config
        if c.dataset == "sceneflow":
            train = list_samples("sceneflow", c.roots[0], "train")
            try:
                self.val_samples = list_samples("sceneflow", c.roots[0], "test")
            except ValueError as error:
                raise ValueError(f"validation reads SceneFlow's TEST split, which {c.roots[0]} lacks "
                                 f"({error})") from None
        else:
            def layout(root: str) -> str:
                return FILE_LIST if c.dataset == FILE_LIST else kitti_layout(root)

            samples = [s for root in c.roots for s in list_samples(layout(root), root, "train")]
            # A root named twice (or once as X, once as X/training) would train on held-out images.
            seen = {}
            for sample in samples:
                first = seen.setdefault(sample.left.resolve(), sample.left)
                if first is not sample.left:
                    raise ValueError(f"{sample.left} is listed twice (also as {first}): give each --root once")
            held_out = set(range(0, len(samples), c.holdout_every)) if c.holdout_every else set()
            train = [s for i, s in enumerate(samples) if i not in held_out]
            self.val_samples = [samples[i] for i in sorted(held_out)]
            if not train:
                raise ValueError(f"--holdout-every {c.holdout_every} holds out all {len(samples)} images: "
                                 "none is left to train on")
        # Checked here, not in a DataLoader worker, whose errors arrive wrapped.
        height, width = io.read_disparity(train[0].disparity).shape
        if height < c.crop[0] or width < c.crop[1]:
            raise ValueError(f"--crop {c.crop[0]}x{c.crop[1]} is larger than the {height}x{width} image "
                             f"{train[0].left}")
        self.train_set = FileTrainingSet(train, c.crop, c.seed, self.schedule.occlusion_patch_probability)
        # Which files were trained on and held out: a resumed run must see the same (see load_state).
        names = "\n".join(str(s.left) for s in train) + "\n\n" + "\n".join(str(s.left) for s in self.val_samples)
        self.data_files = {"train": len(train), "val": len(self.val_samples),
                           "digest": hashlib.sha256(names.encode()).hexdigest()}

    def steps_per_epoch(self) -> int:
        c = self.config
        size = c.epoch_size if c.dataset == "procedural" else len(self.train_set)
        steps = size // c.batch_size
        if steps == 0:
            raise ValueError(f"an epoch of {size} samples holds no full batch of {c.batch_size}")
        return steps

    def batches(self):
        """The rest of this epoch's batches (from `self.position`), as dicts on the device."""
        c, p = self.config, self.process
        steps = self.steps_per_epoch()
        if c.dataset == "procedural":
            epoch, patch_probability = self.epoch, self.schedule.occlusion_patch_probability  # fixed for the thread

            def batch_at(position):
                numbers = [c.first_scene + n
                           for n in scene_numbers(epoch * steps + position, c.batch_size, p.rank, p.world_size)]
                scene = generate([_training_seed(c.seed, n) for n in numbers], *c.crop, max_disp=c.max_disp,
                                 device=p.device)
                return _augment_batch(scene, c.seed, epoch, numbers[0], patch_probability)

            yield from _one_ahead(batch_at, range(self.position, steps), self.batch_stream)
            return
        sampler = torch.utils.data.DistributedSampler(self.train_set, p.world_size, p.rank, shuffle=True,
                                                      seed=c.seed, drop_last=True)
        sampler.set_epoch(self.epoch)
        indices = list(sampler)[self.position * self.batch:steps * self.batch]
        loader = torch.utils.data.DataLoader(self.train_set, batch_size=self.batch,
                                             sampler=[(self.epoch, i) for i in indices],
                                             num_workers=default_workers() if c.workers is None else c.workers,
                                             drop_last=True,
                                             pin_memory=p.device.type == "cuda")
        for batch in loader:
            yield {k: v.to(p.device, non_blocking=True) for k, v in batch.items()}

    # -- one step
    def train_step(self, batch) -> float:
        c = self.config
        left, right = batch["left"], batch["right"]
        if c.channels_last:
            left, right = (t.contiguous(memory_format=torch.channels_last) for t in (left, right))
        # The train-mode forward updates BatchNorm's running statistics: kept, to undo a skipped step's
        # (a fused copy per dtype into tensors made once, not ~300 allocations a step).
        for live, kept in self._buffers:
            torch._foreach_copy_(kept, live)
        with torch.autocast(self.process.device.type, dtype=torch.bfloat16, enabled=c.bf16):
            full, quarter = self.net(left, right)
        loss = disparity_loss(full.float(), quarter.float(), batch["disparity"], max_disp=c.max_disp,
                              distributed=self.process.world_size > 1)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # The loss of the whole batch (the mean of the processes'), the same number on every process.
        reported = loss.detach()
        if self.process.world_size > 1:
            dist.all_reduce(reported)  # SUM: gloo has no AVG
            reported = reported / self.process.world_size
        # The gradients' norm, clipped or not: a finite loss can still have a NaN gradient (an overflow;
        # on the CPU, torch 2.13's bfloat16 Conv3d weight gradient at 2 disparity levels now and then).
        # The gradients are the same on every process after DDP's reduction, and so is their norm.
        if c.clip_grad is not None:
            norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.clip_grad)
        else:
            norm = torch.nn.utils.get_total_norm([p.grad for p in self.model.parameters() if p.grad is not None])
        value, norm = torch.stack([reported, norm.to(reported.dtype)]).tolist()  # the step's one read back
        if not (math.isfinite(value) and math.isfinite(norm)):
            # A NaN or inf (a bad pixel in the data, an overflow) would make every weight NaN for good.
            self.optimizer.zero_grad(set_to_none=True)
            with torch.no_grad():
                for live, kept in self._buffers:
                    torch._foreach_copy_(live, kept)
            return math.nan  # the log counts the step as skipped
        self.optimizer.step()
        return value

    # -- validation
    @torch.no_grad()
    def validate(self) -> dict:
        """EPE, D1 and bad-2.0 over 0 < gt < max_disp, the mean over the held-out images. Every
        process scores its share; the means are over all of them."""
        c = self.config
        self.model.eval()
        scores = []
        try:
            for est, gt in self._validation_pairs():
                mask = valid_mask(gt, c.max_disp)
                if mask.any():
                    scores.append((end_point_error(est, gt, mask).item(), d1_error(est, gt, mask).item(),
                                   bad_pixel_rate(est, gt, mask, 2.0).item()))
        finally:
            self.model.train()
        if self.process.world_size > 1:
            everyone = [None] * self.process.world_size
            dist.all_gather_object(everyone, scores)
            scores = [s for share in everyone for s in share]
        if not scores:
            return {"val_images": 0}
        epe, d1, bad2 = np.mean(scores, axis=0)
        return {"val_epe": float(epe), "val_d1": 100 * float(d1), "val_bad2": 100 * float(bad2),
                "val_images": len(scores)}

    def _validation_pairs(self):
        c, p = self.config, self.process
        if c.dataset == "procedural":
            crop = c.val_crop or c.crop
            mine = list(range(p.rank, c.val_size, p.world_size))
            for start in range(0, len(mine), self.batch):
                seeds = [_validation_seed(c.seed, i) for i in mine[start:start + self.batch]]
                scene = generate(seeds, *crop, max_disp=c.max_disp, device=p.device)
                with torch.autocast(p.device.type, dtype=torch.bfloat16, enabled=c.bf16):
                    est = self.model(normalize(scene["left"]), normalize(scene["right"]))
                yield from zip(est.float(), scene["disparity"])
            return
        crop = PROTOCOLS["sceneflow"].crop if c.dataset == "sceneflow" else None  # as `dcvsm eval` scores it
        for sample in self.val_samples[p.rank::p.world_size]:
            data = crop_sample(load_sample(sample), crop)
            est = predict(self.model, data["left"], data["right"])
            yield torch.from_numpy(est), torch.from_numpy(data["disparity"])

    # -- checkpoints
    def state(self) -> dict:
        return {
            "config": dataclasses.asdict(self.config),
            "world_size": self.process.world_size,
            "model_config": self.model.config.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step, "epoch": self.epoch, "position": self.position,
            "best_epe": self.best_epe, "history": self.history, "pending_losses": self.pending_losses,
            "data_files": self.data_files,
            "rng": {"torch": torch.get_rng_state(), "numpy": _numpy_state.rng_state(), "python": random.getstate(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        }

    def save_state(self) -> None:
        if self.process.is_main:
            with io.atomic_output(self.output / STATE_FILE) as f:
                torch.save(self.state(), f)

    def load_state(self) -> None:
        path = self.output / STATE_FILE
        if not path.is_file():
            stopped_early = (f": the run stopped before its first checkpoint; remove {self.output / LOG_FILE} "
                             "to start it again" if (self.output / LOG_FILE).exists() else "")
            raise ValueError(f"--resume: no {STATE_FILE} in {self.output}{stopped_early}")
        try:
            state = _load_state_file(path)
        except Exception as exc:
            raise ValueError(f"--resume: cannot read {path}: {load_error(exc)}") from exc
        optional = {"data_files"}  # states saved before it was added have none
        missing = sorted(self.state().keys() - optional - (state.keys() if isinstance(state, dict) else set()))
        if missing:
            raise ValueError(f"--resume: {path} is not a training state (no {', '.join(missing)})")
        # A field added since that state was saved counts as its default (the run had it so).
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
        saved = {**defaults, **state["config"], "world_size": state["world_size"]}
        wanted = {**dataclasses.asdict(self.config), "world_size": self.process.world_size}
        differ = [f"{k} {_plain(saved.get(k))} -> {_plain(wanted[k])}" for k in RUN_DEFINING + ("world_size",)
                  if _plain(saved.get(k)) != _plain(wanted[k])]
        if differ:
            raise ValueError(f"--resume: {path} is another run ({'; '.join(differ)})")
        then, now = state.get("data_files"), self.data_files
        if then is not None and then != now:  # the held-out images are chosen by position: they would move
            raise ValueError(f"--resume: the dataset's files changed since {path} was saved ({then['train']} "
                             f"training and {then['val']} held-out images then, {now['train']} and {now['val']} "
                             "now, or other files): train into a new --output-dir")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.epoch, self.position = state["step"], state["epoch"], state["position"]
        self.best_epe, self.history = state["best_epe"], state["history"]
        self.pending_losses = state["pending_losses"]
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        _numpy_state.set_rng_state(rng["numpy"])
        random.setstate(rng["python"])
        if rng["cuda"] is not None and torch.cuda.is_available() and len(rng["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(rng["cuda"])

    # -- logging
    def log(self, record: dict) -> None:
        if not self.process.is_main:
            return
        record = {"step": self.step, "epoch": self.epoch, **record}
        self.history.append(record)
        with open(self.output / LOG_FILE, "a") as f:
            f.write(json.dumps(record) + "\n")

    def _rewrite_log(self) -> None:
        """The log as the checkpoint saw it: on resume, lines a killed run wrote after its last
        checkpoint are dropped; a new run starts an empty log."""
        if self.process.is_main:
            with io.atomic_output(self.output / LOG_FILE, "w") as f:
                f.writelines(json.dumps(r) + "\n" for r in self.history)

    # -- the run
    def run(self) -> dict:
        c = self.config
        if self.output.exists() and not self.output.is_dir():
            raise ValueError(f"--output-dir {self.output} is a file, not a folder")
        self.output.mkdir(parents=True, exist_ok=True)
        if c.resume:
            self.load_state()
        else:  # a new run replaces none of an earlier one's files; every process looks, so that all stop
            earlier = [name for name in RUN_FILES if (self.output / name).exists()]
            if earlier:
                raise ValueError(f"{self.output} holds a run already ({', '.join(earlier)}): pass --resume to "
                                 "continue it or choose another --output-dir")
        steps = self.steps_per_epoch()  # a configuration it refuses leaves no log behind
        if self.process.world_size > 1:
            torch.distributed.barrier()  # every process has looked before rank 0 starts the log
        self._rewrite_log()
        try:
            return self._train(steps)
        except BaseException:
            self._drop_empty_log()
            raise

    def _train(self, steps: int) -> dict:
        """The epochs from where the run stands; steps: per epoch."""
        c = self.config
        clock, samples = time.perf_counter(), 0
        deadline = time.monotonic() + 60 * c.max_minutes if c.max_minutes else math.inf
        while self.epoch < self.schedule.epochs:
            if c.max_steps is not None and self.step >= c.max_steps:
                return self._finish(stopped=True)
            bar = _progress(steps, self.position, f"epoch {self.epoch}") if self.process.is_main else None
            for batch in self.batches():
                loss = self.train_step(batch)
                self.step += 1
                self.position += 1
                self.pending_losses.append(loss)
                samples += c.batch_size
                if bar:
                    bar(loss)
                if self.step % c.log_every == 0:
                    finite = [v for v in self.pending_losses if math.isfinite(v)]
                    record = {"loss": float(np.mean(finite)) if finite else math.nan,
                              "lr": self.optimizer.param_groups[0]["lr"],
                              "samples_per_s": samples / (time.perf_counter() - clock)}
                    if len(finite) < len(self.pending_losses):  # steps whose update was left out
                        record["skipped_steps"] = len(self.pending_losses) - len(finite)
                    self.log(record)
                    self.pending_losses, clock, samples = [], time.perf_counter(), 0
                if self.step % c.checkpoint_every == 0:
                    self.save_state()
                # Without a time limit no process can run out of it: no collective per step.
                out_of_time = c.max_minutes is not None and self._any_process(time.monotonic() > deadline)
                if (c.max_steps is not None and self.step >= c.max_steps) or out_of_time:
                    self.save_state()
                    return self._finish(stopped=True)
            self.epoch += 1
            self.position = 0
            with warnings.catch_warnings():
                # A run resumed from a state saved after an epoch's last step steps the (loaded, right)
                # schedule before its first update, which torch takes for a misordered call.
                warnings.filterwarnings("ignore", r"Detected call of `lr_scheduler\.step\(\)` before", UserWarning)
                self.scheduler.step()
            if self.epoch % c.val_every == 0 or self.epoch == self.schedule.epochs:
                self._validate_and_keep_best()
            self.save_state()
        return self._finish(stopped=False)

    def _any_process(self, flag: bool) -> bool:
        """Whether `flag` holds on any process (so that all stop at the same step)."""
        if self.process.world_size == 1:
            return flag
        value = torch.tensor([float(flag)], device=self.process.device)
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def _validate_and_keep_best(self) -> None:
        if self.config.dataset == "procedural" or self.val_samples:
            metrics = self.validate()
            self.log(metrics)
            if self.process.is_main and metrics.get("val_epe", math.inf) < self.best_epe:
                self.best_epe = metrics["val_epe"]
                save_checkpoint(self.model, self.output / BEST_FILE, step=self.step, epoch=self.epoch, **metrics)
        if self.process.is_main:
            plot_curves(self.history, self.output / CURVES_FILE)

    def _drop_empty_log(self) -> None:
        """A run that fails before its first log line leaves no log, which would block the corrected
        command (a killed one leaves it empty: --resume then says to remove it)."""
        log = self.output / LOG_FILE
        if self.process.is_main and not self.history and log.is_file() and log.stat().st_size == 0:
            log.unlink()

    def _finish(self, stopped: bool) -> dict:
        summary = {"step": self.step, "epoch": self.epoch, "stopped_early": stopped}
        if self.process.world_size > 1:
            summary["replica_max_abs_diff"] = _replica_difference(self.model)
        if self.process.is_main:
            save_checkpoint(self.model, self.output / FINAL_FILE, step=self.step, epoch=self.epoch)
            self.log({"finished": summary})
        return summary


def _plain(value):
    """Config values as JSON would hold them (tuples and lists alike)."""
    return json.loads(json.dumps(value))


def _load_state_file(path) -> dict:
    """The training state at `path`, read by torch's weights-only unpickler (no code from the file
    runs); states of the older layout through `_numpy_state.old_layout`."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "numpy" not in str(error):
            raise
        with _numpy_state.old_layout():
            return torch.load(path, map_location="cpu", weights_only=True)


def _replica_difference(model: torch.nn.Module) -> float:
    """The largest |difference| between any replica's parameters and rank 0's."""
    flat = torch.cat([p.detach().reshape(-1).float() for p in model.parameters()])
    gathered = [torch.empty_like(flat) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, flat)
    return max((g - gathered[0]).abs().max().item() for g in gathered)


def scene_numbers(step: int, batch_size: int, rank: int, world_size: int) -> range:
    """The procedural scenes of this process at a step: the step's batch_size scenes in order, each
    process its contiguous share."""
    share = batch_size // world_size
    first = step * batch_size + rank * share
    return range(first, first + share)


def _training_seed(seed: int, index: int) -> int:
    return seed * 2**40 + index


def _validation_seed(seed: int, index: int) -> int:
    # A range no training seed reaches (training indices stay below 2**40).
    return 2**62 + seed * 2**20 + index


def _augment_batch(scene: dict, seed: int, epoch: int, first: int, patch_probability: float) -> dict:
    """`augment` on each generated scene of a batch, without the crop (scenes come at the crop size)."""
    samples = [augment(scene["left"][i], scene["right"][i], scene["disparity"][i], None,
                       _sample_generator(seed, epoch, first + i), patch_probability)
               for i in range(scene["left"].shape[0])]
    return {key: torch.stack(views) for key, views in zip(("left", "right", "disparity"), zip(*samples))}


def _one_ahead(make, items, stream: torch.cuda.Stream | None = None):
    """make(item) for each item, the next one made in a background thread while the caller works on the
    current one: drawing and rendering a procedural batch (CPU scene drawing, then GPU rendering, 48 ms
    of a 194 ms step at batch 8 on an H200) overlap the training step instead of preceding it. With a
    CUDA `stream` the thread renders on it; the caller's stream waits for it before using a batch. The
    batches are the same as made in line: each is a function of its item alone. An error in `make`
    reaches the caller at the batch it would have been."""

    def produce(item):
        if stream is None:
            return make(item), None
        with torch.cuda.stream(stream):
            batch = make(item)
            done = torch.cuda.Event()
            done.record(stream)
        return batch, done

    def hand_over(made):
        batch, done = made
        if done is not None:
            current = torch.cuda.current_stream(stream.device)
            current.wait_event(done)
            for tensor in batch.values():
                tensor.record_stream(current)  # the side stream's allocations are now used on this one
        return batch

    # The thread's current device is the stream's from the start: leaving `torch.cuda.stream` restores the
    # thread's device, and a default device 0 would open a CUDA context on GPU 0 for every DDP rank.
    setup = dict(initializer=torch.cuda.set_device, initargs=(stream.device,)) if stream is not None else {}
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="dcvsm-batches", **setup) as pool:
        pending = None
        for item in items:
            ahead = pool.submit(produce, item)
            if pending is not None:
                yield hand_over(pending.result())
            pending = ahead
        if pending is not None:
            yield hand_over(pending.result())


def _progress(total: int, done: int, label: str):
    """A tqdm bar on stderr when it is a terminal (JSON lines in log.jsonl either way)."""
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, desc=label, unit="step", file=sys.stderr, leave=False, disable=None)

    def update(loss: float) -> None:
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}")
        if bar.n >= total:
            bar.close()
    return update


# ---- the curves ----------------------------------------------------------------------------------------

def plot_curves(history: list[dict], path) -> None:
    """A PNG with the training loss and the validation EPE against the step (drawn with OpenCV)."""
    import cv2

    panels = []
    for key, title in (("loss", "training loss"), ("val_epe", "validation EPE (px)")):
        points = [(r["step"], r[key]) for r in history if key in r and math.isfinite(r[key])]
        panel = np.full((300, 480, 3), 255, np.uint8)
        cv2.putText(panel, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        left, top, right, bottom = 60, 40, 465, 270
        cv2.rectangle(panel, (left, top), (right, bottom), (0, 0, 0), 1)
        if points:
            steps, values = np.array(points, dtype=np.float64).T
            lo, hi = values.min(), values.max()
            hi = hi if hi > lo else lo + 1
            smax = max(steps.max(), 1)
            xy = np.stack([left + (right - left) * steps / smax,
                           bottom - (bottom - top) * (values - lo) / (hi - lo)], 1).round().astype(np.int32)
            cv2.polylines(panel, [xy], False, (200, 60, 20), 2, cv2.LINE_AA)
            for text, y in ((f"{hi:.3g}", top + 5), (f"{lo:.3g}", bottom)):
                cv2.putText(panel, text, (5, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            cv2.putText(panel, f"step {int(smax)}", (right - 80, bottom + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(panel)
    io.write_png(path, np.hstack(panels))


def train(config: TrainConfig) -> dict:
    """Run (or resume) a training run; returns a summary (steps done, replica agreement under DDP)."""
    try:
        return Trainer(config).run()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
