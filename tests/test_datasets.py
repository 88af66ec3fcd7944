"""Dataset readers: tiny datasets written in each official layout and file format, listed and loaded.

The writers and the hand-made ground truth (`design`) are shared with test_eval.py.
"""

import pathlib
from dataclasses import dataclass

import numpy as np
import pytest

from dcvsmnet import io
from dcvsmnet.datasets import DATASETS, FILE_LIST, SCENEFLOW_TEST_LEFT_OUT, StereoSample, list_samples, load_sample

H, W = 64, 96


@dataclass
class Design:
    """One image's truth, made of blocks so test_eval can count pixels by hand.

    gt: float32 [H, W], 0 = no ground truth; noc, fg: bool [H, W]; err: the error the stub predictor
    adds at each pixel (its prediction is gt + err where gt > 0).
    """

    gt: np.ndarray
    noc: np.ndarray
    fg: np.ndarray
    err: np.ndarray


def design(k: int) -> Design:
    gt, err = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    noc, fg = np.zeros((H, W), bool), np.zeros((H, W), bool)
    if k == 0:
        gt[:, 16:32], gt[:, 32:48], gt[:, 48:] = 20, 40, 120   # columns 0-15: no ground truth
        err[0:16], err[16:32], err[32:48], err[48:] = 5, -3.5, 1.5, -0.5
        noc[:56] = True                                          # rows 56-63 occluded
        fg[:, 32:64] = True
    elif k == 1:
        gt[:, 48:72], gt[:, 72:] = 40, 200                       # columns 0-47: no ground truth
        err[0:8], err[8:16], err[16:40], err[40:] = 5, -3.5, 1.5, -0.5
        noc[:40] = True
        fg[:, 80:] = True
    else:  # almost all beyond a 192 range: SceneFlow's rule leaves it out
        gt[:], gt[:, 95] = 200, 40
        err[:] = 5
        noc[:] = True
    return Design(gt, noc, fg, err)


def stub_predictor(designs):
    """(left, right) -> gt + err; the left image's gray value is the image's number + 1 (the right
    one's 100 more: a swap of the two views fails here)."""
    calls = []

    def predictor(left, right):
        assert left.dtype == np.uint8 and left.shape == (H, W, 3) and right.shape == left.shape
        assert (right.astype(int) - left == RIGHT_OFFSET).all(), "the views came in the wrong order"
        d = designs[int(left[0, 0, 0]) - 1]
        calls.append(int(left[0, 0, 0]) - 1)
        return np.where(d.gt > 0, d.gt + d.err, 1000.0).astype(np.float32)  # 1000: must be ignored

    predictor.calls = calls
    return predictor


def write_png(path: pathlib.Path, array: np.ndarray) -> pathlib.Path:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)
    return path


RIGHT_OFFSET = 100  # sample k's left image is gray k + 1, its right image k + 101


def uniform_view(k: int, right: bool, gray=False) -> np.ndarray:
    """Sample k's left or right image, one value throughout (gray: one channel)."""
    return np.full((H, W) if gray else (H, W, 3), k + 1 + RIGHT_OFFSET * right, np.uint8)


def pair(folder_left: pathlib.Path, folder_right: pathlib.Path, name: str, k: int, gray=False):
    write_png(folder_left / name, uniform_view(k, False, gray))
    write_png(folder_right / name, uniform_view(k, True, gray))


def kitti16(gt: np.ndarray) -> np.ndarray:
    return np.round(gt * 256).astype(np.uint16)


def middlebury_mask(d: Design) -> np.ndarray:
    return np.where(d.gt > 0, np.where(d.noc, 255, 128), 0).astype(np.uint8)


