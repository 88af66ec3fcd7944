"""Training: the loop overfits a fixed batch, resumes exactly after a kill, trains on files in the
official layouts, and keeps DDP replicas identical (2 gloo processes)."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from dcvsmnet import io
from dcvsmnet.losses import disparity_loss
from dcvsmnet.train import (LOG_FILE, STATE_FILE, TrainConfig, Trainer, _one_ahead, color_jitter, default_workers,
                            occlusion_patch, scene_numbers, train)

from conftest import devices

TINY = dict(max_disp=32, batch_size=2, crop=(64, 128), val_size=2, workers=0, log_every=1)


def read_log(folder) -> list[dict]:
    return [json.loads(line) for line in (pathlib.Path(folder) / LOG_FILE).read_text().splitlines()]


def test_a_few_steps_overfit_a_fixed_procedural_batch(tmp_path):
    trainer = Trainer(TrainConfig("procedural", str(tmp_path), lr=1e-3, **TINY))
    batch = next(trainer.batches())
    losses = [trainer.train_step(batch) for _ in range(40)]
    assert all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3]), losses


def test_a_state_saved_before_a_new_option_resumes_with_its_default(tmp_path):
    """A train_state.pt written before TrainConfig grew a field (channels_last) resumes as a run with
    that field's default, and only then."""
    config = dict(max_steps=1, checkpoint_every=1, **TINY)
    train(TrainConfig("procedural", str(tmp_path), **config))
    state = torch.load(tmp_path / STATE_FILE, weights_only=False)
    del state["config"]["channels_last"]
    torch.save(state, tmp_path / STATE_FILE)
    with pytest.raises(ValueError, match="another run .*channels_last False -> True"):
        train(TrainConfig("procedural", str(tmp_path), resume=True, **{**config, "channels_last": True}))
    train(TrainConfig("procedural", str(tmp_path), resume=True, **{**config, "max_steps": 2}))
    assert torch.load(tmp_path / STATE_FILE, weights_only=False)["step"] == 2


