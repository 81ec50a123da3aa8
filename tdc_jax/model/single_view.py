"""Single-view depth completion (paper §3.1): a DFNet-style U-Net (TransCG) over RGB + raw depth + mask.

Dense blocks at every scale; the raw depth is fed again into every block at that block's resolution
(TransCG's depth pyramid, nearest-neighbour downsampling so holes stay holes); upsampling by dense
upsampling convolution (sub-pixel, as DFNet's DUC). The head gives one logit per depth plane; the
network turns them into `prob_single` and `depth_single` by softmax and soft-argmin.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.model.layers import ConvBN, SubPixelUp, conv2d, maybe_remat

# ImageNet statistics: the usual input normalisation of DFNet/PSMNet-style encoders.
RGB_MEAN = jnp.array([0.485, 0.456, 0.406], jnp.float32)
RGB_STD = jnp.array([0.229, 0.224, 0.225], jnp.float32)


def normalize_rgb(rgb: jax.Array) -> jax.Array:
    """(..., 3) RGB in [0, 1] -> zero-mean, unit-variance channels."""
    return (rgb - RGB_MEAN) / RGB_STD


def normalize_depth(depth: jax.Array, d_min: float, d_max: float) -> jax.Array:
    """(B, H, W) metres -> (B, H, W, 1): valid depth mapped to [0, 1] over the plane range, holes -> -1."""
    d = jnp.where(depth > 0, (depth - d_min) / (d_max - d_min), -1.0)
    return d[..., None]


class DenseBlock(nnx.Module):
    """DenseNet block: each 3x3 conv-BN-ReLU layer sees the concatenation of all earlier outputs, then a
    1x1 transition back to `out_features`."""

    def __init__(self, in_features: int, out_features: int, layers: int, growth: int, *, dtype: Any, rngs):
        self.layers = nnx.List(
            [ConvBN(in_features + i * growth, growth, 3, dtype=dtype, rngs=rngs) for i in range(layers)]
        )
        self.transition = ConvBN(in_features + layers * growth, out_features, 1, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        for layer in self.layers:
            x = jnp.concatenate([x, layer(x)], axis=-1)
        return self.transition(x)


class SingleViewUNet(nnx.Module):
    """(rgb (B,H,W,3), depth_raw (B,H,W), mask (B,H,W)) -> plane logits (B, H, W, num_planes) float32."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        c, L, k = config.sv_width, config.sv_dense_layers, config.sv_growth
        dt = jnp.dtype(config.dtype)
        self.config = config
        self.stem = ConvBN(5, c, 3, dtype=dt, rngs=rngs)
        # Every dense block gets the depth map at its scale as one extra channel.
        self.enc = nnx.List(
            [DenseBlock(c + 1, c, L, k, dtype=dt, rngs=rngs) for _ in range(config.sv_levels + 1)]
        )
        self.down = nnx.List([ConvBN(c, c, 3, 2, dtype=dt, rngs=rngs) for _ in range(config.sv_levels)])
        self.up = nnx.List([SubPixelUp(c, c, ndim=2, dtype=dt, rngs=rngs) for _ in range(config.sv_levels)])
        self.dec = nnx.List(
            [DenseBlock(2 * c + 1, c, L, k, dtype=dt, rngs=rngs) for _ in range(config.sv_levels)]
        )
        self.head = ConvBN(c, c, 3, dtype=dt, rngs=rngs)
        self.logits = conv2d(c, config.num_planes, 1, use_bias=True, dtype=dt, rngs=rngs)

    def __call__(self, rgb: jax.Array, depth_raw: jax.Array, mask: jax.Array) -> jax.Array:
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        depth_n = normalize_depth(depth_raw, cfg.depth_min, cfg.depth_max)
        x = jnp.concatenate([normalize_rgb(rgb), depth_n, mask[..., None].astype(jnp.float32)], -1).astype(dt)
        # Depth pyramid: nearest-neighbour subsampling keeps holes as holes (DFNet).
        pyramid = [depth_n[:, :: 2**i, :: 2**i].astype(dt) for i in range(cfg.sv_levels + 1)]
        block = maybe_remat(lambda m, h: m(h), cfg.remat)

        x = self.stem(x)
        skips = []
        for i in range(cfg.sv_levels + 1):
            if i > 0:
                x = self.down[i - 1](x)
            x = block(self.enc[i], jnp.concatenate([x, pyramid[i]], -1))
            skips.append(x)
        for j, i in enumerate(range(cfg.sv_levels - 1, -1, -1)):
            skip = skips[i]
            x = self.up[j](x, skip.shape[1:3])
            x = block(self.dec[j], jnp.concatenate([x, skip, pyramid[i]], -1))
        return self.logits(self.head(x)).astype(jnp.float32)
