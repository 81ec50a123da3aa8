"""The whole network in JAX against its PyTorch twin (experiments/torch_twin.py): time, memory, FLOPs.

    python -m experiments.bench network --json experiments/results/bench_paper_amd.json
    python -m experiments.bench network --preset small --json experiments/results/bench_small_amd.json

Takes here: about 7 min for `paper` (5 repeats), 2 min for `small`, on the 2-core AMD machine (the
workers' wall times in bench_paper_amd.json and bench_small_amd.json); --quick: the `tiny` preset, 1
repeat. Needs PyTorch: pip install -e '.[bench]'.

First the twin must give the Flax network's outputs (eval mode, float32, calibrated BatchNorm
statistics): max |depth difference| <= 1e-4 m, else no speed is reported (exit status 2). Then each
side and dtype runs in its own subprocess, so peak memory (the RSS high-water mark) does not mix:
- inference: batch 1, eval mode (running averages), all outputs; first-call time (JAX: jit lowering +
  compile; PyTorch: the first eager call) and the median of --repeats calls after it;
- train step: batch 4, train mode (batch statistics), Adam(1e-4), the project's full loss
  (`tdc_jax.losses.depth_completion_loss`: the paper's three masked L1 terms + 0.0005 x normal term + the
  mask head's 0.1 x (BCE + Dice)), plus the gradient norm the JAX step also reports. JAX runs the real
  jitted, donated `tdc_jax.train.step`; PyTorch runs backward + torch.optim.Adam.step (eager).
- float32, then bfloat16 (unless `--dtypes float32`): JAX `ModelConfig(dtype="bfloat16")` (float32
  parameters, bfloat16 compute); PyTorch `torch.autocast("cpu", dtype=torch.bfloat16)` (the same split).
  Sweep and variance stay float32 on both sides.
PyTorch runs with torch.set_num_threads(2), the thread count of XLA's CPU client on this 2-core machine.
Ratios are JAX time / PyTorch time (below 1: JAX is faster).

The roofline: each worker also times a 2048^3 matmul in its own library and dtype (float32; bfloat16
inputs with float32 accumulation, the form that reaches AMX in both), and the JAX worker counts the GFLOP of
its compiled programs (XLA's cost analysis). The same count serves both sides (same work), so `roofline`
gives each side's GFLOP/s, and the rate a side would need to reach a ratio of 0.5 (half PyTorch's time),
as a fraction of the fastest matmul measured in the run: above 1, no schedule of this work on this machine
reaches the goal without doing less of it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from experiments.bench.common import (
    MATMUL_N,
    ROOT,
    TORCH_THREADS,
    jax_matmul_gflops,
    peak_rss_gib,
    rss_gib,
    timed,
    torch_matmul_gflops,
)

NEEDS = ("torch",)
QUICK = {"preset": "tiny", "repeats": 1}
DEPTH_TOLERANCE_M = 1e-4
DTYPES = ("float32", "bfloat16")
TRAIN_BATCH, INFER_BATCH = 4, 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper", choices=["paper", "small", "tiny"])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls after the first (default 5)")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), help="default: the preset's")
    parser.add_argument("--train-batch", type=int, default=TRAIN_BATCH)
    parser.add_argument(
        "--strict-check", action="store_true", help="require the twin within 1e-4 m whatever the noise floor"
    )
    parser.add_argument(
        "--dtypes",
        type=_dtypes,
        default=DTYPES,
        help="float32,bfloat16 (default) or float32: float32 alone where the CPU has no native bfloat16 "
        "(PyTorch's autocast inference then takes minutes a call)",
    )


def _dtypes(text: str) -> tuple[str, ...]:
    dtypes = tuple(d.strip() for d in text.split(",") if d.strip())
    if "float32" not in dtypes or any(d not in DTYPES for d in dtypes):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected float32 or float32,bfloat16 (float32 is the reference)"
        )
    return tuple(d for d in DTYPES if d in dtypes)


def run(args: argparse.Namespace) -> dict:
    if args.repeats < 1:
        raise SystemExit(f"--repeats={args.repeats}: need at least 1")
    result = compare(args)
    if "refused" not in result:
        print_table(result)
    return result


# ---- the workers: one side, one dtype, one process ------------------------------------------------


def _model_config(args):
    from tdc_jax.model import ModelConfig

    over = {"dtype": args.dtype, "remat": args.remat}
    if args.image_size:
        over["image_size"] = tuple(args.image_size)
    if args.planes:
        over["num_planes"] = args.planes
    return ModelConfig.preset(args.preset, **over)


def _load_state(model, path: str) -> None:
    """Copies the arrays saved by `_save_state` into `model` (same structure)."""
    import jax.numpy as jnp
    from flax import nnx

    saved = np.load(path)
    flat = nnx.to_flat_state(nnx.state(model))
    for key, var in flat:
        var.set_value(jnp.asarray(saved["/".join(map(str, key))]))
    nnx.update(model, nnx.from_flat_state(flat))


def _save_state(model, path: str) -> None:
    from flax import nnx

    flat = nnx.to_flat_state(nnx.state(model))
    np.savez(path, **{"/".join(map(str, k)): np.asarray(v.get_value()) for k, v in flat})


def _memory_analysis(compiled) -> dict:
    m = compiled.memory_analysis()
    if m is None:
        return {}
    return {
        "xla_temp_gib": m.temp_size_in_bytes / 2**30,
        "xla_argument_gib": m.argument_size_in_bytes / 2**30,
        "xla_output_gib": m.output_size_in_bytes / 2**30,
    }


def jax_worker(args) -> dict:
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from tdc_jax.losses import LossWeights
    from tdc_jax.model import TDCNet, example_batch
    from tdc_jax.model.flops import gflop, work_gflop
    from tdc_jax.train.state import TrainState
    from tdc_jax.train.step import make_train_step

    jax.config.update("jax_enable_compilation_cache", False)
    cfg = _model_config(args)
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    if args.state:
        _load_state(net, args.state)
    res = {"rss_after_setup_gib": rss_gib(), "matmul_gflops": jax_matmul_gflops(args.dtype)}
    if "infer" in args.what:
        net.eval()
        graphdef, state = nnx.split(net)
        fwd = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b))
        batch1 = jax.device_put(example_batch(INFER_BATCH, 1, cfg.image_size, seed=1))
        t = time.perf_counter()
        compiled = fwd.lower(state, batch1).compile()
        res["infer_compile_s"] = time.perf_counter() - t
        res["infer_gflop"] = gflop(compiled)
        res.update({f"infer_{k}": v for k, v in _memory_analysis(compiled).items()})
        box = []
        first, times = timed(lambda: box.append(jax.block_until_ready(compiled(state, batch1))), args.repeats)
        res["infer_first_call_s"] = res["infer_compile_s"] + first
        res["infer_times_s"] = times
        res["infer_s"] = statistics.median(times)
        res["infer_peak_rss_gib"] = peak_rss_gib()
        if args.depth_out:
            np.save(args.depth_out, np.asarray(box[-1]["depth"], np.float32))
        del box
    if "train" in args.what:
        net.train()
        graphdef, params, rest = nnx.split(net, nnx.Param, ...)
        tx = optax.adam(1e-4)

        def make_step():
            return make_train_step(graphdef, tx, optax.constant_schedule(1e-4), LossWeights())

        step_fn = jax.jit(make_step(), donate_argnums=0)
        state = TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=tx.init(params))
        batch = jax.device_put(example_batch(args.train_batch, 1, cfg.image_size, seed=2))
        rng = jax.random.key(0)
        t = time.perf_counter()
        compiled = step_fn.lower(state, batch, rng).compile()
        res["train_compile_s"] = time.perf_counter() - t
        res["train_gflop"] = work_gflop(make_step, state, batch, rng)
        res.update({f"train_{k}": v for k, v in _memory_analysis(compiled).items()})
        box = [state]
        losses = []

        def run_step():
            box[0], metrics = compiled(box[0], batch, rng)
            losses.append(float(metrics["loss"]))

        first, times = timed(run_step, args.repeats)
        res["train_first_call_s"] = res["train_compile_s"] + first
        res["train_times_s"] = times
        res["train_step_s"] = statistics.median(times)
        res["train_first_loss"] = losses[0]
    res["peak_rss_gib"] = peak_rss_gib()
    return res


def torch_worker(args) -> dict:
    import torch
    from flax import nnx

    from experiments import torch_twin
    from tdc_jax.model import TDCNet, example_batch

    torch.set_num_threads(TORCH_THREADS)
    cfg = _model_config(args).replace(dtype="float32")  # the twin's precision is set by autocast
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    if args.state:
        _load_state(net, args.state)
    twin = torch_twin.from_flax(net)
    del net

    def autocast():
        if args.dtype == "bfloat16":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    res = {
        "rss_after_setup_gib": rss_gib(),
        "torch_threads": torch.get_num_threads(),
        "matmul_gflops": torch_matmul_gflops(args.dtype),
    }
    if "infer" in args.what:
        twin.eval()
        batch1 = torch_twin.torch_batch(example_batch(INFER_BATCH, 1, cfg.image_size, seed=1))
        box = []

        def infer():
            with torch.inference_mode(), autocast():
                box.append(twin(batch1))

        first, times = timed(infer, args.repeats)
        res["infer_first_call_s"] = first
        res["infer_times_s"] = times
        res["infer_s"] = statistics.median(times)
        res["infer_peak_rss_gib"] = peak_rss_gib()
        if args.depth_out:
            np.save(args.depth_out, box[-1]["depth"].float().numpy())
        del box
    if "train" in args.what:
        twin.train()
        opt = torch.optim.Adam(twin.parameters(), lr=1e-4)
        batch = torch_twin.torch_batch(example_batch(args.train_batch, 1, cfg.image_size, seed=2))
        losses = []

        def step():
            opt.zero_grad(set_to_none=True)
            with autocast():
                loss = torch_twin.depth_completion_loss(twin(batch), batch)
            loss.backward()
            torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in twin.parameters()]))
            opt.step()
            losses.append(float(loss))

        first, times = timed(step, args.repeats)
        res["train_first_call_s"] = first
        res["train_times_s"] = times
        res["train_step_s"] = statistics.median(times)
        res["train_first_loss"] = losses[0]
    res["peak_rss_gib"] = peak_rss_gib()
    return res


def run_worker(side: str, dtype: str, args, *, state=None, depth_out=None, extra=()) -> dict:
    """Runs one worker in a fresh process and returns its figures."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "res.json")
        cmd = [sys.executable, "-m", "experiments.bench.network", side, "--dtype", dtype, "--out", out]
        cmd += [
            "--preset",
            args.preset,
            "--repeats",
            str(args.repeats),
            "--train-batch",
            str(args.train_batch),
        ]
        if args.image_size:
            cmd += ["--image-size", *map(str, args.image_size)]
        if state:
            cmd += ["--state", state]
        if depth_out:
            cmd += ["--depth-out", depth_out]
        cmd += list(extra)
        t = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT)
        with open(out) as f:
            res = json.load(f)
        res["process_wall_s"] = time.perf_counter() - t
        return res


