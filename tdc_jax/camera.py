"""The user's camera files and the plausibility checks on them: intrinsics, poses, raw depth and its units.

numpy + cv2 only. Readers return validated float arrays or raise an error naming the file
(`FileNotFoundError`, or `tdc_jax.data.io.DatasetError`, a ValueError). The `check_*` functions return
warning lines (empty when all looks right) and raise for inputs that cannot give a meaningful result;
`name` is what their messages call the input (a file path, or an argument name in a notebook).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from tdc_jax.data import io

# A relative pose between two frames of one hand-held or robot camera is centimetres to decimetres; over
# 2 m it is almost certainly in millimetres.
MAX_PLAUSIBLE_TRANSLATION_M = 2.0
# Under this share of the valid raw depth inside the plane range the network sees mostly holes.
MIN_IN_RANGE_FRACTION = 0.2
# Depth units per metre of common sensors: mm (RealSense D4xx, Kinect), 1/4 mm (L515, as in TransCG),
# 1/5 mm (TUM RGB-D), 0.1 mm, and metres.
COMMON_DEPTH_SCALES = (1.0, 1000.0, 4000.0, 5000.0, 10000.0)
# The scales of the RGB-D sensors the paper's data comes from, named first when they fit: 5000 can put
# more of an L515 frame in range than its own 4000 (and give depth 20% short).
SENSOR_DEPTH_SCALES = {1000.0: "RealSense D4xx", 4000.0: "RealSense L515"}
# A sensor scale "fits" when it puts at least this share of what the best common scale puts in range.
SENSOR_SCALE_FIT = 0.9
# Focal lengths outside this many image widths (heights for fy) are no pinhole camera: a field of view
# over 168 or under 1.1 degrees, or intrinsics of another unit or resolution.
FOCAL_RANGE_PER_PX = (0.05, 50.0)


def _matrix_from_json(obj: Any, p: Path, what: str) -> Any:
    """A nested list, {fx, fy, cx, cy}, a RealSense-SDK dump {fx, fy, ppx, ppy, ...}, or an object with one
    field K / intrinsics / T / pose / matrix holding any of these."""
    if not isinstance(obj, dict):
        return obj
    focal = {"fx", "fy"} <= set(obj)
    for cx, cy in (("cx", "cy"), ("ppx", "ppy")):
        if focal and {cx, cy} <= set(obj):
            return [[obj["fx"], 0, obj[cx]], [0, obj["fy"], obj[cy]], [0, 0, 1]]
    keys = [k for k in ("K", "intrinsics", "T", "pose", "matrix") if k in obj]
    if len(keys) != 1:
        raise io.DatasetError(
            p,
            "JSON must be a matrix (nested list), {fx, fy, cx, cy}, a RealSense dump {fx, fy, ppx, ppy}, or "
            f"an object with one of K / intrinsics / T / pose / matrix; got keys {sorted(obj)}",
        )
    return _matrix_from_json(obj[keys[0]], p, what)


def _holds_bool(obj: Any) -> bool:
    """Whether a JSON value holds true/false anywhere (numpy would read them as 1 and 0)."""
    if isinstance(obj, bool):
        return True
    if isinstance(obj, dict):
        return any(_holds_bool(v) for v in obj.values())
    return isinstance(obj, list) and any(_holds_bool(v) for v in obj)


def load_matrix(path: str | Path, what: str) -> np.ndarray:
    """A numeric matrix from .npy, .json (see `_matrix_from_json`) or text (.txt whitespace, .csv commas)."""
    p = io.require_file(path, f"{what} file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            arr = io.load_npy(p)
        elif suffix == ".json":
            try:
                obj = json.loads(p.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
                raise io.DatasetError(p, f"invalid JSON ({e})") from e
            matrix = _matrix_from_json(obj, p, what)
            if _holds_bool(matrix):
                raise io.DatasetError(p, f"{what} must hold numbers, got {json.dumps(matrix)[:200]}")
            arr = np.asarray(matrix)
        elif suffix in (".txt", ".csv"):
            if not p.read_text().strip():
                raise io.DatasetError(p, f"the {what} file is empty")
            arr = np.loadtxt(p, delimiter="," if suffix == ".csv" else None, dtype=np.float64, ndmin=2)
        else:
            raise io.DatasetError(
                p, f"unsupported {what} file type {suffix!r} (use .npy, .json, .txt or .csv)"
            )
    except io.DatasetError:
        raise
    except (ValueError, OSError, EOFError, TypeError, RecursionError) as e:
        raise io.DatasetError(p, f"could not read the {what} matrix ({e})") from e
    if arr.dtype.kind not in "iuf":
        raise io.DatasetError(p, f"{what} must hold numbers, got values of type {arr.dtype}")
    return arr.astype(np.float64)


def read_intrinsics(path: str | Path) -> np.ndarray:
    """Camera intrinsics (3, 3) float64 from .npy / .json / .txt, validated as a pinhole matrix."""
    return io.validate_intrinsics(load_matrix(path, "intrinsics"), path)


def read_pose(path: str | Path) -> np.ndarray:
    """Relative pose T_src_ref (4, 4) float64 (X_src = T @ X_ref); a 3x4 [R|t] gets the 0 0 0 1 row."""
    T = load_matrix(path, "pose T_src_ref")
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    return io.validate_rigid(T, path)


def check_depth_scale(depth_scale: float, flag: str = "--depth-scale") -> float:
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(
            f"{flag} must be a finite number > 0 (integer depth units per metre), got {depth_scale}"
        )
    return float(depth_scale)


def depth_to_metres(depth: np.ndarray, depth_scale: float, name: str) -> np.ndarray:
    """Raw depth (H, W) -> float32 metres: integer arrays (a 16-bit PNG) are divided by `depth_scale`
    (units per metre), float arrays are taken as metres. NaN, inf and negative values become 0 (no value)."""
    arr = np.asarray(depth)
    floating = is_floating(arr.dtype)
    if arr.ndim != 2 or not (floating or arr.dtype.kind in "iu"):
        raise io.DatasetError(name, f"depth must be a numeric (H, W) array, got {arr.dtype} {arr.shape}")
    d = arr.astype(np.float32) if floating else arr.astype(np.float32) / np.float32(depth_scale)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        negative, nonfinite = int((d < 0).sum()), int((~np.isfinite(d)).sum())
        if not (negative or nonfinite):
            raise io.DatasetError(name, "the raw depth is all zero (no pixel has a measurement)")
        raise io.DatasetError(
            name,
            f"the raw depth has no measurement: of its {d.size} pixels {negative} are negative, {nonfinite} "
            "NaN or infinite and the rest zero (depth must be > 0; 0 = no measurement)",
        )
    return np.where(valid, d, 0.0).astype(np.float32)


def is_floating(dtype: np.dtype) -> bool:
    """numpy's floats and the ml_dtypes ones JAX hands over (bfloat16, float8_*), which numpy calls 'V'."""
    return dtype.kind == "f" or (
        dtype.kind == "V" and dtype.names is None and dtype.name.startswith(("bfloat", "float"))
    )


