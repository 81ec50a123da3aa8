"""tdc-jax: transparent-object depth completion in JAX/Flax (Zhou et al.).

Layers, from the bottom: `geometry` and `metrics` (pure functions), `model` (Flax NNX network),
`losses`, `data` (dataset readers, renderer, grain pipeline), `train` (step, checkpoints, loop), `cli`.
"""

from tdc_jax import _xla_flags  # noqa: F401  (before JAX starts a backend: see the module)

__version__ = "0.1.0"
