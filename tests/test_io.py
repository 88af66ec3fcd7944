"""Image and disparity files: round trips in the real formats, validation, atomic writes."""

import os

import numpy as np
import pytest
import torch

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
    (b"Pf\n4 " + b"9" * 5000 + b"\n-1\n", "bad.pfm: not a PFM file"),  # was Python's int() digit limit, unnamed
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


@pytest.mark.parametrize("magic, maxval, channels", [(b"P5", 4095, 1), (b"P6", 1023, 3), (b"P5", 100, 1),
                                                      (b"P5", 255, 1), (b"P6", 65535, 3), (b"P2", 100, 1),
                                                      (b"P3", 100, 3), (b"P2", 4095, 1), (b"P3", 1023, 3)])
def test_pgm_and_ppm_are_scaled_by_their_maxval(tmp_path, magic, maxval, channels):
    """OpenCV returns a binary PGM/PPM's samples as stored (a 12-bit PGM, maxval 4095, would read almost
    black), and an ASCII one's too above maxval 255; ASCII ones up to 255 it scales itself."""
    rng = np.random.default_rng(0)
    samples = rng.integers(0, maxval + 1, size=(3, 5, channels))
    samples.flat[:2] = 0, maxval
    header = magic + b"\n# a comment\n5 3\n" + str(maxval).encode() + b"\n"
    if magic in (b"P2", b"P3"):
        data = " ".join(map(str, samples.flatten())).encode() + b"\n"
    else:
        data = samples.astype(">u2" if maxval > 255 else "u1").tobytes()
    (tmp_path / "image.pnm").write_bytes(header + data)
    image = io.read_image(tmp_path / "image.pnm")
    expected = np.rint(samples * 255 / maxval)
    if maxval == 65535:
        expected = samples // 257  # as a 16-bit PNG is read
    elif magic in (b"P2", b"P3") and maxval < 255:
        expected = samples * 255 // maxval  # OpenCV's own scaling, rounding down
    assert image.dtype == np.uint8 and image.shape == (3, 5, 3)
    assert np.array_equal(image, np.broadcast_to(expected, (3, 5, 3)).astype(np.uint8))
    assert image.flat[0] == 0 and image.max() == 255