def read_depth_raw(path: str | Path) -> np.ndarray:
    """Raw depth file as stored: a 16-bit PNG (uint16 units) or a .npy (integer units, or float metres)."""
    p = io.require_file(path, "raw depth file")
    return io.load_npy(p) if p.suffix.lower() == ".npy" else io.read_depth16(p)


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """Raw depth file -> float32 (H, W) metres: a 16-bit PNG or an integer .npy divided by `depth_scale`,
    a float .npy taken as metres (see `depth_to_metres`)."""
    check_depth_scale(depth_scale)
    return depth_to_metres(read_depth_raw(path), depth_scale, str(path))


def check_depth_range(
    depth: np.ndarray,
    d_min: float,
    d_max: float,
    depth_scale: float,
    name: str,
    *,
    given_in_metres: bool = False,
    flag: str = "--depth-scale",
) -> list[str]:
    """Refuse raw depth (metres) that is all zero or has no pixel in the model's plane range [d_min, d_max]
    (the network would see only holes: wrong units, or a wrong --depth-scale); the message gives the
    depth's range and the units-per-metre that would fit. A warning when under 20% of it is in range.
    given_in_metres: the depth was floating point, read as metres (`depth_scale` did not apply to it);
    flag: the option that sets this depth's scale. A sensor's scale (SENSOR_DEPTH_SCALES) that fits is
    named first, the other common scale that puts the most in range after it."""
    valid = depth[depth > 0]
    if valid.size == 0:
        raise io.DatasetError(name, "the raw depth is all zero (no pixel has a measurement)")
    inside = float(((valid >= d_min) & (valid <= d_max)).mean())
    if inside >= MIN_IN_RANGE_FRACTION:
        return []
    lo, med, hi = (float(v) for v in np.percentile(valid, [1, 50, 99]))
    # Raw units are metres * depth_scale (the values themselves for float depth, read as metres); scale s
    # puts the median in range for units / s in [d_min, d_max].
    scale = 1.0 if given_in_metres else depth_scale
    units = valid.astype(np.float64) * scale
    share = {s: float(((units / s >= d_min) & (units / s <= d_max)).mean()) for s in COMMON_DEPTH_SCALES}
    top = max(share, key=share.get)
    sensors = [
        s for s in SENSOR_DEPTH_SCALES if share[s] > inside and share[s] >= SENSOR_SCALE_FIT * share[top]
    ]
    best = max(sensors, key=share.get) if sensors else top
    also = ""
    if best in SENSOR_DEPTH_SCALES:
        other = f"; {top:g} would put {share[top]:.0%}" if best != top else ""
        also = f" ({SENSOR_DEPTH_SCALES[best]}'s scale{other})"
    if given_in_metres:
        fit = (
            f"divided by {best:g} it would put {share[best]:.0%} in range{also}"
            if share[best] > inside
            else f"divided by {med / d_max:.4g} to {med / d_min:.4g} its median would be in range"
        )
        units_text = f"read as metres (floating-point depth; {flag} applies to integer depth only)"
        fix = f"convert it to metres, or save it as integers and set {flag}"
    else:
        fit = (
            f"{best:g} units per metre would put {share[best]:.0%} in range{also}"
            if share[best] > inside
            else f"a scale between {med * depth_scale / d_max:.4g} and {med * depth_scale / d_min:.4g} units "
            "per metre would put its median in range"
        )
        units_text, fix = f"at {depth_scale:g} units per metre", f"set {flag}"
    what = (
        f"the raw depth lies between {lo:.3g} and {hi:.3g} m (1st to 99th percentile; median {med:.3g} m) "
        f"{units_text}, and {inside:.0%} of it lies in the model's plane range [{d_min:g}, {d_max:g}] m; "
        f"{fit}"
    )
    if inside == 0.0:
        raise io.DatasetError(name, f"no raw depth pixel is usable: {what} ({fix})")
    return [f"{name}: {what}"]


