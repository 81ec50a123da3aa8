"""Transparent-mask head (not in the paper): lets the network run without a given mask.

Input: the reference view's shared SPP features (1/4 resolution) and two raw-depth cues at that
resolution, the fraction of valid raw depth in each 4x4 cell and the cell's mean normalised depth (holes
at -1): depth sensors miss or misplace transparent surfaces, so holes are a strong cue. It never sees the
mask, so it can feed the single-view branch. Two 3x3 conv-BN-ReLU layers and a 1x1 conv give one logit
per feature pixel, bilinearly upsampled to full resolution: a few tenths of a percent of the forward.

With `ModelConfig.mask_rgb` (every preset; not in checkpoints made before it) the head also sees the
full-resolution RGB and raw-depth cues: the coarse path ends in `FULL_RES_WIDTH` channels instead of a
logit, upsampled and joined with two full-resolution 3x3 convs over [RGB, valid, normalised depth], and a
3x3 conv and a 1x1 conv give the logit per pixel. A 4x4 cell straddles the outline of a thin neck or a
stem; the full-resolution path places the edge (5.4% of the `small` network's forward FLOPs at 128x96,
against 0.7% for the 1/4 path alone: `tests/test_model.py`).

With `ModelConfig.mask_depth_cues` False the head sees no depth at all, at either resolution: the image
alone decides, as in ClearGrasp's mask network.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.model.layers import Conv2D, ConvBN, avg_pool_factor, upsample_bilinear
from tdc_jax.model.single_view import normalize_depth

DEPTH_CUES = 2  # valid fraction, mean normalised depth
FULL_RES_WIDTH = 8


class MaskHead(nnx.Module):
    """(ref_feat (B,h,w,C), depth_raw (B,H,W) metres, scale = H / h) -> mask logits (B,H,W) float32."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        dt = jnp.dtype(config.dtype)
        c = config.feat_channels
        cues = DEPTH_CUES if config.mask_depth_cues else 0
        self.net = nnx.Sequential(
            ConvBN(c + cues, c, 3, dtype=dt, rngs=rngs),
            ConvBN(c, c, 3, dtype=dt, rngs=rngs),
        )
        self.config = config
        if not config.mask_rgb:
            self.logits = Conv2D(c, 1, 1, use_bias=True, dtype=dt, rngs=rngs)
            return
        w = FULL_RES_WIDTH
        self.coarse = ConvBN(c, w, 1, dtype=dt, rngs=rngs)
        self.fine = nnx.Sequential(
            ConvBN(3 + cues, w, 3, dtype=dt, rngs=rngs), ConvBN(w, w, 3, dtype=dt, rngs=rngs)
        )
        self.joint = ConvBN(2 * w, w, 3, dtype=dt, rngs=rngs)
        self.logits = Conv2D(w, 1, 1, use_bias=True, dtype=dt, rngs=rngs)

    def __call__(self, ref_feat: jax.Array, depth_raw: jax.Array, scale: int, rgb: jax.Array) -> jax.Array:
        """rgb: the reference image (B, H, W, 3) in [0, 1] (used with `mask_rgb`)."""
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        cues_full = []
        if cfg.mask_depth_cues:
            valid = (depth_raw > 0).astype(jnp.float32)[..., None]
            cues_full = [valid, normalize_depth(depth_raw, cfg.depth_min, cfg.depth_max)]
        cues = [avg_pool_factor(cue, scale).astype(dt) for cue in cues_full]
        x = jnp.concatenate([ref_feat.astype(dt), *cues], axis=-1)
        if not cfg.mask_rgb:
            logits = self.logits(self.net(x)).astype(jnp.float32)
            return upsample_bilinear(logits, scale)[..., 0]
        coarse = upsample_bilinear(self.coarse(self.net(x)), scale)
        fine = self.fine(jnp.concatenate([rgb, *cues_full], axis=-1).astype(dt))
        y = self.joint(jnp.concatenate([coarse.astype(dt), fine], axis=-1))
        return self.logits(y).astype(jnp.float32)[..., 0]
