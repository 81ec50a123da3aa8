"""Speed and memory of TDCNet on this machine (a benchmark, not a test).

    python experiments/bench_model.py                       # paper preset at 320x240 (batch 4), then small
    python experiments/bench_model.py --presets small --json /tmp/bench_model.json

For each preset: parameter count, compile time and steady time of the jitted, donated train step (the
real `tdc_jax.train.step`, Adam, batch B), compile time and time of a batch-1 forward pass in eval mode,
the FLOPs of both programs from XLA's cost analysis (and the GFLOP/s they imply; a plain fp32 matrix
product reaches about 125 GFLOP/s on the 2-core project machine), and the process's peak resident memory.
Times are medians over --repeats runs after one warm-up. The persistent compilation cache is disabled
so compile times are cold.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from _timing import median_seconds  # experiments/_timing.py, beside this script
from flax import nnx

from tdc_jax.losses import LossWeights
from tdc_jax.model import ModelConfig, TDCNet, example_batch
from tdc_jax.model.flops import gflop, work_gflop
from tdc_jax.train.state import TrainState
from tdc_jax.train.step import make_train_step


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux reports KiB


def bench(cfg: ModelConfig, batch_size: int, repeats: int, train: bool) -> dict[str, float]:
    res: dict[str, float] = {}
    t = time.perf_counter()
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    res["init_s"] = time.perf_counter() - t
    graphdef, params, rest = nnx.split(net, nnx.Param, ...)
    res["params"] = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))

    if train:
        tx = optax.adam(1e-4)

        def make_step():
            return make_train_step(graphdef, tx, optax.constant_schedule(1e-4), LossWeights())

        step_fn = jax.jit(make_step(), donate_argnums=0)
        state = TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=tx.init(params))
        batch = jax.device_put(example_batch(batch_size, cfg.num_source_views, cfg.image_size))
        rng = jax.random.key(0)
        t = time.perf_counter()
        compiled = step_fn.lower(state, batch, rng).compile()
        res["train_compile_s"] = time.perf_counter() - t
        res["train_gflop"] = work_gflop(make_step, state, batch, rng)
        box = [state]

        def run_step():
            box[0], metrics = compiled(box[0], batch, rng)
            jax.block_until_ready(metrics["loss"])

        res["train_step_s"] = median_seconds(run_step, repeats)
        res["train_gflops_per_s"] = res["train_gflop"] / res["train_step_s"]
        net = nnx.merge(graphdef, box[0].params, box[0].rest)

    net.eval()
    graphdef, state = nnx.split(net)
    fwd = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b)["depth"])
    batch1 = jax.device_put(example_batch(1, cfg.num_source_views, cfg.image_size, seed=1))
    t = time.perf_counter()
    compiled = fwd.lower(state, batch1).compile()
    res["infer_compile_s"] = time.perf_counter() - t
    res["infer_gflop"] = gflop(compiled)
    res["infer_s"] = median_seconds(lambda: jax.block_until_ready(compiled(state, batch1)), repeats)
    res["infer_gflops_per_s"] = res["infer_gflop"] / res["infer_s"]
    res["peak_rss_gib"] = peak_rss_gib()
    return res


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--presets", nargs="+", default=["paper", "small"])
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-train", action="store_true", help="only the inference pass")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)

    if len(args.presets) > 1:
        # One process per preset: peak resident memory is per process and never goes down.
        results = {}
        for name in args.presets:
            with tempfile.TemporaryDirectory() as tmp:
                out = os.path.join(tmp, "res.json")
                cmd = [
                    sys.executable,
                    __file__,
                    "--presets",
                    name,
                    "--batch-size",
                    str(args.batch_size),
                    "--repeats",
                    str(args.repeats),
                    "--json",
                    out,
                ] + (["--no-train"] if args.no_train else [])
                subprocess.run(cmd, check=True)
                with open(out) as f:
                    results.update(json.load(f))
    else:
        name = args.presets[0]
        cfg = ModelConfig.preset(name)
        w, h = cfg.image_size
        print(
            f"== {name}: {w}x{h}, {cfg.num_planes} planes, batch {args.batch_size} "
            f"(backend {jax.default_backend()}, {jax.device_count()} device(s))",
            flush=True,
        )
        res = bench(cfg, args.batch_size, args.repeats, train=not args.no_train)
        results = {name: {"image_size": [w, h], "batch_size": args.batch_size, **res}}
        for k, v in res.items():
            print(f"  {k:<20} {v:,.3f}" if isinstance(v, float) else f"  {k:<20} {v:,}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
