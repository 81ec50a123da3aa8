"""Transparent-mask head (not in the paper): lets the network run without a given mask.

Input: the reference view's shared SPP features (1/4 resolution) and two raw-depth cues at that
resolution, the fraction of valid raw depth in each 4x4 cell and the cell's mean normalised depth (holes
at -1): depth sensors miss or misplace transparent surfaces, so holes are a strong cue. It never sees the
mask, so it can feed the single-view branch. Two 3x3 conv-BN-ReLU layers and a 1x1 conv give one logit
per feature pixel, bilinearly upsampled to full resolution: a few tenths of a percent of the forward.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.model.layers import Conv2D, ConvBN, avg_pool_factor, upsample_bilinear
from tdc_jax.model.single_view import normalize_depth

DEPTH_CUES = 2  # valid fraction, mean normalised depth


class MaskHead(nnx.Module):
    """(ref_feat (B,h,w,C), depth_raw (B,H,W) metres, scale = H / h) -> mask logits (B,H,W) float32."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        dt = jnp.dtype(config.dtype)
        c = config.feat_channels
        self.net = nnx.Sequential(
            ConvBN(c + DEPTH_CUES, c, 3, dtype=dt, rngs=rngs),
            ConvBN(c, c, 3, dtype=dt, rngs=rngs),
        )
        self.logits = Conv2D(c, 1, 1, use_bias=True, dtype=dt, rngs=rngs)
        self.config = config

    def __call__(self, ref_feat: jax.Array, depth_raw: jax.Array, scale: int) -> jax.Array:
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        valid = avg_pool_factor((depth_raw > 0).astype(jnp.float32)[..., None], scale)
        depth = avg_pool_factor(normalize_depth(depth_raw, cfg.depth_min, cfg.depth_max), scale)
        x = jnp.concatenate([ref_feat.astype(dt), valid.astype(dt), depth.astype(dt)], axis=-1)
        logits = self.logits(self.net(x)).astype(jnp.float32)
        return upsample_bilinear(logits, scale)[..., 0]
