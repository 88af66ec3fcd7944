"""Reading and writing stereo images and disparity maps, each validated, each write atomic.

Images: PNG, JPG, PPM/PGM and anything else OpenCV decodes -> uint8 [H, W, 3] RGB (grayscale is
repeated to three channels). Disparities: PFM (float, both byte orders, one or three channels),
KITTI 16-bit PNG (disparity x 256, 0 = invalid) and .npy. Point clouds: binary PLY (written only).
Every reader raises `UnreadableFileError` (a ValueError) naming the file when it is missing, truncated
or not what it claims to be; every writer writes a temporary file beside the target and renames it, so
a failed write never leaves a half-written output behind.
"""

from __future__ import annotations

import contextlib
import io as _stdio
import math
import os
import pathlib
import re
import stat
import tempfile

import numpy as np

class UnreadableFileError(ValueError):
    """A file that is missing, truncated or not in the format its name says."""


@contextlib.contextmanager
def atomic_output(path, mode: str = "wb"):
    """Yields a file object on a temporary file beside `path`; renames it onto `path` on success and
    removes it, and the parent folders it made, on failure. The new file keeps the permissions of the
    one it replaces. A symlink at `path` is replaced, not written through: following it would let a link
    planted in a shared folder redirect the write."""
    path = pathlib.Path(path)
    if path.is_dir():  # else os.replace fails at the end, naming the temporary file
        raise IsADirectoryError(f"{path}: is a folder, not a file to write")
    check_parent_folders(path)  # else mkdir says "File exists"
    created = [p for p in path.parents if not p.exists()]  # nearest first: the order to remove them
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        except OSError as error:  # a read-only folder: name the output, not the temporary file
            raise OSError(error.errno, error.strerror, str(path)) from error
        with os.fdopen(fd, mode) as f:
            os.chmod(tmp, _new_file_mode(path))  # mkstemp makes 0600
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        for folder in created:  # a failed write leaves no folders behind; rmdir keeps any not empty
            with contextlib.suppress(OSError):
                folder.rmdir()
        if isinstance(error, OSError) and error.filename is None and error.errno is not None:
            # A write's own error (a full disk, a file-size limit) names no file: name the output.
            raise OSError(error.errno, error.strerror, str(path)) from error
        raise


def check_parent_folders(path) -> None:
    """Raises NotADirectoryError when the nearest existing parent of `path` is a file, FileNotFoundError
    when it is a broken link (no file can be written there)."""
    path = pathlib.Path(path)
    parent = next((p for p in path.parents if os.path.lexists(p)), None)  # a broken link too
    if parent is None:
        return
    if not parent.exists():  # else mkdir fails after all the work with "File exists"
        raise FileNotFoundError(f"{path}: {parent} is a link to {os.readlink(parent)}, which does not exist")
    if not parent.is_dir():
        raise NotADirectoryError(f"{path}: {parent} is a file, not a folder")


def _cv2():
    """OpenCV, with its own warnings off: our readers raise one clear error instead."""
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    return cv2


def _new_file_mode(path: pathlib.Path) -> int:
    """The permissions of the file replacing `path`: those of the file it replaces, else what a new file
    gets under the process's umask."""
    with contextlib.suppress(OSError):
        if path.is_file() and not path.is_symlink():
            return stat.S_IMODE(path.stat().st_mode)
    return 0o666 & ~_umask()


def _umask() -> int:
    """The umask, read from /proc where Linux gives it: os.umask reads it only by setting it, and a file
    another thread made in that moment would get mode 0666."""
    with contextlib.suppress(OSError, ValueError):
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _real_array(array, function: str) -> np.ndarray:
    """array as a numpy array of numbers (bool, int or float), or ValueError naming `function`."""
    if hasattr(array, "detach"):  # a torch.Tensor, perhaps one that requires grad or lives on a GPU
        array = array.detach().cpu()
        try:
            array = array.numpy()
        except TypeError:  # a dtype numpy lacks (bfloat16, float8): float32 holds its values
            array = array.float().numpy()
    array = np.asarray(array)
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == bool) or np.iscomplexobj(array):
        raise ValueError(f"{function} takes an array of real numbers, got dtype {array.dtype}")
    if array.size == 0:
        raise ValueError(f"{function} takes a non-empty array, got shape {array.shape}")
    return array


