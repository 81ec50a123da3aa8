"""Demo config: the README's main job. The `small` network on the built-in synthetic set, on a laptop CPU.

    pip install -e . && tdc-jax train --workdir runs/demo

Renders the synthetic set once into the user cache, trains the small preset, validates on the test
scenes and prints the metrics table; writes runs/demo/{metrics.jsonl, loss_curve.png, images/step_N/}.
Expected on the 2-core project machine: about 8 minutes in all (render, compile, train, validate).
"""

from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        name="demo",
        model=ModelConfig.preset("small"),
        data=DataConfig(synthetic_scenes=12, synthetic_perspectives=6, synthetic_spp=16),
        batch_size=4,
        steps=500,
        learning_rate=1e-3,
        log_every=10,
        checkpoint_every=100,
        keep_checkpoints=2,
        eval_every=0,
        eval_batch_size=4,
        eval_images=8,
    )
