"""The `dcvsm` command: help, demo, infer on files and folders, and one-line errors with exit status 2
(eval and bench: tests/test_eval.py)."""

import importlib
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import torch

import dcvsmnet
from dcvsmnet import cli, io
from dcvsmnet.cli import main

# A small random-weight network keeps these fast: 64 disparities.
FAST = ["--max-disp", "64"]
# A train command that ends within seconds whether or not it is refused (a test of a refusal must not train for hours).
ONE_STEP = ["--max-steps", "1", "--epoch-size", "2", "--batch-size", "1", "--val-size", "1", "--device", "cpu",
            "--workers", "0"]


def write_pair(folder, height=64, width=96, seed=0):
    """left.png and right.png in folder (the right view shifted by 3 px) -> their paths."""
    import cv2

    left = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "left.png"), left)
    cv2.imwrite(str(folder / "right.png"), np.roll(left, -3, axis=1))
    return folder / "left.png", folder / "right.png"


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("argv", [["--help"], ["demo", "--help"], ["infer", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: dcvsm" in out
    if argv[0] == "infer":
        assert "--checkpoint" in out and "--color" in out and "--batch-size" in out


@pytest.mark.parametrize("command,options", [
    ("eval", ["--dataset", "--root", "--split", "--output-dir", "--limit", "--overwrite", "--checkpoint",
              "kitti2015, kitti2012, middlebury2014, eth3d, sceneflow", "D1-bg/fg/all"]),
    ("bench", ["--height", "--width", "--batch-size", "--repeats", "--warmup", "--ops", "--device", "ext,reference"]),
    ("export", ["--onnx", "--height", "--width", "--batch", "--opset", "--overwrite", "--checkpoint",
                "multiples of 32"]),
    ("train", ["--dataset", "--root", "--output-dir", "--epochs", "--lr", "--milestones", "--batch-size", "--crop",
               "--bf16", "--channels-last", "--compile", "--clip-grad", "--checkpoint-every", "--resume", "--init",
               "--holdout-every",
               "torchrun"]),
])
def test_subcommand_help(command, options, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert out.startswith(f"usage: dcvsm {command}")
    for option in options:
        assert option in out, option


def test_train_options_reach_the_run_configuration(tmp_path, monkeypatch):
    training = importlib.import_module("dcvsmnet.train")  # the module (dcvsmnet.train is also a function)
    seen = []
    monkeypatch.setattr(training, "train", lambda config: seen.append(config) or {"step": 0, "epoch": 0})
    argv = ["train", "--dataset", "procedural", "--output-dir", str(tmp_path), "--device", "cpu"]
    assert main(argv) == 0 and main(argv + ["--bf16", "--channels-last", "--compile", "--first-scene", "64"]) == 0
    plain, chosen = seen
    assert (plain.bf16, plain.channels_last, plain.compile, plain.first_scene) == (False, False, False, 0)
    assert (chosen.bf16, chosen.channels_last, chosen.compile, chosen.first_scene) == (True, True, True, 64)


def test_module_entry_point_runs_and_reports_errors_in_one_line(tmp_path):
    result = subprocess.run([sys.executable, "-m", "dcvsmnet", "infer", str(tmp_path / "missing.png"),
                             str(tmp_path / "missing2.png"), "-o", str(tmp_path / "out.pfm")],
                            capture_output=True, text=True, timeout=120, cwd=tmp_path)  # the installed package
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"dcvsm: error: {tmp_path / 'missing.png'}: no such file"]


def test_demo_writes_the_picture_and_prints_metrics(tmp_path, capsys):
    code, out, err = run(["demo", "-o", str(tmp_path)] + FAST, capsys)
    assert code == 0, err
    assert "weights: the shipped weights" in out
    for name in ("EPE", "bad-1.0", "bad-2.0", "bad-3.0", "D1"):
        assert name in out
    bad2 = float(out.split("bad-2.0 ")[1].split(" %")[0])
    assert bad2 < 18.0  # better than SGBM's 18 % (tests/test_pretrained.py); 64 disparities cover this scene
    picture = io.read_image(tmp_path / "dcvsm_demo.png")
    assert picture.shape == (1000, 1482, 3)  # 2 x 2 panels of 500 x 741
    code, _, err = run(["demo", "-o", str(tmp_path)] + FAST, capsys)
    assert code == 2 and "exists (use --overwrite" in err


@pytest.mark.parametrize("suffix", [".pfm", ".png", ".npy"])
def test_infer_one_pair_each_format(tmp_path, capsys, suffix):
    left, right = write_pair(tmp_path / "l")
    out = tmp_path / f"disp{suffix}"
    code, _, err = run(["infer", str(left), str(right), "-o", str(out), "--color", str(tmp_path / "c.png")] + FAST,
                       capsys)
    assert code == 0, err
    disparity = io.read_disparity(out)
    # What the API gives for the pair in this order (swapped views give a median 1.5 px off here);
    # a KITTI .png rounds to 1/256 px.
    expected = dcvsmnet.predict(dcvsmnet.load_pretrained(max_disp=64), io.read_image(left), io.read_image(right))
    np.testing.assert_allclose(disparity, expected, rtol=0, atol=0.5 / 256 + 1e-6 if suffix == ".png" else 1e-6)
    assert io.read_image(tmp_path / "c.png").shape == (64, 96, 3)


def test_infer_pads_with_zeros_or_replicated_edges(tmp_path, capsys):
    left, right = write_pair(tmp_path / "l", height=50, width=90)  # padded to 64 x 96
    maps = {}
    for pad in ("zeros", "replicate"):
        out = tmp_path / f"{pad}.npy"
        code, _, err = run(["infer", str(left), str(right), "-o", str(out), "--pad", pad] + FAST, capsys)
        assert code == 0, err
        maps[pad] = np.load(out)
    assert maps["zeros"].shape == maps["replicate"].shape == (50, 90)
    assert not np.array_equal(maps["zeros"], maps["replicate"])
    # Two sizes in one batch go through predict one pair at a time: --pad must reach that branch too.
    other_left, other_right = write_pair(tmp_path / "o", height=40, width=70, seed=1)
    for side, (a, b) in (("L", (left, other_left)), ("R", (right, other_right))):
        (tmp_path / side).mkdir()
        (tmp_path / side / "a.png").hardlink_to(a)
        (tmp_path / side / "b.png").hardlink_to(b)
    code, _, err = run(["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "out"),
                        "--format", "npy", "--batch-size", "2", "--pad", "replicate"] + FAST, capsys)
    assert code == 0, err
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "a.npy"), maps["replicate"])
    code, _, err = run(["infer", str(other_left), str(other_right), "-o", str(tmp_path / "b.npy"), "--pad",
                        "replicate"] + FAST, capsys)
    assert code == 0, err
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "b.npy"), np.load(tmp_path / "b.npy"))
    with pytest.raises(SystemExit) as stop:
        main(["infer", str(left), str(right), "-o", str(tmp_path / "x.npy"), "--pad", "reflect"])
    assert stop.value.code == 2 and "invalid choice: 'reflect'" in capsys.readouterr().err