def write_kitti(root: pathlib.Path, year: int, count: int = 2) -> list[Design]:
    """root/training/... in the KITTI 2015 or 2012 layout, 16-bit disparities, an 8-bit obj_map."""
    left, right, occ, noc = (("image_2", "image_3", "disp_occ_0", "disp_noc_0") if year == 2015 else
                             ("colored_0", "colored_1", "disp_occ", "disp_noc"))
    base = root / "training"
    designs = [design(k) for k in range(count)]
    for k, d in enumerate(designs):
        name = f"{k:06d}_10.png"
        pair(base / left, base / right, name, k)
        pair(base / left, base / right, f"{k:06d}_11.png", k)  # the second frame: not a sample
        write_png(base / occ / name, kitti16(d.gt))
        write_png(base / noc / name, kitti16(np.where(d.noc, d.gt, 0)))
        if year == 2015:
            write_png(base / "obj_map" / name, np.where(d.fg, 1 + k, 0).astype(np.uint8))
    (root / "testing" / left).mkdir(parents=True)
    (root / "testing" / right).mkdir(parents=True)
    pair(root / "testing" / left, root / "testing" / right, "000000_10.png", 0)
    return designs


MIDDLEBURY_SCENES = ["Adirondack", "Jadeplant", "Motorcycle"]


def write_middlebury(root: pathlib.Path, count: int = 2, resolution: str = "H") -> list[Design]:
    """MiddEval3 with its GT unpacked: root/training<res>/<Scene>/im0.png, im1.png, disp0GT.pfm
    (inf = no ground truth), mask0nocc.png (255 / 128 / 0), calib.txt."""
    designs = [design(k) for k in range(count)]
    for k, d in enumerate(designs):
        scene = root / f"training{resolution}" / MIDDLEBURY_SCENES[k]
        write_png(scene / "im0.png", uniform_view(k, False))
        write_png(scene / "im1.png", uniform_view(k, True))
        io.write_pfm(scene / "disp0GT.pfm", np.where(d.gt > 0, d.gt, np.inf))
        write_png(scene / "mask0nocc.png", middlebury_mask(d))
        (scene / "calib.txt").write_text(f"cam0=[1 0 48; 0 1 32; 0 0 1]\ncam1=[1 0 48; 0 1 32; 0 0 1]\n"
                                         f"doffs=0\nbaseline=100\nwidth={W}\nheight={H}\nndisp={64 + k}\n"
                                         "isint=0\nvmin=10\nvmax=60\ndyavg=0\ndymax=0\n")
    return designs


ETH3D_SCENES = ["delivery_area_1l", "electro_1l", "facade_1s"]


def write_eth3d(root: pathlib.Path, count: int = 2) -> list[Design]:
    """two_view_training/<scene>/im0.png, im1.png (grayscale); the first scene's ground truth in
    two_view_training_gt/<scene>/, the others' beside the images (both layouts exist)."""
    designs = [design(k) for k in range(count)]
    for k, d in enumerate(designs):
        scene = root / "two_view_training" / ETH3D_SCENES[k]
        write_png(scene / "im0.png", uniform_view(k, False, gray=True))
        write_png(scene / "im1.png", uniform_view(k, True, gray=True))
        gt_home = root / "two_view_training_gt" / ETH3D_SCENES[k] if k == 0 else scene
        gt_home.mkdir(parents=True, exist_ok=True)
        io.write_pfm(gt_home / "disp0GT.pfm", np.where(d.gt > 0, d.gt, np.inf))
        write_png(gt_home / "mask0nocc.png", middlebury_mask(d))
    return designs


SCENEFLOW_TEST = [("A", "0000", "0006"), ("B", "0001", "0007"), ("C", "0002", "0008")]


def write_sceneflow(root: pathlib.Path, count: int = 3) -> list[Design]:
    """FlyingThings3D: frames_finalpass/{TEST,TRAIN}/<subset>/<seq>/{left,right}/*.png and
    disparity/.../left/*.pfm (a right-view disparity too, which is not a sample)."""
    designs = [design(k) for k in range(count)]
    entries = [("TEST", *e, k) for k, e in enumerate(SCENEFLOW_TEST[:count])] + [("TRAIN", "A", "0750", "0010", 0)]
    for split, subset, seq, frame, k in entries:
        frames = root / "frames_finalpass" / split / subset / seq
        pair(frames / "left", frames / "right", f"{frame}.png", k)
        disparity = root / "disparity" / split / subset / seq
        (disparity / "left").mkdir(parents=True, exist_ok=True)
        (disparity / "right").mkdir(parents=True, exist_ok=True)
        io.write_pfm(disparity / "left" / f"{frame}.pfm", designs[k].gt)
        io.write_pfm(disparity / "right" / f"{frame}.pfm", designs[k].gt)
    return designs


