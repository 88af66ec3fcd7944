"""Depth from disparity: the formula, the invalid pixels, the calib.txt reader, point clouds and their PLY
files, `dcvsm infer` with depth and points."""

import warnings

import numpy as np
import pytest
import torch

from dcvsmnet import StereoGeometry, disparity_to_depth, io, point_cloud
from dcvsmnet.cli import main

from test_cli import FAST, run, write_pair

# Middlebury 2014's Motorcycle calib.txt (full resolution), as published.
MOTORCYCLE_CALIB = """cam0=[3979.911 0 1244.772; 0 3979.911 1019.507; 0 0 1]
cam1=[3979.911 0 1369.115; 0 3979.911 1019.507; 0 0 1]
doffs=124.343
baseline=193.001
width=2964
height=1988
ndisp=270
isint=0
vmin=23
vmax=245
dyavg=0
dymax=0
"""


def test_depth_is_focal_times_baseline_over_disparity():
    geometry = StereoGeometry(focal=700.0, baseline=0.5, doffs=2.0)
    disparity = np.array([[8.0, 33.0], [0.0, -2.0]], dtype=np.float32)
    depth = disparity_to_depth(disparity, geometry)
    # 700 * 0.5 / 10 = 35; / 35 = 10; / 2 = 175; at -2 + 2 = 0 there is no depth
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth[0], [35.0, 10.0], rtol=1e-6)
    assert depth[1, 0] == pytest.approx(175.0) and np.isnan(depth[1, 1])


def test_depth_of_a_tensor_keeps_its_type():
    geometry = StereoGeometry(focal=100.0, baseline=2.0)
    disparity = torch.tensor([4.0, float("nan"), float("inf"), -1.0], dtype=torch.float64)
    depth = disparity_to_depth(disparity, geometry)
    assert isinstance(depth, torch.Tensor) and depth.dtype == torch.float64
    assert depth[0].item() == 50.0 and torch.isnan(depth[1:]).all()


def test_a_disparity_near_zero_has_no_depth_rather_than_an_infinite_one():
    geometry = StereoGeometry(focal=700.0, baseline=0.5)
    disparity = np.array([1e-45, np.inf, 2.0], dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "overflow encountered in divide" too
        depth = disparity_to_depth(disparity, geometry)
    assert np.isnan(depth[:2]).all() and depth[2] == 175.0
    tensor = disparity_to_depth(torch.from_numpy(disparity), geometry)
    assert torch.isnan(tensor[:2]).all() and tensor[2].item() == 175.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(focal=0.0, baseline=1.0), "focal must be a positive number"),
    (dict(focal=float("nan"), baseline=1.0), "focal must be a positive number"),
    (dict(focal=500.0, baseline=-0.1), "baseline must be a positive number"),
    (dict(focal=500.0, baseline=1.0, doffs=float("inf")), "doffs must be a finite number"),
    (dict(focal=True, baseline=1.0), "focal must be a positive number"),
    (dict(focal=500.0, baseline=1.0, cx=float("nan")), "cx must be a finite number, got nan"),
    (dict(focal=500.0, baseline=1.0, cy="3"), "cy must be a finite number, got '3'"),
    (dict(focal=500.0, baseline=1.0, doffs=None), "doffs must be a finite number, got None"),
])
def test_geometry_rejects_bad_numbers(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StereoGeometry(**kwargs)


def test_geometry_takes_numpy_scalars():
    # A focal length read from a float32 camera matrix was refused as "not a positive number".
    matrix = np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]], dtype=np.float32)
    geometry = StereoGeometry(focal=matrix[0, 0], baseline=np.float32(0.5), doffs=np.int64(2))
    assert geometry == StereoGeometry(700.0, 0.5, 2.0) and type(geometry.focal) is float
    assert disparity_to_depth(torch.tensor([8.0]), geometry).item() == pytest.approx(35.0)
    with pytest.raises(ValueError, match="baseline must be a positive number"):
        StereoGeometry(700.0, np.bool_(True))


def test_depth_rejects_bad_input():
    geometry = StereoGeometry(1.0, 1.0)
    with pytest.raises(ValueError, match="floating array"):
        disparity_to_depth(np.zeros(3, dtype=np.int32), geometry)
    with pytest.raises(ValueError, match="floating tensor"):
        disparity_to_depth(torch.zeros(3, dtype=torch.int64), geometry)
    with pytest.raises(ValueError, match="numpy array or a tensor"):
        disparity_to_depth([1.0, 2.0], geometry)
    with pytest.raises(ValueError, match="StereoGeometry"):
        disparity_to_depth(np.zeros(3), (1.0, 1.0))
    with pytest.raises(ValueError, match=r"masked array: fill it first, e.g. np.ma.filled\(disparity, np.nan\)"):
        disparity_to_depth(np.ma.masked_array([1.0, 2.0], mask=[0, 1]), geometry)


