"""Shared-weight SPP feature extractor (paper §3.1, PSMNet style): (B, H, W, 3) -> (B, H/4, W/4, C).

PSMNet's layout: three 3x3 convs (the first with stride 2), four residual stages (the second with
stride 2, the fourth dilated), then spatial pyramid pooling (average pools of several window sizes, a 1x1
conv each, upsampled back) concatenated with the stage-2 and stage-4 outputs and fused by two convs.

Grid: the first conv ("SAME", stride 2) centres half-resolution pixel i on input pixel 2i + 1, and the
strided residual stage (symmetric padding) centres feature pixel j on half-resolution pixel 2j, so feature
pixel j sits on input pixel 4j + 1 (tests/test_layers.py). The intrinsics, the pooling of the injected
probabilities and the upsampling use the pixel-centre convention, 4j + 1.5: 0.5 input px away. All-"SAME"
padding would put the grid at 4j + 3 and all-symmetric padding at 4j, 1.5 px away either way.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.model.layers import Conv2D, ConvBN, avg_pool_factor, maybe_remat

# ImageNet statistics: PSMNet's input standardisation.
RGB_MEAN = jnp.array([0.485, 0.456, 0.406], jnp.float32)
RGB_STD = jnp.array([0.229, 0.224, 0.225], jnp.float32)


def normalize_rgb(rgb: jax.Array) -> jax.Array:
    """(..., 3) RGB in [0, 1] -> zero-mean, unit-variance channels."""
    return (rgb - RGB_MEAN) / RGB_STD


class BasicBlock(nnx.Module):
    """ResNet basic block as in PSMNet: conv-BN-ReLU, conv-BN, plus the (projected) input; no final ReLU."""

    def __init__(self, cin: int, cout: int, stride: int, dilation: int, *, dtype: Any, rngs: nnx.Rngs):
        # Symmetric padding keeps a strided conv1 on the grid of the 1x1 strided projection (with "SAME"
        # the two paths would be one input pixel apart). At stride 1 it equals "SAME".
        self.conv1 = ConvBN(
            cin, cout, 3, stride, dilation=dilation, padding="symmetric", dtype=dtype, rngs=rngs
        )
        self.conv2 = ConvBN(cout, cout, 3, 1, dilation=dilation, relu=False, dtype=dtype, rngs=rngs)
        self.proj = (
            ConvBN(cin, cout, 1, stride, relu=False, dtype=dtype, rngs=rngs)
            if (cin != cout or stride != 1)
            else None
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        shortcut = x if self.proj is None else self.proj(x)
        return self.conv2(self.conv1(x)) + shortcut


class SPPFeatures(nnx.Module):
    """rgb (B, H, W, 3) in [0, 1] -> features (B, H/4, W/4, feat_channels) in the compute dtype."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        dt = jnp.dtype(config.dtype)
        w0, w1, w2, w3 = config.feat_widths
        n0, n1, n2, n3 = config.feat_blocks
        self.remat = config.remat
        self.dtype = dt
        self.pools = config.spp_pools
        self.first = nnx.Sequential(
            ConvBN(3, w0, 3, 2, dtype=dt, rngs=rngs),
            ConvBN(w0, w0, 3, dtype=dt, rngs=rngs),
            ConvBN(w0, w0, 3, dtype=dt, rngs=rngs),
        )

        def stage(cin: int, cout: int, n: int, stride: int, dilation: int) -> nnx.List:
            return nnx.List(
                [
                    BasicBlock(
                        cin if i == 0 else cout, cout, stride if i == 0 else 1, dilation, dtype=dt, rngs=rngs
                    )
                    for i in range(n)
                ]
            )

        self.layer1 = stage(w0, w0, n0, 1, 1)
        self.layer2 = stage(w0, w1, n1, 2, 1)
        self.layer3 = stage(w1, w2, n2, 1, 1)
        self.layer4 = stage(w2, w3, n3, 1, 2)
        branch_c = config.feat_channels
        self.branches = nnx.List([ConvBN(w3, branch_c, 1, dtype=dt, rngs=rngs) for _ in self.pools])
        self.fuse = ConvBN(w1 + w3 + branch_c * len(self.pools), w3, 3, dtype=dt, rngs=rngs)
        self.out = Conv2D(w3, config.feat_channels, 1, dtype=dt, rngs=rngs)

    def __call__(self, rgb: jax.Array) -> jax.Array:
        block = maybe_remat(lambda m, h: m(h), self.remat)
        x = self.first(normalize_rgb(rgb).astype(self.dtype))
        for layer in (self.layer1, self.layer2):
            for b in layer:
                x = block(b, x)
        raw = x
        for layer in (self.layer3, self.layer4):
            for b in layer:
                x = block(b, x)
        skip = x
        b_, h, w, _ = skip.shape
        pyramid = []
        for pool, conv in zip(self.pools, self.branches, strict=True):
            p = min(pool, h, w)  # a window larger than the map would pool beyond it
            y = conv(avg_pool_factor(skip, p))
            pyramid.append(jax.image.resize(y, (b_, h, w, y.shape[-1]), "bilinear").astype(self.dtype))
        return self.out(self.fuse(jnp.concatenate([raw, skip, *pyramid], axis=-1)))