# ---- the comparison ------------------------------------------------------------------------------


def compare(args) -> dict:
    import torch

    from experiments import torch_twin
    from tdc_jax.model import ModelConfig, example_batch

    torch.set_num_threads(TORCH_THREADS)
    over = {"image_size": tuple(args.image_size)} if args.image_size else {}
    cfg = ModelConfig.preset(args.preset, **over)
    result = {
        "preset": args.preset,
        "image_size": list(cfg.image_size),
        "num_planes": cfg.num_planes,
        "train_batch_size": args.train_batch,
        "infer_batch_size": INFER_BATCH,
        "repeats": args.repeats,
        "dtypes": list(args.dtypes),
        "torch_threads": TORCH_THREADS,
        "bf16_jax": 'ModelConfig(dtype="bfloat16"): float32 parameters, bfloat16 compute',
        "bf16_torch": 'torch.autocast("cpu", dtype=torch.bfloat16), float32 parameters',
        "train_loss": "tdc_jax.losses.depth_completion_loss, LossWeights() (paper's 4 terms + mask term), "
        "Adam(1e-4)",
    }
    t = time.perf_counter()
    model = torch_twin.calibrated_model(cfg)
    check = torch_twin.output_diffs(model, example_batch(1, 1, cfg.image_size, seed=1))
    result["twin_check"] = {**check, "seconds": time.perf_counter() - t}
    result["outputs_max_abs_diff_m"] = check["depth_max_abs_diff"]
    # The gate: 1e-4 m, or (unless --strict-check) twice the float32 noise floor where that is larger --
    # at the paper's size torch's own two conv backends disagree by ~1.4e-4 m (its single-view branch
    # amplifies rounding), while a porting error shows up at 1e-2 m and more.
    noise = check["depth_noise_floor_m"]
    tolerance = DEPTH_TOLERANCE_M if args.strict_check else max(DEPTH_TOLERANCE_M, 2 * noise)
    result["twin_check"]["tolerance_m"] = tolerance
    result["twin_check"]["within_1e-4_m"] = check["depth_max_abs_diff"] <= DEPTH_TOLERANCE_M
    print(
        f"twin check ({args.preset}, {cfg.width}x{cfg.height}, float32): max |depth diff| = "
        f"{check['depth_max_abs_diff']:.2e} m (float32 noise floor {noise:.2e} m, tolerance {tolerance:.2e})",
        flush=True,
    )
    if not check["depth_max_abs_diff"] <= tolerance:
        result["refused"] = f"twin differs by more than {tolerance:.2e} m: no speed reported"
        return result

    with tempfile.TemporaryDirectory() as tmp:
        state = os.path.join(tmp, "state.npz")
        _save_state(model, state)
        del model
        raw, depths = {}, {}
        for dtype in args.dtypes:
            for side in ("jax", "torch"):
                name = f"{side}_{dtype}"
                print(f"== {name}", flush=True)
                depth_out = os.path.join(tmp, f"{name}.npy")
                raw[name] = run_worker(side, dtype, args, state=state, depth_out=depth_out)
                depths[name] = np.load(depth_out)
    result["raw"] = raw

    def diff(a, b):
        return float(np.max(np.abs(depths[a] - depths[b])))

    pairs = {
        "jax_vs_torch_float32": ("jax_float32", "torch_float32"),
        "jax_vs_torch_bfloat16": ("jax_bfloat16", "torch_bfloat16"),
        "jax_bfloat16_vs_float32": ("jax_bfloat16", "jax_float32"),
        "torch_bfloat16_vs_float32": ("torch_bfloat16", "torch_float32"),
    }
    result["depth_max_abs_diff_m"] = {k: diff(a, b) for k, (a, b) in pairs.items() if a in raw and b in raw}
    for suffix, dtype in (("", "float32"), ("_bf16", "bfloat16")):
        if dtype not in args.dtypes:
            continue
        jax_raw, torch_raw = raw[f"jax_{dtype}"], raw[f"torch_{dtype}"]
        result[f"train_step_ratio{suffix}"] = jax_raw["train_step_s"] / torch_raw["train_step_s"]
        result[f"infer_ratio{suffix}"] = jax_raw["infer_s"] / torch_raw["infer_s"]
    result["roofline"] = roofline(raw)
    return result


