"""The learning curve of one training run on real frames: each kept checkpoint of RUN scored by `tdc-jax
evaluate --workdir RUN --step S --frames DIR` beside `fill`, with the run's own validation on renders at
the steps where it validated.

    python experiments/frames_layout.py /path/to/transcg_sample /tmp/frames
    python experiments/frames_curve.py --workdir runs/pretrained_v2_long --frames /tmp/frames \\
        --json experiments/results/pretrained_v2_long_curve.json

Writes OUT (per step: the frames' figures of experiments/v2_ablation.py and the renders' single-view and
fused RMSE over `fill` where the run validated), OUT.md (the table) and OUT.png (the ratios to `fill`
against the step). A step already scored (RUN/frames_curve/stepS/metrics.json) is read, not scored again:
rerun it as checkpoints arrive. Takes here: about a minute a checkpoint on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from tdc_jax import files
from tdc_jax.visualize import plot_loss_curve

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments.bench.common import commit, machine  # noqa: E402
from experiments.v2_ablation import FIGURES, figures, score_frames  # noqa: E402

FRAME_FIGURES = [label for label, path in FIGURES.items() if path[0] == "frames"]
PLOTTED = ("frames single / fill", "frames two views / fill", "renders single / fill", "renders fused / fill")


def checkpoint_steps(workdir: Path) -> list[int]:
    """The steps of RUN's kept checkpoints, in order."""
    ckpt = workdir / "checkpoints"
    if not ckpt.is_dir():
        raise FileNotFoundError(f"{workdir}: no checkpoints/ (not a training run directory?)")
    return sorted(int(p.name) for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit())


def render_ratios(workdir: Path) -> dict[int, dict[str, float]]:
    """Per validated step of RUN's metrics.jsonl: single-view and fused RMSE over `fill`'s, on renders."""
    out = {}
    lines = (
        (workdir / "metrics.jsonl").read_text().splitlines() if (workdir / "metrics.jsonl").is_file() else []
    )
    for line in lines:
        rec = json.loads(line)
        if "val/fill/rmse" in rec:
            fill = rec["val/fill/rmse"]
            out[int(rec["step"])] = {
                "renders single / fill": rec["val/depth_single/rmse"] / fill,
                "renders fused / fill": rec["val/depth/rmse"] / fill,
            }
    return out


def score(workdir: Path, step: int, frames: Path) -> dict[str, float]:
    metrics = score_frames(workdir, frames, workdir / "frames_curve" / f"step{step}", step)
    return figures({"frames": metrics}, FRAME_FIGURES)


def markdown(result: dict[str, Any]) -> str:
    labels = [*FRAME_FIGURES, "renders single / fill", "renders fused / fill"]
    lines = ["| step | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for step, row in result["steps"].items():
        lines.append(f"| {step} | " + " | ".join(f"{row[k]:.4f}" if k in row else "-" for k in labels) + " |")
    return f"{result['workdir']} on the frames of {result['frames']}:\n\n" + "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", type=Path, required=True, help="a training run directory")
    p.add_argument(
        "--frames", type=Path, required=True, help="real frames with ground truth (evaluate --frames)"
    )
    p.add_argument(
        "--json", type=Path, required=True, help="where the curve goes (OUT.md, OUT.png beside it)"
    )
    args = p.parse_args(argv)
    if not args.frames.is_dir():
        p.error(f"--frames {args.frames}: no such directory")
    try:
        steps = checkpoint_steps(args.workdir)
    except FileNotFoundError as e:
        p.error(str(e))
    if not steps:
        p.error(f"--workdir {args.workdir}: no checkpoint yet")
    renders = render_ratios(args.workdir)
    rows = {s: score(args.workdir, s, args.frames) | renders.get(s, {}) for s in steps}
    result = {
        "command": shlex.join(
            ["python", "experiments/frames_curve.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "commit": commit(),
        "machine": machine(),
        "workdir": str(args.workdir),
        "frames": str(args.frames),
        "steps": rows,
    }
    files.write_json(args.json, result)
    files.write_text(args.json.with_suffix(".md"), markdown(result) + "\n")
    series = {k: [rows[s].get(k, float("nan")) for s in steps] for k in PLOTTED}
    plot_loss_curve(steps, series, args.json.with_suffix(".png"), f"{args.workdir.name}: RMSE / fill", "o")
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