class _TouchesAFile:
    """A pickled object whose unpickling creates a file: how a tampered train_state.pt would run code."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return pathlib.Path.touch, (self.path,)


def test_resume_runs_no_code_from_the_state_and_reads_states_of_the_older_format(tmp_path):
    """A run folder may come from someone else: --resume unpickles its state with weights_only, so a state
    holding code is refused without running it. States that held numpy's RNG state as an array (before
    it became a list) still resume."""
    config = dict(max_steps=1, checkpoint_every=1, **TINY)
    train(TrainConfig("procedural", str(tmp_path), **config))
    state = torch.load(tmp_path / STATE_FILE, weights_only=True)
    marker = tmp_path / "code ran"
    torch.save({**state, "payload": _TouchesAFile(marker)}, tmp_path / STATE_FILE)
    with pytest.raises(ValueError, match="--resume: cannot read .*train_state.pt"):
        train(TrainConfig("procedural", str(tmp_path), resume=True, **config))
    assert not marker.exists()
    name, keys, *rest = state["rng"]["numpy"]
    # numpy arrays other than the RNG's 624 uint32 keys are refused even in the older layout: numpy's own
    # unpickling would build arrays of any dtype (an object dtype over the file's bytes reads any memory).
    for other in (np.array(keys, dtype=np.uint64), np.array(keys[:10], dtype=np.uint32), np.array([None] * 624)):
        torch.save({**state, "rng": {**state["rng"], "numpy": (name, other, *rest)}}, tmp_path / STATE_FILE)
        with pytest.raises(ValueError, match="--resume: cannot read .*train_state.pt: "):
            train(TrainConfig("procedural", str(tmp_path), resume=True, **config))
    older = {**state, "rng": {**state["rng"], "numpy": (name, np.array(keys, dtype=np.uint32), *rest)}}
    torch.save(older, tmp_path / STATE_FILE)
    assert train(TrainConfig("procedural", str(tmp_path), resume=True, **{**config, "max_steps": 2}))["step"] == 2
    torch.save(older, tmp_path / STATE_FILE)
    trainer = Trainer(TrainConfig("procedural", str(tmp_path), resume=True, **{**config, "max_steps": 2}))
    np.random.seed(123)
    trainer.load_state()
    assert np.random.get_state()[1].tolist() == keys  # numpy's RNG as the older state held it


def test_a_new_run_replaces_no_files_and_a_bad_state_is_reported(tmp_path):
    """Without --resume, a folder holding any file a run writes is refused (the files kept); an output
    folder that is a file, and a state file that is not one, fail in one clear line."""
    config = dict(max_steps=1, **TINY)
    (tmp_path / "best.pt").write_bytes(b"an earlier run's weights")
    with pytest.raises(ValueError, match=r"holds a run already \(best.pt\)"):
        train(TrainConfig("procedural", str(tmp_path), **config))
    assert (tmp_path / "best.pt").read_bytes() == b"an earlier run's weights"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt"]  # no log started either
    with pytest.raises(ValueError, match="is a file, not a folder"):
        train(TrainConfig("procedural", str(tmp_path / "best.pt"), **config))
    (tmp_path / STATE_FILE).write_bytes(b"truncated")
    with pytest.raises(ValueError, match="--resume: cannot read"):
        train(TrainConfig("procedural", str(tmp_path), resume=True, **config))
    torch.save({"step": 3}, tmp_path / STATE_FILE)
    with pytest.raises(ValueError, match="is not a training state \\(no best_epe, config"):
        train(TrainConfig("procedural", str(tmp_path), resume=True, **config))


def test_a_run_refused_or_stopped_before_its_first_checkpoint_leaves_a_usable_folder(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="an epoch of 1 samples holds no full batch of 2"):
        train(TrainConfig("procedural", str(tmp_path), epoch_size=1, **TINY))
    assert list(tmp_path.iterdir()) == []  # so the corrected command may run there
    (tmp_path / LOG_FILE).write_text('{"step": 0}\n')  # a run killed before its first train_state.pt
    with pytest.raises(ValueError, match=f"no {STATE_FILE} in .*stopped before its first checkpoint; remove"):
        train(TrainConfig("procedural", str(tmp_path), resume=True, **TINY))
    (tmp_path / LOG_FILE).unlink()

    def fails(self, batch):
        raise RuntimeError("a corrupt scene")

    with monkeypatch.context() as patch, pytest.raises(RuntimeError, match="a corrupt scene"):
        patch.setattr(Trainer, "train_step", fails)  # a run that fails before its first log line
        train(TrainConfig("procedural", str(tmp_path), max_steps=1, **TINY))
    assert list(tmp_path.iterdir()) == []  # leaves no empty log, which would block the corrected command
    train(TrainConfig("procedural", str(tmp_path), max_steps=1, **TINY))


def test_a_killed_run_resumes_to_the_same_losses(tmp_path, monkeypatch):
    # 2 epochs of 3 steps, a checkpoint every 2 steps (so the one it resumes from is mid-epoch),
    # validation after every epoch.
    config = dict(epochs=2, epoch_size=6, checkpoint_every=2, **TINY)
    whole = tmp_path / "whole"
    train(TrainConfig("procedural", str(whole), **config))

    killed = tmp_path / "killed"
    original_step = Trainer.train_step

    def dies_at_step_6(self, batch):
        if self.step == 5:  # after the checkpoint of step 4 (epoch 1, position 1) and the log of step 5
            raise KeyboardInterrupt
        return original_step(self, batch)

    monkeypatch.setattr(Trainer, "train_step", dies_at_step_6)
    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig("procedural", str(killed), **config))
    state = torch.load(killed / STATE_FILE, weights_only=False)
    assert (state["step"], state["epoch"], state["position"]) == (4, 1, 1)
    assert read_log(killed)[-1]["step"] == 5  # a line the resumed run must drop
    monkeypatch.setattr(Trainer, "train_step", original_step)
    with pytest.raises(ValueError, match="--resume"):  # an existing run is not overwritten
        train(TrainConfig("procedural", str(killed), **config))
    with pytest.raises(ValueError, match="another run .*seed 0 -> 1"):  # nor continued with other data
        train(TrainConfig("procedural", str(killed), resume=True, **{**config, "seed": 1}))
    with pytest.raises(ValueError, match="another run .*val_size 2 -> 3"):  # or another validation set
        train(TrainConfig("procedural", str(killed), resume=True, **{**config, "val_size": 3}))
    train(TrainConfig("procedural", str(killed), resume=True, **config))

    expected, got = read_log(whole), read_log(killed)
    assert [r["step"] for r in got] == [r["step"] for r in expected]
    for a, b in zip(expected, got):
        for key in ("loss", "val_epe", "val_d1", "lr"):
            if key in a:
                assert b[key] == a[key], (a, b)
    assert expected[-1]["finished"]["step"] == 6
    assert [r["step"] for r in got if "val_epe" in r] == [3, 6]
    weights = [torch.load(folder / "final.pt", weights_only=True)["model"] for folder in (whole, killed)]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert (whole / "curves.png").is_file() and (whole / "best.pt").is_file()


# The stubbed step never calls optimizer.step(), which torch's scheduler warns about.
@pytest.mark.filterwarnings("ignore:Detected call of `lr_scheduler.step\\(\\)` before `optimizer.step\\(\\)`")
def test_learning_rate_follows_the_schedule(tmp_path, monkeypatch):
    # The real loop with the network step replaced: epochs of 2 steps, drops at epochs 1 and 3.
    monkeypatch.setattr(Trainer, "train_step", lambda self, batch: self.optimizer.param_groups[0]["lr"])
    train(TrainConfig("procedural", str(tmp_path), epochs=4, epoch_size=4, milestones=(1, 3), lr=1e-3,
                      lr_gamma=0.5, val_every=10, **TINY))
    rates = [(r["epoch"], r["lr"]) for r in read_log(tmp_path) if "lr" in r]
    assert rates == [(0, 1e-3), (0, 1e-3), (1, 5e-4), (1, 5e-4), (2, 5e-4), (2, 5e-4), (3, 2.5e-4), (3, 2.5e-4)]
    assert TrainConfig("kitti", str(tmp_path), roots=("x",)).schedule.milestones == (300,)
    assert TrainConfig("sceneflow", str(tmp_path), roots=("x",)).schedule.epochs == 60


def test_augmentation_keeps_range_and_views_differ():
    generator = torch.Generator().manual_seed(0)
    views = torch.rand(2, 3, 256, 512)
    jittered = color_jitter(views.clone(), generator)
    assert jittered.shape == views.shape and jittered.min() >= 0 and jittered.max() <= 1
    assert not torch.allclose(jittered[0] / views[0].clamp_min(1e-3), jittered[1] / views[1].clamp_min(1e-3))
    patched = occlusion_patch(views[1], torch.Generator().manual_seed(1), probability=1.0)
    changed = (patched != views[1]).any(0)
    rows, cols = changed.any(1).nonzero(), changed.any(0).nonzero()
    assert changed.sum() == (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)  # one rectangle
    assert torch.allclose(patched[:, changed], views[1].mean((1, 2))[:, None].expand(3, int(changed.sum())))
    assert torch.equal(occlusion_patch(views[1], generator, probability=0.0), views[1])
    # The authors' sizes: half-heights U(35, 100), half-widths U(25, 75).
    sizes = []
    for seed in range(200):
        changed = (occlusion_patch(views[1], torch.Generator().manual_seed(seed), 1.0) != views[1]).any(0)
        sizes.append((int(changed.any(1).sum()), int(changed.any(0).sum())))
    heights, widths = np.array(sizes).T
    assert 70 <= heights.min() < 90 and 180 < heights.max() <= 200, (heights.min(), heights.max())
    assert 50 <= widths.min() < 65 and 135 < widths.max() <= 150, (widths.min(), widths.max())


@pytest.mark.parametrize("bad, message", [
    (dict(dataset="imagenet"), "dataset must be one of"),
    (dict(dataset="sceneflow"), "needs a root"),
    (dict(batch_size=0), "batch_size must be a positive int"),
    (dict(crop=(60, 128)), "multiples of 32"),
    (dict(max_disp=30), "max_disp must be a positive multiple of 32"),
    (dict(epochs=0), "epochs must be a positive int"),
    (dict(lr=0.0), "lr must be positive"),
    (dict(lr_gamma=0.0), r"lr_gamma must be in \(0, 1\]"),
    (dict(milestones=(0, 5)), "milestones must be positive epochs"),
    (dict(seed=-1), "seed must be an int in"),
    (dict(first_scene=-8), "first_scene must be an int in"),
    (dict(first_scene=2**39), "first_scene must be an int in"),
    (dict(first_scene=True), "first_scene must be an int in"),
    (dict(dataset="sceneflow", roots=("a",), first_scene=8), "first_scene picks generated scenes"),
    (dict(holdout_every=1), "holdout_every must be 0 or an int >= 2"),
    (dict(workers=-1), "workers must be None or an int >= 0"),
    (dict(workers=2.5), "workers must be None or an int >= 0"),
    (dict(dataset="kitti", roots="/data/kitti"), "roots must be a tuple of folder paths"),
    (dict(dataset="sceneflow", roots=("a", "b")), "sceneflow takes one --root"),
])
def test_bad_configurations_are_refused(tmp_path, bad, message):
    arguments = {"dataset": "procedural", "output_dir": str(tmp_path), **bad}
    with pytest.raises(ValueError, match=message):
        TrainConfig(**arguments)


@pytest.mark.parametrize("cpus, expected", [(1, 1), (2, 2), (16, 4)])
def test_default_workers_are_four_or_the_cpus_this_process_may_use(monkeypatch, cpus, expected):
    """More workers than CPUs only slow the loader (and torch warns on every run): a 2-CPU box gets 2."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)), raising=False)
    assert default_workers() == expected
    assert TrainConfig(dataset="procedural", output_dir="x").workers is None


