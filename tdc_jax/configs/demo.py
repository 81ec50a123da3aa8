"""Demo config: the README's main job. The `small` network on the built-in synthetic set, on a laptop CPU.

    pip install -e . && tdc-jax train --workdir runs/demo

Renders the synthetic set (12 scenes x 6 views at 64x48) once into the user cache, trains the small preset
500 steps, validates on the 12 held-out views and prints the metrics table; writes
runs/demo/{metrics.jsonl, loss_curve.png, images/step_500/, summary.json}. Running it again only reports
the finished run.

Expected on the 2-core project machine (measured, fresh caches, shared machine): about 4-5 minutes in
all (render 20 s, first step 48 s, 3-4 steps/s), final validation (transparent-mask pixels):

                  rmse     rel     mae  delta_1.05  delta_1.10  delta_1.25
    depth        0.076   0.104   0.067        24.5        52.9        95.1
    depth_single 0.105   0.146   0.093        27.1        40.4        78.9
    depth_multi  0.080   0.108   0.070        27.4        50.3        92.8
    raw          0.516   0.704   0.480         3.1         6.8        21.0
"""

from tdc_jax.configs.common import cpu_cadence
from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig


def get_config(variant: str | None = None) -> TrainConfig:
    if variant is not None:
        raise ValueError(f"config demo has no variants, got {variant!r}")
    return TrainConfig(
        name="demo",
        model=ModelConfig.preset("small"),
        data=DataConfig(synthetic_scenes=12, synthetic_perspectives=6, synthetic_spp=16),
        batch_size=4,
        learning_rate=1e-3,
        **cpu_cadence(500),
    )
