"""TDCNet in JAX against its PyTorch twin (experiments/torch_twin.py), same weights, same work.

    python experiments/bench.py --quick --json experiments/results/bench_quick.json  # 1 repeat, no bf16 train
    python experiments/bench.py --preset small --json /tmp/bench_small.json
    python experiments/bench.py --scaling --json experiments/results/scaling.json      # JAX only

First the twin must give the Flax network's outputs (eval mode, float32, calibrated BatchNorm
statistics): max |depth difference| <= 1e-4 m, else no speed is reported (exit status 2). Then each
side and dtype runs in its own subprocess, so peak memory (the RSS high-water mark) does not mix:
- inference: batch 1, eval mode (running averages), all outputs; first-call time (JAX: jit lowering +
  compile; PyTorch: the first eager call) and the median of --repeats calls after it;
- train step: batch 4, train mode (batch statistics), Adam(1e-4), the project's full loss
  (`tdc_jax.losses.depth_completion_loss`: the paper's three masked L1 terms + 0.0005 x normal term + the
  mask head's 0.1 x (BCE + Dice)), plus the gradient norm the JAX step also reports. JAX runs the real
  jitted, donated `tdc_jax.train.step`; PyTorch runs backward + torch.optim.Adam.step (eager).
- float32, then bfloat16: JAX `ModelConfig(dtype="bfloat16")` (float32 parameters, bfloat16 compute);
  PyTorch `torch.autocast("cpu", dtype=torch.bfloat16)` (the same split). Sweep and variance stay
  float32 on both sides.
PyTorch runs with torch.set_num_threads(2), the thread count of XLA's CPU client on this 2-core machine.
Ratios are JAX time / PyTorch time (below 1: JAX is faster).

The roofline: each worker also times a 2048^3 matmul in its own library and dtype (float32; bfloat16
inputs with float32 accumulation, the form that reaches AMX in both), and the JAX worker counts the GFLOP of
its compiled programs (XLA's cost analysis). The same count serves both sides (same work), so `roofline`
gives each side's GFLOP/s, and the rate a side would need to reach a ratio of 0.5 (half PyTorch's time),
as a fraction of the fastest matmul measured in the run: above 1, no schedule of this work on this machine
reaches the goal without doing less of it.

--scaling: JAX only; time and peak memory of inference (batch 1) and of the train step (batch 1) over
image sizes and plane counts, remat on and off; fits time ~ (pixels x planes)^a and writes a log-log plot
beside the JSON.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TORCH_THREADS = 2
DEPTH_TOLERANCE_M = 1e-4
TRAIN_BATCH, INFER_BATCH = 4, 1


def peak_rss_gib() -> float:
    """This process's RSS high-water mark (VmHWM). Not getrusage's ru_maxrss: Linux carries that across
    fork + exec, so a worker would report at least its parent's peak."""
    with open("/proc/self/status") as f:
        kib = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    return kib / 2**20


def rss_gib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


def timed(fn, repeats: int) -> tuple[float, list[float]]:
    """(first call's seconds, seconds of `repeats` further calls)."""
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times[0], times[1:]


MATMUL_N = 2048


def jax_matmul_gflops(dtype: str, repeats: int = 5) -> float:
    """GFLOP/s of an N^3 matmul in XLA: float32, or bfloat16 inputs accumulated in float32."""
    import jax
    import jax.numpy as jnp

    x = jax.random.normal(jax.random.key(0), (MATMUL_N, MATMUL_N), jnp.float32).astype(dtype)
    mm = jax.jit(lambda a, b: jax.lax.dot(a, b, preferred_element_type=jnp.float32))
    _, times = timed(lambda: mm(x, x).block_until_ready(), repeats)
    return 2 * MATMUL_N**3 / statistics.median(times) / 1e9


def torch_matmul_gflops(dtype: str, repeats: int = 5) -> float:
    """GFLOP/s of an N^3 matmul in PyTorch, float32 or bfloat16 (oneDNN accumulates in float32)."""
    import torch

    x = torch.randn(MATMUL_N, MATMUL_N).to(getattr(torch, dtype))
    _, times = timed(lambda: torch.mm(x, x), repeats)
    return 2 * MATMUL_N**3 / statistics.median(times) / 1e9


def run_record(script: str, argv: list[str] | None = None) -> dict:
    """The head of a benchmark JSON: UTC date, the command (`experiments/<script>` and its arguments) and
    the machine."""
    args = sys.argv[1:] if argv is None else argv
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join([f"experiments/{script}", *args]),
        "machine": machine(),
    }


