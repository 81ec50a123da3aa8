"""Pretrained configs, trained only on our renders; variant `v5` is the network shipped in
`tdc_jax/pretrained/tabletop/` (at the end), `v4` and `v3` the ones before it, the base config and
`stage2` the one before those:

    tdc-jax render --out data/tabletop --scenes 300 --perspectives 5 --size 320x240 --aspects 4:3,16:9 \\
        --spp 8 --seed 0 --test-fraction 0.1                    # 3,000 views; 66 min on 2 cores
    tdc-jax train --config pretrained --workdir runs/pretrained --set data.root=data/tabletop
    tdc-jax train --config pretrained:stage2 --workdir runs/pretrained_stage2 --set data.root=data/tabletop

(Without `--set data.root` the same set is rendered into the user cache first.) Rerunning a train
command resumes from its latest checkpoint, exactly. Stage 2 starts from stage 1's run directory
(`init_from`; run it from the same directory, or `--set init_from=...`).

Data: 300 scenes x 5 perspectives of the generator's version 4 (the set this network was trained on; this
code renders only the newest version, so a rerun trains on other data), half at 4:3 (320x240) and half
at 16:9 (320x180);
each perspective gives two samples (each camera once the reference): 2,700 training and 300 test samples.
Views are read at 320x180 (4:3 ones centre-cropped to 16:9, never stretched), and training takes random
256x144 crops of them at the native scale (intrinsics moved to match), with colour jitter, blur, noise
and flips. Network: the `small` preset at a 320x180 working size, 45 planes over 0.25-2.0 m (3.9 cm apart,
soft-argmin between them), mask head with full-resolution RGB, its loss weight 0.5 (the demo's 0.1 left
the head at IoU 0.2). Schedule: Adam, batch 4, 1,700 steps (6,800 samples, 2.5 epochs: 4.4 s a step on the
2-core machine, about 2.1 h), cosine decay from 2e-3 after 100 warm-up steps; validation on 100 test
samples every 500. (The shipped network's run was planned at 2,000 steps and shortened to 1,700 when it
resumed at step 546, to finish inside a session: its learning rate stepped from 1.74e-3 down to 1.64e-3
there and then followed this schedule. A fresh run follows this schedule throughout.)

Stage 2 (variant `stage2`): 800 more steps from stage 1's weights with a fresh Adam, cosine from 5e-4
after 50 warm-up steps, data order seed 1. It fixes what stage 1 left untaught: its mask loss counted
only pixels with ground truth, so the raw-depth holes outside the glass (stereo shadows, dropouts) were
never labelled, and the head called 14% of them glass. Now every pixel counts (tdc_jax/losses.py), the
mask term's weight is 1.0, and half the samples get a sensor's invalid image border in the raw depth
(`data.border_prob`: a D435's left band, a Kinect's margins), which stage 1 marked as glass on the real
frame.

Expected (2026-12-18, render version 4): on the 300 test renders fused 0.25x `fill`, single view 0.35x,
mask IoU 0.75; on the real TransCG frame single view 2.55x `fill`, two views 1.08x (its card is in git
history, tdc_jax/pretrained/tabletop/MODEL_CARD.md before 2026-12-25).

Variant `v2`: the fixes of issue 34 (good on renders, poor on real frames), trained from scratch:

    tdc-jax render --out data/tabletop_v2 --scenes 300 --perspectives 5 --size 320x240 --aspects 4:3,16:9 \\
        --spp 8 --seed 0 --test-fraction 0.1              # the newest generator: true depth everywhere
    tdc-jax train --config pretrained:v2 --workdir runs/pretrained_v2 --set data.root=data/tabletop_v2

Stage 1's recipe (the `small` network at 320x180, 256x144 crops, batch 4, 1,700 steps, its schedule)
with: the whole-map L1 terms (`loss.everywhere`: the network's depth off the glass was never trained);
the raw depth's holes filled from the nearest valid pixel before the single-view branch
(`model.fill_input_holes`: DFNet's fix of its near bias, TransCG issue 4); ClearGrasp's colour
augmentation and coarse depth dropout (the mask head called opaque dark and glossy things glass); a random
scale of each scene about its camera (0.8-1.25x); and stage 2's mask fixes from the start (mask weight
1.0, invalid borders in half the samples). Resize + conv upsampling (every preset's), hence from scratch:
the shipped network's ICNR upsampling convs have other shapes. It needs the renderer's version after 5,
which stores the true depth everywhere in depth_gt (`data.synthetic_version` None: the newest; on version
5 the whole-map terms teach the raw depth off the glass). Expected (measured 2026-12-22 on version 6,
whose set `tdc-jax render ... --generator-version 6` renders again; 66 min on the 2-core AVX2 machine;
experiments/results/README.md): on 100 test renders fused 0.35x `fill`, single view 0.37x, mask IoU 0.46;
on the real TransCG frame (`tdc-jax evaluate --frames`) single view 3.66x `fill`, two views 1.25x, IoU 0.04,
its depth off the mask 1.01-1.05x the raw depth: worse than the shipped network there, so it is not shipped.

Variant `v3`, shipped 2026-12-25 before v4: v2 with `model.input_depth_prior` (the single-view branch as
a residual over its filled input depth) for 500 steps (cosine to zero over them), seed 0:

    tdc-jax render --out data/tabletop_v2 --scenes 300 --perspectives 5 --size 320x240 --aspects 4:3,16:9 \\
        --spp 8 --seed 0 --test-fraction 0.1 --generator-version 6   # the set it was trained on, 57 min
    tdc-jax train --config pretrained:v3 --workdir runs/pretrained_v3 --set data.root=data/tabletop_v2
    python -m tdc_jax.pretrained export runs/pretrained_v3 tabletop --overwrite   # into the package

About 20 min of training on the 2-core AVX2 machine. Expected (measured 2026-12-25 as
`experiments/v2_ablation.py`'s depth_prior_s0, the same settings; experiments/results/pretrained_v3_run/):
on 100 test renders fused 0.27x `fill`, single view 0.35x; on the real TransCG frame single view 0.78x
`fill`, two views 0.66x, its depth off the mask 1.00x the raw depth; seed 1 gave 0.88x and 0.64x. Its
model card (tdc_jax/pretrained/tabletop/MODEL_CARD.md before v4, in git history) has every figure.

Variant `v4`, shipped before v5: v3 on render version 8 (its glass lit by 16 bounces without Russian
roulette, a median in place of the firefly clamp: issue 34), seed 1:

    tdc-jax render --out data/tabletop_v8 --scenes 300 --perspectives 5 --size 320x240 --aspects 4:3,16:9 \\
        --spp 8 --seed 0 --test-fraction 0.1                    # render version 8; 64 min here
    tdc-jax train --config pretrained:v4 --workdir runs/pretrained_v4 --set data.root=data/tabletop_v8
    python -m tdc_jax.pretrained export runs/pretrained_v4 tabletop --overwrite

About 17 min of training on the 2-core AVX2 machine. Expected (measured 2026-12-25; seeds 0 and 1 in
experiments/results/v3_recipe_on_render_v8.json, this run in experiments/results/pretrained_v4_run/):
on 100 test renders fused 0.29x `fill`; on the real TransCG frame single view 0.90x `fill`, two views
0.57x, mask IoU 0.29 (v3: 0.04). The model card, tdc_jax/pretrained/tabletop/MODEL_CARD.md, has every
figure beside `raw` and `fill`.

Variant `v5`, the shipped network: v4 trained four times as long (2,000 steps, the same cosine
stretched over them, a checkpoint every 250 steps), seed 1:

    tdc-jax render --out data/tabletop_v8 --scenes 300 --perspectives 5 --size 320x240 --aspects 4:3,16:9 \\
        --spp 8 --seed 0 --test-fraction 0.1                    # render version 8; 44 min here
    tdc-jax train --config pretrained:v5 --workdir runs/pretrained_v5 --set data.root=data/tabletop_v8
    python -m tdc_jax.pretrained export runs/pretrained_v5 tabletop --overwrite

About 55-70 min of training alone on the 2-core AVX2 machine (1.6-2 s a step). Expected (measured
2026-12-25 on a run started as v4 with steps=2000, the same settings, paused at step 768 and resumed
exactly in a later session; experiments/results/pretrained_v5_run/): on the 300 test renders fused
0.27x `fill` (v4: 0.34x), single view 0.39x, mask IoU 0.46; on the real TransCG frame single view
0.88x `fill`, two views 0.48x, mask IoU 0.24. The model card has every figure beside `raw` and `fill`.
"""

