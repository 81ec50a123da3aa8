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


def process_shard(shard_by_process: bool) -> tuple[int, int]:
    """(index, count) of this process's shard: grain's ShardByJaxProcess (JAX's process index and count;
    call it after jax.distributed.initialize in a multi-process job), or (0, 1) when not sharding."""
    if not shard_by_process:
        return 0, 1
    opts = grain.sharding.ShardByJaxProcess(drop_remainder=True)
    return int(opts.shard_index), int(opts.shard_count)


class Augment(grain.transforms.RandomMap):
    """Random photometric jitter of every view's RGB (if `photometric`), a random crop (if `crop_size`) and
    a consistent horizontal flip (with probability `flip_prob`).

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
    left band U(2%, 12%) of the width wide, and each other side, with probability 0.5, in a band of up to
    3% of its length. Real sensors leave such bands: a D435's depth aligned to its left imager has no
    stereo match on the left, as wide as the disparity at the scene's depth (fx B / z: 7% of the width at
    0.5 m), and Kinect frames have invalid margins. Our sensor model has none, and a network trained
    without them marks them as glass. Ground truth and mask stay: the band hides depth, not objects.
    """

    def __init__(
        self,
        photometric: bool = True,
        flip_prob: float = 0.0,
        crop_size: tuple[int, int] | None = None,
        border_prob: float = 0.0,
    ):
        for name, p in (("flip_prob", flip_prob), ("border_prob", border_prob)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        self.photometric = bool(photometric)
        self.flip_prob = float(flip_prob)
        self.border_prob = float(border_prob)
        self.crop_size = None if crop_size is None else (int(crop_size[0]), int(crop_size[1]))

    @staticmethod
    def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        img = img * rng.uniform(0.75, 1.25)
        mean = img.mean()
        img = (img - mean) * rng.uniform(0.75, 1.25) + mean
        gray = img.mean(axis=-1, keepdims=True)
        img = (img - gray) * rng.uniform(0.7, 1.3) + gray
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
        if self.flip_prob > 0 and rng.random() < self.flip_prob:
            out = flip_sample(out)
        if self.border_prob > 0 and rng.random() < self.border_prob:
            out["depth_raw"] = invalid_border(out["depth_raw"], rng)
        return out


def invalid_border(depth_raw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A copy of (H, W) `depth_raw` with a sensor's invalid image border: see `Augment`."""
    h, w = depth_raw.shape
    out = depth_raw.copy()
    out[:, : max(1, round(rng.uniform(0.02, 0.12) * w))] = 0.0
    for length, window in ((h, lambda b: np.s_[:b]), (h, lambda b: np.s_[-b:]), (w, lambda b: np.s_[:, -b:])):
        if rng.random() < 0.5:  # top, bottom, right
            out[window(int(rng.integers(1, max(2, round(0.03 * length) + 1))))] = 0.0
    return out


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
    if augment or flip_prob > 0 or crop_size is not None or border_prob > 0:
        ds = ds.random_map(Augment(augment, flip_prob, crop_size, border_prob), seed=seed + 1)
    threads = read_threads or min(4, os.cpu_count() or 1)
    # A small prefetch buffer: grain's default of 500 samples would hold gigabytes of 640x480 views.
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(8, 2 * batch_size))
    )
    it = it.batch(batch_size, drop_remainder=drop_remainder, batch_fn=_collate)
    if num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return it