def torch_ready(array: np.ndarray) -> np.ndarray:
    """array, or a copy in native byte order, C-contiguous and writable: what torch.from_numpy takes
    without an error (big-endian data) or a warning (read-only: a memmap, np.frombuffer)."""
    return np.require(array.astype(array.dtype.newbyteorder("="), copy=False), requirements=("C", "W"))


def _read_bytes(path) -> bytes:
    path = pathlib.Path(path)
    if path.is_dir():
        raise UnreadableFileError(f"{path}: is a folder, not a file")
    if not path.exists():
        raise UnreadableFileError(f"{path}: no such file")
    if not path.is_file():
        raise UnreadableFileError(f"{path}: not a regular file (a pipe or device?)")
    try:
        return path.read_bytes()
    except OSError as error:
        raise UnreadableFileError(f"{path}: cannot read ({error.strerror})") from error


def _decode(path, data: bytes | None = None) -> np.ndarray:
    """The file's pixels as OpenCV decodes them (any depth and channel count; colour as BGR). data: the
    file's bytes, when the caller has read them already."""
    cv2 = _cv2()
    data = _read_bytes(path) if data is None else data
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    except cv2.error as error:  # e.g. a header claiming more pixels than OpenCV decodes
        raise UnreadableFileError(f"{path}: not a readable image (OpenCV refused it, failing its check "
                                  f"{error.err or error})") from None
    if image is None:
        raise UnreadableFileError(f"{path}: not a readable image (corrupt, truncated or unknown format)")
    return image


def read_image(path) -> np.ndarray:
    """-> uint8 [H, W, 3] RGB. 16-bit images are scaled to 8 bits, and PGM/PPM images by their maxval
    (a 12-bit PGM has maxval 4095); an alpha channel is dropped."""
    data = _read_bytes(path)
    image = _decode(path, data)
    maxval = _netpbm_maxval(data)
    if maxval is not None and maxval not in (255, 65535):  # OpenCV returns these samples unscaled
        scaled = np.rint(np.minimum(image, maxval).astype(np.float64) * 255 / maxval)
        image = scaled.astype(np.uint8)
    elif image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)
    if image.dtype != np.uint8:
        raise UnreadableFileError(f"{path}: unsupported image dtype {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image[:, :, ::-1])  # OpenCV decodes to BGR


_NETPBM_HEADER = re.compile(rb"P[2356](?:\s+|#[^\n]*\n)+(?:\d+(?:\s+|#[^\n]*\n)+){2}(\d+)\s")


def _netpbm_maxval(data: bytes) -> int | None:
    """The maxval of a PGM/PPM file (its bytes) whose samples OpenCV returns as stored, else None: binary
    ones (P5, P6), and ASCII ones (P2, P3) above 255 (those up to 255 it scales to 0..255 itself).
    Comments may sit between the header's fields."""
    match = _NETPBM_HEADER.match(data[:4096])
    if match and int(match.group(1)) > 0:
        maxval = int(match.group(1))
        return maxval if match.group(0)[:2] in (b"P5", b"P6") or maxval > 255 else None
    return None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the IEND chunk: the last 12 bytes of a whole PNG


def image_size(path) -> tuple[int, int]:
    """An image's (height, width) in pixels: from a PNG's header when the file ends as a whole PNG does,
    without decoding it, else by decoding (which says what is wrong with a truncated or corrupt file).
    Reads 36 bytes of a PNG, so that thousands of images are checked in well under a second."""
    path = pathlib.Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
            f.seek(max(f.seek(0, os.SEEK_END) - len(_PNG_END), 0))
            tail = f.read()
    except OSError:
        head = tail = b""  # _decode says what is wrong with it
    if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR" and tail == _PNG_END:
        return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    return _decode(path).shape[:2]


_PFM_HEADER = re.compile(rb"^(PF|Pf)\s+(\d{1,9})\s+(\d{1,9})\s+(\S+)(?=\s)")  # sizes: 9 digits at most
_PFM_LINE_END = re.compile(rb"[ \t]*(\r\n|\n|\r)")


def read_pfm(path) -> np.ndarray:
    """-> float32 [H, W] ('Pf') or [H, W, 3] ('PF'), top row first. A negative scale means little endian."""
    data = _read_bytes(path)
    match = _PFM_HEADER.match(data)
    if not match:
        raise UnreadableFileError(f"{path}: not a PFM file (expected 'PF' or 'Pf', width, height, scale)")
    kind, width, height = match.group(1), int(match.group(2)), int(match.group(3))
    try:
        scale = float(match.group(4))
    except ValueError:
        raise UnreadableFileError(f"{path}: PFM scale {match.group(4)!r} is not a number") from None
    if scale == 0 or not math.isfinite(scale) or width < 1 or height < 1:
        raise UnreadableFileError(f"{path}: PFM header gives {width}x{height}, scale {scale}")
    channels = 3 if kind == b"PF" else 1
    count = width * height * channels
    body = data[match.end():]
    # A header of lines (the usual one): the data starts on the line after the scale, past any spaces
    # and its "\n" or "\r\n", as line-reading readers (the authors') take it. A one-line header: after
    # one whitespace byte.
    line_end = _PFM_LINE_END.match(body) if re.search(rb"[\r\n]", data[:match.end()]) else None
    body = body[line_end.end() if line_end else 1:]
    if len(body) < 4 * count:
        raise UnreadableFileError(f"{path}: PFM truncated: {len(body)} bytes of data, expected {4 * count}")
    values = np.frombuffer(body, "<f4" if scale < 0 else ">f4", count)
    shape = (height, width, channels) if channels == 3 else (height, width)
    return np.flipud(values.reshape(shape)).astype(np.float32)  # PFM stores the bottom row first


def write_pfm(path, array: np.ndarray) -> None:
    """array: float [H, W] or [H, W, 3]; written little endian, bottom row first."""
    array = _real_array(array, "write_pfm").astype(np.float32)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"write_pfm takes [H, W] or [H, W, 3], got shape {array.shape}")
    kind = "PF" if array.ndim == 3 else "Pf"
    header = f"{kind}\n{array.shape[1]} {array.shape[0]}\n-1.0\n".encode()
    with atomic_output(path) as f:
        f.write(header)
        f.write(np.flipud(array).astype("<f4").tobytes())


