"""A synthetic batch in the network's input layout, for tests, benchmarks and trying the model out."""

from __future__ import annotations

import numpy as np


def example_batch(
    batch_size: int, num_views: int, image_size: tuple[int, int], seed: int = 0
) -> dict[str, np.ndarray]:
    """A slanted plane seen from `num_views` sources shifted sideways, with holes in the raw depth.

    `image_size` is `(W, H)`. The keys and shapes are the sample layout of `tdc_jax.data.schema` with a batch
    axis: `rgb_ref (B, H, W, 3)`, `rgb_src (B, V, H, W, 3)`, `depth_raw`/`depth_gt (B, H, W)` metres,
    `mask (B, H, W)` (the central quarter, where 70% of the raw depth is missing), `K_ref (B, 3, 3)`,
    `K_src (B, V, 3, 3)`, `T_src_ref (B, V, 4, 4)` (source v is 0.05 (v + 1) m to the side). The colours
    are uniform noise, so the images do not match the geometry: it exercises shapes and gradients, not
    accuracy.
    """
    w, h = image_size
    b, v = batch_size, num_views
    rng = np.random.default_rng(seed)
    K = np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1]], np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (b, v, 1, 1))
    T[..., 0, 3] = -0.05 * (1 + np.arange(v))
    gt = np.broadcast_to(np.linspace(0.5, 1.2, w, dtype=np.float32), (b, h, w)).copy()
    mask = np.zeros((b, h, w), bool)
    mask[:, h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = True
    raw = np.where(mask & (rng.random((b, h, w)) < 0.7), 0.0, gt).astype(np.float32)
    return {
        "rgb_ref": rng.random((b, h, w, 3), dtype=np.float32),
        "rgb_src": rng.random((b, v, h, w, 3), dtype=np.float32),
        "depth_raw": raw,
        "depth_gt": gt,
        "mask": mask,
        "K_ref": np.tile(K, (b, 1, 1)),
        "K_src": np.tile(K, (b, v, 1, 1)),
        "T_src_ref": T,
    }
