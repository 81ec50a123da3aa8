"""Validated reading of the datasets' files, and the resizing both readers share.

numpy + cv2 only (no JAX): grain worker processes receive the readers by pickling.

Every reader either returns an array of the documented dtype and shape or raises one error that names the
file and says what is wrong: `FileNotFoundError` for a missing file, `DatasetError` (a `ValueError`) for a
file that is there but unusable (not a PNG, truncated, wrong bit depth, wrong channel count, wrong shape).
Both pickle with their message intact, so an error raised in a grain worker process still names the file.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

PathLike = str | os.PathLike

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The IEND chunk (length 0, type, CRC) closes every complete PNG: its absence means the file was cut short.
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_NPY_MAGIC = b"\x93NUMPY"
_JPEG_SOI = b"\xff\xd8"  # start of image
# A marker in a scan's entropy-coded data: 0xFF followed by neither a stuffed 0x00, a restart nor a fill 0xFF.
_JPEG_SCAN_END = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


class DatasetError(ValueError):
    """A dataset file exists but cannot be used; the message names the file and the problem."""

    def __init__(self, path: PathLike, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        # The default pickles `self.args` (the one message) and calls __init__ with it, which fails: an error
        # raised in a grain worker would then reach the trainer as a TypeError without the file name.
        return type(self), (self.path, self.problem)


def require_file(path: PathLike, what: str = "file") -> Path:
    """Return `path` as a Path, or raise FileNotFoundError naming it (and what it should have been)."""
    p = Path(path)
    if p.is_dir():
        raise FileNotFoundError(f"{what} not found: {p} is a directory")
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p


def load_npy(path: PathLike) -> np.ndarray:
    """A numeric `.npy` file's array (no pickles), or DatasetError naming the file."""
    p = Path(path)
    with p.open("rb") as f:
        magic = f.read(len(_NPY_MAGIC))
    if magic != _NPY_MAGIC:
        raise DatasetError(p, "not a .npy file (no NUMPY header; save it with numpy.save)")
    try:
        return np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(p, f"not a readable .npy array ({e})") from e


def _decode_png(path: PathLike) -> np.ndarray:
    """Read a PNG exactly as stored (bit depth and channels unchanged; colour channels in cv2's BGR)."""
    p = require_file(path, "PNG file")
    return _png_from_bytes(p, p.read_bytes())


