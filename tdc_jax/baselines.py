"""Trivial depth-completion baselines: what anyone gets without a network, scored beside it.

`nearest_fill` is the `fill` row of every evaluation table: the raw depth with the transparent region and
the raw holes filled from the nearest valid raw pixel outside the mask. The network's worth is how far
it beats this.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def nearest_fill(depth_raw: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) or (B, H, W) raw depth (metres, 0 = hole) and transparent mask -> filled depth, same shape.

    Every pixel inside `mask`, and every raw hole, takes the depth of the nearest (Euclidean) pixel that
    has valid raw depth and lies outside the mask. An image with no such pixel stays all zero.
    """
    depth_raw = np.asarray(depth_raw, np.float32)
    mask = np.asarray(mask, bool)
    if depth_raw.shape != mask.shape or depth_raw.ndim not in (2, 3):
        raise ValueError(
            f"depth_raw {depth_raw.shape} and mask {mask.shape} must both be (H, W) or (B, H, W)"
        )
    if depth_raw.ndim == 3:
        return np.stack([nearest_fill(d, m) for d, m in zip(depth_raw, mask, strict=True)])
    trusted = (depth_raw > 0) & ~mask
    if not trusted.any():
        return np.zeros_like(depth_raw)
    # Indices of the nearest trusted pixel for every pixel (trusted pixels map to themselves).
    _, (iy, ix) = ndimage.distance_transform_edt(~trusted, return_indices=True)
    return depth_raw[iy, ix]


__all__ = ["nearest_fill"]
