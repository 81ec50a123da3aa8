"""Smoke config: the smallest real run (narrowest network, 32x24 images, 8 planes, 3 synthetic scenes).

Used by the tests (tests/test_train*.py) and to check an installation end to end in about a minute:

    tdc-jax train --config smoke --workdir /tmp/tdc-smoke

Expected: renders a 3-scene synthetic set into the user cache (seconds), compiles, trains 8 steps and
prints validation metrics for depth / depth_single / depth_multi / raw. Numbers mean nothing at this size;
the loss must be finite and the run directory must hold checkpoints/8, metrics.jsonl, loss_curve.png.
"""

from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig


def get_config(variant: str | None = None) -> TrainConfig:
    if variant is not None:
        raise ValueError(f"config smoke has no variants, got {variant!r}")
    return TrainConfig(
        name="smoke",
        # Every module of the network at the narrowest widths: the tests compile this step several times.
        model=ModelConfig.preset("tiny"),
        data=DataConfig(synthetic_scenes=3, synthetic_perspectives=2, synthetic_spp=4),
        batch_size=4,
        steps=8,
        learning_rate=1e-3,
        log_every=1,
        checkpoint_every=4,
        keep_checkpoints=2,
        eval_batches=1,
        eval_batch_size=2,
        eval_images=2,
    )