def test_infer_folders_matched_by_name_in_batches(tmp_path, capsys):
    import cv2

    for i in range(3):
        image = np.random.default_rng(i).integers(0, 255, (64, 96, 3), dtype=np.uint8)
        for side in ("left", "right"):
            (tmp_path / side).mkdir(exist_ok=True)
            cv2.imwrite(str(tmp_path / side / f"{i:03d}.png"), image)
    cv2.imwrite(str(tmp_path / "left" / "only_left.png"), image)  # no partner: skipped, and said
    code, _, err = run(["infer", str(tmp_path / "left"), str(tmp_path / "right"), "-o", str(tmp_path / "out"),
                        "--format", "npy", "--batch-size", "2"] + FAST, capsys)
    assert code == 0, err
    assert "1 left image(s) without a namesake on the other side, left out (first: only_left.png)" in err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000.npy", "001.npy", "002.npy"]


def test_existing_output_is_kept_without_overwrite(tmp_path, capsys):
    left, right = write_pair(tmp_path / "l")
    out = tmp_path / "disp.npy"
    io.write_npy(out, np.zeros(2))
    code, _, err = run(["infer", str(left), str(right), "-o", str(out)] + FAST, capsys)
    assert code == 2 and "exists (use --overwrite" in err
    assert np.array_equal(io.read_npy(out), np.zeros(2))


