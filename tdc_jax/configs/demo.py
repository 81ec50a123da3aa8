"""Demo config: the README's main job. The study's recipe (`tdc_jax.configs.study`) on a laptop CPU.

    pip install -e . && tdc-jax train --workdir runs/demo

Renders the built-in synthetic set once into the user cache (48 scenes x 4 perspectives at 128x96, the
study's set), trains the `small` network (mask head on) for the study's 200 steps with its schedule
(Adam, cosine decay after a 20-step warm-up, peak learning rate 2e-3: the one the study chose on its
validation scenes), validates on the 40 held-out test views and prints the metrics table beside the
`raw` and `fill` baselines; writes runs/demo/{metrics.jsonl, loss_curve.png, images/step_200/,
summary.json}. Running it again only reports the finished run.

Expected: see the README ("Main job"), where the table this prints was measured from a fresh clone.
"""

from tdc_jax.configs import study
from tdc_jax.train.config import TrainConfig

# The learning rate the study chose on its validation scenes (experiments/results/study.json, "tuning").
LEARNING_RATE = 2e-3


def get_config(variant: str | None = None) -> TrainConfig:
    if variant is not None:
        raise ValueError(f"config demo has no variants, got {variant!r}")
    recipe = study.make_config("full", "full", learning_rate=LEARNING_RATE)
    # One validation, at the end, with more images: the study validates five times to draw its curves.
    return recipe.replace(name="demo", eval_every=0, eval_images=8, checkpoint_every=50)