def _png_from_bytes(p: Path, data: bytes) -> np.ndarray:
    """`_decode_png` of a file's bytes, already read."""
    if not data.startswith(_PNG_SIGNATURE):
        raise DatasetError(p, "not a PNG file (bad signature)")
    if _PNG_IEND not in data[-64:]:
        raise DatasetError(p, "truncated PNG (no IEND chunk at the end of the file)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise DatasetError(p, "corrupt PNG (the decoder could not read it)")
    return img


def read_rgb(path: PathLike) -> np.ndarray:
    """Colour PNG -> uint8 (H, W, 3) in RGB order (cv2 decodes BGR; the flip happens here, once)."""
    return _rgb_channels(_decode_png(path), path)


def _rgb_channels(img: np.ndarray, path: PathLike) -> np.ndarray:
    """cv2's 8-bit BGR(A) decode -> uint8 (H, W, 3) RGB, or DatasetError naming the file."""
    if img.dtype != np.uint8:
        raise DatasetError(path, f"colour image must be 8-bit, got {img.dtype}")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise DatasetError(path, f"colour image must have 3 channels, got shape {img.shape}")
    return np.ascontiguousarray(img[..., 2::-1])


def _jpeg_reaches_its_end(data: bytes) -> bool:
    """Whether a JPEG's bytes hold its end-of-image marker. OpenCV decodes a JPEG cut short with a grey
    lower part, so this is checked here: segment by segment along their lengths and each scan up to its
    next marker, so that an end marker in an EXIF thumbnail is not taken for it and bytes after it (a
    camera's trailer, appended images) do not matter."""
    i = 2
    while True:
        i = data.find(b"\xff", i)  # libjpeg skips stray bytes before a marker too
        while 0 <= i < len(data) - 1 and data[i + 1] == 0xFF:  # fill bytes
            i += 1
        if i < 0 or i + 1 >= len(data):
            return False
        marker = data[i + 1]
        if marker == 0xD9:  # end of image
            return True
        if 0xD0 <= marker <= 0xD8 or marker == 0x01:  # markers without a length
            i += 2
            continue
        if i + 3 >= len(data):
            return False
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
        if marker == 0xDA:  # start of scan: its entropy-coded data runs to the next marker
            scan_end = _JPEG_SCAN_END.search(data, i)
            if scan_end is None:
                return False
            i = scan_end.start()


def read_color(path: PathLike) -> np.ndarray:
    """A camera's colour image in any format OpenCV reads (PNG, JPEG, BMP, TIFF, WebP, ...) -> uint8
    (H, W, 3) RGB. PNGs are checked as `read_rgb` checks them; a JPEG without its end marker is refused
    (cut short, it would decode with a grey lower part)."""
    p = require_file(path, "colour image")
    data = p.read_bytes()
    if data.startswith(_PNG_SIGNATURE):
        return _rgb_channels(_png_from_bytes(p, data), p)
    if data.startswith(_JPEG_SOI) and not _jpeg_reaches_its_end(data):
        raise DatasetError(p, "truncated JPEG (the file ends before its end-of-image marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None or img.size == 0:
        raise DatasetError(p, "not an image OpenCV can read (PNG, JPEG, BMP, TIFF, WebP, ...)")
    return _rgb_channels(img, p)


def read_depth16(path: PathLike) -> np.ndarray:
    """16-bit single-channel depth PNG -> uint16 (H, W) in the dataset's integer units."""
    img = _decode_png(path)
    if img.ndim != 2:
        raise DatasetError(path, f"depth image must be single-channel, got shape {img.shape}")
    if img.dtype != np.uint16:
        raise DatasetError(path, f"depth image must be 16-bit, got {img.dtype} (8-bit depth loses range)")
    return img


def read_gray(path: PathLike) -> np.ndarray:
    """Single-channel 8- or 16-bit PNG (masks, instance labels) -> (H, W) integer array."""
    img = _decode_png(path)
    if img.ndim == 3 and img.shape[2] >= 3 and np.array_equal(img[..., 0], img[..., 1]):
        img = img[..., 0]  # a grey image saved as 3 equal channels holds the same labels
    if img.ndim != 2:
        raise DatasetError(path, f"mask/label image must be single-channel, got shape {img.shape}")
    return img


def read_mask(path: PathLike) -> np.ndarray:
    """Mask PNG holding 0/1 (TransCG) or 0/255 -> bool (H, W)."""
    return read_gray(path) > 0


def read_json(path: PathLike, what: str = "metadata file") -> dict[str, Any]:
    """JSON object file -> dict, with the file named in any error."""
    p = require_file(path, what)
    try:
        obj = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise DatasetError(p, f"invalid JSON ({e})") from e
    if not isinstance(obj, dict):
        raise DatasetError(p, f"expected a JSON object, got {type(obj).__name__}")
    return obj


def _numeric(a: Any, source: PathLike, what: str) -> np.ndarray:
    """`a` as float64, or DatasetError naming `source` when it holds strings, objects or booleans."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "iuf":
        raise DatasetError(source, f"{what} must hold numbers, got values of type {arr.dtype}")
    return arr.astype(np.float64)


def validate_intrinsics(K: np.ndarray, source: PathLike) -> np.ndarray:
    """Check a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] (finite, fx, fy > 0, the skew s in its place);
    returns float64 (3, 3). The error names the entry that is wrong."""
    K = _numeric(K, source, "camera intrinsics")
    if K.shape != (3, 3):
        raise DatasetError(source, f"camera intrinsics must be a 3x3 matrix, got shape {K.shape}")
    layout = "a pinhole intrinsics matrix is [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]"
    bad = [f"K[{i}][{j}] = {K[i, j]:g}" for i, j in np.argwhere(~np.isfinite(K))]
    if bad:
        raise DatasetError(source, f"camera intrinsics must be finite, got {', '.join(bad)} ({layout})")
    expected = {(1, 0): 0.0, (2, 0): 0.0, (2, 1): 0.0, (2, 2): 1.0}
    bad = [
        f"K[{i}][{j}] = {K[i, j]:g}, not {v:g}"
        for (i, j), v in expected.items()
        if not np.isclose(K[i, j], v)
    ]
    bad += [f"{k} = K[{i}][{i}] = {K[i, i]:g}, not > 0" for i, k in enumerate(("fx", "fy")) if K[i, i] <= 0]
    if bad:
        raise DatasetError(source, f"not a pinhole intrinsics matrix: {'; '.join(bad)} ({layout})")
    return K


def validate_rigid(T: np.ndarray, source: PathLike) -> np.ndarray:
    """Check a 4x4 rigid transform (orthonormal rotation, last row 0 0 0 1); returns float64 (4, 4)."""
    T = _numeric(T, source, "extrinsic")
    if T.shape != (4, 4):
        raise DatasetError(source, f"extrinsic must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise DatasetError(source, "extrinsic must be finite with last row 0 0 0 1")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) <= 0:
        raise DatasetError(source, "extrinsic rotation block is not a proper rotation matrix")
    return T


def read_npy_matrix(path: PathLike, kind: str) -> np.ndarray:
    """`.npy` calibration file -> validated float64 matrix; kind is "intrinsics" (3x3) or "rigid" (4x4)."""
    p = require_file(path, f"{kind} calibration file")
    arr = load_npy(p)
    return validate_intrinsics(arr, p) if kind == "intrinsics" else validate_rigid(arr, p)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics (3, 3) for an image resized by `sx` in x and `sy` in y.

    Pixel-centre convention (pixel (0, 0) is the centre of the top-left pixel, as in
    `tdc_jax.geometry.scale_intrinsics`): fx' = fx*sx, cx' = (cx + 0.5)*sx - 0.5, and the same in y.
    """
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] = K[0, 0] * sx
    out[0, 1] = K[0, 1] * sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1] = K[1, 1] * sy
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def resize_nearest(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize to size = (W, H), sampling each output pixel's centre.

    cv2's INTER_NEAREST takes source pixel floor(i*s) (a shift of about half an output pixel against the
    pixel-centre convention the intrinsics follow); INTER_NEAREST_EXACT takes floor((i+0.5)*s).
    """
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    dtype = img.dtype
    src = img.astype(np.uint8) if dtype == np.bool_ else img
    out = cv2.resize(src, tuple(size), interpolation=cv2.INTER_NEAREST_EXACT)
    return out.astype(dtype) if dtype == np.bool_ else out


def resize_area(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Area-average resize (anti-aliased when shrinking) of an image to size = (W, H)."""
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)