def write_sceneflow(root, height=96, width=160):
    """A tiny FlyingThings3D tree: 3 training and 1 test pair, the right view the left shifted by the disparity."""
    import cv2

    rng = np.random.default_rng(0)
    for split, count in (("TRAIN", 3), ("TEST", 1)):
        for i in range(count):
            left = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
            shift = 4 + i
            right = np.roll(left, -shift, axis=1)
            sequence = pathlib.Path(root, "frames_finalpass", split, "A", f"{i:04d}")
            disparity_folder = pathlib.Path(root, "disparity", split, "A", f"{i:04d}", "left")
            for view, image in (("left", left), ("right", right)):
                (sequence / view).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(sequence / view / "0006.png"), image)
            disparity_folder.mkdir(parents=True, exist_ok=True)
            io.write_pfm(disparity_folder / "0006.pfm", np.full((height, width), shift, np.float32))


def test_trains_on_a_sceneflow_layout(tmp_path, monkeypatch):
    import dataclasses

    evaluate = sys.modules["dcvsmnet.evaluate"]  # the module, which the function of that name shadows
    # Validation cuts the test images as `dcvsm eval` does (the authors' bottom-right 960x512; here 64x128).
    monkeypatch.setitem(evaluate.PROTOCOLS, "sceneflow", dataclasses.replace(evaluate.PROTOCOLS["sceneflow"],
                                                                              crop=(64, 128)))
    module, seen = sys.modules["dcvsmnet.train"], []
    predict = module.predict
    monkeypatch.setattr(module, "predict", lambda model, left, right: seen.append(left.shape) or predict(model, left, right))
    write_sceneflow(tmp_path / "sceneflow")
    summary = train(TrainConfig("sceneflow", str(tmp_path / "run"), roots=(str(tmp_path / "sceneflow"),),
                                epochs=1, **{**TINY, "batch_size": 1}))
    assert summary["step"] == 3
    log = read_log(tmp_path / "run")
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3]
    validation = [r for r in log if "val_epe" in r]
    assert len(validation) == 1 and validation[0]["val_images"] == 1 and np.isfinite(validation[0]["val_epe"])
    assert seen == [(64, 128, 3)]


