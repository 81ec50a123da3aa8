"""The `tdc-jax` command line: a thin front over the library.

Each subcommand is registered by one `_add_<name>(subparsers)` function that declares its arguments and
sets `handler`; handlers import the library lazily so `tdc-jax --help` stays instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tdc_jax import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tdc-jax",
        description="Transparent-object depth completion: single-view RGB-D completion fused with "
        "multi-view plane-sweep stereo (JAX/Flax).",
    )
    parser.add_argument("--version", action="version", version=f"tdc-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # subcommands are registered here as they land: _add_<name>(sub)
    _add_train(sub)
    _add_render(sub)
    _add_check_data(sub)
    _add_evaluate(sub)
    _add_predict(sub)
    return parser


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train (or resume) a network in a run directory",
        description="Train, or resume from the latest checkpoint in --workdir. With no --data the built-in "
        "synthetic set is rendered once into the user cache and reused. A finished run is only reported "
        "(raise --steps to continue it, or --overwrite to start afresh).",
    )
    p.add_argument("--workdir", required=True, help="run directory (checkpoints, metrics.jsonl, images)")
    p.add_argument("--config", default="demo", help="name in experiments/ or a .py path (default: demo)")
    p.add_argument("--data", help="dataset root directory (default: the built-in synthetic set)")
    p.add_argument("--dataset", choices=("transcg", "clearpose", "synthetic"),
                   help="layout of --data (default: transcg when --data is given)")
    p.add_argument("--steps", type=int, help="number of optimizer steps (overrides the config)")
    p.add_argument("--batch-size", type=int, help="global batch size (overrides the config)")
    p.add_argument("--checkpoint-every", type=int, help="steps between checkpoints")
    p.add_argument("--log-every", type=int, help="steps between metrics.jsonl records")
    p.add_argument("--eval-every", type=int, help="steps between validations (0 = only at the end)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, repeatable (e.g. --set model.num_planes=8 --set seed=1)")
    p.add_argument("--overwrite", action="store_true", help="delete earlier run artefacts first")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. for log files)")
    p.add_argument("--coordinator", help="multi-host: coordinator host:port (or $TDC_COORDINATOR)")
    p.add_argument("--num-processes", type=int, help="multi-host: process count (or $TDC_NUM_PROCESSES)")
    p.add_argument("--process-id", type=int, help="multi-host: this process's index (or $TDC_PROCESS_ID)")
    p.set_defaults(handler=_train)


def _train(args: argparse.Namespace) -> int:
    from tdc_jax.train import distributed

    # Before anything touches a device: jax.distributed must come first.
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    from tdc_jax.train.config import load_config
    from tdc_jax.train.loop import NonFiniteLossError, train

    flags = {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "checkpoint_every": args.checkpoint_every,
        "log_every": args.log_every,
        "eval_every": args.eval_every,
    }
    overrides = [f"{k}={v}" for k, v in flags.items() if v is not None]
    if args.steps is not None:
        overrides.append("epochs=None")  # an explicit step count wins over an epoch-based recipe
    if args.data is not None:
        overrides += [f"data.dataset={args.dataset or 'transcg'}", f"data.root={args.data}"]
    elif args.dataset not in (None, "synthetic"):
        print(f"error: --dataset {args.dataset} needs --data ROOT (the dataset directory)", file=sys.stderr)
        return 2
    try:
        config = load_config(args.config, overrides + args.overrides)
        summary = train(config, args.workdir, overwrite=args.overwrite, progress=not args.no_progress)
    except NonFiniteLossError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 130 if summary.get("interrupted") else 0


def _parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H) for argparse."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 160x120 (WxH), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render",
        help="render a synthetic transparent-object dataset (TransCG layout) with Mitsuba 3",
        description="Render random table-top scenes with glass objects seen by a two-camera rig, in the "
        "TransCG layout (tdc_jax.data.TransCG reads it). Deterministic from --seed; rerunning the same "
        "command resumes an interrupted render. Writes OUT/contact_sheet.png to check the views by eye.",
    )
    p.add_argument("--out", required=True, help="dataset directory to create or resume")
    p.add_argument("--scenes", type=int, default=8, help="number of scenes (default: 8)")
    p.add_argument("--perspectives", type=int, default=4, help="rig poses per scene (default: 4)")
    p.add_argument("--size", type=_parse_size, default=(160, 120), help="image size WxH (default: 160x120)")
    p.add_argument("--spp", type=int, default=16, help="path-tracing samples per pixel (default: 16)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="share of scenes in the test split")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_render)


def _render(args: argparse.Namespace) -> int:
    import time

    from tdc_jax.data.render import render_dataset

    t0 = time.perf_counter()
    try:
        root = render_dataset(
            args.out, args.scenes, image_size=args.size, spp=args.spp, seed=args.seed,
            perspectives_per_scene=args.perspectives, test_fraction=args.test_fraction,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"rendered {args.scenes} scenes x {args.perspectives} perspectives into {root} "
          f"in {time.perf_counter() - t0:.1f} s; contact sheet: {root / 'contact_sheet.png'}")
    return 0


def _add_check_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check-data",
        help="scan a dataset and list every missing or malformed file",
        description="Read every file of a TransCG- or ClearPose-layout dataset and print each problem "
        "found (missing files, unreadable or truncated PNGs, non-16-bit depth, bad calibration, "
        "mismatched sizes), then a summary. Exit status 1 when there are problems.",
    )
    p.add_argument("root", help="dataset root directory")
    p.add_argument("--format", choices=("transcg", "clearpose"), default="transcg", help="dataset layout")
    p.add_argument("--threads", type=int, help="parallel readers (default: one per CPU core)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_check_data)


def _check_data(args: argparse.Namespace) -> int:
    from tdc_jax.data.check import check_dataset

    report = check_dataset(args.root, args.format, progress=not args.no_progress, threads=args.threads)
    for line in report.problems + report.notes:
        print(line)
    print(report.summary())
    return 0 if report.ok else 1


def _refuse_existing_out(out: Path, overwrite: bool) -> None:
    """--out must be new (or empty) unless --overwrite: results of an earlier run are not clobbered."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"--out {out} already exists and is not empty; pass --overwrite to replace "
                              "its files")


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score a trained run on a test set (TransCG metrics) and write depth / error images",
        description="Load a checkpoint of --workdir and report RMSE, REL, MAE and delta accuracies over the "
        "transparent mask for the restored depth, both branches and the raw input depth. Default data: the "
        "run's own test split (for the built-in synthetic set, its cached render). Writes OUT/metrics.json "
        "and OUT/images/ (default OUT: WORKDIR/eval/<dataset>-<split>-step<N>).",
    )
    p.add_argument("--workdir", required=True, help="training run directory (holds checkpoints/)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    p.add_argument("--data", help="dataset root directory (default: the run's own data)")
    p.add_argument("--dataset", choices=("transcg", "clearpose", "synthetic"),
                   help="layout of --data (default: transcg when --data is given, else the run's dataset)")
    p.add_argument("--split", default="test", help="split to score (default: test; ClearPose also "
                   "set1_test, ...)")
    p.add_argument("--category", help="ClearPose test category (e.g. heavy_occlusion; default: all)")
    p.add_argument("--extrinsic", help="TransCG T_camera2_camera1.npy when not at its standard place")
    p.add_argument("--out", help="output directory (default: WORKDIR/eval/<dataset>-<split>-step<N>)")
    p.add_argument("--batch-size", type=int, help="batch size (default: the run's eval_batch_size)")
    p.add_argument("--max-batches", type=int, help="score only the first N batches")
    p.add_argument("--max-images", type=int, default=8, help="images written to OUT/images (default: 8)")
    p.add_argument("--overwrite", action="store_true", help="write into an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    from tdc_jax.train.evaluate import evaluate_run, format_metrics_table, resolve_step

    dataset = args.dataset or ("transcg" if args.data else None)
    try:
        if args.batch_size is not None and args.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
        step, config = resolve_step(args.workdir, args.step)
        if args.out:
            out = Path(args.out)
        else:
            name = "-".join(x for x in (dataset or config.data.dataset, args.split, args.category) if x)
            out = Path(args.workdir) / "eval" / f"{name}-step{step}"
        _refuse_existing_out(out, args.overwrite)
        report = evaluate_run(
            args.workdir, out, step=step, dataset=dataset, root=args.data, split=args.split,
            category=args.category, extrinsic_path=args.extrinsic, batch_size=args.batch_size,
            max_batches=args.max_batches, max_images=args.max_images, progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{report['config']} step {report['step']} on {report['dataset']} {report['split']}"
          f"{' ' + report['category'] if report['category'] else ''} ({report['num_samples']} samples, "
          f"{report['root']}):")
    print(format_metrics_table(report["metrics"]))
    print(f"wrote {out / 'metrics.json'} and {out / 'images'}")
    return 0


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict",
        help="restore the depth of your own RGB-D frame (plus source views) with a trained run",
        description="Read a reference RGB image, its raw depth (16-bit PNG, or .npy), the transparent-object "
        "mask, one or more source RGB images with intrinsics and relative poses (T_src_ref: X_src = T @ "
        "X_ref, metres), resize them to the model's image size (intrinsics scaled to match), run the "
        "network and write OUT/depth.png (uint16, millimetres), .npy maps (metres), colour PNGs and "
        "prediction.json (the intrinsics of the output size).",
    )
    p.add_argument("--workdir", required=True, help="training run directory (holds checkpoints/)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    p.add_argument("--rgb", required=True, help="reference colour image (PNG)")
    p.add_argument("--depth", required=True, help="reference raw depth: 16-bit PNG (--depth-scale) or .npy")
    p.add_argument("--mask", required=True, help="transparent-object mask PNG (non-zero = transparent)")
    p.add_argument("--source", action="append", required=True, help="source colour image (PNG), repeatable")
    p.add_argument("--intrinsics", required=True,
                   help="reference 3x3 intrinsics at --rgb's size: .npy, .json ([[..]] / fx,fy,cx,cy), .txt")
    p.add_argument("--source-intrinsics", action="append",
                   help="intrinsics of the source views: once (shared) or once per --source "
                   "(default: --intrinsics)")
    p.add_argument("--pose", action="append", required=True,
                   help="T_src_ref 4x4 (or 3x4) per --source, in the order of --source (.npy/.json/.txt)")
    p.add_argument("--depth-scale", type=float, default=1000.0,
                   help="depth PNG units per metre (default: 1000 = millimetres; TransCG L515: 4000)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true", help="write into an existing non-empty --out")
    p.set_defaults(handler=_predict)


def _predict(args: argparse.Namespace) -> int:
    from tdc_jax import predict as pred

    out = Path(args.out)
    try:
        _refuse_existing_out(out, args.overwrite)
        # Every input file is validated before the (slower) model load.
        frames = pred.load_frames(
            args.rgb, args.depth, args.mask, args.source, args.intrinsics, args.pose,
            source_intrinsics=args.source_intrinsics, depth_scale=args.depth_scale,
        )
        from tdc_jax.train.checkpoint import load_for_inference
        from tdc_jax.train.evaluate import resolve_step

        step, _ = resolve_step(args.workdir, args.step)
        model, config = load_for_inference(args.workdir, step)
        m = config.model
        sample = pred.prepare_sample(frames, m.image_size, (m.depth_min, m.depth_max))
        outputs = pred.predict(model, sample)
        info = {"workdir": str(Path(args.workdir).absolute()), "step": step, "config": config.name,
                "inputs": {"rgb": args.rgb, "depth": args.depth, "mask": args.mask, "source": args.source}}
        pred.write_prediction(out, sample, outputs, (m.depth_min, m.depth_max), info)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not sample["mask"].any():
        print("warning: the mask has no transparent pixel at the model's size; the depth is still written",
              file=sys.stderr)
    d = outputs["depth"]
    print(f"restored depth {d.shape[1]}x{d.shape[0]} ({float(d.min()):.3f}-{float(d.max()):.3f} m) with "
          f"{config.name} step {step}; wrote {out}/depth.png (mm), depth.npy (m) and colour PNGs")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    return int(handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
