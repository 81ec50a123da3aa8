"""The paper's ClearPose recipe (its Table 5, part 1): 640x480, 45 planes, Adam 1e-4, batch 4, 4 epochs,
source frame = reference frame + 40 in the same scene. Train: set1 scenes 1-4, sets 4-7 scenes 1-5.

Needs the ClearPose dataset and an accelerator:

    tdc-jax train --config clearpose --data /path/to/clearpose --workdir runs/clearpose

Expected test results (the paper, per category): new background RMSE 0.0222 / MAE 0.0159, heavy
occlusion 0.0343 / 0.0230, translucent cover 0.0876 / 0.0690, opaque distractor 0.0570 / 0.0415,
filled liquid 0.0363 / 0.0253, non planar 0.0663 / 0.0437. Score one category with
`tdc-jax evaluate` (or `--set data.clearpose_val_category=<name>` for the validation set here).
"""

from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        name="clearpose",
        model=ModelConfig.preset("paper", image_size=(640, 480)),
        data=DataConfig(dataset="clearpose", root="/path/to/clearpose", frame_gap=40, num_workers=4),
        batch_size=4,
        epochs=4,
        learning_rate=1e-4,
        log_every=100,
        checkpoint_every=5000,
        keep_checkpoints=3,
        eval_every=10000,
        eval_batches=100,
        eval_batch_size=4,
    )