def roofline(raw: dict) -> dict:
    """GFLOP/s of each timed call, and what the 0.5x goal would ask of this machine (see the docstring)."""
    gflop = {"train": raw["jax_float32"]["train_gflop"], "infer": raw["jax_float32"]["infer_gflop"]}
    keys = {"train": "train_step_s", "infer": "infer_s"}
    out = {
        "gflop": gflop,
        "gflop_source": (
            "XLA cost analysis of the JAX float32 programs: inference compiled, the train step lowered "
            "with XLA's own conv weight gradients (flops.work_gflop); the same work on both sides"
        ),
        "matmul_n": MATMUL_N,
        "matmul_gflops": {name: r["matmul_gflops"] for name, r in raw.items()},
        "achieved_gflops": {
            name: {what: gflop[what] / r[key] for what, key in keys.items() if key in r}
            for name, r in raw.items()
        },
    }
    for dtype in (d for d in DTYPES if f"jax_{d}" in raw):
        ceiling = max(raw[f"{side}_{dtype}"]["matmul_gflops"] for side in ("jax", "torch"))
        for what, key in keys.items():
            torch_s = raw[f"torch_{dtype}"].get(key)
            if torch_s is None:
                continue
            needed = gflop[what] / (0.5 * torch_s)
            out[f"goal_{what}_{dtype}"] = {
                "seconds": 0.5 * torch_s,
                "gflops_needed": needed,
                "fastest_matmul_gflops": ceiling,
                "fraction_of_fastest_matmul": needed / ceiling,
            }
    return out


