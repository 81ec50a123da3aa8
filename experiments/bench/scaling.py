"""How the network's cost grows: JAX inference and train step (batch 1) over image sizes x plane counts.

    python -m experiments.bench scaling --repeats 1 --json experiments/results/scaling_amd.json

The `paper` network in float32 (JAX only), inference (batch 1) at every point of `--infer-grid` and the
train step (batch 1) at every point of `--train-grid`, remat off and on; default: sizes {160x120, 320x240,
640x480} x planes {24, 45, 90}. Each point runs in its own process (the network benchmark's JAX worker),
so peak memory does not mix. Fits time ~ (pixels x planes)^a, per axis too, extrapolates the train batch
that fits 24 GiB at 640x480, and writes a log-log plot beside the JSON. The JSON is written after every
point, so a cut-short grid keeps what it measured and `--resume` goes on from it.

Takes here: about 32 min for the default grid at 1 repeat on the 2-core AMD machine (the workers' wall
times in scaling_amd.json); --quick (the `tiny` preset, one inference and one train point) took 2 min
beside a training job on 2026-12-17, most of it two processes compiling.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess

import numpy as np

from experiments.bench.network import INFER_BATCH, run_worker

NEEDS = ()
QUICK = {
    "preset": "tiny",
    "repeats": 1,
    "infer_grid": [[[32, 24], 8]],
    "train_grid": [[[32, 24], 8, False]],
}
FULL = [((w, h), d) for w, h in [(160, 120), (320, 240), (640, 480)] for d in (24, 45, 90)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper", choices=["paper", "small", "tiny"])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls after the first (default 5)")
    parser.add_argument(
        "--infer-grid", type=json.loads, default=FULL, help="JSON [[[W, H], planes], ...] (default: all)"
    )
    parser.add_argument(
        "--train-grid",
        type=json.loads,
        default=[(s, d, r) for s, d in FULL for r in (False, True)],
        help="JSON [[[W, H], planes, remat], ...] (default: all, remat off and on)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="keep the runs in --json, measure only the rest"
    )


def run(args: argparse.Namespace) -> dict:
    result = scaling(args)
    if args.json:
        plot_scaling(result, args.record, os.path.splitext(args.json)[0] + ".png")
    print(json.dumps(result["fits"], indent=2))
    return result


def scaling(args) -> dict:
    """Inference (remat only acts in the backward pass) at the sizes and plane counts of `infer_grid`,
    the train step (batch 1) at those of `train_grid`, with remat on or off. Saves the JSON (if --json)
    after every run, so a cut-short grid keeps what it measured (and --resume goes on from it)."""
    runs = []
    grid = [("infer", s, d, False) for s, d in args.infer_grid]
    grid += [("train", s, d, r) for s, d, r in args.train_grid]
    result = {
        "preset": args.preset,
        "repeats": args.repeats,
        "train_batch_size": 1,
        "infer_batch_size": INFER_BATCH,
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
        sub = argparse.Namespace(preset=args.preset, repeats=args.repeats, image_size=[w, h], train_batch=1)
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
        args.save(result)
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


def plot_scaling(result: dict, record: dict, path: str) -> None:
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
    when = f"{record['date'][:10]}, {record['commit']}, {record['machine']['cpu']}"
    fig.suptitle(f"TDCNet {result['preset']} (JAX, float32, CPU), {when}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