def test_geometry_from_a_middlebury_calib(tmp_path):
    (tmp_path / "calib.txt").write_text(MOTORCYCLE_CALIB)
    geometry = StereoGeometry.from_calib(tmp_path / "calib.txt")
    assert geometry == StereoGeometry(3979.911, 193.001, 124.343, cx=1244.772, cy=1019.507)
    # Saved by Windows Notepad: a UTF-8 byte order mark before "cam0" hid the key.
    (tmp_path / "bom.txt").write_bytes(b"\xef\xbb\xbf" + MOTORCYCLE_CALIB.replace("\n", "\r\n").encode())
    assert StereoGeometry.from_calib(tmp_path / "bom.txt") == geometry
    (tmp_path / "focal_only.txt").write_text("cam0=[700]\nbaseline=1\n")  # no principal point: the image centre
    assert StereoGeometry.from_calib(tmp_path / "focal_only.txt") == StereoGeometry(700.0, 1.0)
    (tmp_path / "bad.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\n")
    with pytest.raises(io.UnreadableFileError, match="baseline"):
        StereoGeometry.from_calib(tmp_path / "bad.txt")
    with pytest.raises(io.UnreadableFileError):
        StereoGeometry.from_calib(tmp_path / "missing.txt")


def test_infer_writes_depth(tmp_path, capsys):
    left, right = write_pair(tmp_path / "l")
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "disp.npy")] + FAST, capsys)
    assert code == 0, err
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "depth.npy"), "--focal", "500",
                        "--baseline", "0.2", "--doffs", "1.5"] + FAST, capsys)
    assert code == 0, err
    disparity, depth = io.read_npy(tmp_path / "disp.npy"), io.read_npy(tmp_path / "depth.npy")
    valid = disparity + 1.5 > 0
    np.testing.assert_allclose(depth[valid], 100.0 / (disparity[valid] + 1.5), rtol=1e-5)
    assert np.isnan(depth[~valid]).all()


