"""Depth completion of the user's own camera frames, at the camera's resolution.

What a camera gives is enough: RGB, raw depth and intrinsics, optionally a second frame. The library
entry point works on arrays (for notebooks); the command line reads files into it and writes its result:

    result = complete(model, rgb, depth, K)                               # single view, predicted mask
    result = complete(model, rgb, depth, K, source_rgb=[src], source_depth=[src_depth])   # pose estimated
    result = complete(model, rgb, depth, K, mask=mask, source_rgb=[src], T_src_ref=[T])   # all given
    write_outputs(out_dir, result)

Over many frames, `run_frames` is the loop of both commands (each frame's files written while the next is
computed; a frame that fails is skipped and named): `predict_frames` for `tdc-jax predict`,
`evaluate_frames` for `tdc-jax evaluate --frames` (frames with ground truth, scored with TransCG's metrics
beside the raw depth and the fill baseline).

The cases:
- views: with source images the fused multi-view depth is delivered ("multi"). Without one ("single"),
  the single-view branch's depth is: the network still takes a source tensor, so the reference is fed as
  its own source with the identity pose (its cost volume is then flat, and the fused depth, which mixes
  that uninformed branch in, is not delivered); prediction.json's T_src_ref is then an empty list. A
  source is left out (a warning, `sources_left_out`) when it is too close to the reference for the plane
  sweep (MIN_SWEEP_PARALLAX_PX) or, with single_view_fallback (`--frames`), when its pose cannot be
  estimated; with none left the single-view depth is delivered.
- mask_source: a given mask, or ("predicted") the network's own mask head (probability > 0.5), which the
  network is then also fed.
- pose_source: given T_src_ref, or ("estimated") estimated per source view from the two RGB-D frames
  (tdc_jax.pose), leaving the mask's raw depth out of the 3D points. Without a given mask that is the
  predicted one, from a first pass of the mask head alone; a predicted mask over half the image or more
  is not used (a warning says so): RANSAC and the source-depth check then reject the wrong points.
- A given pose whose inverse explains the source clearly better (`pose.likely_inverted`: the source
  sampled where each pose puts the reference's raw depth) gets a warning.
- The network runs at the camera's aspect ratio within its trained size (`fit_work_size`: 1280x720 at
  320x180 for 320x240), or at work_size; inputs are resized as the training data is (RGB by area, depth
  and mask by nearest at pixel centres, intrinsics scaled per axis); its depth comes back to the camera's
  size through tdc_jax.composite (raw depth kept outside the mask unless keep_raw=False).
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from tdc_jax import camera, composite, files, pointcloud
from tdc_jax import pose as pose_mod
from tdc_jax import visualize as vis
from tdc_jax.baselines import nearest_fill
from tdc_jax.data import io
from tdc_jax.data.render import MAX_PIXELS
from tdc_jax.inference import Network
from tdc_jax.metrics import REPORTED_KEYS, MetricAccumulator, depth_metrics
from tdc_jax.model.network import FEATURE_SCALE

DEFAULT_DEPTH_SCALE = 1000.0  # depth units per metre (millimetres)
# A predicted mask over more of the image than this is not trusted to say where the raw depth is wrong.
MAX_EXCLUDED_FRACTION = 0.5
# A source whose planes lie less than this far apart in the cost volume (`sweep_parallax_px`) gives the
# plane sweep nothing to tell them by: its cost volume is flat (an identical frame, a pure rotation). With
# TransCG's D435 at 320 px wide (fx 229 px) and the 0.3-1.5 m planes that is a baseline under 6.5 mm.
MIN_SWEEP_PARALLAX_PX = 1.0
PNG16_MAX = int(np.iinfo(np.uint16).max)
_VIEW_KEYS = ("rgb_src", "K_src", "T_src_ref")  # the per-source-view entries of a network sample
# Every file `write_outputs` may write: an earlier run's are removed first, so none is left beside
# another run's prediction.json.
OUTPUT_FILES = (
    "prediction.json", "depth.png", "depth.npy", "depth_color.png", "raw_depth_color.png", "points.ply",
    "depth_single.npy", "depth_single_color.png", "depth_multi.npy", "depth_multi_color.png",
    "conf_multi.npy", "confidence_color.png", "mask_prob.npy", "mask_pred.png",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Completion:
    """The result of `complete`, all at the camera's resolution (H, W).

    depth: float32 metres, the delivered depth (0 nowhere: every pixel gets a value); mask: bool, the
    transparent mask used (given or predicted); rgb: uint8 RGB reference image; raw_depth: float32
    metres as given; K: (3, 3); maps: float32 network maps upsampled plainly (depth_single, and for
    multi-view depth_multi and conf_multi; mask_prob with a mask head); points (N, 3) float32 and colors
    (N, 3) uint8: the point cloud of `depth`; info: what ran (see `complete`).
    """

    depth: np.ndarray
    mask: np.ndarray
    rgb: np.ndarray
    raw_depth: np.ndarray
    K: np.ndarray
    maps: dict[str, np.ndarray]
    points: np.ndarray
    colors: np.ndarray
    info: dict[str, Any]


# ----------------------------------------------------------------------------------------------------------
# Model-resolution sample


def _rgb01(img: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    return np.clip(io.resize_area(img.astype(np.float32) / 255.0, wh), 0.0, 1.0).astype(np.float32)


def model_sample(
    rgb: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray | None,
    K: np.ndarray,
    sources: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    image_size: tuple[int, int],
    depth_range: tuple[float, float],
) -> dict[str, np.ndarray]:
    """The network's unbatched input at image_size = (W, H), resized the way the training data is.

    rgb uint8 (H0, W0, 3), depth metres, mask bool or None (then no "mask" key: the network predicts it),
    K (3, 3); sources: V tuples (rgb_src uint8, K_src at its own size, T_src_ref (4, 4)). Raw depth outside
    depth_range becomes 0, as in training. Keys: rgb_ref, rgb_src (V, H, W, 3), depth_raw, [mask], K_ref,
    K_src (V, 3, 3), T_src_ref (V, 4, 4), float32 (mask bool).
    """
    w, h = io.validate_image_size(image_size)

    def scaled(K_: np.ndarray, img: np.ndarray) -> np.ndarray:
        return io.scale_intrinsics(K_, w / img.shape[1], h / img.shape[0]).astype(np.float32)

    sample = {
        "rgb_ref": _rgb01(rgb, (w, h)),
        "rgb_src": np.stack([_rgb01(s, (w, h)) for s, _, _ in sources]),
        "depth_raw": io.clip_depth_range(io.resize_nearest(depth, (w, h)), *depth_range),
        "K_ref": scaled(K, rgb),
        "K_src": np.stack([scaled(Ks, s) for s, Ks, _ in sources]),
        "T_src_ref": np.stack([T for _, _, T in sources]).astype(np.float32),
    }
    if mask is not None:
        sample["mask"] = io.resize_nearest(mask, (w, h))
    return sample


def run_network(network: Network, sample: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Eval-mode forward of one unbatched sample -> (h, w) numpy maps (inference.forward_maps' keys)."""
    maps = network({k: np.asarray(v)[None] for k, v in sample.items()})
    return {k: np.asarray(v[0]) for k, v in jax.device_get(maps).items()}


