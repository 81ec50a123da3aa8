"""Inference on the user's own camera frames: read and validate files, resize to the model, run, write.

Pipeline (each step a function, usable on its own from a notebook):
    load_frames(paths...)          -> Frames at the camera's resolution (validated, depth in metres)
    prepare_sample(frames, model)  -> unbatched sample dict at the model's image size (intrinsics scaled)
    predict(model, sample)         -> depth, depth_single, depth_multi, conf_multi, conf_single (H, W) numpy
    write_prediction(out, ...)     -> depth.png (uint16 mm), .npy files (metres), colour PNGs, prediction.json

Resizing follows the training data (tdc_jax.data.transcg): RGB by area averaging, depth and mask by
nearest neighbour at pixel centres, intrinsics scaled with the pixel-centre convention, raw depth outside
the model's plane range set to 0 (invalid). Outputs are at the model's resolution; prediction.json holds
the intrinsics of that resolution so the depth can be back-projected.
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx

from tdc_jax import visualize as vis
from tdc_jax.data import io
from tdc_jax.train.evaluate import forward_maps

DEPTH_PNG_SCALE = 1000.0  # depth.png holds millimetres


@dataclasses.dataclass(frozen=True)
class Frames:
    """One reference RGB-D frame and its source views, at the camera's own resolution.

    rgb_ref (H, W, 3) uint8 RGB; depth_raw (H, W) float32 metres (0 = no measurement); mask (H, W) bool;
    K_ref (3, 3); rgb_src: V images (Hv, Wv, 3) uint8 (sizes may differ from the reference); K_src (V, 3, 3)
    at each source's own size; T_src_ref (V, 4, 4) with X_src = T @ X_ref.
    """

    rgb_ref: np.ndarray
    depth_raw: np.ndarray
    mask: np.ndarray
    K_ref: np.ndarray
    rgb_src: tuple[np.ndarray, ...]
    K_src: np.ndarray
    T_src_ref: np.ndarray


# ----------------------------------------------------------------------------------------------------------
# Reading and validating the user's files


def _read_json_value(path: Path, what: str) -> Any:
    p = io.require_file(path, what)
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise io.DatasetError(p, f"invalid JSON ({e})") from e


def _load_matrix(path: str | Path, what: str) -> np.ndarray:
    """A matrix from .npy, .json (a nested list, or an object with one matrix field) or text (.txt/.csv)."""
    p = io.require_file(path, what)
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            return np.load(p, allow_pickle=False)
        if suffix == ".json":
            obj = _read_json_value(p, what)
            if isinstance(obj, dict):
                if {"fx", "fy", "cx", "cy"} <= set(obj):
                    return np.array(
                        [[obj["fx"], 0, obj["cx"]], [0, obj["fy"], obj["cy"]], [0, 0, 1]], np.float64
                    )
                keys = [k for k in ("K", "intrinsics", "T", "pose", "matrix") if k in obj]
                if len(keys) != 1:
                    raise io.DatasetError(
                        p,
                        "JSON must be a matrix (nested list), {fx, fy, cx, cy}, or an object with one of "
                        f"K / intrinsics / T / pose / matrix; got keys {sorted(obj)}",
                    )
                obj = obj[keys[0]]
            return np.asarray(obj, dtype=np.float64)
        if suffix in (".txt", ".csv"):
            return np.loadtxt(p, delimiter="," if suffix == ".csv" else None, dtype=np.float64, ndmin=2)
    except io.DatasetError:
        raise
    except (ValueError, OSError, EOFError, TypeError) as e:
        raise io.DatasetError(p, f"could not read a {what} matrix ({e})") from e
    raise io.DatasetError(p, f"unsupported {what} file type {suffix!r} (use .npy, .json, .txt or .csv)")


def read_intrinsics(path: str | Path) -> np.ndarray:
    """Camera intrinsics (3, 3) float64 from .npy / .json / .txt, validated as a pinhole matrix."""
    K = _load_matrix(path, "intrinsics")
    return io.validate_intrinsics(K, path)


def read_pose(path: str | Path) -> np.ndarray:
    """Relative pose T_src_ref (4, 4) float64 (X_src = T @ X_ref); a 3x4 [R|t] gets the 0 0 0 1 row."""
    T = _load_matrix(path, "pose T_src_ref")
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    return io.validate_rigid(T, path)


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """Raw depth -> float32 (H, W) metres: a 16-bit PNG divided by `depth_scale` (units per metre), or a
    .npy array (integer arrays divided by `depth_scale`, float arrays taken as metres).
    NaN, inf and negative values become 0 (no measurement)."""
    if not depth_scale > 0:
        raise ValueError(f"--depth-scale must be > 0 (integer depth units per metre), got {depth_scale}")
    p = io.require_file(path, "raw depth file")
    if p.suffix.lower() == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise io.DatasetError(p, f"not a readable .npy array ({e})") from e
        if arr.ndim != 2 or arr.dtype.kind not in "iuf":
            raise io.DatasetError(p, f"depth array must be numeric (H, W), got {arr.dtype} {arr.shape}")
        depth = arr.astype(np.float32) if arr.dtype.kind == "f" else arr.astype(np.float32) / depth_scale
    else:
        depth = io.read_depth16(p).astype(np.float32) / np.float32(depth_scale)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def _per_source(
    paths: Sequence[str | Path] | None, n: int, default: str | Path, flag: str
) -> list[str | Path]:
    """One entry per source view: none given -> `default` for all, one -> shared by all, n -> one each."""
    paths = list(paths or [])
    if not paths:
        return [default] * n
    if len(paths) == 1:
        return paths * n
    if len(paths) != n:
        raise ValueError(
            f"{flag} was given {len(paths)} times but there are {n} --source images (give 1 or {n})"
        )
    return paths


def load_frames(
    rgb: str | Path,
    depth: str | Path,
    mask: str | Path,
    sources: Sequence[str | Path],
    intrinsics: str | Path,
    poses: Sequence[str | Path],
    source_intrinsics: Sequence[str | Path] | None = None,
    depth_scale: float = 1000.0,
) -> Frames:
    """Read and validate every file (errors name the file). Source intrinsics: none given -> the reference
    intrinsics for every source; one -> shared by all sources; else one per source. One pose per source."""
    if not sources:
        raise ValueError("at least one --source image is needed (the multi-view branch needs a second view)")
    n = len(sources)
    if len(poses) != n:
        raise ValueError(
            f"--pose was given {len(poses)} times but there are {n} --source images: one pose each"
        )
    rgb_ref = io.read_rgb(rgb)
    depth_raw = read_depth(depth, depth_scale)
    mask_arr = io.read_mask(mask)
    io.check_same_size({Path(rgb): rgb_ref.shape, Path(depth): depth_raw.shape, Path(mask): mask_arr.shape})
    K_ref = read_intrinsics(intrinsics)
    rgb_src = tuple(io.read_rgb(s) for s in sources)
    K_src = np.stack(
        [read_intrinsics(p) for p in _per_source(source_intrinsics, n, intrinsics, "--source-intrinsics")]
    )
    T = np.stack([read_pose(p) for p in poses])
    return Frames(rgb_ref, depth_raw, mask_arr, K_ref, rgb_src, K_src, T)


# ----------------------------------------------------------------------------------------------------------
# Model-resolution sample and inference


def prepare_sample(frames: Frames, image_size: tuple[int, int], depth_range: tuple[float, float]) -> dict:
    """Resize `frames` to image_size = (W, H) the way the training data is, returning an unbatched sample
    dict (DESIGN.md §3 keys: rgb_ref (H,W,3), rgb_src (V,H,W,3) float32 [0,1], depth_raw (H,W), mask (H,W),
    K_ref (3,3), K_src (V,3,3), T_src_ref (V,4,4)), raw depth outside depth_range set to 0."""
    w, h = io.validate_image_size(image_size)

    def rgb01(img: np.ndarray) -> np.ndarray:
        return np.clip(io.resize_area(img.astype(np.float32) / 255.0, (w, h)), 0.0, 1.0).astype(np.float32)

    def scaled(K: np.ndarray, img: np.ndarray) -> np.ndarray:
        return io.scale_intrinsics(K, w / img.shape[1], h / img.shape[0]).astype(np.float32)

    d_min, d_max = depth_range
    return {
        "rgb_ref": rgb01(frames.rgb_ref),
        "rgb_src": np.stack([rgb01(s) for s in frames.rgb_src]),
        "depth_raw": io.clip_depth_range(io.resize_nearest(frames.depth_raw, (w, h)), d_min, d_max),
        "mask": io.resize_nearest(frames.mask, (w, h)),
        "K_ref": scaled(frames.K_ref, frames.rgb_ref),
        "K_src": np.stack([scaled(K, s) for K, s in zip(frames.K_src, frames.rgb_src, strict=True)]),
        "T_src_ref": frames.T_src_ref.astype(np.float32),
    }


def predict(model: nnx.Module, sample: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Run `model` (a TDCNet, in eval mode through a view) on one unbatched sample at its image size.

    Returns float32 numpy (H, W) maps: depth, depth_single, depth_multi (metres), conf_multi, conf_single.
    """
    # Any number of source views works (the cost volume is a variance over views); the image size must
    # be the trained one (the SPP pooling windows and receptive fields were learnt at that scale).
    cfg = getattr(model, "config", None)
    h, w = sample["depth_raw"].shape
    if cfg is not None and (w, h) != tuple(cfg.image_size):
        raise ValueError(f"sample is {w}x{h} but the model expects image_size {tuple(cfg.image_size)}")
    batch = {k: np.asarray(v)[None] for k, v in sample.items()}
    out = jax.device_get(forward_maps(model, batch))
    return {k: np.asarray(v[0], np.float32) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------------------
# Writing


def _save_npy(path: Path, arr: np.ndarray) -> Path:
    buf = _io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return vis.write_bytes_atomic(path, buf.getvalue())


def depth_to_png16(depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """Depth (H, W) metres -> uint16 in 1/scale metres (mm by default), rounded, clipped to [0, 65535]."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * scale), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def write_prediction(
    out_dir: str | Path,
    sample: Mapping[str, np.ndarray],
    outputs: Mapping[str, np.ndarray],
    depth_range: tuple[float, float],
    info: Mapping[str, Any] | None = None,
) -> list[Path]:
    """Write the prediction into out_dir (created); every file is written atomically. Returns the paths.

    depth.png (uint16, millimetres), depth.npy / depth_single.npy / depth_multi.npy (float32 metres),
    conf_multi.npy; colour PNGs depth_color, depth_single_color, depth_multi_color, raw_depth_color,
    confidence_color (conf_multi), rgb, mask; prediction.json (image size, intrinsics K of these images,
    depth PNG scale, depth range, plus `info`).
    """
    out = Path(out_dir)
    d_min, d_max = depth_range
    paths = [vis.write_png_atomic(out / "depth.png", depth_to_png16(outputs["depth"]))]
    for k in ("depth", "depth_single", "depth_multi", "conf_multi"):
        paths.append(_save_npy(out / f"{k}.npy", np.asarray(outputs[k], np.float32)))
    for k in ("depth", "depth_single", "depth_multi"):
        paths.append(
            vis.write_png_atomic(out / f"{k}_color.png", vis.colorize_depth(outputs[k], d_min, d_max))
        )
    paths += [
        vis.write_png_atomic(
            out / "raw_depth_color.png", vis.colorize_depth(sample["depth_raw"], d_min, d_max)
        ),
        vis.write_png_atomic(out / "confidence_color.png", vis.colorize_confidence(outputs["conf_multi"])),
        vis.write_png_atomic(out / "rgb.png", vis.to_uint8_rgb(sample["rgb_ref"])),
        vis.write_png_atomic(out / "mask.png", vis.to_uint8_rgb(sample["mask"])),
    ]
    h, w = np.asarray(outputs["depth"]).shape
    meta = {
        "image_size": [w, h],
        "K": np.asarray(sample["K_ref"], np.float64).tolist(),
        "depth_png_units_per_metre": DEPTH_PNG_SCALE,
        "depth_range": [d_min, d_max],
        **(dict(info) if info else {}),
    }
    paths.append(
        vis.write_bytes_atomic(out / "prediction.json", (json.dumps(meta, indent=2) + "\n").encode())
    )
    return paths


__all__ = [
    "DEPTH_PNG_SCALE",
    "Frames",
    "depth_to_png16",
    "load_frames",
    "predict",
    "prepare_sample",
    "read_depth",
    "read_intrinsics",
    "read_pose",
    "write_prediction",
]