def test_first_scene_moves_the_training_scenes_and_keeps_the_validation_scenes(tmp_path):
    """A run from scene 4 (batch 2) trains first on what a run from scene 0 trains at its third step,
    and validates on the same scenes: its best EPE compares with the earlier run's."""
    from_zero = Trainer(TrainConfig("procedural", str(tmp_path / "a"), **TINY))
    from_four = Trainer(TrainConfig("procedural", str(tmp_path / "b"), first_scene=4, **TINY))
    third = [batch for _, batch in zip(range(3), from_zero.batches())][-1]
    first = next(from_four.batches())
    assert all(torch.equal(first[key], third[key]) for key in ("left", "right", "disparity"))
    assert not torch.equal(first["left"], next(from_zero.batches())["left"])
    assert from_zero.validate() == from_four.validate()


def test_processes_share_each_batch_without_overlap():
    for world in (1, 2, 4):
        seen = [n for step in range(3) for rank in range(world) for n in scene_numbers(step, 8, rank, world)]
        assert seen == list(range(24)), world


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_gloo_ddp_keeps_replicas_identical(tmp_path):
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
               "-m", "dcvsmnet", "train", "--dataset", "procedural", "--output-dir", str(tmp_path),
               "--max-disp", "32", "--batch-size", "2", "--crop", "64x128", "--epoch-size", "4",
               "--epochs", "1", "--val-size", "1", "--workers", "0", "--device", "cpu", "--log-every", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # From tmp_path: `-m` puts the working folder first on sys.path, and the source tree's dcvsm_ext has no build.
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    log = read_log(tmp_path)
    finished = log[-1]["finished"]
    assert finished["step"] == 2  # 4 scenes, a batch of 2 split over 2 processes
    assert finished["replica_max_abs_diff"] == 0.0
    assert len([r for r in log if "loss" in r]) == 2  # rank 0 alone logs
    # The logged loss is the whole batch's: the mean of the two processes' (scene 0 on rank 0, scene 1 on
    # rank 1), each the loss of a batch of one from the same initial weights.
    single = Trainer(TrainConfig("procedural", str(tmp_path / "single"), epoch_size=4, **{**TINY, "batch_size": 1}))
    with torch.no_grad():
        scenes = [disparity_loss(*single.net(b["left"], b["right"]), b["disparity"], max_disp=32).item()
                  for b, _ in zip(single.batches(), range(2))]
    assert abs(scenes[0] - scenes[1]) > 1e-3 * scenes[0]  # else rank 0's share alone would pass too
    assert log[0]["loss"] == pytest.approx(np.mean(scenes), rel=1e-4), (log[0], scenes)


