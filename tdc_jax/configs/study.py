"""Study config: the recipe of the reproduction study (`experiments/study.py`), one variant per ablation.

    python experiments/study.py --json experiments/results/study.json     # 6 variants x 3 seeds
    tdc-jax train --config study:full --workdir runs/study-full            # one run of the recipe

Data: the built-in synthetic set at 128x96, 48 scenes x 4 perspectives (the render holds out its last
10 scenes as the test split); the study holds out the last `val_scenes` training scenes (6) as its
validation split and trains on the other 32 scenes (128 samples). Network: the `small` preset at 128x96
(mask head on). Schedule: Adam, batch 4, 200 steps, cosine decay after a 20-step warm-up; the peak
learning rate is chosen by the study from `Scale.learning_rates` on the `full` variant's validation
split (never on the test scenes) and recorded in study.json; `get_config` uses `DEFAULT_LEARNING_RATE`.

`tdc-jax train --config study:VARIANT` trains the same network, data render and schedule, but on all 38
training scenes and validating on the test scenes (the held-out validation scenes are the study's own
choice, `experiments/study.py`). Variants (the paper's ablations, Tables 3 and 4):

    full               the method
    no_injection       the paper's "w/o injection": plain 3D convolutions instead of the injection U-Net
    no_injection_unet  the same 3D U-Net as `full`, without the single-view probability volume
    no_refinement      no confidence fusion: depth = depth_multi
    no_icnr            ours, not the paper's: sub-pixel upsamplings initialised plainly (the grid artefact)
    icnr_up            ours: sub-pixel upsamplings with ICNR initialisation, in place of the presets' resize

`study:quick-VARIANT` and `study:test-VARIANT` are the smaller scales of `experiments/study.py --quick`
(tiny network at 64x48, minutes) and of its test (tiny at 32x24, seconds); their numbers mean nothing.
Expected result of the full study: experiments/results/study.md. Its size was set from measurements on
the 2-core project machine while 3-4 others shared it (load 5-20): the small preset at 128x96, batch 4,
trains at 0.5-1.0 steps/s (first step, i.e. compile, 40-120 s per variant). Measured 2026-12-21 (the
2-core Intel machine, renderer version 5, resize + conv upsampling): 46.6 min for the 19 runs, most of it
beside a test run (78-92 s a run alone, about 2 steps/s; the render, 35 s, was cached); it chose lr 2e-3
and gave, on the 40 test views, fused RMSE 0.096 +- 0.009 m against fill 0.153 (0.62x), multi-view
0.099, single-view 0.119.
"""

# No `from __future__ import annotations`: load_config may run this file by its path, outside sys.modules,
# where dataclasses cannot resolve annotations given as strings.
import dataclasses
from typing import Any

from tdc_jax.configs.common import cpu_cadence
from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig

VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "no_injection": dict(injection=False, cost_regularizer="plain"),
    "no_injection_unet": dict(injection=False, cost_regularizer="unet"),
    "no_refinement": dict(refinement=False),
    "no_icnr": dict(upsampling="subpixel"),
    "icnr_up": dict(upsampling="icnr"),
}
DEFAULT_LEARNING_RATE = 1e-3  # the demo's; the study tunes it
# experiments/results/study.json was measured on version 5, which this code no longer renders: a rerun
# measures version 6.
STUDY_RENDER_VERSION = 6


@dataclasses.dataclass(frozen=True)
class Scale:
    """How big one study is: data, network, schedule and the learning rates it tunes over.

    Attributes:
      preset, image_size: the ModelConfig preset and (W, H).
      scenes, perspectives, spp: the synthetic render (its last 20% of scenes are the test split).
      val_scenes: training scenes the study holds out as its validation split (the last ones).
      steps, warmup_steps, batch_size: the schedule (cosine decay to 0 at `steps`).
      val_points: validations per run (the validation curve), the last at the final step.
      learning_rates: the candidates tuned on `full`'s validation split.
      seeds: seeds per variant.
    """

    preset: str
    image_size: tuple[int, int]
    scenes: int
    perspectives: int
    spp: int
    val_scenes: int
    steps: int
    warmup_steps: int
    batch_size: int
    val_points: int
    learning_rates: tuple[float, ...]
    seeds: int


SCALES: dict[str, Scale] = {
    "full": Scale(
        preset="small",
        image_size=(128, 96),
        scenes=48,
        perspectives=4,
        spp=16,
        val_scenes=6,
        steps=200,
        warmup_steps=20,
        batch_size=4,
        val_points=5,
        learning_rates=(1e-3, 2e-3),
        seeds=3,
    ),
    "quick": Scale(
        preset="tiny",
        image_size=(64, 48),
        scenes=12,
        perspectives=4,
        spp=8,
        val_scenes=2,
        steps=120,
        warmup_steps=10,
        batch_size=4,
        val_points=3,
        learning_rates=(1e-3, 3e-3),
        seeds=1,
    ),
    "test": Scale(
        preset="tiny",
        image_size=(32, 24),
        scenes=4,
        perspectives=2,
        spp=2,
        val_scenes=1,
        steps=2,
        warmup_steps=0,
        batch_size=2,
        val_points=1,
        learning_rates=(1e-3,),
        seeds=1,
    ),
}


def validation_interval(steps: int, points: int) -> int:
    """Steps between validations so a run validates `points` times, the last being the final one: never a
    divisor of `steps`, because the final step is validated anyway (the periodic one would repeat it)."""
    every = steps // points + 1
    while steps % every == 0:
        every += 1
    return every


def make_config(
    variant: str, scale: str = "full", *, seed: int = 0, learning_rate: float | None = None
) -> TrainConfig:
    """The TrainConfig of one study run: `variant` of VARIANTS at `scale` of SCALES."""
    if variant not in VARIANTS:
        raise ValueError(f"study variant {variant!r}: expected one of {sorted(VARIANTS)}")
    if scale not in SCALES:
        raise ValueError(f"study scale {scale!r}: expected one of {sorted(SCALES)}")
    s = SCALES[scale]
    cadence = cpu_cadence(s.steps)
    cadence.update(eval_every=validation_interval(s.steps, s.val_points), eval_batch_size=s.batch_size)
    cadence.update(eval_images=4)
    return TrainConfig(
        name=f"study-{variant}" if scale == "full" else f"study-{scale}-{variant}",
        model=ModelConfig.preset(s.preset, image_size=s.image_size, **VARIANTS[variant]),
        # Pinned: a newer renderer must not move the study's data under its published numbers (bump it
        # with a rerun).
        data=DataConfig(
            synthetic_scenes=s.scenes,
            synthetic_perspectives=s.perspectives,
            synthetic_spp=s.spp,
            synthetic_version=STUDY_RENDER_VERSION,
        ),
        batch_size=s.batch_size,
        learning_rate=learning_rate if learning_rate is not None else DEFAULT_LEARNING_RATE,
        lr_schedule="cosine",
        warmup_steps=s.warmup_steps,
        seed=seed,
        **cadence,
    )


def get_config(variant: str | None = None) -> TrainConfig:
    """`study:VARIANT` (full scale) or `study:SCALE-VARIANT` (SCALE quick or test); default `full`."""
    variant = variant or "full"
    scale, sep, name = variant.partition("-")
    if not sep:
        scale, name = "full", variant
    return make_config(name, scale)
