"""Final depth refinement (paper §3.2): confidence maps from reference features and `prob_multi`.

A small CNN over `[F0, P_multi]` (planes as channels, at the feature resolution) predicts two logits per
pixel; they are upsampled to full resolution and a softmax across the two gives `conf_multi + conf_single
= 1`; the restored depth is `conf_multi * depth_multi + conf_single * depth_single`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.model.layers import Conv2D, ConvBN, upsample_bilinear


class ConfidenceFusion(nnx.Module):
    """(ref_feat (B,h,w,C), prob_multi (B,D,h,w), scale) -> (conf_multi, conf_single) (B,H,W) float32."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        dt = jnp.dtype(config.dtype)
        c = config.fusion_width
        self.net = nnx.Sequential(
            ConvBN(config.feat_channels + config.num_planes, c, 3, dtype=dt, rngs=rngs),
            ConvBN(c, c, 3, dtype=dt, rngs=rngs),
        )
        self.logits = Conv2D(c, 2, 3, use_bias=True, dtype=dt, rngs=rngs)
        self.dtype = dt

    def __call__(self, ref_feat: jax.Array, prob_multi: jax.Array, scale: int) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate(
            [ref_feat.astype(self.dtype), jnp.moveaxis(prob_multi, 1, -1).astype(self.dtype)], -1
        )
        logits = upsample_bilinear(self.logits(self.net(x)).astype(jnp.float32), scale)
        conf = jax.nn.softmax(logits, axis=-1)
        return conf[..., 0], conf[..., 1]