def check_same_size(shapes: dict[Path, tuple[int, ...]]) -> tuple[int, int]:
    """All files of one view must share (H, W); returns it or raises naming the odd file."""
    items = list(shapes.items())
    ref_path, ref = items[0]
    for p, s in items[1:]:
        if s[:2] != ref[:2]:
            raise DatasetError(
                p, f"image size {s[1]}x{s[0]} differs from {ref[1]}x{ref[0]} of {ref_path.name}"
            )
    return ref[0], ref[1]


def validate_image_size(image_size: Any, name: str = "image_size") -> tuple[int, int]:
    """(W, H) of positive ints, else ValueError naming the argument."""
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be (W, H), got {image_size!r}") from e
    if w <= 0 or h <= 0:
        raise ValueError(f"{name} must be positive (W, H), got {image_size!r}")
    return w, h


def validate_depth_range(depth_range: Any) -> tuple[float, float]:
    """(d_min, d_max) with 0 <= d_min < d_max, else ValueError."""
    d_min, d_max = (float(v) for v in depth_range)
    if not 0.0 <= d_min < d_max:
        raise ValueError(f"depth_range must satisfy 0 <= d_min < d_max, got {depth_range!r}")
    return d_min, d_max


def clip_depth_range(depth: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """Depth in metres with values outside [d_min, d_max] set to 0 (invalid), as TransCG's loader does.

    Applied to the raw-depth input only: ground truth keeps every valid pixel, so all of mask & (gt > 0)
    is scored even where it lies outside the plane range (see `masked_gt_out_of_range`).
    """
    return np.where((depth >= d_min) & (depth <= d_max), depth, 0.0).astype(np.float32)


def masked_gt_out_of_range(
    depth_gt: np.ndarray, mask: np.ndarray, d_min: float, d_max: float
) -> tuple[int, int]:
    """(num_out, num_masked): of the pixels of mask & (depth_gt > 0) (any shape, metres), how many lie
    outside [d_min, d_max]. The plane sweep cannot put depth there, so a large share means the depth range
    does not fit the data."""
    valid = np.asarray(mask, bool) & (depth_gt > 0)
    out = valid & ((depth_gt < d_min) | (depth_gt > d_max))
    return int(out.sum()), int(valid.sum())
