"""Training: time to the first step (trace + compile + run) and steady steps per second, per preset, with a
cold and a warm persistent compilation cache.

    python -m experiments.bench train --json experiments/results/train_amd.json    # small and paper, batch 4
    python -m experiments.bench train --presets small --steps 20
    python -m experiments.bench train --presets pretrained:v2 --steps 20   # a config's own step

A `--presets` entry with a colon, or naming a config (`tdc_jax/configs/`), times that config's step: its
network, loss and batch size, at its training crop size (`data.crop_size`, else the network's size).

Each measurement runs in a fresh subprocess (the cache is configured at JAX start-up): "cold" starts with
an empty cache directory and fills it, "warm" is the same command again reading that directory. Inputs are
random arrays of the preset's image size (data loading is not part of the step). The step is the real one
(tdc_jax.train.step: forward, the paper's loss, backward, Adam), jitted with the state donated.

Takes here: about 3.5 min for `small` and `paper` on the 2-core AMD machine (the children's wall times
in train_amd.json); --quick: `tiny`, 2 steps.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

NEEDS = ()
QUICK = {"presets": ["tiny", "smoke"], "steps": 2}  # a preset and a config

_CHILD = r"""
import json, sys, time
t_start = time.perf_counter()
import jax, numpy as np
from tdc_jax.model import PRESETS, ModelConfig, example_batch
from tdc_jax.train import distributed, state as S, step as St
from tdc_jax.train.config import TrainConfig, load_config
preset, batch_size, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
if preset in PRESETS:
    cfg = TrainConfig(model=ModelConfig.preset(preset), batch_size=batch_size)
    size = cfg.model.image_size
else:
    cfg = load_config(preset)
    batch_size, size = cfg.batch_size, cfg.data.crop_size or cfg.model.image_size
batch = example_batch(batch_size, cfg.model.num_source_views, size)
mesh = distributed.make_mesh()
repl = distributed.replicated(mesh)
tx, schedule = S.make_optimizer(cfg, cfg.steps)
t0 = time.perf_counter()
state = S.create_train_state(cfg, tx, repl)
t_init = time.perf_counter() - t0
fn = St.jit_train_step(St.make_train_step(S.train_graphdef(cfg.model), tx, schedule, cfg.loss), repl,
                       distributed.batch_sharding(mesh))
rng = jax.jit(lambda: jax.random.key(0), out_shardings=repl)()
gbatch = distributed.to_global(batch, mesh)
t0 = time.perf_counter()
state, metrics = fn(state, gbatch, rng)
jax.block_until_ready(metrics)
t_first = time.perf_counter() - t0
t0 = time.perf_counter()
for _ in range(steps):
    state, metrics = fn(state, gbatch, rng)
jax.block_until_ready(metrics)
dt = time.perf_counter() - t0
n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
print("RESULT " + json.dumps({
    "preset": preset, "batch_size": batch_size, "image_size": list(size),
    "num_planes": cfg.model.num_planes,
    "params": n_params, "device": str(jax.devices()[0].device_kind), "init_s": t_init,
    "first_step_s": t_first, "steps_per_s": steps / dt, "samples_per_s": steps * batch_size / dt,
    "process_to_first_step_s": time.perf_counter() - t_start - dt, "loss": float(metrics["loss"]),
}))
"""


def run_child(preset: str, batch_size: int, steps: int, cache_dir: str, timeout: float) -> dict:
    env = {
        **os.environ,
        "JAX_COMPILATION_CACHE_DIR": cache_dir,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, preset, str(batch_size), str(steps)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child for {preset} failed:\n{proc.stderr[-3000:]}")
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    return {**json.loads(line[7:]), "wall_s": time.perf_counter() - t0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--presets",
        nargs="+",
        default=["small", "paper"],
        help="network presets or config names (e.g. pretrained:v2)",
    )
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=10, help="timed steps (paper: at most 3)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per subprocess")


def run(args: argparse.Namespace) -> dict:
    results = []
    for preset in args.presets:
        steps = min(args.steps, 3) if preset == "paper" else args.steps
        preset_name = preset.replace(":", "-")
        with tempfile.TemporaryDirectory(prefix=f"bench-train-{preset_name}-") as cache:
            for mode in ("cold", "warm"):
                r = {**run_child(preset, args.batch_size, steps, cache, args.timeout), "cache": mode}
                results.append(r)
                print(
                    f"{preset:6s} {mode:4s} batch {r['batch_size']} "
                    f"{r['image_size'][0]}x{r['image_size'][1]} "
                    f"D={r['num_planes']}: first step {r['first_step_s']:.1f} s, process start to first step "
                    f"{r['process_to_first_step_s']:.1f} s, {r['steps_per_s']:.3f} steps/s "
                    f"({r['samples_per_s']:.2f} samples/s) on {r['device']}",
                    flush=True,
                )
    return {"runs": results}