def read_kitti_disparity(path) -> np.ndarray:
    """KITTI 16-bit PNG -> float32 [H, W] disparity; invalid pixels (stored as 0) are 0."""
    image = _decode(path)
    if image.dtype != np.uint16 or image.ndim != 2:
        raise UnreadableFileError(f"{path}: a KITTI disparity is a 16-bit one-channel PNG, got "
                                  f"{image.dtype} with shape {image.shape}")
    return image.astype(np.float32) / 256.0


KITTI_MAX_DISPARITY = 65535 / 256  # the largest disparity a KITTI 16-bit PNG holds, in px


def write_kitti_disparity(path, disparity: np.ndarray) -> None:
    """float [H, W] disparity -> 16-bit PNG of disparity x 256, as the KITTI devkit writes it: NaN, inf
    and disparities <= 0 are 0 (invalid); a positive one stays valid (at least 1/256). ValueError for a
    disparity over the format's KITTI_MAX_DISPARITY px (write .pfm or .npy) rather than a clipped wrong value."""
    disparity = _real_array(disparity, "write_kitti_disparity").astype(np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"write_kitti_disparity takes [H, W], got shape {disparity.shape}")
    valid = np.isfinite(disparity) & (disparity > 0)
    scaled = np.zeros_like(disparity)
    scaled[valid] = np.maximum(np.round(disparity[valid] * 256.0), 1.0)
    if scaled.max() > 65535:
        raise ValueError(f"{path}: disparity {disparity[valid].max():.6g} px is over the {KITTI_MAX_DISPARITY:.3f} px "
                         "a KITTI 16-bit PNG holds; write a .pfm or .npy file")
    write_png(path, scaled.astype(np.uint16))


