"""The network (Flax NNX): `ModelConfig` (presets "paper" / "small") and `TDCNet`."""

from tdc_jax.model.config import PRESETS, ModelConfig
from tdc_jax.model.network import TDCNet

__all__ = ["PRESETS", "ModelConfig", "TDCNet"]