def print_table(result: dict) -> None:
    print(
        f"\n{result['preset']} {result['image_size'][0]}x{result['image_size'][1]}, "
        f"{result['num_planes']} planes; "
        f"load {os.getloadavg()[0]:.1f}; "
        f"twin max |depth diff| {result['outputs_max_abs_diff_m']:.1e} m"
    )
    print(f"{'':<16}{'train step s':>13}{'infer s':>10}{'first train s':>15}{'first infer s':>15}", end="")
    print(f"{'peak GiB':>10}")

    for name, r in result["raw"].items():
        print(
            f"{name:<16}{r['train_step_s']:>13.3f}{r['infer_s']:>10.3f}"
            f"{r['train_first_call_s']:>15.1f}{r['infer_first_call_s']:>15.1f}{r['peak_rss_gib']:>10.2f}"
        )
    print(
        f"JAX / PyTorch: train {result['train_step_ratio']:.2f} infer {result['infer_ratio']:.2f} (float32)"
        + (
            f"; train {result['train_step_ratio_bf16']:.2f} infer {result['infer_ratio_bf16']:.2f} (bfloat16)"
            if "train_step_ratio_bf16" in result
            else ""
        )
    )
    roof = result["roofline"]
    print(
        f"GFLOP (XLA): train step {roof['gflop']['train']:.4g}, inference {roof['gflop']['infer']:.4g}; "
        "matmul GFLOP/s: " + ", ".join(f"{k} {v:.0f}" for k, v in roof["matmul_gflops"].items())
    )
    for name, rates in roof["achieved_gflops"].items():
        print(f"  {name}: " + ", ".join(f"{what} {v:.0f} GFLOP/s" for what, v in rates.items()))
    for key, goal in roof.items():
        if key.startswith("goal_"):
            print(
                f"  {key}: {goal['seconds']:.3f} s needs {goal['gflops_needed']:.0f} GFLOP/s = "
                f"{goal['fraction_of_fastest_matmul']:.2f} x the fastest matmul"
            )


def worker_main(argv: list[str] | None = None) -> int:
    """One worker process: `python -m experiments.bench.network SIDE --out RES.json [options]`."""
    parser = argparse.ArgumentParser(description="one side and dtype of the network benchmark (internal)")
    parser.add_argument("side", choices=["jax", "torch"])
    parser.add_argument("--out", required=True)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--what", default="infer,train")
    parser.add_argument("--planes", type=int)
    parser.add_argument("--remat", action="store_true")
    parser.add_argument("--state")
    parser.add_argument("--depth-out")
    add_arguments(parser)
    args = parser.parse_args(argv)
    res = (jax_worker if args.side == "jax" else torch_worker)(args)
    with open(args.out, "w") as f:
        json.dump(res, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(worker_main())
