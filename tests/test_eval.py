"""`dcvsm eval` and `dcvsm bench`: every metric against pixel counts worked out by hand, the outputs,
the conventions, the command end to end, and its user errors.

The tiny datasets and the stub predictor come from test_datasets.py: two 64 x 96 images whose ground
truth and prediction errors are blocks (see `design`). The counts below follow from those blocks.

Image 0: columns 16-95 have ground truth (80 columns, 5120 px): 20 in 16-31, 40 in 32-47, 120 in 48-95.
  Rows 0-15 err +5, 16-31 -3.5, 32-47 +1.5, 48-63 -0.5 (1280 px each). Non-occluded: rows 0-55
  (4480 px; -0.5 on only 8 rows = 640 px). Foreground: columns 32-63 (2048 px; background 3072 px).
  D1 (> 3 px and > 5 %): +5 and -3.5 on gt 20 and 40 (32 rows x 32 columns = 1024 px); never on 120
  (5/120 < 5 %); 1.5 on 20 is 7.5 % but not > 3 px. Foreground: 32 x 16 = 512, background 512.
  |e| > 3 and > 2: rows 0-31 = 2560 px; > 4: 1280 px; > 1: rows 0-47 = 3840 px.
  Summed |e|: 1280 x (5 + 3.5 + 1.5 + 0.5) = 13440; non-occluded 6400 + 4480 + 1920 + 320 = 13120.
Image 1: columns 48-95 (48 columns, 3072 px): 40 in 48-71, 200 in 72-95. Rows 0-7 +5, 8-15 -3.5
  (384 px each), 16-39 +1.5, 40-63 -0.5 (1152 px each). Non-occluded rows 0-39 (1920 px).
  Foreground columns 80-95 (1024 px, all gt 200), background 2048 px.
  D1: rows 0-15 on gt 40: 16 x 24 = 384 px, all background. > 3: 768; > 4: 384; > 1: rows 0-39 = 1920.
  Summed |e|: 1920 + 1344 + 1728 + 576 = 5568; non-occluded 1920 + 1344 + 1728 = 4992.
  In SceneFlow's range (gt < 192) only columns 48-71: 1536 px, D1 384, summed |e| 960 + 672 + 864 + 288 = 2784.
Image 2 (SceneFlow only): gt 200 but one column of 40: 64 in-range px of 6144 (< 10 %): left out.
"""

import csv
import json
import sys

import numpy as np
import pytest
import torch

from dcvsmnet import cli
from dcvsmnet.cli import main
from dcvsmnet.evaluate import PROTOCOLS, Evaluation, evaluate, output_paths, write_outputs
from test_datasets import EVAL_SPLIT, NAMES, ROOT_IN_FOLDER, WRITERS, H, W, stub_predictor, write_kitti

# Per image: {metric: value}; rates in %, EPE in px.
EXPECTED_ROWS = {
    "kitti2015": [
        {"D1-bg": 100 * 512 / 3072, "D1-fg": 100 * 512 / 2048, "D1-all": 100 * 1024 / 5120, "EPE": 13440 / 5120,
         "pixels-all": 5120, "pixels-fg": 2048, "pixels-bg": 3072},
        {"D1-bg": 100 * 384 / 2048, "D1-fg": 0.0, "D1-all": 100 * 384 / 3072, "EPE": 5568 / 3072,
         "pixels-all": 3072, "pixels-fg": 1024, "pixels-bg": 2048},
    ],
    "kitti2012": [
        {"Out-Noc-3": 100 * 2560 / 4480, "Out-All-3": 100 * 2560 / 5120, "Out-Noc-4": 100 * 1280 / 4480,
         "Out-All-4": 100 * 1280 / 5120, "EPE-Noc": 13120 / 4480, "EPE-All": 13440 / 5120,
         "pixels-all": 5120, "pixels-noc": 4480},
        {"Out-Noc-3": 100 * 768 / 1920, "Out-All-3": 100 * 768 / 3072, "Out-Noc-4": 100 * 384 / 1920,
         "Out-All-4": 100 * 384 / 3072, "EPE-Noc": 4992 / 1920, "EPE-All": 5568 / 3072,
         "pixels-all": 3072, "pixels-noc": 1920},
    ],
    "middlebury2014": [
        {"bad-2.0-noc": 100 * 2560 / 4480, "bad-2.0-all": 100 * 2560 / 5120, "EPE-noc": 13120 / 4480,
         "EPE-all": 13440 / 5120},
        {"bad-2.0-noc": 100 * 768 / 1920, "bad-2.0-all": 100 * 768 / 3072, "EPE-noc": 4992 / 1920,
         "EPE-all": 5568 / 3072},
    ],
    "eth3d": [
        {"bad-1.0-noc": 100 * 3840 / 4480, "bad-1.0-all": 100 * 3840 / 5120, "EPE-noc": 13120 / 4480,
         "EPE-all": 13440 / 5120},
        {"bad-1.0-noc": 100 * 1920 / 1920, "bad-1.0-all": 100 * 1920 / 3072, "EPE-noc": 4992 / 1920,
         "EPE-all": 5568 / 3072},
    ],
    "sceneflow": [
        {"EPE": 13440 / 5120, "D1": 100 * 1024 / 5120, "pixels-all": 5120, "counted": True},
        {"EPE": 2784 / 1536, "D1": 100 * 384 / 1536, "pixels-all": 1536, "counted": True},
        {"pixels-all": 64, "counted": False},
    ],
    "filelist": [
        {"EPE-all": 13440 / 5120, "bad-1.0-all": 100 * 3840 / 5120, "bad-2.0-all": 100 * 2560 / 5120,
         "bad-3.0-all": 100 * 2560 / 5120, "D1-all": 100 * 1024 / 5120, "pixels-all": 5120},
        {"EPE-all": 5568 / 3072, "bad-1.0-all": 100 * 1920 / 3072, "bad-2.0-all": 100 * 768 / 3072,
         "bad-3.0-all": 100 * 768 / 3072, "D1-all": 100 * 384 / 3072, "pixels-all": 3072},
    ],
}

