"""The grain input pipeline: source -> process shard -> seeded shuffle -> epochs -> augmentation -> batches.

    ds = make_dataset(TransCG(root), batch_size=4, seed=0, augment=True, flip_prob=0.5)
    it = iter(ds)            # grain DatasetIterator: it.get_state() / it.set_state(state), and
    batch = next(it)         # grain.checkpoint.CheckpointSave(it) / CheckpointRestore(it) under Orbax
    jax_batch = {k: batch[k] for k in ARRAY_KEYS}

Batches are dicts of numpy arrays with a leading batch axis in the layout of `tdc_jax.data.schema`
(sample_id becomes an array of str).
Everything here is numpy: worker processes (num_workers > 0) receive the pipeline by pickling.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import cv2
import grain
import numpy as np

from tdc_jax.data import io


def process_shard(shard_by_process: bool) -> tuple[int, int]:
    """(index, count) of this process's shard: grain's ShardByJaxProcess (JAX's process index and count;
    call it after jax.distributed.initialize in a multi-process job), or (0, 1) when not sharding."""
    if not shard_by_process:
        return 0, 1
    opts = grain.sharding.ShardByJaxProcess(drop_remainder=True)
    return int(opts.shard_index), int(opts.shard_count)


class Augment(grain.transforms.RandomMap):
    """Random photometric jitter of every view's RGB (if `photometric`), a random crop (if `crop_size`), a
    consistent horizontal flip (with probability `flip_prob`), and the options below (all off by default).

    Photometric (each view independently, as two cameras differ): brightness x U(0.75, 1.25), contrast
    x U(0.75, 1.25) about the image mean, saturation x U(0.7, 1.3); with probability 0.3 a Gaussian blur
    (sigma U(0.3, 1.2) px: focus and motion); additive Gaussian noise sigma U(0, 0.02); result clipped to
    [0, 1]. Depth, mask and geometry are untouched.

    Crop (W, H) <= the sample's size: one random window, the same for every view, at the native scale
    (no resampling): each K's principal point moves by the window's corner, so the plane sweep stays
    exact (a source pixel outside its window is simply not seen). Random crops teach a fully
    convolutional network positions and image borders it would otherwise see in one place only.

    Flip (probability `flip_prob`): every image and map is mirrored left-right together with the geometry:
    cx' = W - 1 - cx in every K, and T_src_ref' = F T F with F = diag(-1, 1, 1, 1) (the mirrored world), so
    plane-sweep correspondences stay exact.

    Invalid border (probability `border_prob`, after the flip): the reference's raw depth is zeroed in a
    left band U(2%, 12%) of the width wide (on the right instead with probability `border_right_prob`),
    and each other side, with probability 0.5, in a band of up to 3% of its length. Real sensors leave
    such bands: a D435's depth aligned to its left imager has no stereo match on the left, as wide as the
    disparity at the scene's depth (fx B / z: 7% of the width at 0.5 m), and Kinect frames have invalid
    margins (the Kinect frame we look at: 6% of the width on the right). Our sensor model has none, and a
    network trained without them marks them as glass. Ground truth and mask stay: the band hides depth,
    not objects.

    ClearGrasp's colour augmentation (`rgb_augment`, for the mask head, which called opaque dark and
    glossy things glass: issue 34), after the jitter: with probability 0.3 a hue rotation U(-180, 180)
    degrees about the grey axis, and with probability 0.2 a blend U(0, 1) of the way to grey, both the same
    in every view (the stereo match still sees one scene); with probability 0.2 coarse dropout of the
    reference: an n x n grid (n U{4..16}) whose cells each go, with probability 0.02, black or (half the
    samples) one random colour each.

    Depth dropout (probability `depth_dropout_prob`): the same grid, cells with probability 0.05, zeroed
    in the reference's raw depth: holes on opaque things that are not glass. Ground truth and mask stay.

    Depth scale (`depth_scale_range` (lo, hi)): the whole scene scaled about the reference camera by s,
    log-uniform in [lo, hi]: raw and ground-truth depth and the translation of every T_src_ref times s,
    intrinsics unchanged, so every plane-sweep correspondence stays where it was; raw depth that leaves
    `depth_range` is zeroed, as the readers do. The renders' objects come in a few sizes at a few
    distances; scaled scenes keep the network from reading depth off an object's size in the image.
    """

    def __init__(
        self,
        photometric: bool = True,
        flip_prob: float = 0.0,
        crop_size: tuple[int, int] | None = None,
        border_prob: float = 0.0,
        *,
        border_right_prob: float = 0.0,
        rgb_augment: bool = False,
        depth_dropout_prob: float = 0.0,
        depth_scale_range: tuple[float, float] | None = None,
        depth_range: tuple[float, float] | None = None,
    ):
        probs = (
            ("flip_prob", flip_prob),
            ("border_prob", border_prob),
            ("border_right_prob", border_right_prob),
            ("depth_dropout_prob", depth_dropout_prob),
        )
        for name, p in probs:
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        if depth_scale_range is not None:
            if not 0.0 < depth_scale_range[0] <= depth_scale_range[1]:
                raise ValueError(
                    f"depth_scale_range must be (lo, hi) with 0 < lo <= hi, got {depth_scale_range}"
                )
            if depth_range is None:
                raise ValueError("depth_scale_range needs depth_range: scaled raw depth outside it is zeroed")
        self.photometric = bool(photometric)
        self.flip_prob = float(flip_prob)
        self.border_prob = float(border_prob)
        self.border_right_prob = float(border_right_prob)
        self.crop_size = None if crop_size is None else (int(crop_size[0]), int(crop_size[1]))
        self.rgb_augment = bool(rgb_augment)
        self.depth_dropout_prob = float(depth_dropout_prob)
        self.depth_scale_range = None if depth_scale_range is None else tuple(map(float, depth_scale_range))
        self.depth_range = None if depth_range is None else tuple(map(float, depth_range))

    @property
    def changes_samples(self) -> bool:
        """Whether any augmentation is on (else the pipeline leaves the map out)."""
        return (
            self.photometric
            or self.flip_prob > 0
            or self.crop_size is not None
            or self.border_prob > 0
            or self.rgb_augment
            or self.depth_dropout_prob > 0
            or self.depth_scale_range is not None
        )

    @staticmethod
    def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        img = img * rng.uniform(0.75, 1.25)
        mean = img.mean()
        img = (img - mean) * rng.uniform(0.75, 1.25) + mean
        img = saturate(img, rng.uniform(0.7, 1.3))
        if rng.random() < 0.3:
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.3, 1.2))
        img = img + rng.normal(0.0, rng.uniform(0.0, 0.02), img.shape)
        return np.clip(img, 0.0, 1.0).astype(np.float32)

    def random_map(self, element: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        out = dict(element)
        if self.crop_size is not None:
            out = crop_sample(out, self.crop_size, rng)
        if self.photometric:
            out["rgb_ref"] = self._jitter(out["rgb_ref"], rng)
            out["rgb_src"] = np.stack([self._jitter(v, rng) for v in out["rgb_src"]])
        if self.rgb_augment:
            out = recolour(out, rng)
            if rng.random() < DROPOUT_PROB:
                out["rgb_ref"] = rgb_dropout(out["rgb_ref"], rng)
        if self.flip_prob > 0 and rng.random() < self.flip_prob:
            out = flip_sample(out)
        if self.border_prob > 0 and rng.random() < self.border_prob:
            out["depth_raw"] = invalid_border(out["depth_raw"], rng, self.border_right_prob)
        if self.depth_dropout_prob > 0 and rng.random() < self.depth_dropout_prob:
            cell, drawn = coarse_cells(out["depth_raw"].shape, DEPTH_CELL_PROB, rng)
            out["depth_raw"] = np.where(drawn[cell], 0.0, out["depth_raw"]).astype(np.float32)
        if self.depth_scale_range is not None:
            lo, hi = np.log(self.depth_scale_range)
            out = scale_depth(out, float(np.exp(rng.uniform(lo, hi))), self.depth_range)
        return out


HUE_PROB, GRAY_PROB, DROPOUT_PROB = 0.3, 0.2, 0.2  # ClearGrasp's augmentation, as `Augment` states it
RGB_CELL_PROB, DEPTH_CELL_PROB = 0.02, 0.05


def saturate(img: np.ndarray, factor: float) -> np.ndarray:
    """(..., 3) colours scaled away from (factor > 1) or towards (< 1; 0 = grey) their per-pixel grey."""
    gray = img.mean(axis=-1, keepdims=True)
    return (img - gray) * factor + gray


def hue_rotation(angle: float) -> np.ndarray:
    """(3, 3) rotation of RGB by `angle` radians about the grey axis (1, 1, 1): grey stays grey, and so
    does every pixel's mean over R, G, B (Rodrigues' formula)."""
    a = np.full(3, 1 / np.sqrt(3))
    cross = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.cos(angle) * np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * np.outer(a, a)


def recolour(sample: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """A hue rotation and a blend to grey, each drawn or not (`Augment`), the same for every view."""
    rotation = hue_rotation(rng.uniform(-np.pi, np.pi)) if rng.random() < HUE_PROB else None
    grey = rng.uniform(0.0, 1.0) if rng.random() < GRAY_PROB else 0.0
    if rotation is None and grey == 0.0:
        return sample
    out = dict(sample)
    for k in ("rgb_ref", "rgb_src"):
        img = sample[k] if rotation is None else sample[k] @ rotation.T.astype(np.float32)
        out[k] = np.clip(saturate(img, 1.0 - grey), 0.0, 1.0).astype(np.float32)
    return out


def coarse_cells(
    shape: tuple[int, int], cell_prob: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A random n x n grid (n U{4..16}) over (H, W): (each pixel's cell, (H, W) int in 0 .. n*n - 1,
    and which cells are drawn, (n*n,) bool, each with probability `cell_prob`)."""
    h, w = shape
    n = int(rng.integers(4, 17))
    cell = (np.arange(h) * n // h)[:, None] * n + (np.arange(w) * n // w)[None, :]
    return cell, rng.random(n * n) < cell_prob


def rgb_dropout(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) with coarse cells (`Augment`) black or, half the time, one random colour each."""
    cell, drawn = coarse_cells(rgb.shape[:2], RGB_CELL_PROB, rng)
    colours = rng.random((drawn.size, 3)) * (rng.random() < 0.5)
    return np.where(drawn[cell][..., None], colours[cell], rgb).astype(np.float32)


def scale_depth(sample: dict[str, Any], scale: float, depth_range: tuple[float, float]) -> dict[str, Any]:
    """The scene scaled about the reference camera by `scale` (`Augment`): depths and translations times
    `scale`, intrinsics unchanged; raw depth outside `depth_range` zeroed."""
    out = dict(sample)
    out["depth_raw"] = io.clip_depth_range(sample["depth_raw"] * np.float32(scale), *depth_range)
    out["depth_gt"] = (sample["depth_gt"] * np.float32(scale)).astype(np.float32)
    out["T_src_ref"] = sample["T_src_ref"].copy()
    out["T_src_ref"][:, :3, 3] *= scale
    return out


def invalid_border(depth_raw: np.ndarray, rng: np.random.Generator, right_prob: float = 0.0) -> np.ndarray:
    """A copy of (H, W) `depth_raw` with a sensor's invalid image border, its wide band on the right with
    probability `right_prob`: see `Augment`."""
    h, w = depth_raw.shape
    # Drawn only where asked for, so that the recipes without it see the same bands as before.
    mirrored = right_prob > 0 and rng.random() < right_prob  # the bands drawn on the mirrored map
    out = np.ascontiguousarray(depth_raw[:, ::-1]) if mirrored else depth_raw.copy()
    out[:, : max(1, round(rng.uniform(0.02, 0.12) * w))] = 0.0
    for length, window in ((h, lambda b: np.s_[:b]), (h, lambda b: np.s_[-b:]), (w, lambda b: np.s_[:, -b:])):
        if rng.random() < 0.5:  # top, bottom, right
            out[window(int(rng.integers(1, max(2, round(0.03 * length) + 1))))] = 0.0
    return np.ascontiguousarray(out[:, ::-1]) if mirrored else out


def crop_sample(
    sample: dict[str, Any], crop_size: tuple[int, int], rng: np.random.Generator
) -> dict[str, Any]:
    """The same random (W, H) window of every view of a sample, intrinsics moved to match."""
    h, w = sample["rgb_ref"].shape[:2]
    cw, ch = crop_size
    if cw > w or ch > h or sample["rgb_src"].shape[1:3] != (h, w):
        raise ValueError(
            f"crop {cw}x{ch} needs reference and source views of at least that size, got {w}x{h} and "
            f"{sample['rgb_src'].shape[2]}x{sample['rgb_src'].shape[1]}"
        )
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    out = dict(sample)
    for k in ("rgb_ref", "depth_raw", "depth_gt", "mask"):
        out[k] = np.ascontiguousarray(sample[k][y0 : y0 + ch, x0 : x0 + cw])
    out["rgb_src"] = np.ascontiguousarray(sample["rgb_src"][:, y0 : y0 + ch, x0 : x0 + cw])
    shift = np.array([x0, y0], dtype=sample["K_ref"].dtype)
    out["K_ref"], out["K_src"] = sample["K_ref"].copy(), sample["K_src"].copy()
    out["K_ref"][:2, 2] -= shift
    out["K_src"][:, :2, 2] -= shift
    return out


def flip_sample(sample: dict[str, Any]) -> dict[str, Any]:
    """Mirror a sample left-right, transforming intrinsics and poses so the geometry stays consistent."""
    out = dict(sample)
    w = sample["rgb_ref"].shape[1]
    for k in ("rgb_ref", "depth_raw", "depth_gt", "mask"):
        out[k] = np.ascontiguousarray(sample[k][:, ::-1])
    out["rgb_src"] = np.ascontiguousarray(sample["rgb_src"][:, :, ::-1])
    w_src = sample["rgb_src"].shape[2]
    K_ref, K_src = sample["K_ref"].copy(), sample["K_src"].copy()
    K_ref[0, 2] = w - 1 - K_ref[0, 2]
    K_src[:, 0, 2] = w_src - 1 - K_src[:, 0, 2]
    out["K_ref"], out["K_src"] = K_ref, K_src
    F = np.diag([-1.0, 1.0, 1.0, 1.0]).astype(sample["T_src_ref"].dtype)
    out["T_src_ref"] = F @ sample["T_src_ref"] @ F
    return out


def _collate(samples: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


def make_dataset(
    source: Any,
    *,
    batch_size: int,
    seed: int,
    shuffle: bool = True,
    augment: bool = False,
    num_epochs: int | None = None,
    drop_remainder: bool = True,
    shard_by_process: bool = True,
    num_workers: int = 0,
    flip_prob: float = 0.0,
    crop_size: tuple[int, int] | None = None,
    border_prob: float = 0.0,
    border_right_prob: float = 0.0,
    rgb_augment: bool = False,
    depth_dropout_prob: float = 0.0,
    depth_scale_range: tuple[float, float] | None = None,
    depth_range: tuple[float, float] | None = None,
    read_threads: int | None = None,
) -> grain.IterDataset:
    """Batched grain IterDataset over a random-access `source` (len + getitem of sample dicts).

    Args:
        source: e.g. TransCG(...), ClearPose(...).
        batch_size: samples per batch on this process.
        seed: shuffle order (reshuffled every epoch) and augmentation draws.
        shuffle: False for evaluation (source order).
        augment: photometric jitter of the RGB (see Augment).
        flip_prob: probability of a left-right flip with intrinsics and poses transformed to match.
        crop_size: (W, H) of a random window of every sample (intrinsics moved to match; see Augment).
        border_prob: probability of a sensor's invalid image border in the raw depth (see Augment).
        border_right_prob: probability that its wide band is on the right, not the left (see Augment).
        rgb_augment: ClearGrasp's colour augmentation (hue, grey, coarse dropout; see Augment).
        depth_dropout_prob: probability of coarse dropout of the raw depth (see Augment).
        depth_scale_range: (lo, hi) of a random scale of the whole scene about the camera (see Augment);
          needs depth_range, the model's plane range (metres), outside which scaled raw depth is zeroed.
        num_epochs: passes over the data; None = repeat forever (training).
        drop_remainder: drop a last partial batch (keep it for evaluation).
        shard_by_process: each JAX process reads a disjoint equal-size slice (grain ShardByJaxProcess).
        num_workers: > 0 decodes in that many worker processes (mp_prefetch); 0 = threads in-process.
        read_threads: decoding threads of the in-process reader (default min(4, cpu count)).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if len(source) == 0:
        raise ValueError(f"the data source {source!r} has no samples")
    ds = grain.MapDataset.source(source)
    index, count = process_shard(shard_by_process)
    if count > 1:
        ds = ds[: len(ds) // count * count][index::count]  # equal shards: every process runs the same steps
    if shuffle:
        ds = ds.shuffle(seed=seed)
    if num_epochs != 1:
        ds = ds.repeat(num_epochs)
    augmentation = Augment(
        augment,
        flip_prob,
        crop_size,
        border_prob,
        border_right_prob=border_right_prob,
        rgb_augment=rgb_augment,
        depth_dropout_prob=depth_dropout_prob,
        depth_scale_range=depth_scale_range,
        depth_range=depth_range,
    )
    if augmentation.changes_samples:
        ds = ds.random_map(augmentation, seed=seed + 1)
    threads = read_threads or min(4, os.cpu_count() or 1)
    # A small prefetch buffer: grain's default of 500 samples would hold gigabytes of 640x480 views.
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(8, 2 * batch_size))
    )
    it = it.batch(batch_size, drop_remainder=drop_remainder, batch_fn=_collate)
    if num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return it
