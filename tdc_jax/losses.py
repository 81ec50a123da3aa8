"""The paper's training loss (§3.3), over the transparent-object mask only.

    L = L1(depth) + 0.8 L1(depth_multi) + 0.5 L1(depth_single) + 0.0005 L_normal

Every L1 term is a mean over the pixels of `mask & (depth_gt > 0)` of the whole batch; `L_normal` is the
mean L1 distance (summed over x, y, z) between the surface normals of `depth_single` and of the ground
truth, over the masked pixels where the ground-truth normal is defined. An empty mask gives 0, not NaN.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from tdc_jax import geometry


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the four terms (the paper's lambda_1..3 with 1 for the restored depth)."""

    restored: float = 1.0
    multi: float = 0.8
    single: float = 0.5
    normal: float = 0.0005


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `values` over `mask` (same shape); 0 when the mask is empty (gradient 0, not NaN)."""
    m = mask.astype(jnp.float32)
    return jnp.sum(values * m) / jnp.maximum(jnp.sum(m), 1.0)


def depth_completion_loss(
    outputs: Mapping[str, jax.Array], batch: Mapping[str, jax.Array], weights: LossWeights = LossWeights()
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total loss and its terms.

    Args:
      outputs: TDCNet outputs with depth, depth_multi, depth_single (B, H, W).
      batch: depth_gt (B, H, W) metres (0 = invalid), mask (B, H, W) bool, K_ref (B, 3, 3).
      weights: the term weights.
    Returns:
      (total scalar float32, {"restored", "multi", "single", "normal"} unweighted scalar terms).
    """
    gt = jnp.asarray(batch["depth_gt"], jnp.float32)
    m = jnp.asarray(batch["mask"], bool) & (gt > 0)
    terms = {
        name: masked_mean(jnp.abs(outputs[key].astype(jnp.float32) - gt), m)
        for name, key in (("restored", "depth"), ("multi", "depth_multi"), ("single", "depth_single"))
    }
    K = jnp.asarray(batch["K_ref"], jnp.float32)
    normals = jax.vmap(geometry.depth_to_normals)
    n_pred = normals(outputs["depth_single"].astype(jnp.float32), K)
    n_gt = normals(gt, K)
    # depth_to_normals gives zeros where the ground truth (or a neighbour) is invalid or on the border.
    m_n = m & (jnp.sum(jnp.abs(n_gt), axis=-1) > 0)
    terms["normal"] = masked_mean(jnp.sum(jnp.abs(n_pred - n_gt), axis=-1), m_n)
    total = (
        weights.restored * terms["restored"]
        + weights.multi * terms["multi"]
        + weights.single * terms["single"]
        + weights.normal * terms["normal"]
    )
    return total, terms