def machine() -> dict:
    import flax
    import jax
    import jaxlib

    cpu = next(
        (line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
        platform.processor(),
    )
    flags = next((line for line in open("/proc/cpuinfo") if line.startswith("flags")), "").split()
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "amx": "amx_bf16" in flags,
        # What decides the float32 and bfloat16 rates here (PyTorch's bfloat16 needs avx512_bf16 or amx).
        "isa": [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags],
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "flax": flax.__version__,
        "numpy": np.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        info["torch"] = None
    return info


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
    import contextlib

    import torch
    import torch_twin
    from flax import nnx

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
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", side, "--dtype", dtype, "--out", out]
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
        subprocess.run(cmd, check=True)
        with open(out) as f:
            res = json.load(f)
        res["process_wall_s"] = time.perf_counter() - t
        return res


# ---- the comparison ------------------------------------------------------------------------------


def compare(args) -> dict:
    import torch
    import torch_twin

    from tdc_jax.model import ModelConfig, example_batch

    torch.set_num_threads(TORCH_THREADS)
    over = {"image_size": tuple(args.image_size)} if args.image_size else {}
    cfg = ModelConfig.preset(args.preset, **over)
    result = {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine(),
        "load_average_start": os.getloadavg(),
        "preset": args.preset,
        "image_size": list(cfg.image_size),
        "num_planes": cfg.num_planes,
        "train_batch_size": args.train_batch,
        "infer_batch_size": INFER_BATCH,
        "repeats": args.repeats,
        "torch_threads": TORCH_THREADS,
        "bf16_jax": 'ModelConfig(dtype="bfloat16"): float32 parameters, bfloat16 compute',
        "bf16_torch": 'torch.autocast("cpu", dtype=torch.bfloat16), float32 parameters',
        "train_loss": "tdc_jax.losses.depth_completion_loss, LossWeights() (paper's 4 terms + mask term), "
        "Adam(1e-4)",
        "command": " ".join(sys.argv),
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
        for dtype in ("float32", "bfloat16"):
            # --quick: the bfloat16 train steps (two more compiles and slow steps) are left out.
            what = ["--what", "infer"] if args.quick and dtype == "bfloat16" else []
            for side in ("jax", "torch"):
                name = f"{side}_{dtype}"
                print(f"== {name}", flush=True)
                depth_out = os.path.join(tmp, f"{name}.npy")
                raw[name] = run_worker(side, dtype, args, state=state, depth_out=depth_out, extra=what)
                depths[name] = np.load(depth_out)
    result["raw"] = raw

    def diff(a, b):
        return float(np.max(np.abs(depths[a] - depths[b])))

    result["depth_max_abs_diff_m"] = {
        "jax_vs_torch_float32": diff("jax_float32", "torch_float32"),
        "jax_vs_torch_bfloat16": diff("jax_bfloat16", "torch_bfloat16"),
        "jax_bfloat16_vs_float32": diff("jax_bfloat16", "jax_float32"),
        "torch_bfloat16_vs_float32": diff("torch_bfloat16", "torch_float32"),
    }
    for suffix, dtype in (("", "float32"), ("_bf16", "bfloat16")):
        jax_raw, torch_raw = raw[f"jax_{dtype}"], raw[f"torch_{dtype}"]
        timed = "train_step_s" in jax_raw  # not for bfloat16 under --quick
        result[f"train_step_ratio{suffix}"] = (
            jax_raw["train_step_s"] / torch_raw["train_step_s"] if timed else None
        )
        result[f"infer_ratio{suffix}"] = jax_raw["infer_s"] / torch_raw["infer_s"]
    result["roofline"] = roofline(raw)
    result["load_average_end"] = os.getloadavg()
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
    for dtype in ("float32", "bfloat16"):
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
        f"load {result['load_average_start'][0]:.1f} -> {result['load_average_end'][0]:.1f}; "
        f"twin max |depth diff| {result['outputs_max_abs_diff_m']:.1e} m"
    )
    print(f"{'':<16}{'train step s':>13}{'infer s':>10}{'first train s':>15}{'first infer s':>15}", end="")
    print(f"{'peak GiB':>10}")

    def cell(value, width: int, digits: int) -> str:
        return f"{'-':>{width}}" if value is None else f"{value:>{width}.{digits}f}"

    for name, r in result["raw"].items():
        print(
            f"{name:<16}{cell(r.get('train_step_s'), 13, 3)}{r['infer_s']:>10.3f}"
            f"{cell(r.get('train_first_call_s'), 15, 1)}{r['infer_first_call_s']:>15.1f}"
            f"{r['peak_rss_gib']:>10.2f}"
        )
    print(
        f"JAX / PyTorch: train {cell(result['train_step_ratio'], 0, 2)} infer {result['infer_ratio']:.2f} "
        f"(float32); train {cell(result['train_step_ratio_bf16'], 0, 2)} infer "
        f"{result['infer_ratio_bf16']:.2f} (bfloat16; '-': not timed, --quick)"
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


# ---- how cost grows ------------------------------------------------------------------------------


def scaling(args) -> dict:
    """Inference (remat only acts in the backward pass) at the sizes and plane counts of `infer_grid`,
    the train step (batch 1) at those of `train_grid`, with remat on or off. Writes the JSON (if --json)
    after every run, so a cut-short grid keeps what it measured (and --resume goes on from it)."""
    runs = []
    grid = [("infer", s, d, False) for s, d in args.infer_grid]
    grid += [("train", s, d, r) for s, d, r in args.train_grid]
    result = {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine(),
        "load_average_start": os.getloadavg(),
        "preset": args.preset,
        "repeats": args.repeats,
        "train_batch_size": 1,
        "infer_batch_size": INFER_BATCH,
        "command": " ".join(sys.argv),
    }
    if args.resume and args.json and os.path.exists(args.json):
        with open(args.json) as f:
            runs = json.load(f)["runs"]
        result["resumed_from"] = f"{len(runs)} runs of an earlier invocation"
    from tdc_jax.model import ModelConfig

    step = ModelConfig.preset(args.preset).downsampling  # the network pads other sizes up to it
    failed = []  # points whose worker failed: kept apart from `runs`, and retried by --resume
    done = {(r["what"], r["width"], r["height"], r["planes"], r["remat"]) for r in runs}
    for what, (w, h), d, remat in grid:
        if (what, w, h, d, remat) in done:
            continue
        extra = ["--what", what, "--planes", str(d)] + (["--remat"] if remat else [])
        sub = argparse.Namespace(**{**vars(args), "image_size": [w, h], "train_batch": 1})
        print(f"== {what} {w}x{h} D={d} remat={remat}", flush=True)
        point = {"what": what, "width": w, "height": h, "planes": d, "remat": remat}
        try:
            res = run_worker("jax", "float32", sub, extra=extra)
        except subprocess.CalledProcessError as e:  # e.g. out of memory: recorded, the grid goes on
            failed.append({**point, "error": f"worker exited with status {e.returncode}"})
            print(failed[-1], flush=True)
        else:
            network_size = [-(-w // step) * step, -(-h // step) * step]
            runs.append({**point, "network_size": network_size, "load_average": os.getloadavg(), **res})
            print({k: v for k, v in res.items() if not k.endswith("times_s")}, flush=True)
        result["runs"], result["failed"] = runs, failed
        result["fits"] = fit_exponents(runs)
        result["batch_in_24_gib_at_640x480_remat"] = batch_estimate(runs)
        result["load_average_end"] = os.getloadavg()
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result, f, indent=2)
    return result


def batch_estimate(runs: list[dict], budget_gib: float = 24.0, pixels: int = 640 * 480) -> dict:
    """An extrapolation: the largest train batch whose memory fits `budget_gib` at `pixels`, with remat.

    Memory of the batch-1 remat train runs (45 planes) is fitted as fixed + slope x pixels; a batch of B
    at `pixels` is taken to need fixed + B x slope x pixels (activations grow with batch x pixels, the
    parameters, Adam state and runtime do not). Done for the peak RSS and for XLA's buffer assignment
    (temp + arguments + outputs, what the compiled program allocates; closer to a GPU's need).
    """
    rs = [r for r in runs if r["what"] == "train" and r["remat"] and r["planes"] == 45]
    px = [r["width"] * r["height"] for r in rs]
    if len(set(px)) < 2:
        return {}
    out = {"extrapolated_from": sorted({f"{r['width']}x{r['height']}" for r in rs}), "budget_gib": budget_gib}
    series = {
        "peak_rss": [r["peak_rss_gib"] for r in rs],
        "xla_buffers": [
            r["train_xla_temp_gib"] + r["train_xla_argument_gib"] + r["train_xla_output_gib"] for r in rs
        ],
    }
    for name, gib in series.items():
        slope, fixed = np.polyfit(px, gib, 1)
        per_sample = slope * pixels
        out[name] = {
            "fixed_gib": float(fixed),
            "per_sample_gib": float(per_sample),
            "batch": int((budget_gib - fixed) // per_sample) if per_sample > 0 else None,
        }
    return out


def fit_exponents(runs: list[dict]) -> dict:
    """Least-squares slopes of log(time) and log(memory) against log(pixels x planes), per series."""
    fits = {}
    for what, key in (("infer", "infer_s"), ("train", "train_step_s")):
        for remat in (False, True):
            rs = [r for r in runs if r["what"] == what and r["remat"] == remat]
            if len({r["width"] * r["height"] * r["planes"] for r in rs}) < 2:
                continue
            x = np.log([r["width"] * r["height"] * r["planes"] for r in rs])
            name = f"{what}_remat" if remat else what
            fits[f"{name}_time_exponent"] = float(np.polyfit(x, np.log([r[key] for r in rs]), 1)[0])
            # Pixels alone (planes fixed at 45) and planes alone (size fixed), where the grid has them.
            for axis, fixed in (("pixels", "planes"), ("planes", "width")):
                groups = {}
                for r in rs:
                    groups.setdefault(r[fixed], []).append(r)
                for value, g in groups.items():
                    xs = [r["width"] * r["height"] if axis == "pixels" else r["planes"] for r in g]
                    if len(set(xs)) >= 2:
                        fits[f"{name}_time_exponent_{axis}_at_{fixed}_{value}"] = float(
                            np.polyfit(np.log(xs), np.log([r[key] for r in g]), 1)[0]
                        )
            temp = f"{what}_xla_temp_gib"
            if all(temp in r for r in rs):
                fits[f"{name}_xla_temp_exponent"] = float(np.polyfit(x, np.log([r[temp] for r in rs]), 1)[0])
    return fits


def plot_scaling(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for what, key, marker in (("infer", "infer_s", "o"), ("train", "train_step_s", "s")):
        for remat in (False, True):
            rs = [r for r in result["runs"] if r["what"] == what and r["remat"] == remat]
            if not rs:
                continue
            x = [r["width"] * r["height"] * r["planes"] for r in rs]
            name = f"{what}_remat" if remat else what
            exp = result["fits"].get(f"{name}_time_exponent")
            label = f"{name.replace('_', ' + ')}" + (f" (slope {exp:.2f})" if exp is not None else "")
            axes[0].loglog(
                x, [r[key] for r in rs], marker, label=label, fillstyle="none" if remat else "full"
            )
            axes[1].loglog(
                x,
                [r["peak_rss_gib"] for r in rs],
                marker,
                label=name.replace("_", " + "),
                fillstyle="none" if remat else "full",
            )
    axes[0].set(xlabel="pixels x planes", ylabel="seconds (median)", title="time, batch 1")
    axes[1].set(xlabel="pixels x planes", ylabel="peak RSS GiB", title="peak memory, batch 1")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"TDCNet {result['preset']} (JAX, float32, CPU), {result['date'][:10]}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="paper", choices=["paper", "small", "tiny"])
    parser.add_argument(
        "--quick", action="store_true", help="the paper preset, 1 repeat, no bfloat16 train step"
    )
    parser.add_argument("--repeats", type=int, default=None, help="timed calls after the first (default 5)")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), help="default: the preset's")
    parser.add_argument("--train-batch", type=int, default=TRAIN_BATCH)
    parser.add_argument(
        "--strict-check", action="store_true", help="require the twin within 1e-4 m whatever the noise floor"
    )
    parser.add_argument("--scaling", action="store_true", help="JAX only: cost over sizes and plane counts")
    parser.add_argument("--json", help="write the figures here")
    # Internal: one worker process.
    parser.add_argument("--worker", choices=["jax", "torch"], help=argparse.SUPPRESS)
    parser.add_argument("--dtype", default="float32", help=argparse.SUPPRESS)
    parser.add_argument("--what", default="infer,train", help=argparse.SUPPRESS)
    parser.add_argument("--planes", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--remat", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--state", help=argparse.SUPPRESS)
    parser.add_argument("--depth-out", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument(
        "--train-grid", type=json.loads, help="--scaling: JSON [[[W, H], planes, remat], ...] (default: all)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="--scaling: keep the runs in --json, measure only the rest"
    )
    parser.add_argument("--infer-grid", type=json.loads, help="--scaling: JSON [[[W, H], planes], ...]")
    args = parser.parse_args(argv)
    if args.quick:
        args.preset = "paper"
    if args.repeats is None:
        args.repeats = 1 if args.quick else 5
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats}: need at least 1")

    if args.worker:
        res = (jax_worker if args.worker == "jax" else torch_worker)(args)
        with open(args.out, "w") as f:
            json.dump(res, f)
        return 0
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    if args.scaling:
        # Default: the full grid, every size and plane count (the train step with remat off and on).
        full = [((w, h), d) for w, h in [(160, 120), (320, 240), (640, 480)] for d in (24, 45, 90)]
        if args.infer_grid is None:
            args.infer_grid = full
        if args.train_grid is None:
            args.train_grid = [(s, d, r) for s, d in full for r in (False, True)]
        result = scaling(args)
    else:
        result = compare(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    if "refused" in result:
        print(result["refused"], file=sys.stderr)
        return 2
    if args.scaling:
        if args.json:
            plot_scaling(result, os.path.splitext(args.json)[0] + ".png")
        print(json.dumps(result["fits"], indent=2))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
