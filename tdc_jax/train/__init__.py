"""Training: config (TrainConfig, load_config), state, the pure jitted step, checkpoints, the loop.

Entry points: `tdc_jax.train.loop.train(config, workdir)` (what `tdc-jax train` runs) and
`tdc_jax.train.checkpoint.load_run(workdir)`. Submodules import lazily so that the CLI and
`tdc_jax.train.evaluate` stay cheap to import.
"""