LIST_FILE = "pairs.txt"


def write_filelist(root: pathlib.Path, count: int = 2) -> list[Design]:
    """Your own pairs, listed in root/pairs.txt: a "#" and a space in file names (the space quoted),
    one absolute path, ground truth as .pfm (inf = none) and as a 16-bit .png, a comment, a blank line."""
    designs = [design(k) for k in range(count)]
    lines = ["# left right disparity", ""]
    for k, d in enumerate(designs):
        name = "a#0.png" if k == 0 else f"b {k}.png"
        pair(root / "left", root / "right", name, k)
        (root / "gt").mkdir(parents=True, exist_ok=True)
        if k % 2:
            write_png(root / "gt" / f"{k}.png", kitti16(d.gt))
        else:
            io.write_pfm(root / "gt" / f"{k}.pfm", np.where(d.gt > 0, d.gt, np.inf))
        lines.append(f'"left/{name}" "{root / "right" / name}" gt/{k}.{"png" if k % 2 else "pfm"}')
    (root / LIST_FILE).write_text("\n".join(lines) + "\n")
    return designs


WRITERS = {
    "kitti2015": lambda root: write_kitti(root, 2015),
    "kitti2012": lambda root: write_kitti(root, 2012),
    "middlebury2014": write_middlebury,
    "eth3d": write_eth3d,
    "sceneflow": write_sceneflow,
    FILE_LIST: write_filelist,
}
ROOT_IN_FOLDER = {FILE_LIST: LIST_FILE}  # what list_samples takes as root in the folder a writer filled
NAMES = {
    "kitti2015": ["000000_10", "000001_10"],
    "kitti2012": ["000000_10", "000001_10"],
    "middlebury2014": MIDDLEBURY_SCENES[:2],
    "eth3d": ETH3D_SCENES[:2],
    "sceneflow": [f"TEST/{s}/{q}/{f}" for s, q, f in SCENEFLOW_TEST],
    FILE_LIST: ["left/a#0", "left/b 1"],
}
EVAL_SPLIT = {"sceneflow": "test"}


# ---- listing and loading -------------------------------------------------------------------------

@pytest.mark.parametrize("dataset", DATASETS)
def test_each_layout_lists_and_loads_its_samples(tmp_path, dataset):
    designs = WRITERS[dataset](tmp_path)
    samples = list_samples(dataset, tmp_path / ROOT_IN_FOLDER.get(dataset, ""), EVAL_SPLIT.get(dataset, "train"))
    assert [s.name for s in samples] == NAMES[dataset]
    for k, sample in enumerate(samples):
        assert isinstance(sample, StereoSample) and sample.left.is_file() and sample.right.is_file()
        assert sample.left != sample.right and sample.disparity is not None
        data = load_sample(sample)
        d = designs[k]
        assert data["left"].dtype == np.uint8 and data["left"].shape == (H, W, 3)
        assert (data["left"] == k + 1).all()  # ETH3D's gray -> 3 channels
        assert (data["right"] == k + 1 + RIGHT_OFFSET).all()
        assert data["disparity"].dtype == np.float32
        assert np.array_equal(data["disparity"], d.gt)  # inf (Middlebury, ETH3D) and KITTI's 0 -> 0
        assert data["nonoccluded"].dtype == bool
        if dataset in ("sceneflow", FILE_LIST):
            assert sample.nonoccluded is None and data["nonoccluded"].all()
        else:
            assert np.array_equal(data["nonoccluded"] & (d.gt > 0), d.noc & (d.gt > 0))
        if dataset == "kitti2015":
            assert np.array_equal(data["foreground"], d.fg)
        else:
            assert "foreground" not in data
        if dataset == "middlebury2014":
            assert data["ndisp"] == 64 + k
        if dataset == "kitti2012":
            assert sample.extra == {}


