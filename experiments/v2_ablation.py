"""Issue 34's bias study: the pretrained:v2 recipe with one of its switches off (or one added), several
seeds, scored on the held-out renders and on real frames, each beside `fill`.

    tdc-jax render --out data/tabletop_v2 --scenes 300 --perspectives 5 --size 320x240 --aspects 4:3,16:9 \\
        --spp 8 --seed 0 --test-fraction 0.1
    python experiments/frames_layout.py /path/to/transcg_sample /tmp/frames
    python experiments/v2_ablation.py --data data/tabletop_v2 --frames /tmp/frames --steps 500 \\
        --json experiments/results/v2_ablation.json

Each variant x seed is `tdc-jax train --config pretrained:v2 --set seed=S --set steps=N ...` in its own
run directory under --workdir (a rerun resumes it or reports it finished), then `tdc-jax evaluate
--workdir RUN --frames DIR`. Writes OUT (every run's figures and, per variant, their mean and sample
standard deviation over seeds) and OUT.md (the table). Takes here: about 24 min a run of 500 steps on
the 2-core AVX2 machine (2.1-2.3 s a step, a minute of compile, two of validation and the frame).
experiments/results/v2_ablation.* were measured on render version 6 (the render above with
`--generator-version 6`).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from tdc_jax import files
from tdc_jax.data.io import read_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments.bench.common import commit, machine  # noqa: E402

VARIANTS: dict[str, list[str]] = {  # name: --set overrides of pretrained:v2
    "v2": [],
    "no_fill": ["model.fill_input_holes=False"],  # DFNet's fix of its near bias, off
    "no_scale_aug": ["data.depth_scale_range=None"],
    "mask_loss_only": ["loss.everywhere=0"],  # the paper's in-mask depth terms only
    "depth_prior": ["model.input_depth_prior=True"],  # added: the single view as a residual over its input
    # pretrained:v3 with a mask head that sees no depth: does "a hole means glass" cost it the real frames?
    "mask_image_only": ["model.input_depth_prior=True", "model.mask_depth_cues=False"],
    # pretrained:v3 with the wide invalid border on either side: the Kinect frame's 6% right band
    "border_either": ["model.input_depth_prior=True", "data.border_right_prob=0.5"],
}
# (label, where in the run's figures): the renders' validation rows, then the real frames' summary.
FIGURES = {
    "renders single RMSE": ("val", "rows", "depth_single", "rmse"),
    "renders single bias": ("val", "rows", "depth_single", "bias"),
    "renders fused RMSE": ("val", "rows", "depth", "rmse"),
    "renders fill RMSE": ("val", "rows", "fill", "rmse"),
    "renders mask IoU": ("val", "mask_iou"),
    "frames single RMSE": ("frames", "rows", "depth_single", "rmse"),
    "frames single bias": ("frames", "rows", "depth_single", "bias"),
    "frames single / fill": ("frames", "rmse_vs_fill", "depth_single"),
    "frames two views / fill": ("frames", "rmse_vs_fill", "depth"),
    "frames fill RMSE": ("frames", "rows", "fill", "rmse"),
    "frames mask IoU": ("frames", "mask_iou"),
    "frames net/raw off mask": ("frames", "network_raw_ratio", "depth_single"),
}


def _run(argv: list[str]) -> None:
    print("+ " + shlex.join(argv), flush=True)
    subprocess.run(argv, check=True)


def train_and_score(run_dir: Path, overrides: list[str], seed: int, args: argparse.Namespace) -> dict:
    sets = [
        f"data.root={args.data}",
        f"seed={seed}",
        f"steps={args.steps}",
        f"eval_every={args.steps}",
        *args.set,
    ]
    train = ["tdc-jax", "train", "--config", "pretrained:v2", "--workdir", str(run_dir), "--no-progress"]
    _run(train + [a for s in sets + overrides for a in ("--set", s)])
    val = read_json(run_dir / "summary.json", "run summary")["val"]
    return {"val": val, "frames": score_frames(run_dir, args.frames, run_dir / "frames_eval")}


def score_frames(run_dir: Path, frames: Path, out: Path, step: int | None = None) -> dict:
    """`tdc-jax evaluate --frames` of the run (checkpoint `step`, default the latest) into `out`, unless
    out/metrics.json is there already; returns that metrics.json."""
    if not (out / "metrics.json").is_file():
        argv = ["tdc-jax", "evaluate", "--workdir", str(run_dir), "--frames", str(frames), "--out", str(out)]
        _run(argv + (["--step", str(step)] if step is not None else []) + ["--no-progress"])
    return read_json(out / "metrics.json", "frames metrics")


def figures(run: dict[str, Any], labels: list[str] | None = None) -> dict[str, float]:
    """The FIGURES named by `labels` (default: all) of one run."""
    out = {}
    for label in labels or FIGURES:
        value: Any = run
        for key in FIGURES[label]:
            value = value[key]
        out[label] = float(value)
    return out


def summarise(per_seed: list[dict[str, float]]) -> dict[str, dict[str, float | None]]:
    """Mean and sample standard deviation over seeds (None for one seed) of every figure."""
    stats = {}
    for label in FIGURES:
        a = np.asarray([r[label] for r in per_seed], np.float64)
        stats[label] = {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else None}
    return stats


def markdown(result: dict[str, Any]) -> str:
    names = list(result["variants"])
    lines = [f"| figure | {' | '.join(names)} |", "|---|" + "---|" * len(names)]
    for label in FIGURES:
        cells = []
        for name in names:
            s = result["variants"][name]["stats"][label]
            cells.append(f"{s['mean']:.4f}" + (f" ± {s['std']:.4f}" if s["std"] is not None else ""))
        lines.append(f"| {label} | {' | '.join(cells)} |")
    seeds = {name: sorted(v["runs"]) for name, v in result["variants"].items()}
    return (
        f"pretrained:v2 variants, {result['steps']} steps, seeds {seeds} (mean ± sample std):\n\n"
        + "\n".join(lines)
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="the rendered set (tdc-jax render, above)")
    p.add_argument(
        "--frames", type=Path, required=True, help="real frames with ground truth (evaluate --frames)"
    )
    p.add_argument("--variants", nargs="+", default=["v2", "no_fill"], choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--workdir", type=Path, default=Path("runs/v2_ablation"), help="one run directory per run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override of every run")
    p.add_argument("--json", type=Path, required=True, help="where the figures go (and OUT.md beside it)")
    args = p.parse_args(argv)
    for path, what in ((args.data, "--data"), (args.frames, "--frames")):
        if not path.is_dir():
            p.error(f"{what} {path}: no such directory")
    result: dict[str, Any] = {
        "command": shlex.join(
            ["python", "experiments/v2_ablation.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "commit": commit(),
        "machine": machine(),
        "steps": args.steps,
        "variants": {},
    }
    runs: dict[str, dict[int, dict[str, float]]] = {name: {} for name in args.variants}
    for seed in args.seeds:  # seed-major: one seed of every variant first
        for name in args.variants:
            run = train_and_score(args.workdir / f"{name}_s{seed}", VARIANTS[name], seed, args)
            runs[name][seed] = figures(run)
            result["variants"] = {
                n: {"overrides": VARIANTS[n], "runs": r, "stats": summarise(list(r.values()))}
                for n, r in runs.items()
                if r
            }
            files.write_json(args.json, result)  # after each run: what is done is kept
            files.write_text(args.json.with_suffix(".md"), markdown(result) + "\n")
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
