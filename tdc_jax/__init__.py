"""tdc-jax: transparent-object depth completion in JAX/Flax (Zhou et al.).

Layers, from the bottom: `geometry` and `metrics` (pure functions), `model` (Flax NNX network),
`losses`, `data` (dataset readers, renderer, grain pipeline), `train` (step, checkpoints, loop), `cli`.
"""

__version__ = "0.1.0"