def test_kitti_noc_is_the_noc_disparity_and_occluded_rows_are_false(tmp_path):
    write_kitti(tmp_path, 2015)
    data = load_sample(list_samples("kitti2015", tmp_path)[0])
    assert not data["nonoccluded"][56:].any() and data["nonoccluded"][:56, 16:].all()
    assert not data["nonoccluded"][:, :16].any()  # no ground truth there: nothing is known visible


def test_split_folder_itself_can_be_the_root(tmp_path):
    write_kitti(tmp_path / "kitti", 2015)
    write_middlebury(tmp_path / "mb")
    assert [s.name for s in list_samples("kitti2015", tmp_path / "kitti" / "training")] == NAMES["kitti2015"]
    assert [s.name for s in list_samples("middlebury2014", tmp_path / "mb" / "trainingH")] == MIDDLEBURY_SCENES[:2]
    with pytest.raises(ValueError, match="is the test split; for split 'train' pass its parent"):
        list_samples("kitti2015", tmp_path / "kitti" / "testing", "train")


def test_test_split_without_ground_truth(tmp_path):
    write_kitti(tmp_path, 2012)
    (sample,) = list_samples("kitti2012", tmp_path, "test")
    assert sample.disparity is None and sample.nonoccluded is None
    data = load_sample(sample)
    assert data["disparity"] is None and data["nonoccluded"].all()


def test_middlebury_ground_truth_in_the_authors_eval3_gt_tree(tmp_path):
    write_middlebury(tmp_path, resolution="Q")
    for scene in MIDDLEBURY_SCENES[:2]:
        home = tmp_path / "Eval3_GT" / "trainingQ" / scene
        home.mkdir(parents=True)
        for name in ("disp0GT.pfm", "mask0nocc.png"):
            (tmp_path / "trainingQ" / scene / name).rename(home / name)
    for root in (tmp_path, tmp_path / "trainingQ"):
        first = list_samples("middlebury2014", root)[0]
        assert first.disparity == tmp_path / "Eval3_GT/trainingQ" / MIDDLEBURY_SCENES[0] / "disp0GT.pfm"
        assert first.nonoccluded == first.disparity.parent / "mask0nocc.png"


def test_middlebury_with_several_resolutions_asks_for_one(tmp_path):
    write_middlebury(tmp_path, resolution="H")
    write_middlebury(tmp_path, resolution="Q")
    with pytest.raises(ValueError, match="holds trainingH, trainingQ: pass one of them as the root"):
        list_samples("middlebury2014", tmp_path)


def test_middlebury_calib_of_another_resolution_is_refused(tmp_path):
    write_middlebury(tmp_path)
    sample = list_samples("middlebury2014", tmp_path)[0]
    calib = sample.extra["calib"]
    calib.write_text(calib.read_text().replace(f"width={W}", f"width={2 * W}"))
    with pytest.raises(ValueError, match=f"gives {2 * W}x{H} but .* is {W}x{H}"):
        load_sample(sample)


def test_eth3d_ground_truth_in_either_place(tmp_path):
    write_eth3d(tmp_path)
    first, second = list_samples("eth3d", tmp_path)
    assert first.disparity == tmp_path / "two_view_training_gt" / ETH3D_SCENES[0] / "disp0GT.pfm"
    assert first.nonoccluded.parent == first.disparity.parent
    assert second.disparity == tmp_path / "two_view_training" / ETH3D_SCENES[1] / "disp0GT.pfm"


def test_sceneflow_splits_flat_variants_and_a_combined_root(tmp_path):
    write_sceneflow(tmp_path / "FlyingThings3D")
    (train,) = list_samples("sceneflow", tmp_path / "FlyingThings3D", "train")
    assert train.name == "TRAIN/A/0750/0010"
    assert train.right == tmp_path / "FlyingThings3D/frames_finalpass/TRAIN/A/0750/right/0010.png"
    assert train.disparity == tmp_path / "FlyingThings3D/disparity/TRAIN/A/0750/left/0010.pfm"
    # Monkaa: frames_finalpass/<scene>/{left,right}/ with no TRAIN/TEST level: training data only.
    monkaa = tmp_path / "Monkaa"
    pair(monkaa / "frames_finalpass/eating_x2/left", monkaa / "frames_finalpass/eating_x2/right", "0001.png", 0)
    io.write_pfm(monkaa / "disparity/eating_x2/left/0001.pfm", design(0).gt)
    assert [s.name for s in list_samples("sceneflow", monkaa)] == ["eating_x2/0001"]
    with pytest.raises(ValueError, match="no samples: no left/\\*.png under .*Monkaa \\(no TEST folder\\)"):
        list_samples("sceneflow", monkaa, "test")
    names = [s.name for s in list_samples("sceneflow", tmp_path, "train")]
    assert names == ["FlyingThings3D/TRAIN/A/0750/0010", "Monkaa/eating_x2/0001"]
    assert len(list_samples("sceneflow", tmp_path, "test")) == 3


