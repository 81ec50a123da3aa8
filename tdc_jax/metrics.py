"""Depth-completion metrics with TransCG's definitions (docs/design.md), which the paper reports.

Per image, over m = mask & (gt > 0):
    rmse = sqrt(Σ m (pred - gt)² / Σ m)          metres
    mae  = Σ m |pred - gt| / Σ m                   metres
    rel  = Σ m |pred - gt| / gt / Σ m              fraction
    delta_t = 100 · Σ m [max(pred/gt, gt/pred) < t] / Σ m   percent, strict <, t in {1.05, 1.10, 1.25}
and ours beside TransCG's six (METRIC_KEYS), since a network can be biased toward or away from the camera:
    bias = Σ m (pred - gt) / Σ m                   metres, signed: negative = too near
then averaged over images. Images whose m is empty are left out of the average and counted.

`per_image_metrics` is pure jnp (jit it with the forward pass); `depth_metrics` and `MetricAccumulator`
average on the host, in float64, over one batch or many.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

DELTA_THRESHOLDS: tuple[float, ...] = (1.05, 1.10, 1.25)
METRIC_KEYS: tuple[str, ...] = ("rmse", "rel", "mae") + tuple(f"delta_{t:.2f}" for t in DELTA_THRESHOLDS)
REPORTED_KEYS: tuple[str, ...] = (*METRIC_KEYS, "bias")  # TransCG's six and the signed mean error


def _batched(x: jnp.ndarray, name: str) -> jnp.ndarray:
    x = jnp.asarray(x)
    if x.ndim == 2:
        return x[None]
    if x.ndim != 3:
        raise ValueError(f"{name} must be (H, W) or (B, H, W), got shape {x.shape}")
    return x


def per_image_metrics(pred: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """Metrics of each image.

    pred, gt: (B, H, W) or (H, W) depth in metres (gt 0 = invalid); mask: same shape, bool (the
    transparent-object mask). Returns {key: (B,) float32 for key in REPORTED_KEYS, "valid": (B,) bool}
    where valid = the image has at least one scored pixel; metrics of invalid images are NaN (undefined,
    and loud if someone averages them by mistake). Pure and jittable.
    """
    pred = _batched(pred, "pred").astype(jnp.float32)
    gt = _batched(gt, "gt").astype(jnp.float32)
    mask = _batched(mask, "mask").astype(bool)
    if not (pred.shape == gt.shape == mask.shape):
        raise ValueError(f"pred {pred.shape}, gt {gt.shape} and mask {mask.shape} must have the same shape")

    m = mask & (gt > 0)
    mf = m.astype(jnp.float32)
    n = mf.sum(axis=(1, 2))
    valid = n > 0
    denom = jnp.where(valid, n, 1.0)
    safe_gt = jnp.where(m, gt, 1.0)  # keeps / gt finite off the scored pixels

    err = jnp.where(m, pred - gt, 0.0)
    abs_err = jnp.abs(err)
    out = {
        "rmse": jnp.sqrt((err**2).sum(axis=(1, 2)) / denom),
        "mae": abs_err.sum(axis=(1, 2)) / denom,
        "rel": (abs_err / safe_gt).sum(axis=(1, 2)) / denom,
        "bias": err.sum(axis=(1, 2)) / denom,
    }
    # A non-positive prediction has no meaningful ratio: count it as outside every threshold (otherwise a
    # negative pred/gt would pass "< t").
    safe_pred = jnp.where(pred > 0, pred, 1.0)
    ratio = jnp.where(pred > 0, jnp.maximum(safe_pred / safe_gt, safe_gt / safe_pred), jnp.inf)
    for t in DELTA_THRESHOLDS:
        hit = (m & (ratio < t)).astype(jnp.float32)
        out[f"delta_{t:.2f}"] = 100.0 * hit.sum(axis=(1, 2)) / denom

    nan = jnp.float32(jnp.nan)
    result = {k: jnp.where(valid, out[k], nan) for k in REPORTED_KEYS}
    result["valid"] = valid
    return result


class MetricAccumulator:
    """Averages per-image metrics over many batches on the host (float64 sums).

    acc = MetricAccumulator(); acc.update(per_image_metrics(...)) per batch; acc.result() ->
    {key: mean over non-empty images, "num_images": images averaged, "num_empty": images left out}.
    """

    def __init__(self) -> None:
        self._sums = {k: 0.0 for k in REPORTED_KEYS}
        self.num_images = 0
        self.num_empty = 0

    def update(self, per_image: Mapping[str, np.ndarray]) -> None:
        """Add one batch of `per_image_metrics` output (jax or numpy arrays of shape (B,))."""
        valid = np.asarray(per_image["valid"], dtype=bool).reshape(-1)
        for k in REPORTED_KEYS:
            v = np.asarray(per_image[k], dtype=np.float64).reshape(-1)
            if v.shape != valid.shape:
                raise ValueError(f"metric {k!r} has shape {v.shape}, expected {valid.shape} like 'valid'")
            self._sums[k] += float(v[valid].sum())
        self.num_images += int(valid.sum())
        self.num_empty += int((~valid).sum())

    def result(self) -> dict[str, float | int]:
        """Means over the non-empty images seen so far (NaN when there were none) and the two counts."""
        n = self.num_images
        out: dict[str, float | int] = {k: (self._sums[k] / n if n else math.nan) for k in REPORTED_KEYS}
        out["num_images"] = self.num_images
        out["num_empty"] = self.num_empty
        return out


def depth_metrics(pred: jnp.ndarray, gt: jnp.ndarray, mask: jnp.ndarray) -> dict[str, float | int]:
    """TransCG's metrics of one batch: per image, then averaged over the images with a non-empty mask.

    pred, gt, mask: (B, H, W) or (H, W). Returns {rmse, rel, mae, delta_1.05, delta_1.10, delta_1.25, bias}
    as Python floats (NaN when every image is empty), plus "num_images" (images averaged) and
    "num_empty" (images left out because mask & (gt > 0) was empty).
    """
    acc = MetricAccumulator()
    acc.update(per_image_metrics(pred, gt, mask))
    return acc.result()


__all__ = [
    "DELTA_THRESHOLDS",
    "METRIC_KEYS",
    "REPORTED_KEYS",
    "MetricAccumulator",
    "depth_metrics",
    "per_image_metrics",
]