import dataclasses

from tdc_jax.losses import LossWeights
from tdc_jax.model import ModelConfig
from tdc_jax.train.config import DataConfig, TrainConfig

WORK_SIZE = (320, 180)
CROP_SIZE = (256, 144)
STEPS = 1700  # 4.4 s a step on the 2-core Intel machine (measured): 2.1 h
STAGE2_STEPS = 800  # 2.7 s a step alone on the same machine: 36 min (83 min with the tests sharing it)
V3_STEPS = 500  # 2.1-2.3 s a step alone on the 2-core AVX2 machine: about 20 min
V5_STEPS = 2000  # 1.6-2 s a step alone on the same machine (measured): 55-70 min


VARIANTS = ("stage2", "v2", "v3", "v4", "v5")


def get_config(variant: str | None = None) -> TrainConfig:
    if variant is not None and variant not in VARIANTS:
        names = ", ".join(map(repr, VARIANTS[:-1])) + f" and {VARIANTS[-1]!r}"
        raise ValueError(f"config pretrained has variants {names}; got {variant!r}")
    config = TrainConfig(
        name="pretrained",
        # ICNR, as the shipped network was trained (before the presets moved to resize + conv).
        model=ModelConfig.preset(
            "small", image_size=WORK_SIZE, num_planes=45, depth_min=0.25, depth_max=2.0, upsampling="icnr"
        ),
        loss=LossWeights(mask=0.5),
        data=DataConfig(
            synthetic_scenes=300,
            synthetic_perspectives=5,
            synthetic_spp=8,
            synthetic_seed=0,
            synthetic_aspects=("4:3", "16:9"),
            synthetic_size=(320, 240),
            synthetic_test_fraction=0.1,
            synthetic_version=None,  # was 4, which this code no longer renders
            resize="crop",
            both_cameras=True,
            crop_size=CROP_SIZE,
            augment=True,
            flip_prob=0.5,
        ),
        batch_size=4,
        steps=STEPS,
        learning_rate=2e-3,
        lr_schedule="cosine",
        warmup_steps=100,
        log_every=25,
        checkpoint_every=100,
        keep_checkpoints=2,
        eval_every=500,
        eval_batches=25,
        eval_batch_size=4,
        eval_images=8,
    )
    if variant is None:
        return config
    if variant == "v5":
        v4 = get_config("v4")
        return v4.replace(name="pretrained_v5", steps=V5_STEPS, checkpoint_every=250, keep_checkpoints=20)
    if variant == "v4":
        v3 = get_config("v3")
        return v3.replace(
            name="pretrained_v4",
            data=dataclasses.replace(v3.data, synthetic_version=8),
            seed=1,  # of seeds 0 and 1, the lower fused RMSE on the validation renders (0.049 vs 0.050 m)
        )
    if variant == "v3":
        v2 = get_config("v2")
        return v2.replace(
            name="pretrained_v3",
            model=v2.model.replace(input_depth_prior=True),
            steps=V3_STEPS,
            eval_every=V3_STEPS,
        )
    if variant == "v2":
        return config.replace(
            name="pretrained_v2",
            model=config.model.replace(upsampling="resize", fill_input_holes=True),
            loss=LossWeights(mask=1.0, everywhere=1.0),
            data=dataclasses.replace(
                config.data,
                synthetic_version=None,
                border_prob=0.5,
                rgb_augment=True,
                depth_dropout_prob=0.3,
                depth_scale_range=(0.8, 1.25),
            ),
        )
    return config.replace(
        init_from="runs/pretrained",
        loss=LossWeights(mask=1.0),
        data=dataclasses.replace(config.data, border_prob=0.5),
        steps=STAGE2_STEPS,
        learning_rate=5e-4,
        warmup_steps=50,
        seed=1,
        eval_every=400,
    )
