"""Ablation "w/o injection" (the paper's Table 3, ClearPose averaged over its six test categories): the
depth-injection encoder/decoder is replaced by the same number of plain 3D convolutions; everything else
as experiments/clearpose.py.

    tdc-jax train --config clearpose_no_injection --data /path/to/clearpose --workdir runs/cp_no_injection

Expected (the paper, scores of depth_multi): RMSE 0.1254, REL 0.1161, MAE 0.1046, delta_1.05 31.23,
delta_1.10 54.43, delta_1.25 84.81 (with injection: 0.0518 / 0.0430 / 0.0375 / 72.56 / 89.33 / 97.86).
"""

from pathlib import Path

from tdc_jax.train.config import TrainConfig, load_config


def get_config() -> TrainConfig:
    base = load_config(str(Path(__file__).with_name("clearpose.py")))
    return base.replace(name="clearpose_no_injection", model=base.model.replace(injection=False))