def test_a_step_with_a_nan_leaves_the_weights_alone_and_is_logged(tmp_path, monkeypatch):
    """A NaN in the data makes the loss NaN: the update is left out (else every weight would turn NaN
    and the run go on silently), the next step trains, and the log counts the step left out."""
    trainer = Trainer(TrainConfig("procedural", str(tmp_path / "unit"), clip_grad=1.0, **TINY))
    batch = next(trainer.batches())
    before = [p.detach().clone() for p in trainer.model.parameters()]
    statistics = [b.clone() for b in trainer.model.buffers()]  # BatchNorm's, which the forward updates
    bad = {**batch, "left": batch["left"].clone()}
    bad["left"][0, 0, 0, 0] = float("nan")
    assert np.isnan(trainer.train_step(bad))
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(statistics, trainer.model.buffers()))
    assert np.isfinite(trainer.train_step(batch))
    assert not all(torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))

    original_step = Trainer.train_step
    monkeypatch.setattr(Trainer, "train_step",
                        lambda self, b: float("nan") if self.step == 1 else original_step(self, b))
    train(TrainConfig("procedural", str(tmp_path / "run"), epoch_size=6, epochs=1,
                      **{**TINY, "log_every": 3}))
    record = next(r for r in read_log(tmp_path / "run") if "loss" in r)
    assert record["step"] == 3 and record["skipped_steps"] == 1 and np.isfinite(record["loss"])


def test_a_nan_gradient_under_a_finite_loss_leaves_the_weights_alone(tmp_path):
    """Without --clip-grad too: a gradient can be NaN where the loss is finite (an overflow, or torch's
    CPU bfloat16 Conv3d weight gradient at 2 disparity levels), and one such update made every later
    loss NaN."""
    trainer = Trainer(TrainConfig("procedural", str(tmp_path), **TINY))
    batch = next(trainer.batches())
    before = [p.detach().clone() for p in trainer.model.parameters()]
    statistics = [b.clone() for b in trainer.model.buffers()]
    weight = next(trainer.model.parameters())
    hook = weight.register_hook(lambda grad: torch.full_like(grad, float("nan")))
    assert np.isnan(trainer.train_step(batch))
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(statistics, trainer.model.buffers()))
    hook.remove()
    assert np.isfinite(trainer.train_step(batch))
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())
    assert not all(torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))


def test_a_resumed_run_needs_no_init_file(tmp_path):
    """--resume takes the weights from the run's state: the --init file it started from may be gone."""
    from dcvsmnet import DCVSMNet, save_checkpoint

    save_checkpoint(DCVSMNet(max_disp=32), tmp_path / "init.pt")
    config = dict(init=str(tmp_path / "init.pt"), epoch_size=4, checkpoint_every=1, **TINY)
    train(TrainConfig("procedural", str(tmp_path / "run"), max_steps=1, **config))
    (tmp_path / "init.pt").unlink()
    assert train(TrainConfig("procedural", str(tmp_path / "run"), resume=True, max_steps=2, **config))["step"] == 2
    with pytest.raises(FileNotFoundError):  # a new run still needs it
        train(TrainConfig("procedural", str(tmp_path / "new"), max_steps=1, **config))


