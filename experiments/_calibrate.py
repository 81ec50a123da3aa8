"""BatchNorm statistics for benchmarking an untrained network in eval mode (torch-free, so the JAX-only
scripts use it too; not a config: names starting with "_" are not listed as one)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from flax import nnx

from tdc_jax.model import ModelConfig, TDCNet, example_batch


def calibrate_batch_stats(model: nnx.Module, batch: Mapping[str, np.ndarray]) -> None:
    """Sets every BatchNorm's running statistics of the Flax `model` to the batch statistics of `batch`
    (one train-mode forward with momentum 0), then puts it in eval mode.

    A fresh network's running averages (mean 0, var 1) leave eval-mode activations unnormalised, so
    residual stages grow them by orders of magnitude; calibrated statistics make the eval comparison one
    of a realistic network, and make the loaded statistics matter.
    """
    norms = [m for _, m in nnx.iter_graph(model) if isinstance(m, nnx.BatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.momentum = 0.0
    model.train()
    nnx.jit(lambda net, b: net(b)["depth"])(model, batch)
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    model.eval()


def calibrated_model(cfg: ModelConfig, seed: int = 0) -> nnx.Module:
    """A Flax TDCNet of `cfg` (parameters from `seed`), BatchNorm statistics of batch `seed`, eval mode."""
    model = TDCNet(cfg, rngs=nnx.Rngs(seed))
    calibrate_batch_stats(model, example_batch(2, 1, cfg.image_size, seed=seed))
    return model