# The set: pixel-pooled for KITTI 2015 (its devkit sums counts), else the mean of the images' values.
EXPECTED_SUMMARY = {
    "kitti2015": {"D1-bg": 100 * (512 + 384) / (3072 + 2048), "D1-fg": 100 * (512 + 0) / (2048 + 1024),
                  "D1-all": 100 * (1024 + 384) / (5120 + 3072), "EPE": (13440 + 5568) / (5120 + 3072)},
    "kitti2012": {"Out-Noc-3": (2560 / 4480 + 768 / 1920) * 50, "Out-All-3": (2560 / 5120 + 768 / 3072) * 50,
                  "Out-Noc-4": (1280 / 4480 + 384 / 1920) * 50, "Out-All-4": (1280 / 5120 + 384 / 3072) * 50,
                  "EPE-Noc": (13120 / 4480 + 4992 / 1920) / 2, "EPE-All": (13440 / 5120 + 5568 / 3072) / 2},
    "middlebury2014": {"bad-2.0-noc": (2560 / 4480 + 768 / 1920) * 50, "bad-2.0-all": (2560 / 5120 + 768 / 3072) * 50,
                       "EPE-noc": (13120 / 4480 + 4992 / 1920) / 2, "EPE-all": (13440 / 5120 + 5568 / 3072) / 2},
    "eth3d": {"bad-1.0-noc": (3840 / 4480 + 1) * 50, "bad-1.0-all": (3840 / 5120 + 1920 / 3072) * 50,
              "EPE-noc": (13120 / 4480 + 4992 / 1920) / 2, "EPE-all": (13440 / 5120 + 5568 / 3072) / 2},
    "sceneflow": {"EPE": (13440 / 5120 + 2784 / 1536) / 2, "D1": (1024 / 5120 + 384 / 1536) * 50},
    "filelist": {"EPE-all": (13440 / 5120 + 5568 / 3072) / 2, "bad-1.0-all": (3840 / 5120 + 1920 / 3072) * 50,
                 "bad-2.0-all": (2560 / 5120 + 768 / 3072) * 50, "bad-3.0-all": (2560 / 5120 + 768 / 3072) * 50,
                 "D1-all": (1024 / 5120 + 384 / 3072) * 50},
}
# The other convention, which the summary also reports.
EXPECTED_OTHER = {
    "kitti2015": {"D1-all": (1024 / 5120 + 384 / 3072) * 50, "D1-fg": (512 / 2048 + 0) * 50},
    "kitti2012": {"Out-Noc-3": 100 * (2560 + 768) / (4480 + 1920), "EPE-All": (13440 + 5568) / (5120 + 3072)},
    "sceneflow": {"EPE": (13440 + 2784) / (5120 + 1536), "D1": 100 * (1024 + 384) / (5120 + 1536)},
}