def test_image_claiming_too_many_pixels_is_unreadable_not_a_crash(tmp_path):
    # OpenCV raises its own cv2.error for a header over its pixel limit, where it returns None for others.
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 100_000, 100_000, 8, 0, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(bytes(10))) + chunk(b"IEND", b""))
    (tmp_path / "huge.png").write_bytes(png)
    for read in (io.read_image, io.read_kitti_disparity):
        with pytest.raises(io.UnreadableFileError, match="huge.png: not a readable image \\(OpenCV refused it, "
                                                          "failing its check .*MAX_IMAGE_PIXELS"):
            read(tmp_path / "huge.png")


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.npy"
    io.write_npy(target, np.ones(3))
    with pytest.raises(RuntimeError):
        with io.atomic_output(target) as f:
            f.write(b"partial")
            raise RuntimeError("interrupted")
    assert np.array_equal(io.read_npy(target), np.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["out.npy"]


def test_a_write_keeps_the_mode_of_the_file_it_replaces_and_replaces_a_link(tmp_path):
    target = tmp_path / "out.npy"
    io.write_npy(target, np.ones(3))
    assert target.stat().st_mode & 0o777 == 0o666 & ~io._umask()
    target.chmod(0o600)
    io.write_npy(target, np.zeros(3))
    assert target.stat().st_mode & 0o777 == 0o600
    link = tmp_path / "link.npy"
    link.symlink_to(target)
    io.write_npy(link, np.full(3, 2.0))  # the link is replaced; the file it named is left as it was
    assert not link.is_symlink() and np.array_equal(io.read_npy(link), np.full(3, 2.0))
    assert np.array_equal(io.read_npy(target), np.zeros(3))


def test_umask_is_read_without_changing_it(monkeypatch):
    """Setting the umask to read it would, for a moment, give other threads' new files mode 0666."""
    old = os.umask(0o027)
    try:
        def refuse(mask):
            raise AssertionError("the umask was set")

        with monkeypatch.context() as patch:
            patch.setattr(os, "umask", refuse)
            assert io._umask() == 0o027
    finally:
        os.umask(old)


def test_failed_write_removes_the_folders_it_made_and_keeps_the_others(tmp_path):
    (tmp_path / "a").mkdir()
    with pytest.raises(RuntimeError):
        with io.atomic_output(tmp_path / "a" / "b" / "c" / "out.npy") as f:
            (tmp_path / "a" / "b" / "kept.txt").write_text("another writer's file")
            f.write(b"partial")
            raise RuntimeError("interrupted")
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == ["a", "a/b", "a/b/kept.txt"]


def test_kitti_png_invalid_values_and_range(tmp_path):
    # The devkit's convention: 0 = invalid; inf (Middlebury's "no ground truth") is no disparity of 256 px.
    disparity = np.array([[np.inf, -np.inf, np.nan, -3.0, 0.0, 1e-4, 5.0, 255.99]], dtype=np.float32)
    io.write_kitti_disparity(tmp_path / "d.png", disparity)
    back = io.read_kitti_disparity(tmp_path / "d.png")
    assert np.array_equal(back[0, :5], np.zeros(5)) and back[0, 5] == 1 / 256  # a positive one stays valid
    np.testing.assert_allclose(back[0, 6:], disparity[0, 6:], atol=1 / 512)
    with pytest.raises(ValueError, match="disparity 300 px is over the 255.996 px .* .pfm or .npy"):
        io.write_kitti_disparity(tmp_path / "d.png", np.full((2, 2), 300.0))
    assert np.array_equal(io.read_kitti_disparity(tmp_path / "d.png"), back)  # the old file is kept
    assert [p.name for p in tmp_path.iterdir()] == ["d.png"]


def test_read_disparity_refuses_what_is_not_one_map(tmp_path):
    np.save(tmp_path / "batch.npy", np.ones((1, 3, 4), np.float32))  # a [1, H, W] network output
    np.save(tmp_path / "text.npy", np.array(["a", "b"]))
    np.savez(tmp_path / "archive.npz", d=np.ones((3, 4)))
    (tmp_path / "archive.npz").rename(tmp_path / "archive.npy")
    for name, message in [("batch.npy", "a disparity map is a real-valued \\[H, W\\] array, got float32 with shape "
                                        "\\(1, 3, 4\\)"),
                          ("text.npy", "a disparity map is a real-valued \\[H, W\\] array, got <U1"),
                          ("archive.npy", "an .npz archive, not a .npy array")]:
        with pytest.raises(io.UnreadableFileError, match=f"{name}: {message}"):
            io.read_disparity(tmp_path / name)
    colour = np.random.default_rng(0).normal(size=(3, 4, 3)).astype(np.float32)
    io.write_pfm(tmp_path / "c.pfm", colour)
    assert np.array_equal(io.read_disparity(tmp_path / "c.pfm"), colour[:, :, 0])  # a PF file: its first channel


@pytest.mark.parametrize("image", [np.full((2, 2), 0.5), np.zeros((0, 3), np.uint8), np.zeros((2, 2, 2), np.uint8),
                                   np.zeros((2, 2), np.int32)], ids=["float", "empty", "two-channels", "int32"])
def test_write_png_refuses_what_a_png_cannot_hold(tmp_path, image):
    # OpenCV saturated floats and ints to 8 bits without a word, or failed with an assertion.
    with pytest.raises(ValueError, match="write_png takes a non-empty uint8 or uint16"):
        io.write_png(tmp_path / "x.png", image)
    assert list(tmp_path.iterdir()) == []


def test_pfm_writer_refuses_empty_and_non_numeric(tmp_path):
    with pytest.raises(ValueError, match="write_pfm takes a non-empty array"):
        io.write_pfm(tmp_path / "x.pfm", np.zeros((0, 4)))  # its header would say height 0: unreadable
    with pytest.raises(ValueError, match="write_pfm takes an array of real numbers, got dtype <U3"):
        io.write_pfm(tmp_path / "x.pfm", np.array([["abc"]]))
    with pytest.raises(ValueError, match="write_kitti_disparity takes an array of real numbers"):
        io.write_kitti_disparity(tmp_path / "x.png", np.ones((2, 2), np.complex64))
    with pytest.raises(ValueError, match="write_npy takes a non-empty array"):
        io.write_npy(tmp_path / "x.npy", np.zeros((0, 4)))  # as the other two disparity writers
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("options", [dict(requires_grad=True), dict(dtype=torch.bfloat16)])  # numpy has no bfloat16
def test_writers_take_tensors_that_require_grad_or_have_a_dtype_numpy_lacks(tmp_path, options):
    disparity = torch.full((2, 3), 1.5, **options)
    for suffix in (".pfm", ".png", ".npy"):
        io.write_disparity(tmp_path / f"d{suffix}", disparity)
        assert np.array_equal(io.read_disparity(tmp_path / f"d{suffix}"), np.full((2, 3), 1.5, np.float32))


@pytest.mark.parametrize("suffix", [".pfm", ".png", ".npy"])
def test_a_file_size_limit_names_the_output(tmp_path, suffix):
    """A real write error, in a child process under a 4 KiB file-size limit: np.save straight to the file
    said only "problem writing element ... to file", with no errno and no file name."""
    import subprocess
    import sys

    code = """
import resource, signal, sys
import numpy as np
from dcvsmnet import io
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing the process
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
try:
    io.write_disparity(sys.argv[1], np.random.default_rng(0).uniform(1, 200, (100, 100)))
except OSError as error:
    print(error)
"""
    out = tmp_path / "sub" / f"d{suffix}"
    # cwd: not the source tree, whose dcvsm_ext folder (without its compiled library in a clean clone)
    # `python -c` would import before the installed one.
    result = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=120,
                            cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"[Errno 27] File too large: '{out}'", result.stdout
    assert list(tmp_path.iterdir()) == []  # no partial file, no temporary, no folder made


def test_a_broken_link_on_the_way_to_an_output_is_named_before_writing(tmp_path):
    # An output folder linked to a disk that is not mounted: mkdir failed with "File exists".
    (tmp_path / "results").symlink_to(tmp_path / "unmounted")
    with pytest.raises(FileNotFoundError, match=r"results/sub/d\.pfm: .*results is a link to .*unmounted, which "
                                                r"does not exist"):
        io.write_disparity(tmp_path / "results" / "sub" / "d.pfm", np.ones((2, 2)))
    assert [p.name for p in tmp_path.iterdir()] == ["results"]


def test_a_pipe_in_place_of_an_image_is_named(tmp_path):
    os.mkfifo(tmp_path / "p.png")  # read_bytes would wait for a writer forever
    with pytest.raises(io.UnreadableFileError, match=r"p\.png: not a regular file"):
        io.read_image(tmp_path / "p.png")


def test_a_write_error_names_the_output(tmp_path, monkeypatch):
    import errno

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match=r"No space left on device: '.*out\.pfm'"):
        io.write_pfm(tmp_path / "out.pfm", np.ones((2, 2)))
    assert list(tmp_path.iterdir()) == []


