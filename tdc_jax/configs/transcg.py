"""The paper's TransCG recipe (its Table 5, part 3): 320x240, 45 planes, Adam 1e-4, batch 4, 20 epochs.

Reference = D435 (camera 1), source = L515 (camera 2); losses and metrics on the transparent mask.
Needs the TransCG dataset (not downloadable on the project machines) and an accelerator:

    tdc-jax train --config transcg --data /path/to/transcg --workdir runs/transcg

A training sample is one perspective (the D435 reference view with its L515 source view), so an epoch
counts perspectives, not images: TransCG's 57,715 images are about 28.9k perspectives, and if its 34k
training images count both cameras, the training split is about 17k perspectives and 20 epochs at
batch 4 are about 85k steps. Expected test result (the paper): RMSE 0.010, REL 0.014, MAE 0.006,
delta_1.05 94.64, delta_1.10 98.83, delta_1.25 99.97. Validation here runs on the test split every 10k
steps (first 100 batches).
"""

from tdc_jax.configs.common import paper_cadence
from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig


def get_config(variant: str | None = None) -> TrainConfig:
    if variant is not None:
        raise ValueError(f"config transcg has no variants, got {variant!r}")
    return TrainConfig(
        name="transcg",
        model=ModelConfig.preset("paper", image_size=(320, 240)),
        data=DataConfig(dataset="transcg", root="/path/to/transcg", num_workers=4),
        batch_size=4,
        epochs=20,
        learning_rate=1e-4,
        **paper_cadence(),
    )