def user_errors(tmp_path):
    import cv2

    good, right = write_pair(tmp_path / "l")
    (tmp_path / "corrupt.png").write_bytes(right.read_bytes()[:40])
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((32, 32, 3), np.uint8))
    (tmp_path / "empty_a").mkdir()
    (tmp_path / "empty_b").mkdir()
    (tmp_path / "dcvsm_demo.png").mkdir()
    state = torch.load(pathlib.Path(__file__).parent / "data" / "upstream_vectors.pt")
    broken = dict(state["checkpoint"]["model"])
    broken.pop(next(k for k in broken if "hourglass_2" in k))
    torch.save({"model": broken}, tmp_path / "broken.ckpt")
    wide, wide_right = write_pair(tmp_path / "wide", width=320)
    for side in ("L", "R"):
        for name in ("a", "b"):
            write_pair(tmp_path / side / name)
            (tmp_path / side / name / "left.png").rename(tmp_path / side / f"{name}.png")
    (tmp_path / "SL").mkdir()
    (tmp_path / "SL" / "a.png").symlink_to("/nonexistent/a.png")
    (tmp_path / "unmounted").symlink_to("/nonexistent/disk")
    hard_link = tmp_path / "hard.png"
    hard_link.hardlink_to(good)
    out = str(tmp_path / "o.pfm")
    return [
        (["infer", str(tmp_path / "nope.png"), str(right), "-o", out], "nope.png: no such file"),
        (["infer", str(tmp_path / "corrupt.png"), str(right), "-o", out], "not a readable image"),
        (["infer", str(good), str(tmp_path / "small.png"), "-o", out], "is 96x64 but"),
        (["infer", str(tmp_path / "empty_a"), str(tmp_path / "empty_b"), "-o", str(tmp_path / "o")], "no pairs"),
        (["infer", str(good), str(right), "-o", str(tmp_path / "o.tif")], "unknown output format"),
        (["infer", str(good), str(right), "-o", out, "--checkpoint", str(tmp_path / "broken.ckpt")],
         "fits none of the authors' variants"),
        (["infer", str(good), str(right), "-o", out, "--checkpoint", str(tmp_path / "broken.ckpt"),
          "--cost-volumes", "gwc,norm_correlation"], "missing"),
        (["infer", str(good), str(right), "-o", out, "--checkpoint", str(tmp_path / "broken.ckpt"),
          "--cost-volumes", "gwc,concat"], "missing"),
        (["infer", str(good), str(right), "-o", out, "--half"] + FAST, "--half needs --device cuda"),
        (["infer", str(good), str(right), "-o", out, "--fast", "--bf16", "--half", "--device", "cuda"] + FAST,
         "--bf16 and --half name two precisions: give one"),
        # outputs that could only fail after the work: refused first
        (["infer", str(good), str(right), "-o", str(good / "x.pfm")] + FAST, "left.png is a file, not a folder"),
        (["demo", "-o", str(tmp_path)], "dcvsm_demo.png is a folder"),
        (["demo", "-o", str(good), "--overwrite"], "left.png is a file, not a folder"),
        (["infer", str(tmp_path / "empty_a"), str(right), "-o", out], "not a file and a folder"),
        (["infer", str(tmp_path / "empty_a"), str(tmp_path / "nope"), "-o", str(tmp_path / "o")],
         "nope: no such folder"),
        (["infer", str(good), str(right), "-o", out, "--color", str(tmp_path / "c.jpg")], "the picture is a .png"),
        (["infer", str(good), str(right), "-o", str(tmp_path / "noext"), "--color", str(tmp_path / "c.png")],
         "noext names a folder"),
        (["infer", str(good), str(right), "-o", out, "--calib", str(calib(tmp_path, "big", width=2964, height=1988))]
         + FAST, "gives 2964x1988 but"),
        (["infer", str(good), str(right), "-o", out, "--calib", str(calib(tmp_path, "inf", ndisp="inf"))],
         "ndisp=inf is not a whole number"),
        (["infer", str(wide), str(wide_right), "-o", str(tmp_path / "o.png"), "--max-disp", "288"],
         "holds disparities up to 255.996 px"),
        (["infer", str(good), str(right), "-o", out, "--max-disp", "256"],  # up to the default 192 runs anywhere
         "--max-disp 256 exceeds the image width (96 px, 96 padded)"),
        (["infer", str(good), str(right), "-o", str(hard_link), "--overwrite"] + FAST, "hard.png: is an input image"),
        (["infer", str(good), str(right), "-o", str(tmp_path / "same.png"), "--color", str(tmp_path / "same.png")]
         + FAST, "same.png: named as two outputs (-o and --color)"),
        (["infer", str(good), str(right), "-o", str(tmp_path / "o.npy"), "--color", str(good), "--overwrite"] + FAST,
         "left.png: is an input image"),
        (["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "L"), "--format", "png",
          "--overwrite"] + FAST, "a.png: is an input image"),
        (["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "d.pfm")] + FAST,
         "d.pfm: 2 pairs need an output folder, not a .pfm file"),
        (["infer", str(good), str(right), "-o", out, "--format", "png"] + FAST, "--format is the file type in an output folder"),
        (["infer", str(tmp_path / "SL"), str(tmp_path / "R"), "-o", str(tmp_path / "o")] + FAST,
         "a.png: a link to /nonexistent/a.png, which does not exist"),
        (["infer", str(good), str(right), "-o", out, "--cost-volumes", "norm_correlation,gwc"] + FAST,
         "the shipped weights are gwc,norm_correlation (upper, lower branch), in that order"),
        (["demo", "-o", str(tmp_path / "demo.png"), "--cost-volumes", "gwc"] + FAST,
         "--cost-volumes gwc: the shipped weights are gwc,norm_correlation; give --checkpoint with weights of "
         "this variant"),
        (["infer", str(good), str(right), "-o", str(tmp_path / "unmounted" / "d.pfm")] + FAST,
         "unmounted is a link to /nonexistent/disk, which does not exist"),
        (["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "unmounted")] + FAST,
         "unmounted is a link to /nonexistent/disk, which does not exist"),
        (["infer", str(good), str(right), "-o", out, "--checkpoint", str(tmp_path / "nope.pt")],
         "--checkpoint " + str(tmp_path / "nope.pt") + ": no such file"),
        (["bench", "--height", "64", "--width", "256", "--max-disp", "4096"],
         "--max-disp 4096 exceeds the image width (256 px, 256 padded)"),
    ]


def calib(folder, name, **fields):
    """A Middlebury calib.txt (focal 100 px, baseline 50) with extra fields."""
    path = folder / f"calib_{name}.txt"
    extra = "".join(f"{k}={v}\n" for k, v in fields.items())
    path.write_text("cam0=[100 0 48; 0 100 32; 0 0 1]\nbaseline=50\n" + extra)
    return path


def test_user_errors_exit_2_with_one_line(tmp_path, capsys):
    for argv, message in user_errors(tmp_path):
        code, _, err = run(argv, capsys)
        assert code == 2, (argv, err)
        lines = err.strip().splitlines()
        assert lines[-1].startswith("dcvsm: error: ") and message in lines[-1], (argv, err)
        assert "Traceback" not in err


def test_bf16_on_a_cpu_without_bfloat16_convolutions_names_the_option(tmp_path, capsys, monkeypatch):
    """Refused before the model is built, in the CLI's words (not optimize_for_inference's dtype=)."""
    from dcvsmnet import fast

    monkeypatch.setattr(fast, "bfloat16_supported", lambda device: False)
    left, right = write_pair(tmp_path)
    for argv in (["infer", str(left), str(right), "-o", str(tmp_path / "o.pfm")], ["demo", "-o", str(tmp_path)],
                 ["bench", "--height", "64", "--width", "128", "--max-disp", "32"]):
        code, _, err = run(argv + ["--fast", "--bf16"], capsys)
        assert code == 2 and err.strip().splitlines()[-1] == (
            "dcvsm: error: --bf16: this CPU has no bfloat16 convolutions (a CPU needs AMX, avx512bw/vl/dq or "
            "avx_ne_convert for oneDNN's); leave --bf16 out for float32"), (argv, err)
    assert not (tmp_path / "o.pfm").exists()


def test_a_failed_pair_is_named_and_the_outputs_before_it_kept(tmp_path, capsys, monkeypatch):
    import cv2

    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        for i in range(3):
            cv2.imwrite(str(tmp_path / side / f"{i:03d}.png"), np.full((64, 96, 3), 40 * i, np.uint8))
    write = io.write_disparity
    calls = []

    def disk_full_at_the_second(path, disparity):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        write(path, disparity)

    monkeypatch.setattr(io, "write_disparity", disk_full_at_the_second)
    code, _, err = run(["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "out")] + FAST,
                       capsys)
    assert code == 2 and "stopped at pair 001.png (2 of 3); 1 outputs written" in err, err
    assert err.strip().splitlines()[-1] == "dcvsm: error: [Errno 28] No space left on device"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000.pfm"]


def test_images_are_read_one_batch_at_a_time_after_a_check_of_every_size(tmp_path, capsys, monkeypatch):
    """A sequence needs the memory of one batch: the sizes are checked from the headers first, and an image
    whose pixel data is corrupt (its header and end intact) stops the run at its pair, the outputs before
    it kept."""
    import cv2

    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        for i in range(3):
            cv2.imwrite(str(tmp_path / side / f"{i:03d}.png"), np.full((64, 96, 3), 40 * i, np.uint8))
    corrupt = tmp_path / "R" / "002.png"
    data = bytearray(corrupt.read_bytes())
    data[50:54] = b"\xff" * 4  # in the compressed pixels (IDAT), after the 33-byte header
    corrupt.write_bytes(bytes(data))
    read, held, most = io.read_image, [], []

    def counted(path):
        held.append(path)
        most.append(len(held))
        return read(path)

    def predict_and_let_go(model, left, right, **kwargs):
        held.clear()  # the batch's images are consumed
        return real_predict(model, left, right, **kwargs)

    real_predict = cli.predict
    monkeypatch.setattr(io, "read_image", counted)
    monkeypatch.setattr(cli, "predict", predict_and_let_go)
    code, _, err = run(["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "out")] + FAST,
                       capsys)
    assert code == 2 and "stopped at pair 002.png (3 of 3); 2 outputs written" in err, err
    assert err.strip().splitlines()[-1].endswith("002.png: not a readable image (corrupt, truncated or unknown format)")
    assert max(most) == 2  # one pair at a time (batch size 1)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["000.pfm", "001.pfm"]


def test_an_output_folder_that_takes_no_file_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """A read-only mount or an immutable folder (which os.access does not see as root): refused up front,
    not after the work; the test stands in for it by refusing files in one folder."""
    import errno
    import tempfile

    left, right = write_pair(tmp_path / "l")
    (tmp_path / "ro").mkdir()
    made = tempfile.TemporaryFile

    def read_only_in_ro(*args, dir=None, **kwargs):
        if pathlib.Path(dir) == tmp_path / "ro":
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
        return made(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only_in_ro)
    monkeypatch.setattr(cli, "build_model", lambda args: pytest.fail("the model was built"))
    for target in ("ro/o.pfm", "ro/new/o.pfm"):
        code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / target)], capsys)
        assert code == 2 and err.strip().splitlines() == [
            f"dcvsm: error: {tmp_path / target}: cannot write in {tmp_path / 'ro'} (Read-only file system)"], err


def test_a_glob_over_folders_with_namesakes_is_refused(tmp_path, capsys):
    for seq in ("A", "B"):
        for side in ("left", "right"):
            write_pair(tmp_path / seq / side)
    code, _, err = run(["infer", str(tmp_path / "*" / "left" / "*.png"), str(tmp_path / "*" / "right" / "*.png"),
                        "-o", str(tmp_path / "out")] + FAST, capsys)
    assert code == 2 and "two images named left.png (" in err and "give one folder per side" in err, err
    assert not (tmp_path / "out").exists()


def test_out_of_memory_is_one_line(tmp_path, capsys, monkeypatch):
    import dcvsmnet.cli

    left, right = write_pair(tmp_path / "l")

    def no_memory(*args, **kwargs):
        raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 19200000000 bytes.")

    monkeypatch.setattr(dcvsmnet.cli, "predict", no_memory)
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "o.pfm")] + FAST, capsys)
    assert code == 1 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("dcvsm: error: out of memory (DefaultCPUAllocator")


