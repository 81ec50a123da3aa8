"""Ablation "w/o refinement" (the paper's Table 4, ClearPose averaged over its six test categories): no
confidence fusion, the output depth is depth_multi; everything else as experiments/clearpose.py.

    tdc-jax train --config clearpose_no_refinement --data /path/to/clearpose --workdir runs/cp_no_refinement

Expected (the paper): RMSE 0.0518, REL 0.0430, MAE 0.0375, delta_1.05 72.56, delta_1.10 89.33,
delta_1.25 97.86 (with refinement: 0.0506 / 0.0416 / 0.0364 / 73.76 / 89.62 / 97.82).
"""

from pathlib import Path

from tdc_jax.train.config import TrainConfig, load_config


def get_config() -> TrainConfig:
    base = load_config(str(Path(__file__).with_name("clearpose.py")))
    return base.replace(name="clearpose_no_refinement", model=base.model.replace(refinement=False))