def test_an_image_smaller_than_the_crop_names_its_file_from_a_worker(tmp_path, capsys):
    """The crop is checked against the first training image up front; a later, smaller one fails in a
    DataLoader worker, and the command's one line gives the worker's message with the file."""
    from dcvsmnet.cli import main

    write_sceneflow(tmp_path / "sf")
    small = tmp_path / "sf" / "frames_finalpass" / "TRAIN" / "A" / "0002"
    write_sceneflow(tmp_path / "small", height=48, width=160)
    for view in ("left", "right"):
        (small / view / "0006.png").write_bytes(
            (tmp_path / "small" / "frames_finalpass" / "TRAIN" / "A" / "0000" / view / "0006.png").read_bytes())
    (tmp_path / "sf" / "disparity" / "TRAIN" / "A" / "0002" / "left" / "0006.pfm").write_bytes(
        (tmp_path / "small" / "disparity" / "TRAIN" / "A" / "0000" / "left" / "0006.pfm").read_bytes())
    code = main(["train", "--dataset", "sceneflow", "--root", str(tmp_path / "sf"), "--output-dir",
                 str(tmp_path / "run"), "--max-disp", "32", "--batch-size", "1", "--crop", "64x128",
                 "--epochs", "1", "--workers", "1", "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "larger than a 48x160 training image" in err[-1] and "0002" in err[-1], err


def test_kitti_roots_that_repeat_images_or_leave_none_to_train_are_refused(tmp_path):
    from test_datasets import write_kitti

    write_kitti(tmp_path / "k15", 2015, count=1)
    k15 = str(tmp_path / "k15")
    for roots in ((k15, k15), (k15, k15 + "/training")):  # held-out images would be trained on
        with pytest.raises(ValueError, match="000000_10.png is listed twice .*give each --root once"):
            Trainer(TrainConfig("kitti", str(tmp_path / "run"), roots=roots, holdout_every=0))
    with pytest.raises(ValueError, match="--holdout-every 10 holds out all 1 images: none is left to train on"):
        Trainer(TrainConfig("kitti", str(tmp_path / "run"), roots=(k15,)))


def test_trains_on_a_list_of_your_own_pairs_and_validates_on_every_nth(tmp_path):
    from test_datasets import LIST_FILE, write_filelist

    write_filelist(tmp_path / "mine", count=2)
    listed = str(tmp_path / "mine" / LIST_FILE)
    config = TrainConfig("filelist", str(tmp_path / "run"), roots=(listed,), epochs=2,
                         **{**TINY, "max_disp": 64, "crop": (64, 96), "batch_size": 1, "holdout_every": 2})
    assert config.schedule.milestones == (300,) and config.schedule.gamma == 0.1  # KITTI's fine-tuning
    assert train(config)["step"] == 2  # one image trains, one is held out
    validation = [r for r in read_log(tmp_path / "run") if "val_epe" in r]
    assert [r["val_images"] for r in validation] == [1, 1] and np.isfinite(validation[-1]["val_epe"])
    with pytest.raises(ValueError, match="left/a#0.png is listed twice .*give each --root once"):
        Trainer(TrainConfig("filelist", str(tmp_path / "again"), roots=(listed, listed), **TINY))
    with pytest.raises(ValueError, match="dataset 'filelist' needs a root"):
        TrainConfig("filelist", str(tmp_path / "again"))


def test_a_resumed_run_refuses_files_that_changed(tmp_path):
    """The held-out images are chosen by position: an image added since the state was saved would move
    them, and the best checkpoint would be chosen across two validation sets."""
    import shutil

    from test_datasets import write_kitti

    write_kitti(tmp_path / "k15", 2015, count=2)
    config = dict(TINY, max_disp=64, crop=(64, 96), batch_size=1, holdout_every=2, roots=(str(tmp_path / "k15"),))
    train(TrainConfig("kitti", str(tmp_path / "run"), max_steps=1, **config))
    assert train(TrainConfig("kitti", str(tmp_path / "run"), resume=True, max_steps=2, **config))["step"] == 2
    shutil.rmtree(tmp_path / "k15")
    write_kitti(tmp_path / "k15", 2015, count=3)
    with pytest.raises(ValueError, match=r"--resume: the dataset's files changed since .*train_state.pt was saved "
                                         r"\(1 training and 1 held-out images then, 1 and 2 now"):
        train(TrainConfig("kitti", str(tmp_path / "run"), resume=True, max_steps=3, **config))


def test_a_gpu_index_is_kept_and_refused_under_torchrun(monkeypatch):
    module, current = sys.modules["dcvsmnet.train"], []
    monkeypatch.setattr(module, "parse_device", lambda text: torch.device(text))  # no GPU needed here
    monkeypatch.setattr(torch.cuda, "set_device", current.append)
    assert module._start_process("cuda:1").device == torch.device("cuda", 1) and current == [torch.device("cuda", 1)]
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="--device cuda:1: under torchrun each process takes the GPU of its LOCAL_RANK"):
        module._start_process("cuda:1")
    monkeypatch.setattr(module.dist, "init_process_group", lambda backend: current.append(backend))
    monkeypatch.setattr(module.dist, "get_rank", lambda: 1)
    assert module._start_process("cpu:0").device == torch.device("cpu") and current[-1] == "gloo"


def test_the_command_passes_holdout_every(tmp_path, monkeypatch):
    from dcvsmnet.cli import main

    seen = []
    # the module, which the package's `train` function shadows as an attribute
    monkeypatch.setattr(sys.modules["dcvsmnet.train"], "train",
                        lambda config: seen.append(config) or {"step": 0, "epoch": 0})
    for extra, expected in (([], 10), (["--holdout-every", "0"], 0)):
        assert main(["train", "--dataset", "kitti", "--root", str(tmp_path), "--output-dir", str(tmp_path / "r")]
                    + extra) == 0
        assert seen[-1].holdout_every == expected
    assert main(["train", "--dataset", "filelist", "--root", "pairs.txt", "--output-dir", str(tmp_path / "r")]) == 0
    assert (seen[-1].dataset, seen[-1].roots) == ("filelist", ("pairs.txt",))


def test_bf16_mixed_precision_steps_train(tmp_path):
    # 128 disparities: at TINY's 32 the coarsest hourglass level has 2, where torch 2.13's CPU bfloat16
    # Conv3d weight gradient is now and then NaN (5 runs of 25 here; oneDNN's, not ours; none seen at
    # training sizes). train_step skips such a step (test_a_nan_gradient_under_a_finite_loss_leaves_the_
    # weights_alone); this one checks that bf16 steps train.
    trainer = Trainer(TrainConfig("procedural", str(tmp_path), bf16=True, **{**TINY, "max_disp": 128}))
    batch = next(trainer.batches())
    before = [p.detach().clone() for p in trainer.model.parameters()]
    losses = [trainer.train_step(batch) for _ in range(3)]
    assert all(np.isfinite(losses)) and losses[-1] < losses[0], losses
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())  # float32 master weights
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))