@pytest.mark.parametrize("dataset", list(WRITERS))
def test_every_metric_matches_the_hand_counts(tmp_path, dataset):
    designs = WRITERS[dataset](tmp_path / "data")
    root = tmp_path / "data" / ROOT_IN_FOLDER.get(dataset, "")
    result = evaluate(stub_predictor(designs), dataset, root, output_dir=tmp_path / "out")
    assert [r["name"] for r in result.rows] == NAMES[dataset]
    for row, expected in zip(result.rows, EXPECTED_ROWS[dataset]):
        for key, value in expected.items():
            assert row[key] == pytest.approx(value, rel=1e-6, abs=1e-9), (row["name"], key)
    summary = result.summary
    assert summary["split"] == EVAL_SPLIT.get(dataset, "train")
    assert set(summary["metrics"]) == set(EXPECTED_SUMMARY[dataset])  # nothing unchecked
    for key, value in EXPECTED_SUMMARY[dataset].items():
        assert summary["metrics"][key] == pytest.approx(value, rel=1e-6), key
    for key, value in EXPECTED_OTHER.get(dataset, {}).items():
        assert summary["other_averaging"]["metrics"][key] == pytest.approx(value, rel=1e-6), key
    assert summary["averaging"].startswith("pixels pooled" if dataset == "kitti2015" else "mean of the per-image")
    assert summary["images"] == 2
    assert summary["images_left_out"] == (["TEST/C/0002/0008"] if dataset == "sceneflow" else [])
    assert all(summary["units"][k] == ("px" if k.startswith("EPE") else "%") for k in summary["metrics"])

    # The files hold the same numbers: standard JSON, a CSV row per image.
    csv_path, json_path = output_paths(tmp_path / "out", dataset, summary["split"], root)
    assert json_path.name == ("filelist_pairs_summary.json" if dataset == "filelist"  # named after the list
                              else f"{dataset}_{summary['split']}_summary.json")
    on_disk = json.loads(json_path.read_text())
    for key, value in EXPECTED_SUMMARY[dataset].items():
        assert on_disk["metrics"][key] == pytest.approx(value, rel=1e-6)
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == NAMES[dataset]
    for row, expected in zip(rows, EXPECTED_ROWS[dataset]):
        for key, value in expected.items():
            if key != "counted":
                assert float(row[key]) == pytest.approx(value, rel=1e-5), key


def test_sceneflow_scores_the_bottom_512_rows_as_the_authors(tmp_path):
    # Their test loader cuts each 960x540 image to its bottom-right 960x512; the network sees only that.
    from dcvsmnet import io
    from test_datasets import write_png

    frames = tmp_path / "frames_finalpass/TEST/A/0000"
    image = np.zeros((540, 960, 3), np.uint8)
    image[:28] = 255  # the top rows, which the network must not see
    write_png(frames / "left/0006.png", image)
    write_png(frames / "right/0006.png", image)
    io.write_pfm(tmp_path / "disparity/TEST/A/0000/left/0006.pfm", np.full((540, 960), 50, np.float32))
    seen = []

    def predictor(left, right):
        seen.append(left.shape)
        estimate = np.full(left.shape[:2], 50, np.float32)
        estimate[left[:, :, 0] == 255] = 60  # wrong where the top rows are
        return estimate

    result = evaluate(predictor, "sceneflow", tmp_path)
    assert seen == [(512, 960, 3)]
    assert result.metrics == {"EPE": 0.0, "D1": 0.0} and result.rows[0]["pixels-all"] == 512 * 960


def test_sceneflow_range_follows_max_disp(tmp_path):
    designs = WRITERS["sceneflow"](tmp_path)
    result = evaluate(stub_predictor(designs), "sceneflow", tmp_path, max_disp=256)
    # gt 200 is now in range: image 1 counts all 3072 px, image 2 (6144 px, +5 everywhere) is counted.
    assert [r["pixels-all"] for r in result.rows] == [5120, 3072, 6144]
    assert result.summary["images_left_out"] == [] and result.summary["max_disp"] == 256
    assert result.rows[2]["EPE"] == pytest.approx(5.0)
    assert result.rows[2]["D1"] == pytest.approx(100 * 64 / 6144)  # only the gt-40 column: 5/40 > 5 %


