"""The jitted eval-mode forward pass of a network, and the maps it hands back to the host.

`evaluate` (scoring a test set) and `predict` (the user's own frames) both stand on this module; it
imports only the model, so it stands below training (a run's network comes from
`tdc_jax.train.checkpoint.load_run`):

    maps = forward_maps(model, batch)                # (B, H, W) numpy-able maps, MAP_KEYS

`batch` is a dict of numeric arrays with a leading batch axis in the layout of `tdc_jax.data.schema`
(string ids must stay on the host). Without a "mask" key, or with `predicted_mask=True`, a network with a
mask head feeds its own predicted transparent mask to the single-view branch.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import numpy as np
from flax import nnx

# The per-pixel maps the forward pass hands back to the host (not the (B, D, H, W) probability volumes).
PRED_KEYS: tuple[str, ...] = ("depth", "depth_single", "depth_multi")
MAP_KEYS: tuple[str, ...] = (*PRED_KEYS, "conf_multi", "conf_single")
# Also returned when the network has a mask head: the predicted mask probability and the mask it was fed.
MASK_KEYS: tuple[str, ...] = ("mask_prob", "mask_input")


@functools.partial(jax.jit, static_argnums=(0, 3))
def forward_split(
    graphdef: nnx.GraphDef, state: nnx.State, batch: dict[str, jax.Array], predicted_mask: bool
) -> dict[str, jax.Array]:
    """`forward_maps` on a model already split by `eval_split` (loops over many batches split once)."""
    model = nnx.merge(graphdef, state)
    out = model(batch, predicted_mask=predicted_mask)
    maps = {k: out[k] for k in MAP_KEYS}
    if "mask_logits" in out:
        maps["mask_prob"] = jax.nn.sigmoid(out["mask_logits"])
    if "mask_input" in out:
        maps["mask_input"] = out["mask_input"]
    return maps


def eval_split(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State]:
    """GraphDef + state of `model` in eval mode, through a view: the caller's module is not modified."""
    view = nnx.view(model, deterministic=True, use_running_average=True, raise_if_not_found=False)
    return nnx.split(view)


def forward_maps(
    model: nnx.Module, batch: Mapping[str, np.ndarray], *, predicted_mask: bool = False
) -> dict[str, jax.Array]:
    """Jitted eval-mode forward pass: batch (leading B, numeric arrays only) -> maps (B, H, W).

    Returns MAP_KEYS (float32), plus MASK_KEYS when the network has a mask head ("mask_prob" float32 in
    [0, 1], "mask_input" bool: the mask the single-view branch was fed). One compiled program per
    (network structure, batch shapes, predicted_mask): the jit cache is keyed on the static GraphDef, so
    reloading a checkpoint of the same network reuses it.
    """
    graphdef, state = eval_split(model)
    return forward_split(graphdef, state, dict(batch), predicted_mask)


__all__ = ["MAP_KEYS", "MASK_KEYS", "PRED_KEYS", "eval_split", "forward_maps", "forward_split"]