@pytest.mark.parametrize("device", devices())
def test_channels_last_trains_the_same_model(tmp_path, device):
    """--channels-last changes the layout of weights, optimiser state and activations, not the maths:
    a step on one batch gives the loss and the gradients of the default layout. In float64: in float32
    the two layouts' rounding flips top-2 choices at near-ties of this random network, which moves
    gradients by 10-25 % (the losses still agree to 1e-5)."""
    runs = {}
    for channels_last in (False, True):
        trainer = Trainer(TrainConfig("procedural", str(tmp_path / str(channels_last)), device=device,
                                      channels_last=channels_last, **TINY))
        trainer.model.double()  # keeps each parameter's layout
        for p in trainer.model.parameters():
            layout = {4: torch.channels_last, 5: torch.channels_last_3d}.get(p.dim()) if channels_last else None
            assert p.is_contiguous(memory_format=layout or torch.contiguous_format), (p.shape, p.stride())
        batch = {k: v.double() for k, v in next(trainer.batches()).items()}
        runs[channels_last] = trainer.train_step(batch), [p.grad.cpu() for p in trainer.model.parameters()]
    (loss, grads), (loss_last, grads_last) = runs[False], runs[True]
    assert loss_last == pytest.approx(loss, rel=1e-9)
    for a, b in zip(grads_last, grads):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-9 * b.abs().max().item() + 1e-15)


@pytest.mark.parametrize("device", devices())
def test_channels_last_runs_3d_layers_in_ndhwc(tmp_path, device):
    """In float32 (cuDNN runs float64 in NCDHW whatever the weights, so the test above cannot see this) a
    --channels-last run's 3-D convolutions do output channels_last_3d, and a step's loss is the default
    layout's (TF32 off)."""
    tf32 = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    try:
        losses = {}
        for channels_last in (False, True):
            trainer = Trainer(TrainConfig("procedural", str(tmp_path / str(channels_last)), device=device,
                                          channels_last=channels_last, **TINY))
            ndhwc = []
            hooks = [m.register_forward_hook(lambda m, args, out: ndhwc.append(
                out.is_contiguous(memory_format=torch.channels_last_3d) and not out.is_contiguous()))
                for m in trainer.model.modules() if isinstance(m, torch.nn.Conv3d)]
            batch = next(trainer.batches())
            losses[channels_last] = [trainer.train_step(batch) for _ in range(3)]
            for hook in hooks:
                hook.remove()
            assert any(ndhwc) == channels_last
        assert losses[True][0] == pytest.approx(losses[False][0], rel=1e-4)
        assert np.isfinite(losses[True]).all()
    finally:
        torch.backends.cudnn.allow_tf32 = tf32


def _first_step(tmp_path, **config):
    """The loss and gradients of a run's first step (the same initial weights and batch in every run)."""
    trainer = Trainer(TrainConfig("procedural", str(tmp_path), **{**TINY, **config}))
    loss = trainer.train_step(next(trainer.batches()))
    return trainer, loss, [p.grad.cpu() for p in trainer.model.parameters()]


def test_compile_captures_the_whole_training_step_and_gives_the_eager_gradients(tmp_path, monkeypatch):
    """--compile: the network with the fused ops (their fake and autograd registrations) is captured as
    one graph (fullgraph: a graph break fails), forward and backward, and gives the eager step's loss and
    gradients. Captured with the aot_eager backend, which runs the captured graphs with the same kernels
    (inductor would compile for about 3 minutes on a 2-core CPU; the CUDA test below uses it)."""
    compiled = []
    real_compile = torch.compile

    def capture(model, **kwargs):
        compiled.append(model)
        return real_compile(model, backend="aot_eager", fullgraph=True, **kwargs)

    _, loss, grads = _first_step(tmp_path / "eager")
    monkeypatch.setattr(torch, "compile", capture)
    trainer, loss_compiled, grads_compiled = _first_step(tmp_path / "compiled", compile=True)
    assert compiled == [trainer.model] and trainer.net is not trainer.model
    assert loss_compiled == pytest.approx(loss, rel=1e-6)
    for a, b in zip(grads_compiled, grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item())


