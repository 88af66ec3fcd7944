"""Image and disparity files: round trips in the real formats, validation, atomic writes."""

import numpy as np
import pytest

from dcvsmnet import io


def test_pfm_round_trip_one_and_three_channels(tmp_path):
    rng = np.random.default_rng(0)
    for shape in [(5, 7), (4, 6, 3)]:
        array = rng.normal(size=shape).astype(np.float32) * 50
        io.write_pfm(tmp_path / "x.pfm", array)
        assert np.array_equal(io.read_pfm(tmp_path / "x.pfm"), array)


def test_pfm_big_endian_bottom_row_first(tmp_path):
    # A hand-made big-endian file: rows stored bottom first, positive scale.
    rows = np.array([[1.0, 2.0], [3.0, 4.0]], dtype=np.float32)  # top row [1, 2]
    path = tmp_path / "be.pfm"
    path.write_bytes(b"Pf\n2 2\n1.0\n" + rows[::-1].astype(">f4").tobytes())
    assert np.array_equal(io.read_pfm(path), rows)


@pytest.mark.parametrize("content,message", [
    (b"", "not a PFM file"),
    (b"P6\n2 2\n255\n" + bytes(12), "not a PFM file"),
    (b"Pf\n4 4\n-1.0\n" + bytes(20), "PFM truncated"),
    (b"Pf\n2 2\nabc\n" + bytes(16), "not a number"),
])
def test_bad_pfm_is_rejected(tmp_path, content, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(io.UnreadableFileError, match=message):
        io.read_pfm(path)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(io.UnreadableFileError, match="no such file"):
        io.read_image(tmp_path / "nope.png")


def test_kitti_png_round_trip(tmp_path):
    disparity = np.array([[0.0, 1.5, 100.25], [255.99, 3.0, 0.0]], dtype=np.float32)
    io.write_kitti_disparity(tmp_path / "d.png", disparity)
    back = io.read_kitti_disparity(tmp_path / "d.png")
    assert back.dtype == np.float32 and np.abs(back - disparity).max() <= 1 / 512


def test_disparity_by_extension(tmp_path):
    disparity = np.linspace(0, 64, 12, dtype=np.float32).reshape(3, 4)
    for suffix in (".pfm", ".npy", ".png"):
        io.write_disparity(tmp_path / f"d{suffix}", disparity)
        assert np.abs(io.read_disparity(tmp_path / f"d{suffix}") - disparity).max() <= 1 / 512
    with pytest.raises(ValueError, match="unknown disparity format"):
        io.write_disparity(tmp_path / "d.tif", disparity)


def test_read_image_gray_to_rgb_and_rejects_corrupt(tmp_path):
    import cv2

    gray = (np.arange(12, dtype=np.uint8) * 20).reshape(3, 4)
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    image = io.read_image(tmp_path / "g.png")
    assert image.shape == (3, 4, 3) and (image == gray[:, :, None]).all()
    color = np.zeros((2, 2, 3), np.uint8)
    color[..., 0] = 255  # red in RGB
    cv2.imwrite(str(tmp_path / "c.png"), color[:, :, ::-1])
    assert (io.read_image(tmp_path / "c.png") == color).all()
    truncated = (tmp_path / "c.png").read_bytes()[:30]
    (tmp_path / "t.png").write_bytes(truncated)
    with pytest.raises(io.UnreadableFileError, match="not a readable image"):
        io.read_image(tmp_path / "t.png")


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.npy"
    io.write_npy(target, np.ones(3))
    with pytest.raises(RuntimeError):
        with io.atomic_output(target) as f:
            f.write(b"partial")
            raise RuntimeError("interrupted")
    assert np.array_equal(io.read_npy(target), np.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["out.npy"]