# ----------------------------------------------------------------------------------------------------------
# Arrays in, completed depth out


def _as_list(x: Any, n: int | None = None) -> list:
    """None -> [], a single array of `n`-or-fewer dims -> [x], a sequence/stacked array -> list."""
    if x is None:
        return []
    if isinstance(x, np.ndarray) and n is not None and x.ndim == n:
        return [x]
    return list(x)


def _check_size(arr: np.ndarray, hw: tuple[int, ...], name: str, of: str) -> None:
    if arr.shape[:2] != hw[:2]:
        raise io.DatasetError(
            name, f"size {arr.shape[1]}x{arr.shape[0]} differs from {hw[1]}x{hw[0]} of {of}"
        )


def _rgb(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise io.DatasetError(name, f"colour image must be uint8 (H, W, 3) RGB, got {a.dtype} {a.shape}")
    return a


def _mask(mask: np.ndarray, name: str) -> np.ndarray:
    """A transparent mask as bool: bool, or integers holding only 0/1 or only 0/255; else DatasetError
    naming the values found (a probability map or labels would otherwise all become True)."""
    a = np.asarray(mask)
    if a.dtype == np.bool_:
        return a
    values = np.unique(a) if a.dtype.kind in "iuf" or camera.is_floating(a.dtype) else None
    if a.dtype.kind in "iu" and (set(values.tolist()) <= {0, 1} or set(values.tolist()) <= {0, 255}):
        return a > 0
    found = "" if values is None else " values " + ", ".join(f"{float(v):g}" for v in values[:8])
    more = f" ... ({len(values)} distinct)" if values is not None and len(values) > 8 else ""
    raise io.DatasetError(
        name,
        f"a mask must be bool, or integers 0/1 or 0/255 (non-zero: transparent); got {a.dtype}{found}{more}",
    )


@dataclasses.dataclass(frozen=True)
class CameraInputs:
    """Validated inputs of `complete` (see `check_inputs`): rgb uint8 (H, W, 3), raw float32 metres, mask bool
    or None, K (3, 3); per source view: srcs uint8, src_depths metres (empty, or one each), Ks (3, 3);
    Ts (4, 4) each, or None (to be estimated); notes: warning lines; names: how messages call the inputs."""

    rgb: np.ndarray
    raw: np.ndarray
    mask: np.ndarray | None
    K: np.ndarray
    srcs: list[np.ndarray]
    src_depths: list[np.ndarray]
    Ks: list[np.ndarray]
    Ts: list[np.ndarray] | None
    depth_scale: float
    notes: list[str]
    names: dict[str, str]

    def name(self, key: str) -> str:
        return self.names.get(key, key)


def check_inputs(
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    *,
    depth_range: tuple[float, float],
    mask: np.ndarray | None = None,
    source_rgb: Sequence[np.ndarray] | np.ndarray | None = None,
    source_depth: Sequence[np.ndarray] | np.ndarray | None = None,
    source_K: Sequence[np.ndarray] | np.ndarray | None = None,
    T_src_ref: Sequence[np.ndarray] | np.ndarray | None = None,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    source_depth_scale: float | None = None,
    names: Mapping[str, str] | None = None,
) -> CameraInputs:
    """Validate `complete`'s inputs (arguments as there; depth_range: the model's plane range in metres)
    without a network: sizes, intrinsics, poses, depth units. Raises DatasetError / ValueError naming the
    input; implausible but usable inputs give warning lines in `notes`."""
    names = dict(names or {})

    def nm(key: str) -> str:
        return names.get(key, key)

    camera.check_depth_scale(depth_scale)
    src_scale = camera.check_depth_scale(
        depth_scale if source_depth_scale is None else source_depth_scale, "--source-depth-scale"
    )
    notes: list[str] = []
    rgb = _rgb(rgb, nm("rgb"))
    hw = rgb.shape[:2]
    raw = camera.depth_to_metres(depth, depth_scale, nm("depth"))
    _check_size(raw, hw, nm("depth"), nm("rgb"))
    if mask is not None:
        mask = _mask(mask, nm("mask"))
        _check_size(mask, hw, nm("mask"), nm("rgb"))
    K = io.validate_intrinsics(K, nm("K"))
    notes += camera.check_intrinsics_fit(K, hw, nm("K"))
    notes += camera.check_depth_range(
        raw,
        *depth_range,
        depth_scale,
        nm("depth"),
        given_in_metres=camera.is_floating(np.asarray(depth).dtype),
    )

    srcs = [_rgb(s, nm(f"source[{i}]")) for i, s in enumerate(_as_list(source_rgb, 3))]
    v = len(srcs)
    src_depths = _as_list(source_depth, 2)
    if src_depths and len(src_depths) != v:
        raise ValueError(f"{len(src_depths)} source depth maps for {v} source images: give one per source")
    src_depths = [
        camera.depth_to_metres(d, src_scale, nm(f"source_depth[{i}]")) for i, d in enumerate(src_depths)
    ]
    for i, (d, given) in enumerate(zip(src_depths, _as_list(source_depth, 2), strict=True)):
        _check_size(d, srcs[i].shape, nm(f"source_depth[{i}]"), nm(f"source[{i}]"))
        notes += camera.check_depth_range(
            d, *depth_range, src_scale, nm(f"source_depth[{i}]"),
            given_in_metres=camera.is_floating(np.asarray(given).dtype), flag="--source-depth-scale",
        )  # fmt: skip
    Ks = _as_list(source_K, 2)
    if not Ks:
        for i, s in enumerate(srcs):
            if s.shape[:2] != hw:
                raise io.DatasetError(
                    nm(f"source[{i}]"),
                    f"is {s.shape[1]}x{s.shape[0]}, the reference {hw[1]}x{hw[0]}: the reference intrinsics "
                    "do not hold for it; give the intrinsics of a differently sized source "
                    "(--source-intrinsics)",
                )
        Ks = [K] * v
    elif len(Ks) == 1:
        Ks = Ks * v
    if len(Ks) != v:
        raise ValueError(f"{len(Ks)} source intrinsics for {v} source images: give 1 or {v}")
    Ks = [io.validate_intrinsics(k, nm(f"source_K[{i}]")) for i, k in enumerate(Ks)]
    for i, (k, s) in enumerate(zip(Ks, srcs, strict=True)):
        notes += camera.check_intrinsics_fit(k, s.shape[:2], nm(f"source_K[{i}]"))

    Ts = _as_list(T_src_ref, 2)
    if v and not Ts:
        if len(src_depths) != v:
            raise ValueError(
                "without --pose the relative pose is estimated from the two RGB-D frames: give "
                "the source's raw depth (--source-depth) for every --source"
            )
        Ts = None
    elif len(Ts) != v:
        raise ValueError(f"{len(Ts)} poses for {v} source images: give one T_src_ref per source")
    else:
        Ts = [io.validate_rigid(np.asarray(T, np.float64), nm(f"pose[{i}]")) for i, T in enumerate(Ts)]
        for i, T in enumerate(Ts):
            notes += camera.check_pose_plausible(T, nm(f"pose[{i}]"))
    return CameraInputs(rgb, raw, mask, K, srcs, src_depths, Ks, Ts, float(depth_scale), notes, names)


def fit_work_size(camera_wh: tuple[int, int], trained_wh: tuple[int, int]) -> tuple[int, int]:
    """The size the network runs at for a camera image of camera_wh = (W, H): the largest with the camera's
    aspect ratio that fits in the trained size (1280x720 in 320x240: 320x180), so 16:9 is never
    stretched into 4:3 and no frame costs more than a trained-size one."""
    (cw, ch), (tw, th) = camera_wh, trained_wh
    s = min(tw / cw, th / ch)
    return max(1, round(cw * s)), max(1, round(ch * s))


def check_work_size(
    size: tuple[int, int] | None,
    camera_wh: tuple[int, int] | None = None,
    trained_wh: tuple[int, int] | None = None,
) -> tuple[tuple[int, int], list[str]]:
    """The size (W, H) the network runs at, and warning lines. None: `fit_work_size` (of camera_wh in
    trained_wh). A requested size is validated: ValueError over MAX_PIXELS (OpenCV would fail to allocate
    the resized inputs); warning lines when it stretches the camera's aspect ratio beyond a pixel's rounding,
    is larger than the camera image, or is under a quarter of the trained size on a side (the network then
    sees objects far smaller than it was trained on: at 1x1 its 1/4 feature maps hold under one pixel)."""
    if size is None:
        return fit_work_size(camera_wh, trained_wh), []
    w, h = io.validate_image_size(size, "--work-size")
    if w * h > MAX_PIXELS:
        raise ValueError(f"--work-size {w}x{h} is over the limit of {MAX_PIXELS} pixels (4096x4096)")
    notes: list[str] = []
    if camera_wh is not None:
        cw, ch = camera_wh
        if abs(w - h * cw / ch) > 1 and abs(h - w * ch / cw) > 1:
            stretch = (w / cw) / (h / ch)
            notes.append(
                f"--work-size {w}x{h} has another aspect ratio than the {cw}x{ch} camera image "
                f"({w / h:.3g} against {cw / ch:.3g}): the network sees the scene stretched "
                f"{max(stretch, 1 / stretch):.2f}x {'horizontally' if stretch > 1 else 'vertically'} (the "
                "default keeps the camera's aspect ratio)"
            )
        if w > cw or h > ch:
            notes.append(
                f"--work-size {w}x{h} is larger than the {cw}x{ch} camera image: the network runs on it "
                "upsampled, which adds no detail and costs more"
            )
    if trained_wh is not None and (4 * w < trained_wh[0] or 4 * h < trained_wh[1]):
        notes.append(
            f"--work-size {w}x{h} is under a quarter of the network's trained size {trained_wh[0]}x"
            f"{trained_wh[1]} on a side: objects appear far smaller than any it was trained on, and its "
            "depth there means little"
        )
    return (w, h), notes


def _exclusion_mask(
    network: Network, x: CameraInputs, size: tuple[int, int], d_range, notes: list[str]
) -> np.ndarray | None:
    """The pixels the pose estimation leaves out: the given mask, else the network's (its mask head alone;
    None when it covers too much, said in `notes`)."""
    if x.mask is not None:
        return x.mask
    sample = model_sample(x.rgb, x.raw, None, x.K, [(x.rgb, x.K, np.eye(4))], size, d_range)
    prob = np.asarray(network.mask_prob({k: sample[k][None] for k in ("rgb_ref", "depth_raw")})[0])
    exclude = composite.upsample_mask(prob, x.rgb.shape[:2])
    if exclude.mean() > MAX_EXCLUDED_FRACTION:
        notes.append(
            f"{x.name('rgb')}: the predicted transparent mask covers {exclude.mean():.0%} of the "
            "image, too much to leave out of the pose estimation; all matches were used (RANSAC and "
            "the source depth reject those whose raw depth is wrong)"
        )
        exclude = None
    return exclude


def _estimate_poses(
    x: CameraInputs, exclude: np.ndarray | None, min_inliers: int, fallback: bool, notes: list[str]
) -> list[pose_mod.PoseEstimate | None]:
    """The pose estimate of every source of `x` (`pose.estimate_pose`), leaving `exclude` out of the
    matches; with `fallback`, None for a source whose pose cannot be estimated (said in `notes`)."""
    estimates: list[pose_mod.PoseEstimate | None] = []
    for i, (s, k, d) in enumerate(zip(x.srcs, x.Ks, x.src_depths, strict=True)):
        name = x.name(f"source[{i}]")
        try:
            e = pose_mod.estimate_pose(
                x.rgb, x.raw, x.K, s, k, exclude=exclude, depth_src=d, min_inliers=min_inliers, name=name
            )
        except pose_mod.PoseEstimationError as err:
            if not fallback:
                raise
            notes.append(f"{err}; this source is left out")
            estimates.append(None)
            continue
        notes += camera.check_pose_plausible(e.T_src_ref, f"estimated pose of {name}")
        estimates.append(e)
    return estimates


def sweep_parallax_px(K_work: np.ndarray, T: np.ndarray, depth_range: tuple[float, float]) -> float:
    """About how far (cost-volume pixels) a reference pixel's match moves in the source between the
    nearest and the farthest plane: fx / 4 * |t| * (1/d_min - 1/d_max), K_work at the working size."""
    t = float(np.linalg.norm(np.asarray(T)[:3, 3]))
    return float(K_work[0, 0]) / FEATURE_SCALE * t * (1.0 / depth_range[0] - 1.0 / depth_range[1])


def _single_view(sample: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """`sample` with the reference as its own source (identity pose): the network's single-view input."""
    return {
        **sample,
        "rgb_src": sample["rgb_ref"][None],
        "K_src": sample["K_ref"][None],
        "T_src_ref": np.eye(4, dtype=np.float32)[None],
    }


def _usable_views(
    sample: dict[str, np.ndarray], views: list[int], x: CameraInputs, given: bool, d_range, notes: list[str]
) -> list[int]:
    """Of `views` (the sources in `sample`, in order), those with enough baseline for the plane sweep
    (MIN_SWEEP_PARALLAX_PX), the rest named in `notes`; a given pose whose inverse fits the source clearly
    better (`pose.likely_inverted`) gets a warning."""
    kept = []
    for j, i in enumerate(views):
        T, name = sample["T_src_ref"][j].astype(np.float64), x.name(f"source[{i}]")
        what = f"{x.name(f'pose[{i}]')}: the pose of {name}" if given else f"{name}: the estimated pose"
        parallax = sweep_parallax_px(sample["K_ref"], T, d_range)
        if parallax < MIN_SWEEP_PARALLAX_PX:
            notes.append(
                f"{what} moves the camera by {np.linalg.norm(T[:3, 3]) * 1000:.1f} mm, so the plane sweep's "
                f"{d_range[0]:g}-{d_range[1]:g} m planes lie at most {parallax:.2f} px apart at its "
                f"resolution (under {MIN_SWEEP_PARALLAX_PX:g}): no depth to be had from it; this source is "
                "left out"
            )
            continue
        kept.append(i)
        if not given:
            continue
        inverted = pose_mod.likely_inverted(
            sample["rgb_ref"], sample["depth_raw"], sample["K_ref"], sample["rgb_src"][j], sample["K_src"][j],
            T, exclude=sample.get("mask"),
        )  # fmt: skip
        if inverted is not None:
            fit, fit_inv = inverted
            notes.append(
                f"{x.name(f'pose[{i}]')}: its inverse explains {name} {fit / max(fit_inv, 1e-9):.2g} times "
                f"better (1 - correlation of the source sampled through the raw depth: {fit_inv:.3g} against "
                f"{fit:.3g}); the pose is likely inverted: --pose takes T_src_ref, which maps "
                "reference-camera points into the source camera (X_src = T @ X_ref)"
            )
    return kept


def _network_sample(
    network: Network, x: CameraInputs, size, d_range, min_inliers: int, fallback: bool, notes: list[str]
) -> tuple[dict[str, np.ndarray], list[int], list, list]:
    """The network's input for `x` at `size` with the sources it can use: (sample, kept: the indices of the
    sources in it, Ts: every source's pose or None, estimates: every source's PoseEstimate or None). Poses
    not given are estimated; sources left out are said in `notes`."""
    v = len(x.srcs)
    if x.Ts is None:  # (only with sources: check_inputs)
        exclude = _exclusion_mask(network, x, size, d_range, notes)
        estimates = _estimate_poses(x, exclude, min_inliers, fallback, notes)
        Ts = [e.T_src_ref if e is not None else None for e in estimates]
    else:
        estimates, Ts = [None] * v, list(x.Ts)
    posed = [i for i in range(v) if Ts[i] is not None]
    views = [(x.srcs[i], x.Ks[i], Ts[i]) for i in posed] or [(x.rgb, x.K, np.eye(4))]
    sample = model_sample(x.rgb, x.raw, x.mask, x.K, views, size, d_range)
    kept = _usable_views(sample, posed, x, x.Ts is not None, d_range, notes) if posed else []
    if kept != posed:
        sample = {**sample, **{k: sample[k][[posed.index(i) for i in kept]] for k in _VIEW_KEYS}}
    if not kept:
        sample = _single_view(sample)
    if v and not kept:
        notes.append(f"{x.name('rgb')}: no source view left; the single-view depth is delivered")
    return sample, kept, Ts, estimates


def _delivered(
    out: dict[str, np.ndarray], sample: dict[str, np.ndarray], key: str, x: CameraInputs, keep_raw: bool
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The network's maps `out` at the camera's size: (the delivered depth from out[key] composited with
    the raw depth, the mask used (given, or predicted), the maps upsampled plainly)."""
    hw = x.raw.shape
    net_mask = out["mask_input"] if "mask_input" in out else sample["mask"]
    used_mask = x.mask if x.mask is not None else composite.upsample_mask(out["mask_prob"], hw)
    depth = composite.composite_depth(out[key], net_mask, x.raw, used_mask, keep_raw)
    map_keys = (
        ["depth_single"]
        + (["depth_multi", "conf_multi"] if key == "depth" else [])
        + (["mask_prob"] if "mask_prob" in out else [])
    )
    return depth, used_mask, {k: composite.upsample_bilinear(out[k], hw) for k in map_keys}


def _clipping_note(depth: np.ndarray, clipped: int, scale: float) -> str:
    return (
        f"depth.png: {clipped} pixels ({clipped / depth.size:.2%}) are deeper than {PNG16_MAX} units "
        f"({PNG16_MAX / scale:.5g} m at {scale:g} units per metre) and are clipped to {PNG16_MAX} there; "
        f"depth.npy holds their depth (up to {float(depth.max()):.4g} m)"
    )


def complete(
    model: nnx.Module | Network,
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    source_rgb: Sequence[np.ndarray] | np.ndarray | None = None,
    source_depth: Sequence[np.ndarray] | np.ndarray | None = None,
    source_K: Sequence[np.ndarray] | np.ndarray | None = None,
    T_src_ref: Sequence[np.ndarray] | np.ndarray | None = None,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    source_depth_scale: float | None = None,
    keep_raw: bool = True,
    ply_stride: int = 1,
    min_inliers: int = pose_mod.MIN_INLIERS,
    work_size: tuple[int, int] | None = None,
    single_view_fallback: bool = False,
    names: Mapping[str, str] | None = None,
    warn: bool = True,
) -> Completion:
    """Complete the depth of one RGB-D frame with a trained TDCNet `model` (or its `inference.Network`,
    e.g. `pretrained.load_network()`: the same maps, with no module built when its program is cached).

    rgb: uint8 (H, W, 3) RGB; depth: (H, W) raw depth, integer units (`depth_scale` per metre, e.g. a
    16-bit PNG) or float metres; K (3, 3) at (H, W); mask: bool (H, W), or integers 0/1 or 0/255, or None
    for the predicted mask (the network needs a mask head); source_rgb: V uint8 images (or one);
    source_depth: their raw depth (`source_depth_scale`, default `depth_scale`), needed to estimate poses;
    source_K: V matrices, one shared, or None for K (only when the sources have the reference's size);
    T_src_ref: V 4x4 (X_src = T @ X_ref, metres), or None to estimate them. keep_raw: the raw depth
    outside the mask is delivered as is. work_size: (W, H) the network runs at (default `fit_work_size`:
    the camera's aspect ratio in the trained size). single_view_fallback: a source whose pose cannot be
    estimated is left out (a warning) instead of raising. A source too close to the reference for the
    plane sweep (MIN_SWEEP_PARALLAX_PX) is always left out, with a warning; with none left the single-view
    depth is delivered. names: how messages call the inputs ("rgb", "depth", "mask", "K", "source[i]",
    "source_depth[i]", "source_K[i]", "pose[i]"), e.g. file paths. Warnings (implausible pose or
    intrinsics, a likely inverted pose, little depth in the plane range, depth.png clipping, sources left
    out) go to info["warnings"] and, with warn=True, through `warnings.warn`.

    info: views, delivered (the network map delivered), mask_source, pose_source (None for single view),
    T_src_ref and pose_estimates (per source used: 4x4 lists; matches, inliers, reprojection_px,
    depth_residual_m, or None for a given pose), sources_left_out (their names), image_size [W, H],
    work_size [W, H], K, K_src, depth_units_per_metre, keep_raw, model_image_size (trained), depth_range,
    num_points, ply_stride, depth_png_clipped (pixels over 65535 units), warnings.
    Raises DatasetError / ValueError naming the input, PoseEstimationError naming the count.
    """
    network = model if isinstance(model, Network) else Network.of(model)
    cfg = network.config
    d_range = (float(cfg.depth_min), float(cfg.depth_max))
    x = check_inputs(
        rgb, depth, K, depth_range=d_range, mask=mask, source_rgb=source_rgb, source_depth=source_depth,
        source_K=source_K, T_src_ref=T_src_ref, depth_scale=depth_scale,
        source_depth_scale=source_depth_scale, names=names,
    )  # fmt: skip
    if ply_stride < 1:
        raise ValueError(f"ply_stride must be >= 1, got {ply_stride}")
    if x.mask is None and not getattr(cfg, "mask_head", False):
        raise ValueError(
            "this run's network has no mask head (model.mask_head=False): give the mask with --mask"
        )
    rgb, raw, mask, K, hw, v = x.rgb, x.raw, x.mask, x.K, x.rgb.shape[:2], len(x.srcs)
    size, notes = check_work_size(work_size, (hw[1], hw[0]), tuple(cfg.image_size))
    notes = x.notes + notes
    sample, kept, Ts, estimates = _network_sample(
        network, x, size, d_range, min_inliers, single_view_fallback, notes
    )
    left_out = [x.name(f"source[{i}]") for i in range(v) if i not in kept]
    delivered_key = "depth" if kept else "depth_single"
    depth_full, used_mask, maps = _delivered(run_network(network, sample), sample, delivered_key, x, keep_raw)
    points, colors = pointcloud.depth_to_points(depth_full, K, rgb, ply_stride)
    clipped = int((depth_full * x.depth_scale > PNG16_MAX + 0.5).sum())
    if clipped:
        notes.append(_clipping_note(depth_full, clipped, x.depth_scale))
    if warn:
        for line in notes:
            warnings.warn(line, stacklevel=2)
    info = {
        "views": "multi" if kept else "single",
        "delivered": delivered_key,
        "mask_source": "given" if mask is not None else "predicted",
        "pose_source": None if not kept else ("given" if x.Ts is not None else "estimated"),
        "T_src_ref": [np.asarray(Ts[i], np.float64).tolist() for i in kept],
        "pose_estimates": [estimates[i].summary() if estimates[i] is not None else None for i in kept],
        "sources_left_out": left_out,
        "image_size": [hw[1], hw[0]],
        "work_size": list(size),
        "K": K.tolist(),
        "K_src": [x.Ks[i].tolist() for i in kept],
        "depth_units_per_metre": x.depth_scale,
        "keep_raw": bool(keep_raw),
        "model_image_size": list(cfg.image_size),
        "depth_range": list(d_range),
        "num_points": len(points),
        "ply_stride": ply_stride,
        "depth_png_clipped": clipped,
        "warnings": notes,
    }
    return Completion(depth_full, used_mask, rgb, raw, K, maps, points, colors, info)


# ----------------------------------------------------------------------------------------------------------
# Writing


def depth_to_png16(depth: np.ndarray, scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """Depth (H, W) metres -> uint16 in 1/scale metres (mm by default), rounded, clipped to [0, 65535]."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * scale), 0, PNG16_MAX).astype(np.uint16)


def write_outputs(
    out_dir: str | Path, result: Completion, extra_info: Mapping[str, Any] | None = None
) -> list[Path]:
    """Write `result` into out_dir (created; every file atomically; OUTPUT_FILES of an earlier run are
    removed first). Returns the paths.

    depth.png (uint16 in the input's depth units), depth.npy (float32 metres), points.ply, colour PNGs
    (depth_color, raw_depth_color, depth_single_color, and for multi-view depth_multi_color and
    confidence_color), the maps as .npy, mask_pred.png (0/255) when the mask was predicted, and
    prediction.json (result.info plus `extra_info`).
    """
    out = Path(out_dir)
    for name in OUTPUT_FILES:  # prediction.json first: a folder without one holds no complete result
        (out / name).unlink(missing_ok=True)
    info = result.info
    d_min, d_max = info["depth_range"]
    paths = [
        files.write_png(out / "depth.png", depth_to_png16(result.depth, info["depth_units_per_metre"])),
        files.write_npy(out / "depth.npy", result.depth),
        files.write_png(out / "depth_color.png", vis.colorize_depth(result.depth, d_min, d_max)),
        files.write_png(out / "raw_depth_color.png", vis.colorize_depth(result.raw_depth, d_min, d_max)),
        pointcloud.write_ply(out / "points.ply", result.points, result.colors),
    ]
    for k, m in result.maps.items():
        paths.append(files.write_npy(out / f"{k}.npy", m))
        if k.startswith("depth"):
            paths.append(files.write_png(out / f"{k}_color.png", vis.colorize_depth(m, d_min, d_max)))
    if "conf_multi" in result.maps:
        paths.append(
            files.write_png(out / "confidence_color.png", vis.colorize_confidence(result.maps["conf_multi"]))
        )
    if info["mask_source"] == "predicted":
        paths.append(files.write_png(out / "mask_pred.png", result.mask.astype(np.uint8) * 255))
    paths.append(files.write_json(out / "prediction.json", {**info, **dict(extra_info or {})}))
    return paths


# ----------------------------------------------------------------------------------------------------------
# Files in


def read_inputs(
    rgb: str | Path,
    depth: str | Path,
    intrinsics: str | Path,
    *,
    mask: str | Path | None = None,
    sources: Sequence[str | Path] = (),
    source_depths: Sequence[str | Path] = (),
    source_intrinsics: Sequence[str | Path] = (),
    poses: Sequence[str | Path] = (),
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    source_depth_scale: float | None = None,
) -> dict[str, Any]:
    """Read every file (errors name the file) into `complete`'s keyword arguments, with `names` set to
    the file paths so its checks name them too. Depths are passed as stored (integer units, or float
    metres: `camera.read_depth_raw`), so that `check_inputs` knows which the file held."""
    camera.check_depth_scale(depth_scale)
    src_scale = camera.check_depth_scale(
        depth_scale if source_depth_scale is None else source_depth_scale, "--source-depth-scale"
    )
    n = len(sources)
    for flag, given in (("--pose", poses), ("--source-depth", source_depths)):
        if given and len(given) != n:
            raise ValueError(
                f"{flag} was given {len(given)} times for {n} --source images: give one per --source"
            )
    if len(source_intrinsics) not in (0, 1, n):
        raise ValueError(
            f"--source-intrinsics was given {len(source_intrinsics)} times for {n} --source "
            f"images (give 1 or {n})"
        )
    if poses and source_depths:
        raise ValueError("give either --pose (known poses) or --source-depth (poses estimated), not both")
    names = {"rgb": str(rgb), "depth": str(depth), "K": str(intrinsics)}
    kw: dict[str, Any] = {
        "rgb": io.read_color(rgb),
        "depth": camera.read_depth_raw(depth),
        "K": camera.read_intrinsics(intrinsics),
        "depth_scale": depth_scale,
        "source_depth_scale": src_scale,
    }
    if mask is not None:
        names["mask"] = str(mask)
        kw["mask"] = io.read_mask(mask)
    if n:
        kw["source_rgb"] = [io.read_color(s) for s in sources]
        names.update({f"source[{i}]": str(s) for i, s in enumerate(sources)})
    if source_depths:
        kw["source_depth"] = [camera.read_depth_raw(p) for p in source_depths]
        names.update({f"source_depth[{i}]": str(p) for i, p in enumerate(source_depths)})
    if source_intrinsics:
        kw["source_K"] = [camera.read_intrinsics(p) for p in source_intrinsics]
        paths = list(source_intrinsics) * (n if len(source_intrinsics) == 1 else 1)
        names.update({f"source_K[{i}]": str(p) for i, p in enumerate(paths)})
    if poses:
        kw["T_src_ref"] = [camera.read_pose(p) for p in poses]
        names.update({f"pose[{i}]": str(p) for i, p in enumerate(poses)})
    kw["names"] = names
    return kw


def refuse_out_holding_inputs(out: str | Path, inputs: Sequence[str | Path]) -> None:
    """An output directory that holds (or is) one of the inputs would overwrite it: refuse."""
    out_abs = Path(out).resolve()
    for p in inputs:
        p_abs = Path(p).resolve()
        if p_abs == out_abs or out_abs in p_abs.parents:
            raise FileExistsError(
                f"--out {out} holds the input {p}: its outputs could overwrite the inputs; choose another "
                "--out"
            )


_FRAME = re.compile(r"^(\d+)-color\.png$")


def frame_pairs(frames_dir: str | Path, gap: int | None) -> list[tuple[Path, Path, Path | None, Path | None]]:
    """ClearPose-style frames (NNNNNN-color.png with NNNNNN-depth.png) of `frames_dir`, in index order,
    each paired with the frame `gap` indices later (the last ones, which have none, with the one `gap`
    earlier), or with none for gap None (single view). Returns (color, depth, source color, source depth)
    per frame."""
    if gap is not None and gap < 1:
        raise ValueError(f"--gap must be >= 1, got {gap}")
    d = Path(frames_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"--frames directory not found: {d}")
    ids = sorted((int(m.group(1)), m.group(1)) for f in d.iterdir() if (m := _FRAME.match(f.name)))
    if not ids or (gap is not None and len(ids) <= gap):
        need = "at least one" if gap is None else f"more than --gap {gap} to pair them"
        raise ValueError(f"{d}: {len(ids)} NNNNNN-color.png frames, need {need}")
    by_index = {i: s for i, s in ids}
    pairs: list[tuple[Path, Path, Path | None, Path | None]] = []
    for i, s in ids:
        color, depth = d / f"{s}-color.png", io.require_file(d / f"{s}-depth.png", "depth frame")
        if gap is None:
            pairs.append((color, depth, None, None))
            continue
        j = i + gap if i + gap in by_index else i - gap
        if j not in by_index:
            raise ValueError(f"{d}: frame {s} has no frame {gap} indices before or after it (--gap {gap})")
        t = by_index[j]
        pairs.append((color, depth, d / f"{t}-color.png", d / f"{t}-depth.png"))
    return pairs


# ----------------------------------------------------------------------------------------------------------
# Runs over frames (`tdc-jax predict` and `tdc-jax evaluate --frames`)


@dataclasses.dataclass(frozen=True)
class FrameJob:
    """One frame of a run: `name` (its messages say "frame NAME"), `out` (where its files go), `files`
    (what to read: `read_inputs`' arguments for predict, a frame folder's files for evaluate)."""

    name: str
    out: Path
    files: Mapping[str, Any]

    def paths(self) -> list[Path]:
        """Every file named in `files` (depth scales and other numbers left out)."""
        values = [p for v in self.files.values() for p in (v if isinstance(v, list | tuple) else [v])]
        return [Path(p) for p in values if isinstance(p, str | Path)]


# compute(job) -> (write: the job's file writing, run on the writer thread; its warning lines)
FrameCompute = Callable[[FrameJob], tuple[Callable[[], Any], list[str]]]


def run_frames(jobs: Sequence[FrameJob], compute: FrameCompute, *, progress: bool = True) -> dict[str, str]:
    """Run compute(job) for every job in order, and each job's write on a writer thread while the next
    job computes (PNG encoding and fsync overlap the network). A job whose compute or write raises
    ValueError or OSError (DatasetError, a missing file, a pose that cannot be estimated) is skipped, every
    job alike: its error is printed as it happens ("error: frame NAME: ..."; a lone job's without the
    name), its warnings after its files are written. Returns {name: error} of the jobs that failed."""
    failed: dict[str, str] = {}

    def fail(job: FrameJob, e: Exception) -> None:
        failed[job.name] = str(e)
        tqdm.write(f"error: {f'frame {job.name}: ' if len(jobs) > 1 else ''}{e}", file=sys.stderr)

    def finish(job: FrameJob, writing: Future, notes: list[str]) -> None:
        try:
            writing.result()
        except (ValueError, OSError) as e:
            fail(job, e)
            return
        for line in notes:
            tqdm.write(f"warning: {line}", file=sys.stderr)

    pending = None  # (job, future, warnings) of the job whose files are being written
    with ThreadPoolExecutor(max_workers=1) as writer:
        for job in tqdm(jobs, unit="frame", disable=not progress):
            try:
                write, notes = compute(job)
            except (ValueError, OSError) as e:
                fail(job, e)
                continue
            if pending is not None:
                finish(*pending)
            pending = (job, writer.submit(write), notes)
        if pending is not None:
            finish(*pending)
    return failed


def predict_frames(
    network: nnx.Module | Network,
    jobs: Sequence[FrameJob],
    *,
    first: Mapping[str, Any] | None = None,
    extra_info: Mapping[str, Any] | None = None,
    progress: bool = True,
    **options: Any,
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """`complete` and `write_outputs` for every job (`files`: `read_inputs`' arguments) through
    `run_frames`; first: jobs[0]'s inputs when already read; options: `complete`'s keywords. Each
    prediction.json adds `extra_info` and the input files. Returns ({name: info} of the frames written,
    {name: error} of those that failed)."""
    infos: dict[str, dict[str, Any]] = {}

    def compute(job: FrameJob) -> tuple[Callable[[], Any], list[str]]:
        kw = first if first is not None and job is jobs[0] else read_inputs(**job.files)
        result = complete(network, **kw, warn=False, **options)
        infos[job.name] = result.info
        inputs = {
            k: [str(p) for p in v] if isinstance(v, list) else str(v)
            for k, v in job.files.items()
            if v is not None and not k.endswith("depth_scale")
        }
        write = partial(write_outputs, job.out, result, {**dict(extra_info or {}), "inputs": inputs})
        return write, result.info["warnings"]

    failed = run_frames(jobs, compute, progress=progress and len(jobs) > 1)  # a lone frame: its own line
    return {k: v for k, v in infos.items() if k not in failed}, failed


# ----------------------------------------------------------------------------------------------------------
# Scoring real frames (`tdc-jax evaluate --frames`)

# Without mask.png a frame is scored where the sensor failed: ground truth there, and the raw depth missing
# or off by more than this (the rule of the TransCG sample's mask1_derived.png, before its clean-up).
SENSOR_ERROR_M = 0.01
PRED_MASK = "@pred_mask"  # the rows fed the network's own mask, named as in `tdc-jax evaluate`'s tables
# The rows in table order: two views (frames with a source), single view, the baselines.
FRAME_ROWS = (
    "depth", "depth@pred_mask", "depth_single", "depth_single@pred_mask", "raw", "fill", "fill@pred_mask",
)  # fmt: skip
_SOURCE_ARGS = ("source_rgb", "source_depth", "source_K", "T_src_ref")


def _rgb_file(folder: Path, stem: str) -> Path | None:
    return next(
        (folder / f"{stem}{ext}" for ext in (".png", ".jpg") if (folder / f"{stem}{ext}").is_file()), None
    )


def frame_folders(frames_dir: str | Path) -> list[Path]:
    """The frame folders of `frames_dir` in name order (hidden ones left out), or the folder itself when it
    holds rgb.png / rgb.jpg."""
    d = Path(frames_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"--frames directory not found: {d}")
    if _rgb_file(d, "rgb") is not None:
        return [d]
    found = sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not found:
        raise ValueError(
            f"--frames {d}: no frame folders in it (one per frame, each with rgb.png or rgb.jpg, depth.png, "
            "gt.png and intrinsics.json: docs/usage.md)"
        )
    return found


def read_frame_folder(
    folder: str | Path, depth_scale: float = DEFAULT_DEPTH_SCALE, source_depth_scale: float | None = None
) -> tuple[dict[str, Any], np.ndarray]:
    """One frame folder -> (`complete`'s keyword arguments, as `read_inputs` gives them; the ground-truth
    depth (H, W) in metres). Files: rgb.png or rgb.jpg, depth.png (raw) and gt.png (ground truth) in
    `depth_scale` units per metre, intrinsics.json, optionally mask.png (without it: where gt.png has depth
    and the raw depth is missing or off by over SENSOR_ERROR_M); a second view: source_rgb.png / .jpg with
    T_src_ref.npy (its pose) or else source_depth.png (`source_depth_scale`; the pose is estimated), and
    source_intrinsics.json when its intrinsics differ. Errors name the file."""
    f = Path(folder)
    rgb, src = _rgb_file(f, "rgb"), _rgb_file(f, "source_rgb")
    if rgb is None:
        raise FileNotFoundError(f"{f}: no rgb.png or rgb.jpg")

    def present(name: str) -> list[Path]:
        return [f / name] if (f / name).is_file() else []

    views: dict[str, Any] = {}
    if src is not None:
        views = {"sources": [src], "source_intrinsics": present("source_intrinsics.json")}
        if present("T_src_ref.npy"):
            views["poses"] = present("T_src_ref.npy")
        elif present("source_depth.png"):
            views["source_depths"] = present("source_depth.png")
        else:
            raise FileNotFoundError(
                f"{src}: a source view needs T_src_ref.npy (its pose) or source_depth.png"
            )
    kw = read_inputs(
        rgb, f / "depth.png", f / "intrinsics.json", mask=(present("mask.png") or [None])[0],
        depth_scale=depth_scale, source_depth_scale=source_depth_scale, **views,
    )  # fmt: skip
    gt_path = f / "gt.png"
    gt = camera.depth_to_metres(camera.read_depth_raw(gt_path), depth_scale, str(gt_path))
    _check_size(gt, kw["rgb"].shape, str(gt_path), str(rgb))
    if "mask" not in kw:
        raw = camera.depth_to_metres(kw["depth"], depth_scale, str(f / "depth.png"))
        kw["mask"] = (gt > 0) & ((raw <= 0) | (np.abs(raw - gt) > SENSOR_ERROR_M))
    return kw, gt


def _frame_runs(network: Network, kw: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Completion]:
    """The completions scored on one frame, by row: depth_single (fed the mask given) and, with a mask head,
    depth_single@pred_mask (its own); with a source the same from both views (depth, depth@pred_mask); and
    per view setup the network's own depth (keep_raw=False) as "<row> network"."""
    setups = {"depth_single": {k: v for k, v in kw.items() if k not in _SOURCE_ARGS}}
    if "source_rgb" in kw:
        setups["depth"] = dict(kw)
    runs = {}
    for row, inputs in setups.items():
        runs[row] = complete(network, **inputs, **options)
        runs[f"{row} network"] = complete(network, **inputs, **{**options, "keep_raw": False})
        if getattr(network.config, "mask_head", False):
            runs[row + PRED_MASK] = complete(network, **{**inputs, "mask": None}, **options)
    return runs


def score_frame(
    network: Network, kw: Mapping[str, Any], gt: np.ndarray, **options: Any
) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score one frame (kw, gt: `read_frame_folder`'s; options: `complete`'s keywords) on its mask & gt > 0.
    Returns (its record: per row TransCG's metrics (`metrics.depth_metrics`) and what ran, the mask IoU, the
    network / raw depth ratio off the mask (median where the raw depth is valid, the network's own depth)
    and whether the valid raw depth off each row's mask was delivered unchanged; the depth of each row
    (for images); the masks: given, and predicted)."""
    network = network if isinstance(network, Network) else Network.of(network)
    # A source whose pose cannot be estimated (e.g. with the network's own mask left out of the matches)
    # leaves that row single-view, as `runs` records, rather than failing the frame.
    runs = _frame_runs(network, kw, {**options, "warn": False, "single_view_fallback": True})
    given = runs["depth_single"]
    mask, raw = given.mask, given.raw_depth
    depths = {row: r.depth for row, r in runs.items() if not row.endswith(" network")}
    depths.update(raw=raw, fill=nearest_fill(raw, mask))
    masks, pixels = {"mask": mask}, {"intersection": 0, "union": 0}
    own = runs.get("depth_single" + PRED_MASK)
    if own is not None:
        depths["fill" + PRED_MASK], masks["mask_pred"] = nearest_fill(raw, own.mask), own.mask
        pixels = {"intersection": int((own.mask & mask).sum()), "union": int((own.mask | mask).sum())}
    off = (raw > 0) & ~mask
    ratios = {
        row[: -len(" network")]: float(np.median(r.depth[off] / raw[off])) if off.any() else None
        for row, r in runs.items()
        if row.endswith(" network")
    }
    kept = {
        row: bool(np.array_equal(r.depth[sel], r.raw_depth[sel]))
        for row, r in runs.items()
        if r.info["keep_raw"] and (sel := (r.raw_depth > 0) & ~r.mask).any()
    }
    outside, scored = io.masked_gt_out_of_range(gt, mask, *given.info["depth_range"])
    record = {
        "rows": {row: depth_metrics(depths[row], gt, mask) for row in FRAME_ROWS if row in depths},
        "mask_iou": pixels["intersection"] / pixels["union"] if pixels["union"] else None,
        "mask_pixels": pixels,
        "network_raw_ratio": ratios,
        "raw_kept": kept,
        "runs": {row: {k: r.info[k] for k in ("views", "mask_source", "pose_source", "work_size")}
                 for row, r in runs.items() if not row.endswith(" network")},
        "outside_planes": {"pixels": outside, "scored_pixels": scored},
        "warnings": list(dict.fromkeys(w for r in runs.values() for w in r.info["warnings"])),
    }  # fmt: skip
    return record, depths, masks


def _write_frame_images(directory: Path, rgb, gt, depths, masks, d_range) -> None:
    shown = {k: v for k, v in depths.items() if k != "raw"}
    panels, rows = vis.frame_panels(rgb, depths["raw"], gt, masks, shown, masks["mask"], *d_range)
    for name, img in panels.items():
        files.write_png(directory / f"{vis.safe_name(name)}.png", img)
    files.write_png(directory / "sheet.png", vis.image_grid([[panels[k] for k in r] for r in rows], rows))


def evaluate_frames(
    network: nnx.Module | Network,
    frames_dir: str | Path,
    out_dir: str | Path,
    *,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    source_depth_scale: float | None = None,
    work_size: tuple[int, int] | None = None,
    max_images: int = 8,
    extra_info: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Score `network` on every frame folder of `frames_dir` (`frame_folders`, `read_frame_folder`) with
    `score_frame`, and write out_dir/metrics.json (what this returns) and, for the first `max_images`
    frames, out_dir/images/<frame>/ (a PNG per panel and sheet.png). A frame that fails is skipped and
    named (`run_frames`) in "frames_failed". The report: `extra_info`; rows (each row's metrics averaged
    over the frames it scored), mask_iou (over all pixels of all frames), outside_planes, rmse_vs_fill
    (each network row's RMSE over fill's on the same frames; @pred_mask rows over fill@pred_mask),
    network_raw_ratio (median over the frames), raw_kept (on every frame), and per frame its record.
    Raises ValueError when no frame was scored."""
    network = network if isinstance(network, Network) else Network.of(network)
    out = Path(out_dir)
    jobs = [FrameJob(f.name, out / "images" / f.name, {"folder": f}) for f in frame_folders(frames_dir)]
    frames: dict[str, dict[str, Any]] = {}
    d_range = (float(network.config.depth_min), float(network.config.depth_max))

    def compute(job: FrameJob) -> tuple[Callable[[], Any], list[str]]:
        kw, gt = read_frame_folder(job.files["folder"], depth_scale, source_depth_scale)
        record, depths, masks = score_frame(network, kw, gt, work_size=work_size)
        frames[job.name] = {"mask_file": kw["names"].get("mask"), **record}  # None: the derived mask
        write = partial(_write_frame_images, job.out, kw["rgb"], gt, depths, masks, d_range)
        return (write if len(frames) <= max_images else lambda: None), record["warnings"]

    failed = run_frames(jobs, compute, progress=progress)
    done = {k: v for k, v in frames.items() if k not in failed}
    if not any(r["rows"]["depth_single"]["num_images"] for r in done.values()):
        raise ValueError(
            f"--frames {frames_dir}: nothing was scored ({len(done)} of {len(jobs)} frames read, none with a "
            "masked pixel that has ground truth)"
        )
    report = {**dict(extra_info or {}), "frames_dir": str(frames_dir), "num_frames": len(done),
              "frames_failed": failed, "depth_units_per_metre": depth_scale,
              "source_depth_units_per_metre": source_depth_scale or depth_scale,
              **_frames_summary(list(done.values())), "frames": done}  # fmt: skip
    files.write_json(out / "metrics.json", report)
    return report


def _frames_summary(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What `evaluate_frames` reports over the frames' records (see there)."""
    rows: dict[str, Any] = {}
    for row in FRAME_ROWS:
        acc = MetricAccumulator()
        for r in (r["rows"][row] for r in records if row in r["rows"]):
            acc.update(
                {**{k: np.asarray([r[k]]) for k in REPORTED_KEYS}, "valid": np.asarray([r["num_images"] > 0])}
            )
        if acc.num_images or acc.num_empty:
            rows[row] = acc.result()
    vs_fill = {}
    for row in (r for r in rows if r.startswith("depth")):
        base = "fill" + PRED_MASK if row.endswith(PRED_MASK) else "fill"
        scored = [r["rows"] for r in records if row in r["rows"] and r["rows"][row]["num_images"]]
        vs_fill[row] = float(
            np.mean([s[row]["rmse"] for s in scored]) / np.mean([s[base]["rmse"] for s in scored])
        )
    pixels = {k: sum(r["mask_pixels"][k] for r in records) for k in ("intersection", "union")}
    outside, scored_px = (sum(r["outside_planes"][k] for r in records) for k in ("pixels", "scored_pixels"))
    ratios: dict[str, list[float]] = {}
    kept: dict[str, bool] = {}
    for r in records:
        for row, v in r["network_raw_ratio"].items():
            ratios.setdefault(row, []).extend([v] if v is not None else [])
        for row, v in r["raw_kept"].items():
            kept[row] = kept.get(row, True) and v
    return {
        "rows": rows,
        "mask_iou": pixels["intersection"] / pixels["union"] if pixels["union"] else None,
        "outside_planes": {"pixels": outside, "scored_pixels": scored_px,
                           "fraction": outside / scored_px if scored_px else math.nan},
        "rmse_vs_fill": vs_fill,
        "network_raw_ratio": {row: float(np.median(v)) for row, v in ratios.items() if v},
        "raw_kept": kept,
    }  # fmt: skip


def frames_summary_lines(report: Mapping[str, Any]) -> list[str]:
    """`evaluate_frames`' figures beyond the table and mask IoU, for people."""
    fill = ", ".join(
        f"{row} {x:.2f}x" + (" (of fill@pred_mask)" if row.endswith(PRED_MASK) else "")
        for row, x in report["rmse_vs_fill"].items()
    )
    ratio = ", ".join(f"{row} {x:.3f}" for row, x in report["network_raw_ratio"].items())
    changed = [row for row, ok in report["raw_kept"].items() if not ok]
    lines = [
        f"RMSE against fill on the same pixels: {fill}",
        "network / raw depth off the mask (median where the raw depth is valid; the network's own depth): "
        + ratio,
        "valid raw depth off the mask delivered unchanged: "
        + ("yes, every row" if not changed else f"NO in {', '.join(changed)}"),
    ]
    if report["frames_failed"]:
        lines.append(f"failed frames (not scored): {', '.join(report['frames_failed'])}")
    return lines


__all__ = [
    "DEFAULT_DEPTH_SCALE",
    "FRAME_ROWS",
    "MIN_SWEEP_PARALLAX_PX",
    "OUTPUT_FILES",
    "CameraInputs",
    "Completion",
    "FrameJob",
    "check_inputs",
    "check_work_size",
    "complete",
    "depth_to_png16",
    "evaluate_frames",
    "fit_work_size",
    "frame_folders",
    "frame_pairs",
    "frames_summary_lines",
    "model_sample",
    "predict_frames",
    "read_frame_folder",
    "read_inputs",
    "refuse_out_holding_inputs",
    "run_frames",
    "run_network",
    "score_frame",
    "write_outputs",
]