def test_demo_without_scikit_image_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage.data", None)  # import fails
    code, _, err = run(["demo", "-o", str(tmp_path)], capsys)
    assert code == 2 and "pip install scikit-image" in err, err


def test_an_output_folder_may_have_a_suffix(tmp_path, capsys):
    left, right = write_pair(tmp_path / "l")
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "results.pfm") + "/"] + FAST, capsys)
    assert code == 0, err
    assert [p.name for p in (tmp_path / "results.pfm").iterdir()] == ["left.pfm"]
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "c.npy"), "--format", "npy",
                        "--max-disp", "192"], capsys)  # a --format that agrees; the default range on 96 px
    assert code == 0 and (tmp_path / "c.npy").is_file(), err


def test_unmatched_broken_links_are_left_out(tmp_path, capsys):
    import cv2

    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        cv2.imwrite(str(tmp_path / side / "a.png"), np.zeros((64, 96, 3), np.uint8))
    (tmp_path / "L" / "gone.png").symlink_to(tmp_path / "nowhere.png")
    code, _, err = run(["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "out")] + FAST,
                       capsys)
    assert code == 0 and "1 left image(s) without a namesake" in err, err


@pytest.mark.parametrize("value", ["100", "0", "-32", "x"])
def test_a_max_disp_that_is_no_multiple_of_32_names_the_option(value, capsys):
    for command in (["bench"], ["train", "--dataset", "procedural", "--output-dir", "unused"]):
        with pytest.raises(SystemExit) as stop:
            main(command + ["--max-disp", value])
        assert stop.value.code == 2
        assert (f"argument --max-disp: expected a positive multiple of 32 such as 192, got '{value}'"
                in capsys.readouterr().err)


def test_input_folders_list_every_format_read_image_decodes_and_no_hidden_files(tmp_path, capsys):
    import cv2

    image = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        for suffix in sorted(cli.IMAGE_SUFFIXES):
            pixels = image[..., 0] if suffix == ".pgm" else image  # a .pgm is grey
            assert cv2.imwrite(str(tmp_path / side / f"a{suffix[1:]}{suffix}"), pixels)  # "apng.png": one stem each
        (tmp_path / side / "._apng.png").write_bytes(b"AppleDouble")  # what macOS archives put beside a file
    code, _, err = run(["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "out"),
                        "--format", "npy"] + FAST, capsys)
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(f"a{s[1:]}.npy" for s in cli.IMAGE_SUFFIXES)


def test_bench_and_export_may_name_the_swapped_pair(capsys):
    # Only the commands that give disparities refuse the shipped pair in the other order (a random network).
    code, out, err = run(["bench", "--height", "32", "--width", "64", "--repeats", "1", "--warmup", "0",
                          "--max-disp", "32", "--ops", "reference", "--cost-volumes", "norm_correlation,gwc"], capsys)
    assert code == 0, err


def test_pairs_that_would_write_one_file_are_refused(tmp_path, capsys):
    import cv2

    image = np.zeros((64, 96, 3), np.uint8)
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        for suffix in (".png", ".jpg"):
            cv2.imwrite(str(tmp_path / side / f"a{suffix}"), image)
    code, _, err = run(["infer", str(tmp_path / "L"), str(tmp_path / "R"), "-o", str(tmp_path / "out")] + FAST,
                       capsys)
    assert code == 2 and "would both write" in err and "a.pfm" in err, err
    assert not (tmp_path / "out").exists()


def test_max_disp_applies_to_any_checkpoint(tmp_path):
    from dcvsmnet import DCVSMNet, save_checkpoint
    from dcvsmnet.cli import load_model, make_parser

    save_checkpoint(DCVSMNet(max_disp=64), tmp_path / "d64.pt")

    def config(*options):
        return load_model(make_parser().parse_args(["infer", "l", "r", "-o", "x.pfm", *options])).config

    assert config("--checkpoint", str(tmp_path / "d64.pt")).max_disp == 64  # its own by default
    assert config("--checkpoint", str(tmp_path / "d64.pt"), "--max-disp", "128").max_disp == 128
    assert config("--checkpoint", str(tmp_path / "d64.pt"), "--max-disp", "96",
                  "--cost-volumes", "gwc,norm_correlation").max_disp == 96
    assert config("--max-disp", "64").max_disp == 64 and config().max_disp == 192  # the shipped weights


def test_a_checkpoint_too_deep_for_kitti_png_is_named_as_such(tmp_path, capsys):
    from dcvsmnet import DCVSMNet, save_checkpoint

    save_checkpoint(DCVSMNet(max_disp=288), tmp_path / "d288.pt")
    left, right = write_pair(tmp_path / "wide", width=320)
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "o.png"),
                        "--checkpoint", str(tmp_path / "d288.pt")], capsys)
    assert code == 2 and err.strip().splitlines()[-1] == (
        "dcvsm: error: the checkpoint's max_disp 288: a KITTI 16-bit .png holds disparities up to 255.996 px; "
        "write .pfm or .npy"), err


