"""The paper's training loss (§3.3), over the transparent-object mask only, and our optional whole-map terms.

    L = L1(depth) + 0.8 L1(depth_multi) + 0.5 L1(depth_single) + 0.0005 L_normal

Every L1 term is a mean over the pixels of `mask & (depth_gt > 0)` of the whole batch; `L_normal` is the
mean L1 distance (summed over x, y, z) between the surface normals of `depth_single` and of the ground
truth, over the masked pixels where the ground-truth normal is defined. An empty mask gives 0, not NaN.

With a mask head (outputs hold "mask_logits"; not in the paper) one more term, weight `LossWeights.mask`:

    L_mask = BCE(mask_logits, mask) + soft Dice(sigmoid(mask_logits), mask)

both over every pixel of the images with any valid ground truth. A pixel without ground truth is labelled
not transparent: the ground truth is defined on the whole transparent mask in TransCG and in our renders
(the data's mask is cut to `depth_gt > 0`, which removes almost nothing there), while outside the mask
the ground truth is the raw depth, so its holes (stereo shadows, dark and specular dropout, the sensor's
image border) are exactly the non-glass pixels the head must learn to reject. (Scoring only the pixels
with ground truth, as before, left those holes untaught: the shipped network marked 14% of them as glass.)
An image with no valid ground truth at all (a failed capture) is left out. Dice keeps small objects from
being outweighed by the background. Without mask logits the loss and its terms are exactly the paper's.

With `LossWeights.everywhere` > 0 (not in the paper; 0 by default) three more L1 terms, over every pixel
with ground truth (`depth_gt > 0`), weighted like the paper's:

    everywhere * (L1_all(depth) + 0.8 L1_all(depth_multi) + 0.5 L1_all(depth_single))

(the weights are `restored`, `multi` and `single`). The paper's masked terms leave the network's depth off
the glass untrained: the shipped network gave 0.86-0.92x the raw depth there on real frames and 0.62-0.71x
on renders (issue 34). Where the ground truth outside the mask is the raw depth (TransCG, our renders
before the generator stored the true depth everywhere) these terms teach the network to keep it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from tdc_jax import geometry


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the paper's four terms (its lambda_1..3 with 1 for the restored depth), of the mask
    head's term (ours: used only when the network has a mask head) and of the whole-map L1 terms (ours:
    `everywhere` times the paper's weights; 0 = the paper's loss)."""

    restored: float = 1.0
    multi: float = 0.8
    single: float = 0.5
    normal: float = 0.0005
    mask: float = 0.1
    everywhere: float = 0.0


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `values` over `mask` (same shape); 0 when the mask is empty (gradient 0, not NaN)."""
    m = mask.astype(jnp.float32)
    return jnp.sum(values * m) / jnp.maximum(jnp.sum(m), 1.0)


def mask_loss(logits: jax.Array, target: jax.Array, valid: jax.Array) -> jax.Array:
    """Binary cross-entropy + soft Dice of mask logits against a boolean target, over `valid` pixels.

    All (B, H, W); one scalar for the whole batch. No valid pixel gives 0.
    """
    logits = logits.astype(jnp.float32)
    t = target.astype(jnp.float32)
    v = valid.astype(jnp.float32)
    # log(1 + exp(x)) - t x: the numerically stable form of -t log(p) - (1 - t) log(1 - p).
    bce = masked_mean(jax.nn.softplus(logits) - t * logits, valid)
    p = jax.nn.sigmoid(logits)
    dice = 1.0 - (2.0 * jnp.sum(p * t * v) + 1.0) / (jnp.sum((p + t) * v) + 1.0)
    return bce + dice


def depth_completion_loss(
    outputs: Mapping[str, jax.Array], batch: Mapping[str, jax.Array], weights: LossWeights = LossWeights()
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total loss and its terms.

    Args:
      outputs: TDCNet outputs with depth, depth_multi, depth_single (B, H, W), and mask_logits (B, H, W)
        when the network has a mask head.
      batch: depth_gt (B, H, W) metres (0 = invalid), mask (B, H, W) bool, K_ref (B, 3, 3).
      weights: the term weights.
    Returns:
      (total scalar float32, {"restored", "multi", "single", "normal"} unweighted scalar terms,
      "mask" when outputs hold mask_logits, and "restored_all", "multi_all", "single_all" (the whole-map
      terms) when `weights.everywhere` > 0).
    """
    gt = jnp.asarray(batch["depth_gt"], jnp.float32)
    m = jnp.asarray(batch["mask"], bool) & (gt > 0)
    depth_terms = (("restored", "depth"), ("multi", "depth_multi"), ("single", "depth_single"))
    l1 = {key: jnp.abs(outputs[key].astype(jnp.float32) - gt) for _, key in depth_terms}
    terms = {name: masked_mean(l1[key], m) for name, key in depth_terms}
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
    if weights.everywhere > 0:
        for name, key in depth_terms:
            terms[f"{name}_all"] = masked_mean(l1[key], gt > 0)
            total = total + weights.everywhere * getattr(weights, name) * terms[f"{name}_all"]
    if "mask_logits" in outputs:
        labelled = jnp.broadcast_to(jnp.any(gt > 0, axis=(1, 2), keepdims=True), gt.shape)
        terms["mask"] = mask_loss(outputs["mask_logits"], jnp.asarray(batch["mask"], bool), labelled)
        total = total + weights.mask * terms["mask"]
    return total, terms