def read_ply(path):
    """(header lines, vertex records) of a binary little-endian PLY of float x, y, z [uchar red, green, blue]."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    kinds = {"float": "<f4", "uchar": "u1"}
    fields = [(line.split()[2], kinds[line.split()[1]]) for line in header if line.startswith("property ")]
    return header, np.frombuffer(data[end:], dtype=fields)


def test_points_are_each_pixels_ray_scaled_to_its_depth():
    geometry = StereoGeometry(focal=100.0, baseline=2.0, cx=1.0, cy=0.5)
    disparity = np.array([[10.0, 20.0, np.nan], [0.0, 40.0, 50.0]], dtype=np.float32)
    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    points, colors = point_cloud(disparity, geometry, image)
    # z = 200 / d at (u, v) = (0, 0), (1, 0), (1, 1), (2, 1); x = (u - 1) z / 100, y = (v - 0.5) z / 100
    expected = [[-0.2, -0.1, 20.0], [0.0, -0.05, 10.0], [0.0, 0.025, 5.0], [0.04, 0.02, 4.0]]
    assert points.dtype == np.float32 and colors.dtype == np.uint8
    np.testing.assert_allclose(points, expected, rtol=1e-6, atol=1e-7)
    assert colors.tolist() == [image[0, 0].tolist(), image[0, 1].tolist(), image[1, 1].tolist(), image[1, 2].tolist()]
    centred, none = point_cloud(disparity, StereoGeometry(100.0, 2.0))  # (cx, cy) = the centre, (1, 0.5)
    assert none is None and np.array_equal(centred, points)
    with pytest.raises(ValueError, match=r"disparity must be \[H, W\], got shape \(3,\)"):
        point_cloud(disparity[0], geometry)
    with pytest.raises(ValueError, match="disparity must be a numpy array, got Tensor"):
        point_cloud(torch.from_numpy(disparity), geometry)
    with pytest.raises(ValueError, match="image must be uint8 \\[H, W, 3\\] of the disparity's size"):
        point_cloud(disparity, geometry, image[:, :2])


def test_a_ply_file_holds_the_points_and_colours(tmp_path):
    points = np.array([[0.5, -1.0, 2.0], [1e-3, 3.0, 1e4]], dtype=np.float32)
    colors = np.array([[255, 0, 7], [1, 2, 3]], dtype=np.uint8)
    io.write_ply(tmp_path / "cloud.ply", points, colors)
    header, vertices = read_ply(tmp_path / "cloud.ply")
    assert header[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 2"]
    assert np.array_equal(np.stack([vertices[a] for a in "xyz"], axis=1), points)
    assert np.array_equal(np.stack([vertices[c] for c in ("red", "green", "blue")], axis=1), colors)
    io.write_ply(tmp_path / "plain.ply", points[:0])  # no point has a depth: an empty cloud, no colours
    header, vertices = read_ply(tmp_path / "plain.ply")
    assert "element vertex 0" in header and len(vertices) == 0 and vertices.dtype.names == ("x", "y", "z")
    for bad, match in [((points[:, :2], None), "points of shape \\[N, 3\\]"),
                       ((points * np.nan, None), "finite points"),
                       ((np.array([[1e300, 0.0, 1.0]]), None), "finite points"),  # inf in float32
                       ((points, colors.astype(np.float32)), "colors as uint8 \\[N, 3\\]"),
                       ((points, colors[:1]), "colors as uint8 \\[N, 3\\]")]:
        with pytest.raises(ValueError, match=match):
            io.write_ply(tmp_path / "bad.ply", *bad)
    assert not (tmp_path / "bad.ply").exists()


def test_infer_writes_a_point_cloud(tmp_path, capsys):
    left, right = write_pair(tmp_path / "l")
    geometry = ["--focal", "80", "--baseline", "0.1"]
    for name, centre in (("depth.npy", []), ("cloud.ply", ["--cx", "40", "--cy", "30"])):
        code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / name)] + geometry + centre + FAST,
                           capsys)
        assert code == 0, err
    depth = io.read_npy(tmp_path / "depth.npy")
    _, vertices = read_ply(tmp_path / "cloud.ply")
    rows, columns = np.nonzero(np.isfinite(depth))
    assert len(vertices) == len(rows) > 0
    np.testing.assert_allclose(vertices["z"], depth[rows, columns], rtol=1e-6)
    np.testing.assert_allclose(vertices["x"], (columns - 40) * depth[rows, columns] / 80, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vertices["y"], (rows - 30) * depth[rows, columns] / 80, rtol=1e-5, atol=1e-6)
    image = io.read_image(left)
    assert np.array_equal(vertices["red"], image[rows, columns, 0])
    assert np.array_equal(vertices["blue"], image[rows, columns, 2])
    # No pixel with a depth: an empty cloud, and a word on stderr.
    code, _, err = run(["infer", str(left), str(right), "-o", str(tmp_path / "empty.ply"), "--focal", "80",
                        "--baseline", "0.1", "--doffs", "-1000"] + FAST, capsys)
    assert code == 0 and "empty.ply: no pixel has a depth" in err, err
    assert len(read_ply(tmp_path / "empty.ply")[1]) == 0


@pytest.mark.parametrize("extra, match", [
    (["-o", "OUT.ply"], "a .ply point cloud needs the cameras' geometry: --calib, or --focal and --baseline"),
    (["--calib", "CALIB", "--cx", "5"], "--calib gives the geometry: leave out --cx"),
    (["--focal", "5", "--baseline", "1", "--cy", "5"], "--cx and --cy place the points of a .ply output; .npy files"),
    (["--focal", "500"], "needs --focal and --baseline"),
    (["--focal", "-5", "--baseline", "1"], "--focal must be a positive number"),
    (["--calib", "CALIB", "--focal", "5"], "--calib gives the geometry"),
    (["--calib", "MISSING"], "MISSING"),
    (["--focal", "5", "--baseline", "1", "-o", "OUT.png"], "depth goes to .pfm or .npy"),
])
def test_infer_depth_usage_errors(tmp_path, capsys, extra, match):
    left, right = write_pair(tmp_path / "l")
    (tmp_path / "calib.txt").write_text(MOTORCYCLE_CALIB)
    names = {"CALIB": str(tmp_path / "calib.txt"), "MISSING": str(tmp_path / "MISSING.txt"),
             "OUT.png": str(tmp_path / "depth.png"), "OUT.ply": str(tmp_path / "depth.ply")}
    extra = [names.get(a, a) for a in extra]
    output = [] if "-o" in extra else ["-o", str(tmp_path / "depth.npy")]
    code, _, err = run(["infer", str(left), str(right)] + output + extra + FAST, capsys)
    assert code == 2 and match in err, err
    assert not any((tmp_path / f"depth.{suffix}").exists() for suffix in ("npy", "png", "ply"))
