"""The paper's ClearPose recipe (its Table 5, part 1) and its ablations (Tables 3 and 4) as variants.

640x480, 45 planes, Adam 1e-4, batch 4, 4 epochs, source frame = reference frame + 40 in the same scene.
Train: set1 scenes 1-4, sets 4-7 scenes 1-5. Needs the ClearPose dataset and an accelerator:

    tdc-jax train --config clearpose --data /path/to/clearpose --workdir runs/clearpose
    tdc-jax train --config clearpose:no_injection --data /path/to/clearpose --workdir runs/cp_no_injection
    tdc-jax evaluate --workdir runs/clearpose --category all      # the six categories and their mean

Expected test results (the paper, per category): new background RMSE 0.0222 / MAE 0.0159, heavy
occlusion 0.0343 / 0.0230, translucent cover 0.0876 / 0.0690, opaque distractor 0.0570 / 0.0415,
filled liquid 0.0363 / 0.0253, non planar 0.0663 / 0.0437.

Variants (the six-category mean the paper reports):
- no_injection: the paper's "w/o injection", plain 3D convolutions instead of the injection network.
  Expected (scores of depth_multi): RMSE 0.1254, REL 0.1161, MAE 0.1046, delta_1.05 31.23, delta_1.10
  54.43, delta_1.25 84.81 (with injection: 0.0518 / 0.0430 / 0.0375 / 72.56 / 89.33 / 97.86).
- no_injection_unet: the same 3D encoder/decoder as the full network without the probability volume:
  isolates the injection from the loss of multi-scale capacity (not in the paper).
- no_refinement: the paper's "w/o refinement", depth = depth_multi. Expected: RMSE 0.0518, REL 0.0430,
  MAE 0.0375, delta_1.05 72.56, delta_1.10 89.33, delta_1.25 97.86 (with refinement: 0.0506 / 0.0416 /
  0.0364 / 73.76 / 89.62 / 97.82).
"""

from tdc_jax.configs.common import paper_cadence
from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig

VARIANTS = {
    "no_injection": dict(injection=False, cost_regularizer="plain"),
    "no_injection_unet": dict(injection=False, cost_regularizer="unet"),
    "no_refinement": dict(refinement=False),
}


def get_config(variant: str | None = None) -> TrainConfig:
    if variant is not None and variant not in VARIANTS:
        raise ValueError(f"config clearpose has variants {sorted(VARIANTS)}, got {variant!r}")
    model = ModelConfig.preset("paper", image_size=(640, 480))
    if variant is not None:
        model = model.replace(**VARIANTS[variant])
    return TrainConfig(
        name="clearpose" + (f"_{variant}" if variant else ""),
        model=model,
        data=DataConfig(dataset="clearpose", root="/path/to/clearpose", frame_gap=40, num_workers=4),
        batch_size=4,
        epochs=4,
        learning_rate=1e-4,
        **paper_cadence(),
    )