def test_unknown_masks_are_left_out_not_guessed(tmp_path):
    designs = write_kitti(tmp_path, 2015)
    (tmp_path / "training/obj_map/000001_10.png").unlink()
    result = evaluate(stub_predictor(designs), "kitti2015", tmp_path, output_dir=tmp_path)
    second = result.rows[1]
    assert np.isnan(second["D1-fg"]) and np.isnan(second["D1-bg"]) and second["pixels-fg"] == 0
    assert second["D1-all"] == pytest.approx(100 * 384 / 3072)
    assert result.metrics["D1-fg"] == pytest.approx(100 * 512 / 2048)  # image 0 only
    assert result.metrics["D1-all"] == pytest.approx(100 * 1408 / 8192)
    csv_text = output_paths(tmp_path, "kitti2015", "train")[0].read_text().splitlines()
    assert csv_text[2].split(",")[1:3] == ["", ""]  # unknown -> empty cells


def test_an_image_without_ground_truth_is_left_out_and_listed(tmp_path):
    import cv2

    designs = write_kitti(tmp_path, 2015)
    cv2.imwrite(str(tmp_path / "training/disp_occ_0/000001_10.png"), np.zeros((H, W), np.uint16))  # all invalid
    result = evaluate(stub_predictor(designs), "kitti2015", tmp_path, output_dir=tmp_path)
    assert [r["counted"] for r in result.rows] == [True, False]
    assert result.summary["images"] == 1 and result.summary["images_left_out"] == ["000001_10"]
    assert result.metrics["D1-all"] == pytest.approx(100 * 1024 / 5120)  # image 0 alone


def test_limit_model_and_prediction_checks(tmp_path):
    designs = write_kitti(tmp_path, 2012)
    stub = stub_predictor(designs)
    result = evaluate(stub, "kitti2012", tmp_path, limit=1)
    assert [r["name"] for r in result.rows] == ["000000_10"] and stub.calls == [0]
    with pytest.raises(ValueError, match=r"the predictor returned shape \(64, 95\)"):
        evaluate(lambda left, right: np.zeros((H, W - 1), np.float32), "kitti2012", tmp_path)
    with pytest.raises(ValueError, match=r"the predictor returned 1 non-finite disparities for .*000000_10"):
        one_nan = np.ones((H, W), np.float32)
        one_nan[3, 5] = np.nan
        evaluate(lambda left, right: one_nan, "kitti2012", tmp_path)
    with pytest.raises(ValueError, match="kitti2012 test: no ground truth for 1 of 1 samples"):
        evaluate(stub, "kitti2012", tmp_path, "test")
    with pytest.raises(TypeError, match="predictor must be a DCVSMNet or a callable"):
        evaluate("model", "kitti2012", tmp_path)
    with pytest.raises(ValueError, match="pad='replicate' is for a network; a callable predictor pads"):
        evaluate(stub, "kitti2012", tmp_path, pad="replicate")
    with pytest.raises(ValueError, match="pad must be one of zeros, replicate, got 'edge'"):
        evaluate(stub, "kitti2012", tmp_path, pad="edge")
    with pytest.raises(ValueError, match="unknown dataset 'kitti'"):
        evaluate(stub, "kitti", tmp_path)
    with pytest.raises(ValueError, match="limit must be a positive int"):
        evaluate(stub, "kitti2012", tmp_path, limit=0)


def test_protocols_cover_the_papers_metrics():
    names = {d: [m.name for m in p.metrics] for d, p in PROTOCOLS.items()}
    assert names["kitti2015"] == ["D1-bg", "D1-fg", "D1-all", "EPE"]
    assert names["kitti2012"][:4] == ["Out-Noc-3", "Out-All-3", "Out-Noc-4", "Out-All-4"]
    assert PROTOCOLS["kitti2015"].pooled and not PROTOCOLS["kitti2012"].pooled
    assert PROTOCOLS["sceneflow"].in_range and PROTOCOLS["sceneflow"].split == "test"


# ---- the command -------------------------------------------------------------------------------------

def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def stub_model(monkeypatch):
    """`dcvsm eval` with the stub predictor in place of the network."""
    def use(designs):
        monkeypatch.setattr(cli, "build_model", lambda args: stub_predictor(designs))
    return use