def test_image_size_reads_a_whole_png_header_and_decodes_anything_else(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((5, 37, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a.jpg"), np.zeros((7, 41, 3), np.uint8))
    assert io.image_size(tmp_path / "a.png") == (5, 37) and io.image_size(tmp_path / "a.jpg") == (7, 41)
    (tmp_path / "cut.png").write_bytes((tmp_path / "a.png").read_bytes()[:-1])  # header intact, end cut off
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    for name in ("cut.png", "bad.png"):
        with pytest.raises(io.UnreadableFileError, match=f"{name}: not a readable image"):
            io.image_size(tmp_path / name)
    with pytest.raises(io.UnreadableFileError, match="nope.png: no such file"):
        io.image_size(tmp_path / "nope.png")


def test_a_folder_that_takes_no_file_is_named_as_the_output(tmp_path, monkeypatch):
    """A read-only folder fails at the temporary file; the error names the output instead."""
    import errno
    import tempfile

    def read_only(prefix, suffix, dir):
        name = os.path.join(dir, prefix + "x1y2" + suffix)
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), name)

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    with pytest.raises(OSError, match=r"Read-only file system: '.*/out\.pfm'$"):
        io.write_pfm(tmp_path / "out.pfm", np.ones((2, 2)))
    assert list(tmp_path.iterdir()) == []


def test_pfm_windows_line_ends_and_non_finite_scale(tmp_path):
    rows = np.array([[1.0, 2.0], [3.0, 4.0]], dtype=np.float32)
    body = rows[::-1].astype("<f4").tobytes()
    (tmp_path / "crlf.pfm").write_bytes(b"Pf\r\n2 2\r\n-1.0\r\n" + body)
    assert np.array_equal(io.read_pfm(tmp_path / "crlf.pfm"), rows)  # was shifted by one byte: garbage
    for header in (b"Pf\n2 2\n-1.0 \n", b"Pf\n2 2\n-1.0 \t\r\n", b"Pf 2 2 -1.0 "):  # spaces after the scale
        (tmp_path / "sp.pfm").write_bytes(header + body)
        assert np.array_equal(io.read_pfm(tmp_path / "sp.pfm"), rows), header
    newline_first = np.frombuffer(b"\n\x00\x80\x3f" + bytes(12), "<f4").reshape(2, 2)  # data starting with "\n"
    for trailing in (b"", b"\n"):  # a one-line header ends with one whitespace byte, whatever follows
        (tmp_path / "nl.pfm").write_bytes(b"Pf 2 2 -1.0 " + newline_first.tobytes() + trailing)
        assert np.array_equal(io.read_pfm(tmp_path / "nl.pfm"), newline_first[::-1])
    for header in (b"Pf\n2 2\n-1.0 \n", b"Pf\r\n2 2\r\n-1.0\r\n"):  # a byte short: truncated, not shifted
        (tmp_path / "short.pfm").write_bytes(header + body[:-1])
        with pytest.raises(io.UnreadableFileError, match="PFM truncated: 15 bytes of data, expected 16"):
            io.read_pfm(tmp_path / "short.pfm")
    for scale in (b"nan", b"inf", b"-inf"):
        (tmp_path / "s.pfm").write_bytes(b"Pf\n2 2\n" + scale + b"\n" + body)
        with pytest.raises(io.UnreadableFileError, match="scale"):
            io.read_pfm(tmp_path / "s.pfm")


def test_folders_in_place_of_files_are_named(tmp_path):
    (tmp_path / "d.pfm").mkdir()
    with pytest.raises(io.UnreadableFileError, match="d.pfm: is a folder, not a file"):
        io.read_disparity(tmp_path / "d.pfm")
    with pytest.raises(IsADirectoryError, match="d.pfm: is a folder, not a file to write"):
        io.write_disparity(tmp_path / "d.pfm", np.ones((2, 2)))
    assert [p.name for p in tmp_path.iterdir()] == ["d.pfm"]
    (tmp_path / "f").write_bytes(b"x")
    with pytest.raises(NotADirectoryError, match=r"f/sub/d\.pfm: .*f is a file, not a folder"):
        io.write_disparity(tmp_path / "f" / "sub" / "d.pfm", np.ones((2, 2)))
    assert (tmp_path / "f").read_bytes() == b"x"
