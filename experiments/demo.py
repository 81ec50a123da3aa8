"""Demo config: the README's main job. The `small` network on the built-in synthetic set, on a laptop CPU.

    pip install -e . && tdc-jax train --workdir runs/demo

Renders the synthetic set (12 scenes x 6 views at 64x48) once into the user cache, trains the small preset
500 steps, validates on the 12 held-out views and prints the metrics table; writes
runs/demo/{metrics.jsonl, loss_curve.png, images/step_500/, summary.json}. Running it again only reports
the finished run.

Expected on the 2-core project machine (measured, fresh caches, shared machine): about 4-5 minutes in
all (render 20 s, first step 48 s, 3-4 steps/s), final validation (transparent-mask pixels):

                  rmse     rel     mae  delta_1.05  delta_1.10  delta_1.25
    depth        0.074   0.097   0.065        31.0        59.6        94.7
    depth_single 0.084   0.113   0.070        32.7        56.9        87.8
    depth_multi  0.098   0.130   0.089        18.2        34.1        90.1
    raw          0.516   0.704   0.480         3.1         6.8        21.0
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