def test_sceneflow_test_leaves_out_the_authors_13_sequences(tmp_path):
    frames, disparity = tmp_path / "frames_finalpass", tmp_path / "disparity"
    for split, sequence in (("TEST", "A/0004"), ("TEST", "A/0005"), ("TEST", "C/0142"), ("TRAIN", "A/0004")):
        pair(frames / split / sequence / "left", frames / split / sequence / "right", "0006.png", 0)
        io.write_pfm(disparity / split / sequence / "left" / "0006.pfm", design(0).gt)
    assert [s.name for s in list_samples("sceneflow", tmp_path, "test")] == ["TEST/A/0005/0006"]
    assert [s.name for s in list_samples("sceneflow", tmp_path, "train")] == ["TRAIN/A/0004/0006"]
    assert len(SCENEFLOW_TEST_LEFT_OUT) == 13
    hidden = frames / "TEST" / "A" / "0005" / ".ipynb_checkpoints"
    pair(hidden / "left", hidden / "right", "0006.png", 0)
    assert [s.name for s in list_samples("sceneflow", tmp_path, "test")] == ["TEST/A/0005/0006"]


# ---- user errors ---------------------------------------------------------------------------------

def test_unknown_dataset_split_and_missing_root(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset 'kitti'; known: kitti2015, kitti2012"):
        list_samples("kitti", tmp_path)
    with pytest.raises(ValueError, match="unknown split 'val'"):
        list_samples("kitti2015", tmp_path, "val")
    with pytest.raises(ValueError, match="nope: no such folder"):
        list_samples("eth3d", tmp_path / "nope")


@pytest.mark.parametrize("dataset,make,where", [
    ("kitti2015", "training/image_2", "no \\*_10.png files in .*training/image_2"),
    ("kitti2012", "", "has no training folder"),
    ("middlebury2014", "trainingF/Empty", "no <scene>/im0.png in .*trainingF"),
    ("eth3d", "two_view_training", "no <scene>/im0.png in .*two_view_training"),
    ("sceneflow", "frames_finalpass/TEST/A", "no left/\\*.png under .*frames_finalpass/TEST"),
])
def test_empty_folders_say_where_they_looked(tmp_path, dataset, make, where):
    (tmp_path / make).mkdir(parents=True, exist_ok=True)
    with pytest.raises(ValueError, match="no samples: .*" + where):
        list_samples(dataset, tmp_path, EVAL_SPLIT.get(dataset, "train"))


def test_missing_right_image_and_missing_ground_truth(tmp_path):
    write_kitti(tmp_path, 2015)
    (tmp_path / "training/image_3/000001_10.png").unlink()
    with pytest.raises(ValueError, match="image_3/000001_10.png: no such file \\(the right image of"):
        list_samples("kitti2015", tmp_path)
    write_eth3d(tmp_path / "eth")
    (tmp_path / "eth/two_view_training_gt" / ETH3D_SCENES[0] / "disp0GT.pfm").unlink()
    with pytest.raises(ValueError, match="disp0GT.pfm: no such file .*the train split needs ground truth"):
        list_samples("eth3d", tmp_path / "eth")


def test_size_mismatches_and_corrupt_files(tmp_path):
    write_kitti(tmp_path, 2015)
    first, second = list_samples("kitti2015", tmp_path)
    write_png(second.right, np.zeros((H, W - 32, 3), np.uint8))
    with pytest.raises(ValueError, match=f"000001_10.png is {W}x{H} but .*image_3/000001_10.png is {W - 32}x{H}"):
        load_sample(second)
    write_png(first.nonoccluded, np.zeros((H // 2, W), np.uint16))
    with pytest.raises(ValueError, match=f"disp_noc_0/000000_10.png is {W}x{H // 2} but"):
        load_sample(first)
    first.left.write_bytes(first.left.read_bytes()[:50])
    with pytest.raises(io.UnreadableFileError, match="image_2/000000_10.png: not a readable image"):
        load_sample(first)
    with pytest.raises(TypeError, match="sample must be a StereoSample"):
        load_sample(str(first.left))


def test_macos_dot_files_and_folders_are_not_samples(tmp_path):
    # Archives made on macOS put an AppleDouble "._<name>" beside every file; they were listed as samples.
    write_kitti(tmp_path / "kitti", 2015)
    (tmp_path / "kitti" / "training" / "image_2" / "000009_10.png").mkdir()  # a folder named like a frame
    write_sceneflow(tmp_path / "sf")
    for path in list(tmp_path.rglob("*.p[nf][gm]")):
        (path.parent / f"._{path.name}").write_bytes(b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X")
    assert [s.name for s in list_samples("kitti2015", tmp_path / "kitti")] == NAMES["kitti2015"]
    samples = list_samples("sceneflow", tmp_path / "sf", "test")
    assert [s.name for s in samples] == NAMES["sceneflow"]
    assert load_sample(samples[0])["left"].shape == (H, W, 3)


def test_a_file_list_names_the_line_of_each_problem(tmp_path):
    write_filelist(tmp_path)
    listed = tmp_path / LIST_FILE

    def refused(text: str, message: str) -> None:
        listed.write_text(text)
        with pytest.raises(ValueError, match=message):
            list_samples(FILE_LIST, listed)

    refused("left/a#0.png\n", r"line 1 of .*pairs.txt: expected LEFT RIGHT \[DISPARITY\], got 1 field: ")
    refused("# a comment\nleft/a#0.png right/a#0.png gt/0.pfm more\n", "line 2 of .*: .* got 4 fields")
    refused('"left/b 1.png right/a#0.png\n', "line 1 of .*pairs.txt: No closing quotation .quote a path that holds")
    refused("left/a#0.png right/nope.png gt/0.pfm\n", r"right/nope.png: no such file \(the right image on line 1 of")
    refused("left/a#0.png right/a#0.png\n", "line 1 of .* gives no DISPARITY, which training and evaluation need")
    refused("left/a#0.png right/a#0.png gt/0.pfm\n\nleft/../left/a#0.png right/a#0.png gt/1.png\n",
            "line 3 of .* lists the left image of line 1 again: left/../left/a#0.png")
    (tmp_path / "left" / "a#0.jpg").write_bytes((tmp_path / "left" / "a#0.png").read_bytes())
    refused("left/a#0.png right/a#0.png gt/0.pfm\nleft/a#0.jpg right/a#0.png gt/1.png\n",
            "line 2 of .* repeats the pair name 'left/a#0' of line 1")
    refused("left/a#0.png right/a#0.png left/a#0.tif\n",
            r"line 1 of .*: left/a#0.tif is not a disparity file \(.pfm, .png or .npy\)")
    refused("# nothing yet\n\n", "no samples: .*pairs.txt lists no pairs")
    listed.write_text("left/a#0.png right/a#0.png\n")
    (sample,) = list_samples(FILE_LIST, listed, "test")
    assert sample.disparity is None and load_sample(sample)["disparity"] is None
    # Notepad's byte-order mark and line ends
    listed.write_bytes(b"\xef\xbb\xbfleft/a#0.png right/a#0.png gt/0.pfm\r\n")
    (sample,) = list_samples(FILE_LIST, listed)
    assert sample.disparity == tmp_path / "gt" / "0.pfm"
    with pytest.raises(ValueError, match="is a folder; the filelist dataset reads a text file"):
        list_samples(FILE_LIST, tmp_path)
    with pytest.raises(ValueError, match="file list .*nope.txt: no such file"):
        list_samples(FILE_LIST, tmp_path / "nope.txt")