def test_a_run_may_switch_compile_on_when_it_resumes(tmp_path, monkeypatch):
    """compile changes how the step runs, not the run: it is not among the fields a resumed run must share,
    and the state keeps the plain model's parameter names."""
    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda model, **kw: real_compile(model, backend="aot_eager", **kw))
    config = dict(max_steps=1, checkpoint_every=1, **TINY)
    train(TrainConfig("procedural", str(tmp_path), **config))
    train(TrainConfig("procedural", str(tmp_path), resume=True, compile=True, **{**config, "max_steps": 2}))
    state = torch.load(tmp_path / STATE_FILE, weights_only=False)
    assert state["step"] == 2 and not any(k.startswith("_orig_mod") for k in state["model"])


@pytest.mark.parametrize("device", devices()[1:])  # CUDA only
def test_cuda_compiled_training_steps(tmp_path, device):
    """--compile on the GPU with inductor: the first step's loss is the eager one's (TF32 off; inductor
    reorders float32 sums, so at this random network's near-ties of the top-2 choice the gradients may
    differ by several per cent, as they do between layouts), and a few steps train."""
    tf32 = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    try:
        _, loss, _ = _first_step(tmp_path / "eager", device=device)
        trainer, loss_compiled, _ = _first_step(tmp_path / "compiled", device=device, compile=True)
        assert loss_compiled == pytest.approx(loss, rel=1e-4)
        batch = next(trainer.batches())
        losses = [trainer.train_step(batch) for _ in range(5)]
        assert np.isfinite(losses).all() and losses[-1] < losses[0], losses
    finally:
        torch.backends.cudnn.allow_tf32 = tf32


@pytest.mark.parametrize("device", devices())
def test_batches_made_ahead_are_the_batches_made_in_line(tmp_path, device):
    """`Trainer.batches` makes the next procedural batch in a background thread (on CUDA on its own
    stream): the batches, consumed with GPU work in between, are those of `_one_ahead`'s in-line twin."""
    trainer = Trainer(TrainConfig("procedural", str(tmp_path), epoch_size=8, device=device, **TINY))
    ahead = []
    for batch in trainer.batches():
        ahead.append({k: v.clone() for k, v in batch.items()})
        torch.randn(512, 512, device=device).matmul(torch.randn(512, 512, device=device))  # the "step"
    in_line = []
    for position in range(trainer.steps_per_epoch()):
        trainer.position = position
        in_line.append(next(iter(_one_ahead_off(trainer))))
    assert len(ahead) == len(in_line) == trainer.steps_per_epoch()
    for a, b in zip(ahead, in_line):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_batches_made_ahead_pass_on_errors_and_stop_cleanly():
    def make(item):
        if item == 2:
            raise ValueError("no scene 2")
        return {"x": torch.tensor([item])}

    stream = _one_ahead(make, range(4))
    assert [next(stream)["x"].item() for _ in range(2)] == [0, 1]
    with pytest.raises(ValueError, match="no scene 2"):
        next(stream)
    early = _one_ahead(make, range(2))
    next(early)
    early.close()  # a run that stops mid-epoch: the batch in flight is waited for, no thread is left
    assert not any(t.name.startswith("dcvsm-batches") for t in threading.enumerate())


@pytest.mark.parametrize("device", devices()[1:])
def test_a_batch_made_ahead_on_cuda_is_complete_when_handed_over(device):
    """The side stream is still busy (a long sleep, then the fill) when the batch is handed over: the
    caller's stream must wait for it."""
    def make(item):
        torch.cuda._sleep(50_000_000)  # about 25 ms of GPU time on the side stream
        return {"x": torch.full((1 << 20,), float(item), device=device)}

    stream = torch.cuda.Stream(torch.device(device))
    for item, batch in enumerate(_one_ahead(make, range(3), stream)):
        assert torch.equal(batch["x"], torch.full_like(batch["x"], float(item))), item


def _one_ahead_off(trainer):
    """trainer.batches() with the background thread replaced by the plain loop."""
    train_module = sys.modules["dcvsmnet.train"]  # `dcvsmnet.train` the attribute is the function
    original = train_module._one_ahead
    train_module._one_ahead = lambda make, items, stream: map(make, items)
    try:
        return list(trainer.batches())[:1]
    finally:
        train_module._one_ahead = original