def check_intrinsics_fit(K: np.ndarray, image_hw: tuple[int, int], name: str) -> list[str]:
    """Refuse a focal length no pinhole camera has at this image size (FOCAL_RANGE_PER_PX: the value and
    the field of view it gives are named); a warning when the principal point lies outside the image:
    intrinsics for another resolution (or cx, cy swapped / in the wrong place)."""
    h, w = image_hw
    lo, hi = FOCAL_RANGE_PER_PX
    for key, f, size, axis in (("fx", K[0, 0], w, "width"), ("fy", K[1, 1], h, "height")):
        if not lo * size <= f <= hi * size:
            fov = np.degrees(2 * np.arctan(size / (2 * f)))
            raise io.DatasetError(
                name,
                f"{key} = {f:.6g} px is no focal length for a {w}x{h} image: a field of view of {fov:.3g} "
                f"degrees across its {axis} (a pinhole camera's {key} lies between {lo:g} and {hi:g} times "
                f"the image {axis}, {lo * size:.4g} to {hi * size:.4g} px here); are these intrinsics of "
                "another resolution, or in other units?",
            )
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if -0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5:
        return []
    return [
        f"{name}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {w}x{h} image; these are "
        "likely intrinsics of another resolution (scale fx, fy, cx, cy by the size ratio) or cx and cy are "
        "swapped"
    ]


def check_pose_plausible(T: np.ndarray, name: str) -> list[str]:
    """A warning for a translation over 2 m between two frames: likely a pose in millimetres."""
    t = float(np.linalg.norm(np.asarray(T)[:3, 3]))
    if t <= MAX_PLAUSIBLE_TRANSLATION_M:
        return []
    return [
        f"{name}: the pose translates the camera by {t:.4g} m (over {MAX_PLAUSIBLE_TRANSLATION_M:g} m); the "
        "pose is likely in millimetres (the translation must be in metres: divide it by 1000)"
    ]


__all__ = [
    "COMMON_DEPTH_SCALES",
    "FOCAL_RANGE_PER_PX",
    "SENSOR_DEPTH_SCALES",
    "check_depth_range",
    "check_depth_scale",
    "check_intrinsics_fit",
    "check_pose_plausible",
    "depth_to_metres",
    "is_floating",
    "load_matrix",
    "read_depth",
    "read_depth_raw",
    "read_intrinsics",
    "read_pose",
]
