"""The network (Flax NNX): `ModelConfig` (presets "paper" / "small" / "tiny"), `TDCNet`, `example_batch`."""

from tdc_jax.model.config import PRESETS, ModelConfig
from tdc_jax.model.example_batch import example_batch
from tdc_jax.model.network import TDCNet

__all__ = ["PRESETS", "ModelConfig", "TDCNet", "example_batch"]
