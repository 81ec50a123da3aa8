"""Multi-view cost volume (paper §3.1): plane sweep + variance, 3D-conv regularisation, depth injection.

Layouts: cost volumes are NDHWC `(B, D, h, w, C)` at the feature resolution (1/4); probability volumes
enter as `(B, D, h, w)`.

Depth injection (GeoMVSNet-like, MVSNet's 3D U-Net widths): the first encoder takes the regularised
cost volume concatenated with `prob_single` at the cost volume's size; each later encoder takes the
previous encoded volume concatenated with `prob_single` 3D-max-pooled to that scale; decoders upsample
(sub-pixel 3D conv, no stride-2 ConvTranspose) and add the encoder skips.

Without injection (`config.injection=False`) nothing of `prob_single` enters. The regulariser is then
either the same encoder/decoder (`resolved_cost_regularizer == "unet"`) or, the paper's ablation,
"plain": the same number of 3D conv layers (2 per encoder + 1 per decoder) at the first width, one scale.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax import geometry
from tdc_jax.model.layers import Conv3D, ConvBN, SubPixelUp, maybe_remat


def build_cost_volume(
    ref_feat: jax.Array,
    src_feat: jax.Array,
    K_ref: jax.Array,
    K_src: jax.Array,
    T_src_ref: jax.Array,
    depths: jax.Array,
) -> jax.Array:
    """Variance cost volume of batched features.

    Args:
      ref_feat: (B, h, w, C) reference features; src_feat: (B, V, h, w, C) source features.
      K_ref: (B, 3, 3), K_src: (B, V, 3, 3) intrinsics at the feature resolution; T_src_ref: (B, V, 4, 4).
      depths: (D,) plane depths.
    Returns:
      (B, D, h, w, C) float32 variance over the V + 1 views.
    """
    hw = ref_feat.shape[1:3]
    # float32 whatever the compute dtype: E[f^2] - E[f]^2 cancels catastrophically in bfloat16.
    ref_feat, src_feat = ref_feat.astype(jnp.float32), src_feat.astype(jnp.float32)

    def one(ref, src, k_ref, k_src, t):
        sweep = jax.vmap(lambda s, ks, ts: geometry.plane_sweep(s, k_ref, ks, ts, depths, out_hw=hw)[0])
        # Reduce right after sampling: the sweep's backward needs several times the warped volume.
        return geometry.variance_cost(ref, sweep(src, k_src, t))

    return jax.vmap(one)(ref_feat, src_feat, K_ref, K_src, T_src_ref)


def max_pool3d(x: jax.Array) -> jax.Array:
    """2x2x2 max pooling with "SAME" padding (sizes ceil(n/2), matching a stride-2 SAME conv)."""
    return nnx.max_pool(x, (2, 2, 2), (2, 2, 2), padding="SAME")


class CostRegularizer(nnx.Module):
    """(cost (B,D,h,w,C), prob_single (B,D,h,w) or None) -> enhanced cost logits (B, D, h, w) float32.

    `prob_single` is required with `config.injection` and ignored without.
    """

    def __init__(self, config, *, rngs: nnx.Rngs):
        dt = jnp.dtype(config.dtype)
        impl = config.conv3d_impl
        widths = config.cost_widths
        c0 = widths[0]
        self.injection = config.injection
        self.remat = config.remat

        def cbr(cin: int, cout: int, stride: int = 1) -> ConvBN:
            return ConvBN(cin, cout, 3, stride, ndim=3, dtype=dt, impl=impl, rngs=rngs)

        # "Refined with 3D convolutions" before the injection network.
        self.pre = nnx.Sequential(cbr(config.feat_channels, c0), cbr(c0, c0))
        if config.resolved_cost_regularizer == "unet":
            extra = 1 if config.injection else 0  # the probability volume is concatenated as one channel
            self.enc = nnx.List(
                [
                    nnx.Sequential(
                        cbr(widths[i] + extra, widths[i + 1], 2), cbr(widths[i + 1], widths[i + 1])
                    )
                    for i in range(len(widths) - 1)
                ]
            )
            self.dec = nnx.List(
                [
                    SubPixelUp(
                        widths[i + 1],
                        widths[i],
                        ndim=3,
                        dtype=dt,
                        impl=impl,
                        mode=config.upsampling,
                        rngs=rngs,
                    )
                    for i in reversed(range(len(widths) - 1))
                ]
            )
            self.plain = None
        else:
            self.enc = self.dec = None
            self.plain = nnx.Sequential(*[cbr(c0, c0) for _ in range(3 * (len(widths) - 1))])
        # No bias: softmax over depth ignores a constant shift of all logits (its gradient would be 0).
        self.prob = Conv3D(c0, 1, 3, dtype=dt, impl=impl, rngs=rngs)

    def __call__(self, cost: jax.Array, prob_single: jax.Array | None) -> jax.Array:
        block = maybe_remat(lambda m, h: m(h), self.remat)
        x = block(self.pre, cost)
        if self.plain is not None:
            return self.prob(block(self.plain, x))[..., 0].astype(jnp.float32)
        if self.injection:
            if prob_single is None:
                raise ValueError("CostRegularizer: injection=True needs prob_single")
            p = prob_single[..., None].astype(x.dtype)
        skips = [x]
        for i, enc in enumerate(self.enc):
            if self.injection:
                p = p if i == 0 else max_pool3d(p)
                x = jnp.concatenate([x, p], axis=-1)
            x = block(enc, x)
            skips.append(x)
        for dec, skip in zip(self.dec, reversed(skips[:-1]), strict=True):
            x = dec(x, skip.shape[1:4]) + skip
        return self.prob(x)[..., 0].astype(jnp.float32)