def test_export_writes_an_onnx_file_that_onnxruntime_runs(tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    target = tmp_path / "net.onnx"
    code, out, err = run(["export", "--onnx", str(target), "--height", "64", "--width", "128", "--max-disp", "32"],
                         capsys)
    assert code == 0, err
    assert "wrote" in out and target.stat().st_size > 1_000_000
    import onnxruntime

    session = onnxruntime.InferenceSession(str(target), providers=["CPUExecutionProvider"])
    images = np.random.default_rng(0).standard_normal((2, 1, 3, 64, 128)).astype(np.float32)
    (disparity,) = session.run(None, {"left": images[0], "right": images[1]})
    assert disparity.shape == (1, 64, 128) and np.isfinite(disparity).all()
    code, _, err = run(["export", "--onnx", str(target), "--height", "64", "--width", "128"], capsys)
    assert code == 2 and "exists" in err  # kept without --overwrite


@pytest.mark.parametrize("argv, message", [
    (["export", "--onnx", "x.onnx", "--height", "100", "--width", "128"], "--height must be a positive multiple of 32"),
    (["export", "--onnx", "x.onnx", "--height", "64", "--width", "128", "--batch", "0"], "--batch must be >= 1, got 0"),
    (["train", "--dataset", "procedural", "--output-dir", "run", "--device", "gpu"], "--device must be cpu or cuda"),
    (["bench", "--device", "tpu"], "--device must be cpu or cuda"),
    (["train", "--dataset", "sceneflow", "--output-dir", "run"], "needs a root"),
    (["train", "--dataset", "procedural", "--output-dir", "run", "--crop", "60x128"], "multiples of 32"),
    (["export", "--onnx", "x.onnx", "--height", "64", "--width", "128", "--max-disp", "1024"],
     "--max-disp 1024 exceeds the image width (128 px, 128 padded)"),
    (["train", "--dataset", "procedural", "--output-dir", "run", "--crop", "64x128", "--max-disp", "1024"] + ONE_STEP,
     "max_disp 1024 exceeds the generated scenes' width (128 px, 128 padded)"),
    (["train", "--dataset", "procedural", "--output-dir", "run", "--root", "data"] + ONE_STEP,
     "dataset 'procedural' generates its scenes: it takes no root folder (--root)"),
    (["train", "--dataset", "procedural", "--output-dir", "run", "--init", "nope.pt"] + ONE_STEP,
     "init nope.pt: no such file"),
])
def test_export_and_train_errors_exit_2_with_one_line(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, _, err = run(argv, capsys)
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("dcvsm: error: ") and message in lines[0], err


def test_export_without_onnx_says_how_to_install(tmp_path, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_onnx(name, *args, **kwargs):
        if name.split(".")[0] in ("onnx", "onnxscript"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_onnx)
    monkeypatch.setattr("importlib.import_module", lambda name, *a: no_onnx(name))
    code, _, err = run(["export", "--onnx", str(tmp_path / "x.onnx"), "--height", "64", "--width", "128"], capsys)
    assert code == 2
    assert err.strip().splitlines() == ['dcvsm: error: ONNX export needs onnx and onnxscript, not installed: '
                                        'pip install "onnx>=1.23" "onnxscript>=0.7" "onnxruntime>=1.32"']
    assert not (tmp_path / "x.onnx").exists()