def test_eval_command_end_to_end_with_the_stub(tmp_path, capsys, stub_model):
    stub_model(WRITERS["kitti2015"](tmp_path / "data"))
    argv = ["eval", "--dataset", "kitti2015", "--root", str(tmp_path / "data"), "-o", str(tmp_path / "out")]
    code, out, err = run(argv, capsys)
    assert code == 0, err
    assert "kitti2015 train: 2 images; pixels pooled over the set" in out
    for name, value in [("D1-bg", "17.50 %"), ("D1-fg", "16.67 %"), ("D1-all", "17.19 %"), ("EPE", "2.320 px")]:
        assert any(line.startswith(f"| {name} ") and line.rstrip(" |").endswith(value) for line in out.splitlines()), \
            (name, out)
    csv_path, json_path = output_paths(tmp_path / "out", "kitti2015", "train")
    assert f"wrote {csv_path} and {json_path}" in out
    before = json_path.read_bytes()

    code, _, err = run(argv, capsys)  # outputs kept without --overwrite
    assert code == 2
    assert err.strip().splitlines() == [f"dcvsm: error: {csv_path} exists (use --overwrite to replace it)"]
    assert json_path.read_bytes() == before
    code, _, err = run(argv + ["--overwrite", "--limit", "1"], capsys)
    assert code == 0, err
    assert json.loads(json_path.read_text())["images"] == 1


def test_eval_command_on_a_file_list_names_its_outputs_after_the_list(tmp_path, capsys, stub_model):
    stub_model(WRITERS["filelist"](tmp_path / "data"))
    listed = tmp_path / "data" / ROOT_IN_FOLDER["filelist"]
    code, out, err = run(["eval", "--dataset", "filelist", "--root", str(listed), "-o", str(tmp_path)], capsys)
    assert code == 0, err
    assert f"filelist {listed}: 2 images; mean of the per-image values" in out
    assert any(line.startswith("| bad-2.0-all ") and line.rstrip(" |").endswith("37.50 %") for line in out.splitlines())
    summary = json.loads((tmp_path / "filelist_pairs_summary.json").read_text())
    assert summary["images"] == 2 and (tmp_path / "filelist_pairs_per_image.csv").is_file()


def test_eval_command_runs_the_network(tmp_path, capsys, monkeypatch):
    WRITERS["middlebury2014"](tmp_path / "data")
    code, out, err = run(["eval", "--dataset", "middlebury2014", "--root", str(tmp_path / "data"),
                          "-o", str(tmp_path), "--max-disp", "32", "--limit", "1"], capsys)
    assert code == 0, err
    summary = json.loads(output_paths(tmp_path, "middlebury2014", "train")[1].read_text())
    assert summary["images"] == 1 and "the shipped weights" in summary["description"]
    assert all(v is not None and v >= 0 for v in summary["metrics"].values())
    assert "bad-2.0-noc" in out
    module, pads = sys.modules["dcvsmnet.evaluate"], []  # the module, which the function of that name shadows
    predict = module.predict
    monkeypatch.setattr(module, "predict", lambda *a, pad: pads.append(pad) or predict(*a, pad=pad))
    code, _, err = run(["eval", "--dataset", "middlebury2014", "--root", str(tmp_path / "data"), "-o", str(tmp_path),
                        "--max-disp", "32", "--limit", "1", "--pad", "replicate", "--overwrite"], capsys)
    assert code == 0, err
    assert pads == ["replicate"]
    replicated = json.loads(output_paths(tmp_path, "middlebury2014", "train")[1].read_text())
    assert "cpu, replicate padding)" in replicated["description"]
    code, _, err = run(["eval", "--dataset", "middlebury2014", "--root", str(tmp_path / "data"), "-o", str(tmp_path),
                        "--max-disp", "32", "--limit", "1", "--fast", "--overwrite"], capsys)
    assert code == 0, err
    fast = json.loads(output_paths(tmp_path, "middlebury2014", "train")[1].read_text())
    assert fast["description"].endswith(", cpu, fast path float32)"), fast["description"]
    assert (summary["padding"], replicated["padding"]) == ("zeros", "replicate")