def write_png(path, image: np.ndarray) -> None:
    """uint8 or uint16 [H, W], [H, W, 3] (OpenCV's BGR order) or [H, W, 4] -> a PNG file, written atomically."""
    import cv2

    image = np.asarray(image)
    if (image.dtype not in (np.uint8, np.uint16) or image.size == 0
            or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3, 4)))):
        # OpenCV would saturate other dtypes to 8 bits without a word, or fail with an assertion
        raise ValueError(f"{path}: write_png takes a non-empty uint8 or uint16 [H, W], [H, W, 3] or "
                         f"[H, W, 4] array, got {image.dtype} with shape {image.shape}")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    with atomic_output(path) as f:
        f.write(png.tobytes())


def read_npy(path) -> np.ndarray:
    _read_bytes(path)  # the same errors as the other readers for a missing or unreadable file
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise UnreadableFileError(f"{path}: not a readable .npy file ({error})") from None
    if not isinstance(array, np.ndarray):  # np.load opens an .npz archive whatever the name
        array.close()
        raise UnreadableFileError(f"{path}: an .npz archive, not a .npy array")
    return array


def write_npy(path, array: np.ndarray) -> None:
    array = _real_array(array, "write_npy")
    data = _stdio.BytesIO()  # np.save straight to a file reports a full disk without errno or file name
    np.save(data, array, allow_pickle=False)
    with atomic_output(path) as f:
        f.write(data.getbuffer())


def write_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """A point cloud as binary little-endian PLY (MeshLab, CloudCompare, Open3D and PCL read it): points
    float [N, 3] (x, y, z; finite), colors uint8 [N, 3] RGB or None."""
    points = _real_array(points, "write_ply") if np.size(points) else np.zeros((0, 3))
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"write_ply takes points of shape [N, 3], got {points.shape}")
    with np.errstate(over="ignore"):  # a value past float32's range becomes inf, refused below
        points = points.astype(np.float32)
    if not np.isfinite(points).all():
        raise ValueError("write_ply takes finite points: leave out the pixels without a depth")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.dtype != np.uint8 or colors.shape != points.shape:
            raise ValueError(f"write_ply takes colors as uint8 [N, 3] beside points {points.shape}, got "
                             f"{colors.dtype} with shape {colors.shape}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(points), dtype=fields)
    for axis, name in enumerate("xyz"):
        vertices[name] = points[:, axis]
    if colors is not None:
        for channel, name in enumerate(("red", "green", "blue")):
            vertices[name] = colors[:, channel]
    types = {"<f4": "float", "u1": "uchar"}
    header = "".join(["ply\nformat binary_little_endian 1.0\n", f"element vertex {len(points)}\n",
                      *(f"property {types[kind]} {name}\n" for name, kind in fields), "end_header\n"])
    with atomic_output(path) as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())


DISPARITY_READERS = {".pfm": read_pfm, ".png": read_kitti_disparity, ".npy": read_npy}
DISPARITY_WRITERS = {".pfm": write_pfm, ".png": write_kitti_disparity, ".npy": write_npy}
POINT_CLOUD_SUFFIX = ".ply"  # write_ply's


def read_disparity(path) -> np.ndarray:
    """By extension: .pfm (a three-channel one gives its first channel), .png (KITTI 16-bit) or .npy
    -> float32 [H, W]."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix not in DISPARITY_READERS:
        raise UnreadableFileError(f"{path}: unknown disparity format {suffix!r} (known: .pfm, .png, .npy)")
    disparity = DISPARITY_READERS[suffix](path)
    if suffix == ".pfm" and disparity.ndim == 3:
        disparity = disparity[:, :, 0]
    if disparity.ndim != 2 or not (np.issubdtype(disparity.dtype, np.integer)
                                   or np.issubdtype(disparity.dtype, np.floating)):
        raise UnreadableFileError(f"{path}: a disparity map is a real-valued [H, W] array, got "
                                  f"{disparity.dtype} with shape {disparity.shape}")
    return disparity.astype(np.float32)


def write_disparity(path, disparity: np.ndarray) -> None:
    """By extension: .pfm (float), .png (KITTI 16-bit, x 256) or .npy."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix not in DISPARITY_WRITERS:
        raise ValueError(f"{path}: unknown disparity format {suffix!r} (known: .pfm, .png, .npy)")
    DISPARITY_WRITERS[suffix](path, disparity)
