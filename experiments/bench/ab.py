"""In-process A/B of one implementation switch on the `paper` network (320x240, 45 planes).

    python -m experiments.bench ab conv3d --json experiments/results/ab_conv3d_amd.json
    python -m experiments.bench ab bf16-weight-grad --json experiments/results/ab_bf16_weight_grad_amd.json

Both variants are compiled in one process and then timed alternately (A, B, A, B, ...), so the machine's
drift falls on both alike; the first call of each is left out of the median.
- `conv3d`: the folded 3D convolution with one 2D conv per depth tap (`layers.SIDE_BY_SIDE_MAX_FEATURES
  = 0`, as before 18b5537) against the depth taps side by side (the default); float32 train step at
  batch 4 and inference (depth only) at batch 1.
- `bf16-weight-grad`: bfloat16 compute with the tap form's weight gradient (as before fd58090) against
  "auto" (the float32 kernel through a cast); train step at batch 4.
The variants' train-step losses and gradient norms, and their inference depths, are compared; the
differences are in the JSON (this check found the XLA bug that `tdc_jax/_xla_flags.py` works around).
Measured on the 2-core AMD machine (`paper`, XLA's YNN fusions still on): conv3d train step 5.60 ->
5.12 s, inference 0.53 -> 0.48 s; bfloat16 train step 8.25 -> 6.04 s.

Takes here: a few minutes for `paper` (two compiles of the train step, 4 rounds; estimated from the step
and compile times, not timed as a whole); --quick: `tiny`, 2 rounds.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from experiments.bench.common import calibrated_model
from tdc_jax.losses import LossWeights
from tdc_jax.model import PRESETS, ModelConfig, TDCNet, example_batch, layers
from tdc_jax.model.conv import weight_grad
from tdc_jax.train.state import TrainState
from tdc_jax.train.step import make_train_step

NEEDS = ()
QUICK = {"preset": "tiny", "repeats": 2}


@contextlib.contextmanager
def side_by_side_max(features: int):
    saved, layers.SIDE_BY_SIDE_MAX_FEATURES = layers.SIDE_BY_SIDE_MAX_FEATURES, features
    try:
        yield
    finally:
        layers.SIDE_BY_SIDE_MAX_FEATURES = saved


# name -> (dtype, time inference too, {variant: the context it is traced in}), A first.
SWITCHES = {
    "conv3d": (
        "float32",
        True,
        {"per_tap": lambda: side_by_side_max(0), "side_by_side": contextlib.nullcontext},
    ),
    "bf16-weight-grad": (
        "bfloat16",
        False,
        {"taps": lambda: weight_grad("taps"), "auto": contextlib.nullcontext},
    ),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("switch", choices=sorted(SWITCHES))
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    parser.add_argument(
        "--repeats", type=int, default=4, help="timed calls per variant (the first is dropped)"
    )


def run(args: argparse.Namespace) -> dict:
    if args.repeats < 2:
        raise SystemExit(f"--repeats={args.repeats}: need at least 2 (the first call is not counted)")
    dtype, with_infer, variants = SWITCHES[args.switch]
    jax.config.update("jax_enable_compilation_cache", False)
    cfg = ModelConfig.preset(args.preset, dtype=dtype)
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    batch4 = jax.device_put(example_batch(4, 1, cfg.image_size, seed=2))
    batch1 = jax.device_put(example_batch(1, 1, cfg.image_size, seed=1))
    rng, tx = jax.random.key(0), optax.adam(1e-4)
    net.train()
    graphdef, params, rest = nnx.split(net, nnx.Param, ...)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=tx.init(params))
    # Eval mode with running statistics calibrated on a batch: a fresh network's (mean 0, var 1) leave
    # activations unnormalised, and float rounding differences then grow to metres in the depth.
    eval_graphdef, eval_state = nnx.split(calibrated_model(cfg))

    calls, outputs = {}, {}
    result = {"switch": args.switch, "preset": args.preset, "dtype": dtype}
    for name, context in variants.items():
        with context():
            step = jax.jit(make_train_step(graphdef, tx, optax.constant_schedule(1e-4), LossWeights()))
            start = time.perf_counter()
            calls[f"{name}.train_step"] = (step.lower(state, batch4, rng).compile(), (state, batch4, rng))
            if with_infer:
                infer = jax.jit(lambda s, b: nnx.merge(eval_graphdef, s)(b)["depth"])
                calls[f"{name}.inference"] = (infer.lower(eval_state, batch1).compile(), (eval_state, batch1))
        print(f"{name}: compiled in {time.perf_counter() - start:.1f} s", flush=True)
    times = {key: [] for key in calls}
    for i in range(args.repeats):
        for key, (compiled, inputs) in calls.items():
            start = time.perf_counter()
            outputs[key] = jax.block_until_ready(compiled(*inputs))
            times[key].append(time.perf_counter() - start)
        print(f"round {i + 1}/{args.repeats}", flush=True)
    result["times_s"] = times
    result["median_s"] = {key: statistics.median(t[1:]) for key, t in times.items()}
    # The two variants must compute the same thing: the train step's loss and gradient norm (the weight
    # gradient switch changes only the latter), the inference depth.
    a, b = variants
    metrics_a, metrics_b = outputs[f"{a}.train_step"][1], outputs[f"{b}.train_step"][1]
    result["train_loss_abs_diff"] = abs(float(metrics_a["loss"]) - float(metrics_b["loss"]))
    grad_norm_a, grad_norm_b = float(metrics_a["grad_norm"]), float(metrics_b["grad_norm"])
    result["grad_norm_rel_diff"] = abs(grad_norm_a - grad_norm_b) / grad_norm_a
    if with_infer:
        depth_a, depth_b = outputs[f"{a}.inference"], outputs[f"{b}.inference"]
        result["inference_depth_max_abs_diff_m"] = float(jnp.max(jnp.abs(depth_a - depth_b)))
    print({k: v for k, v in result.items() if "_diff" in k})
    for key, seconds in result["median_s"].items():
        print(f"{key:>28}: {seconds:.3f} s")
    return result