def eval_errors(tmp_path):
    import cv2

    write_kitti(tmp_path / "k", 2015)
    (tmp_path / "empty").mkdir()
    (tmp_path / "no_pairs/training/image_2").mkdir(parents=True)
    write_kitti(tmp_path / "corrupt", 2015)
    left = tmp_path / "corrupt/training/image_2/000000_10.png"
    left.write_bytes(left.read_bytes()[:60])
    write_kitti(tmp_path / "sizes", 2015)
    cv2.imwrite(str(tmp_path / "sizes/training/image_3/000000_10.png"), np.zeros((H, W + 32, 3), np.uint8))
    (tmp_path / "one_column.txt").write_text("# left right disparity\nk/training/image_2/000000_10.png\n")

    def cmd(dataset, root, *more):
        return ["eval", "--dataset", dataset, "--root", str(tmp_path / root), "-o", str(tmp_path / "out"), *more]

    return [
        (cmd("kitti2015", "missing"), "missing: no such folder"),
        (cmd("kitti2015", "empty"), "no samples: "),
        (cmd("kitti2015", "no_pairs"), "no samples: no *_10.png files in"),
        (cmd("kitti2015", "corrupt"), "000000_10.png: not a readable image"),
        (cmd("kitti2015", "sizes"), f"is {W}x{H} but"),
        (cmd("kitti", "k"), "unknown dataset 'kitti'; known: kitti2015"),
        (cmd("kitti2015", "k", "--split", "val"), "unknown split 'val'"),
        (cmd("kitti2015", "k", "--split", "test"), "no ground truth for 1 of 1 samples"),
        (cmd("kitti2015", "k", "--limit", "0"), "--limit must be >= 1"),
        (cmd("kitti2015", "k", "--max-disp", "1024"), f"--max-disp 1024 exceeds the image width ({W} px, 96 padded)"),
        (cmd("filelist", "k"), "k is a folder; the filelist dataset reads a text file of LEFT RIGHT [DISPARITY] lines"),
        (cmd("filelist", "one_column.txt"), "line 2 of "),
    ]


def test_eval_user_errors_exit_2_with_one_line(tmp_path, capsys, stub_model):
    stub_model(WRITERS["kitti2015"](tmp_path / "designs_only"))
    for argv, message in eval_errors(tmp_path):
        code, _, err = run(argv, capsys)
        assert code == 2, (argv, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dcvsm: error: ") and message in lines[0], (argv, err)
    assert not (tmp_path / "out").exists()  # nothing half written


def test_bench_tiny(capsys):
    code, out, err = run(["bench", "--height", "64", "--width", "128", "--max-disp", "32", "--repeats", "1",
                          "--warmup", "0"], capsys)
    assert code == 0, err
    lines = out.splitlines()
    assert "batch 1 at 64x128, float32, 0 warm-up + 1 timed runs" in lines[0]
    assert f"torch {torch.__version__}" in lines[1] and "CPU: " in lines[1]
    assert lines[2].split("|")[1:5] == [" ops       ", " median (ms) ", " min (ms) ", " pairs/s "]
    rows = {line.split("|")[1].strip(): [float(c) for c in line.split("|")[2:5]] for line in lines[4:]}
    assert set(rows) == {"ext", "reference"}
    for median, fastest, per_second in rows.values():
        assert 0 < fastest <= median and per_second == pytest.approx(1000 / median, rel=0.01, abs=0.006)


@pytest.mark.parametrize("argv,message", [
    (["--height", "100"], "--height must be a positive multiple of 32, got 100"),
    (["--width", "0"], "--width must be a positive multiple of 32, got 0"),
    (["--ops", "ext,fast"], "--ops takes ext, reference or both"),
    (["--repeats", "0"], "--repeats must be >= 1"),
])
def test_bench_user_errors(argv, message, capsys):
    code, _, err = run(["bench", "--max-disp", "32"] + argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"dcvsm: error: {message}"), err


def test_a_scene_name_that_is_not_utf8_is_written_as_its_bytes(tmp_path):
    # Such a name (os.fsdecode gives "\\udcff") failed in encode() after every image was scored.
    paths = tmp_path / "a.csv", tmp_path / "a.json"
    write_outputs(Evaluation({"images": ["scene\udcff"]}, [{"name": "scene\udcff", "EPE": 1.0}]), *paths)
    assert paths[0].read_bytes() == b"name,EPE\nscene\xff,1\n"
    assert json.loads(paths[1].read_text()) == {"images": ["scene\udcff"]}


def test_a_summary_json_cannot_hold_replaces_neither_file(tmp_path):
    designs = write_kitti(tmp_path / "data", 2015)
    evaluate(stub_predictor(designs), "kitti2015", tmp_path / "data", output_dir=tmp_path / "out")
    paths = output_paths(tmp_path / "out", "kitti2015", "train")
    before = [p.read_bytes() for p in paths]
    # A non-text description failed in json.dumps after all images were scored and the CSV replaced.
    predictor = stub_predictor(designs)
    with pytest.raises(ValueError, match="description must be a str or None, got PosixPath"):
        evaluate(predictor, "kitti2015", tmp_path / "data", output_dir=tmp_path / "out", description=tmp_path)
    assert predictor.calls == []
    with pytest.raises(TypeError, match="not JSON serializable"):
        write_outputs(Evaluation({"description": object()}, [{"name": "x", "EPE": 1.0}]), *paths)
    assert [p.read_bytes() for p in paths] == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(p.name for p in paths)
