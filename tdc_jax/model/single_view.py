"""Single-view depth completion (paper §3.1): TransCG's DFNet over RGB + raw depth + mask, with a head of
one logit per depth plane (the paper's change); the network turns them into `prob_single` and
`depth_single` by softmax and soft-argmin.

DFNet's layout (TransCG, models/DFNet.py and models/dense.py), for `sv_levels` = L (DFNet: 4):
- a stride-2 3x3 first conv: the dense levels sit at 1/2 ... 1/2**L, nothing runs at full resolution
  but the head;
- every stage is conv3x3 -> [concatenate the raw depth at that scale] -> dense block -> conv3x3; the
  encoder stages at levels 1 .. L-1 end with a stride-2 conv, the one at level L with a stride-1 conv;
- separate skip stages (the same layout, stride 1) at levels 1 .. L-1 feed the decoder;
- L decoder stages (the first on the bottom features, the others on [upsampled, skip]) end with dense
  upsampling convolution (DUC: conv to 4x the channels + pixel shuffle) back to full resolution;
- the dense layer is a bottleneck, 1x1 conv to 4k then 3x3 conv to the growth rate k, each BN-ReLU; a
  block outputs only its last layer's k channels.

Input choices:
- RGB enters in [0, 1] as in DFNet (TransCG feeds RGB/255): the first conv is followed by BatchNorm,
  which absorbs any per-channel scaling, so a mean/std standardisation would add nothing.
- Depth: DFNet feeds metres / 10 with holes at 0, which puts the holes 0.03 from the nearest valid value
  of a 0.3 m range start. Here the plane range maps to [0, 1] and holes to -1, so a hole is one full range
  away from any valid depth (the raw depth is clipped to the plane range by the readers).
- The depth pyramid is nearest-neighbour subsampling (pixel 2**l * i at level l), so holes stay holes; the
  strided convs pad symmetrically (PyTorch's padding=1, as DFNet), so their output i sits on input 2i,
  the pixel the pyramid takes.
- The transparent mask is a fifth input channel (the paper feeds it; DFNet does not).
- With `fill_input_holes` the raw depth's holes are filled from the nearest valid pixel first
  (`model.holes`), input and pyramid alike: DFNet's authors' fix of its near bias (TransCG issue 4).
- With `input_depth_prior` the plane logits get a Gaussian log-prior centred on the input depth (after
  the fill), so the branch's depth is its input where the network adds nothing: a residual over the
  `fill` baseline, for the real frames where the whole map came out 0.78x the raw depth without it.
- Initialisation: He-normal everywhere (DFNet uses Xavier-normal in its dense layers and PyTorch's
  default elsewhere). Every conv but the logits is followed by BatchNorm, which normalises the initial
  scale away, so one init for the whole network is kept.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.geometry import depth_hypotheses
from tdc_jax.model.holes import fill_holes
from tdc_jax.model.layers import Conv2D, ConvBN, SubPixelUp, maybe_remat

BOTTLENECK = 4  # a dense layer's 1x1 conv widens to BOTTLENECK * growth channels (DenseNet-B, as DFNet)


def normalize_depth(depth: jax.Array, d_min: float, d_max: float) -> jax.Array:
    """(B, H, W) metres -> (B, H, W, 1): valid depth mapped to [0, 1] over the plane range, holes -> -1."""
    d = jnp.where(depth > 0, (depth - d_min) / (d_max - d_min), -1.0)
    return d[..., None]


def depth_prior_logits(depth: jax.Array, d_min: float, d_max: float, num_planes: int) -> jax.Array:
    """(B, H, W) metres -> (B, H, W, D): -z**2 / 2 with z the distance of each plane from `depth` in plane
    spacings (a Gaussian one spacing wide, whose soft-argmin is `depth` inside the range); 0 (no
    preference) where `depth` is a hole (0 or outside the plane range)."""
    planes = depth_hypotheses(d_min, d_max, num_planes)
    z = (planes - depth[..., None]) * ((num_planes - 1) / (d_max - d_min))
    valid = (depth >= d_min) & (depth <= d_max)
    return jnp.where(valid[..., None], -0.5 * z * z, 0.0)


class DenseBlock(nnx.Module):
    """DFNet's dense block: (B, h, w, in_features) -> (B, h, w, growth).

    Layer i (1x1 conv-BN-ReLU to BOTTLENECK * growth, then 3x3 conv-BN-ReLU to growth) sees the block
    input and the outputs of layers 0 .. i-1; the block returns the last layer's output only.
    """

    def __init__(self, in_features: int, layers: int, growth: int, *, dtype: Any, rngs: nnx.Rngs):
        self.layers = nnx.List(
            [
                nnx.Sequential(
                    ConvBN(in_features + i * growth, BOTTLENECK * growth, 1, dtype=dtype, rngs=rngs),
                    ConvBN(BOTTLENECK * growth, growth, 3, dtype=dtype, rngs=rngs),
                )
                for i in range(layers)
            ]
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        seen = [x]
        for layer in self.layers:
            y = layer(jnp.concatenate(seen, axis=-1) if len(seen) > 1 else x)
            seen.append(y)
        return y


class DenseStage(nnx.Module):
    """One DFNet stage: (x (B, h, w, in_features), depth (B, h, w, 1)) -> (B, h', w', width).

    conv3x3-BN-ReLU to `width`, concatenate the depth, DenseBlock to `growth`, then `out`:
    "same" (3x3 conv-BN-ReLU), "down" (the same with stride 2) or "up" (DUC: 2x sub-pixel upsampling).
    """

    def __init__(
        self,
        in_features: int,
        width: int,
        layers: int,
        growth: int,
        out: str,
        *,
        dtype: Any,
        upsampling: str = "icnr",
        rngs: nnx.Rngs,
    ):
        self.conv_in = ConvBN(in_features, width, 3, dtype=dtype, rngs=rngs)
        self.dense = DenseBlock(width + 1, layers, growth, dtype=dtype, rngs=rngs)
        if out == "up":
            self.conv_out = SubPixelUp(growth, width, ndim=2, dtype=dtype, mode=upsampling, rngs=rngs)
        elif out in ("same", "down"):
            stride = 2 if out == "down" else 1
            self.conv_out = ConvBN(growth, width, 3, stride, padding="symmetric", dtype=dtype, rngs=rngs)
        else:
            raise ValueError(f"DenseStage: out={out!r}, expected 'same', 'down' or 'up'")
        self.upsamples = out == "up"

    def __call__(self, x: jax.Array, depth: jax.Array) -> jax.Array:
        y = self.dense(jnp.concatenate([self.conv_in(x), depth], axis=-1))
        if self.upsamples:
            return self.conv_out(y, (2 * y.shape[1], 2 * y.shape[2]))
        return self.conv_out(y)


class SingleViewUNet(nnx.Module):
    """(rgb (B,H,W,3) in [0,1], depth_raw (B,H,W) metres, mask (B,H,W)) -> plane logits (B,H,W,D) float32.

    H and W must be multiples of 2**sv_levels (TDCNet pads other sizes before calling it).
    """

    def __init__(self, config, *, rngs: nnx.Rngs):
        c, n, k = config.sv_width, config.sv_dense_layers, config.sv_growth
        levels = config.sv_levels
        dt = jnp.dtype(config.dtype)
        self.config = config

        def stage(cin: int, out: str) -> DenseStage:
            return DenseStage(cin, c, n, k, out, dtype=dt, upsampling=config.upsampling, rngs=rngs)

        # rgb (3) + normalised depth (1) + mask (1) -> 1/2 resolution.
        self.first = ConvBN(5, c, 3, 2, padding="symmetric", dtype=dt, rngs=rngs)
        self.skips = nnx.List([stage(c, "same") for _ in range(levels - 1)])  # levels 1 .. L-1
        self.downs = nnx.List([stage(c, "down") for _ in range(levels - 1)])  # level l -> l + 1
        self.bottom = stage(c, "same")  # level L
        # Decoder: level L -> L-1 on the bottom features, then [upsampled, skip] at each level back to 0.
        self.ups = nnx.List([stage(c if i == 0 else 2 * c, "up") for i in range(levels)])
        self.head = ConvBN(c, c, 3, dtype=dt, rngs=rngs)
        self.logits = Conv2D(c, config.num_planes, 3, use_bias=True, dtype=dt, rngs=rngs)

    def __call__(self, rgb: jax.Array, depth_raw: jax.Array, mask: jax.Array) -> jax.Array:
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        levels = cfg.sv_levels
        if cfg.fill_input_holes:
            depth_raw = fill_holes(depth_raw, cfg.depth_min, cfg.depth_max)
        depth_n = normalize_depth(depth_raw, cfg.depth_min, cfg.depth_max)
        x = jnp.concatenate([rgb, depth_n, mask[..., None].astype(jnp.float32)], -1).astype(dt)
        # pyramid[l]: the raw depth at 1/2**l by nearest-neighbour subsampling (holes stay holes).
        pyramid = [depth_n[:, :: 2**lv, :: 2**lv].astype(dt) for lv in range(levels + 1)]
        run = maybe_remat(lambda m, h, d: m(h, d), cfg.remat)

        x = self.first(x)
        skips = []
        for lv in range(1, levels):
            skips.append(run(self.skips[lv - 1], x, pyramid[lv]))
            x = run(self.downs[lv - 1], x, pyramid[lv])
        x = run(self.bottom, x, pyramid[levels])
        for i, lv in enumerate(range(levels, 0, -1)):
            if i > 0:
                x = jnp.concatenate([x, skips[lv - 1]], axis=-1)
            x = run(self.ups[i], x, pyramid[lv])
        logits = self.logits(self.head(x)).astype(jnp.float32)
        if cfg.input_depth_prior:
            logits = logits + depth_prior_logits(depth_raw, cfg.depth_min, cfg.depth_max, cfg.num_planes)
        return logits
