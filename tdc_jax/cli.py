"""The `tdc-jax` command line: a thin front over the library.

Each subcommand is registered by one `_add_<name>(subparsers)` function that declares its arguments and
sets `handler`; handlers import the library lazily so `tdc-jax --help` stays instant.
"""

from __future__ import annotations

import argparse
import re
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
    p.add_argument(
        "--config",
        default="demo",
        help="NAME[:VARIANT] of an installed config (demo, smoke, transcg, clearpose[:no_injection"
        "|:no_injection_unet|:no_refinement], pretrained[:stage2|:v2], study[:VARIANT]; listed in "
        "tdc_jax/configs/__init__.py) or a path to a .py file, which is executed (default: demo)",
    )
    p.add_argument("--data", help="dataset root directory (default: the built-in synthetic set)")
    p.add_argument(
        "--dataset",
        choices=("transcg", "clearpose", "synthetic"),
        help="layout of --data (default: transcg when --data is given)",
    )
    p.add_argument("--steps", type=int, help="number of optimizer steps (overrides the config)")
    p.add_argument("--batch-size", type=int, help="global batch size (overrides the config)")
    p.add_argument("--checkpoint-every", type=int, help="steps between checkpoints")
    p.add_argument("--log-every", type=int, help="steps between metrics.jsonl records")
    p.add_argument("--eval-every", type=int, help="steps between validations (0 = only at the end)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, repeatable (e.g. --set model.num_planes=8 --set seed=1)",
    )
    p.add_argument("--overwrite", action="store_true", help="delete earlier run artefacts first")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. for log files)")
    p.add_argument("--coordinator", help="multi-host: coordinator host:port (or $TDC_COORDINATOR)")
    p.add_argument("--num-processes", type=int, help="multi-host: process count (or $TDC_NUM_PROCESSES)")
    p.add_argument("--process-id", type=int, help="multi-host: this process's index (or $TDC_PROCESS_ID)")
    p.set_defaults(handler=_train)


PRETRAINED_PREFIX = "pretrained:"  # init_from=pretrained:NAME: a shipped network's weights file


def _train(args: argparse.Namespace) -> int:
    from tdc_jax.train import signals

    signals.install()  # first: a Ctrl-C during the imports and start-up below still stops the run
    from tdc_jax.train import distributed

    # Before anything touches a device: jax.distributed must come first.
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except ValueError as e:
        print(f"error: {e} (flags: --coordinator, --num-processes, --process-id)", file=sys.stderr)
        return 2
    import jax

    from tdc_jax.train.checkpoint import CorruptCheckpointError
    from tdc_jax.train.config import load_config
    from tdc_jax.train.loop import NonFiniteLossError, train
    from tdc_jax.train.rundir import RunLockedError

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
    intended = {item.split("=", 1)[0].strip() for item in args.overrides}
    try:
        config = load_config(args.config, overrides + args.overrides)
        if (config.init_from or "").startswith(PRETRAINED_PREFIX):
            from tdc_jax import pretrained

            name = config.init_from[len(PRETRAINED_PREFIX) :]
            config = config.replace(init_from=str(pretrained.weights_file(name)))
        summary = train(
            config, args.workdir, overwrite=args.overwrite, progress=not args.no_progress, intended=intended
        )
    except NonFiniteLossError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (ValueError, OSError, RunLockedError, CorruptCheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except jax.errors.JaxRuntimeError as e:
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        print(
            f"error: out of memory ({str(e).splitlines()[0]}): lower --batch-size or model.image_size, or "
            f"set model.remat=true (checkpoints already in {args.workdir} are kept)",
            file=sys.stderr,
        )
        return 1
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


def _allow_negative_sizes(p: argparse.ArgumentParser) -> None:
    """Let a value such as -64x48 reach its type (which names the flag and what is wrong). argparse takes
    an argument that starts with '-' for an option unless it looks like a negative number ('-64', '-6.4'),
    and then says only "--size: expected one argument". No option of ours looks like a number, so here
    every argument that starts with '-' and a digit is a value (as Python 3.13's argparse decides)."""
    p._negative_number_matcher = re.compile(r"^-\.?\d")  # argparse has no public switch for it


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render",
        help="render a synthetic transparent-object dataset (TransCG layout) with Mitsuba 3",
        description="Render random table-top scenes with glass objects seen by a two-camera rig, in the "
        "TransCG layout (tdc_jax.data.TransCG reads it). Deterministic from --seed; rerunning the same "
        "command resumes an interrupted render. Writes OUT/contact_sheet.png to check the views by eye.",
    )
    _allow_negative_sizes(p)
    p.add_argument("--out", required=True, help="dataset directory to create or resume")
    p.add_argument("--scenes", type=int, default=8, help="number of scenes (default: 8)")
    p.add_argument("--perspectives", type=int, default=4, help="rig poses per scene (default: 4)")
    p.add_argument("--size", type=_parse_size, default=(160, 120), help="image size WxH (default: 160x120)")
    p.add_argument("--spp", type=int, default=16, help="path-tracing samples per pixel (default: 16)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="share of scenes in the test split")
    p.add_argument(
        "--aspects",
        default=None,
        help="image shapes drawn per scene, comma-separated from 4:3,16:9 (e.g. 4:3,16:9: a 320-wide "
        "--size gives 320x240 and 320x180 scenes); default: every image at --size",
    )
    p.add_argument(
        "--variant",
        choices=("auto", "scalar_rgb", "llvm_ad_rgb"),
        default="auto",
        help="Mitsuba variant; auto (default): the vectorised llvm_ad_rgb where libLLVM >= 16 is installed "
        "(about 2x faster per core; Debian 12: apt install libllvm19), else scalar_rgb",
    )
    p.add_argument(
        "--workers", type=int, default=None, help="render processes (default: one per core); same output"
    )
    p.add_argument(
        "--sensor",
        choices=("statistical", "stereo"),
        default="statistical",
        help="what makes the raw depth: statistical (default), a model fitted to measured D435 statistics; "
        "stereo, a simulated active-stereo camera (projected dots, two IR renders, StereoSGBM) off the "
        "glass and the statistical model on it (3.3x the render time, measured at 160x120)",
    )
    p.add_argument(
        "--generator-version",
        type=int,
        default=None,
        help="the scene generator's version (default: the newest; an older one this code still renders, "
        "such as 6, re-renders its set exactly)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_render)


def _render(args: argparse.Namespace) -> int:
    import time

    from tdc_jax.data.render import RENDER_VERSION, default_workers, render_dataset

    t0 = time.perf_counter()
    try:
        root = render_dataset(
            args.out,
            args.scenes,
            image_size=args.size,
            spp=args.spp,
            seed=args.seed,
            perspectives_per_scene=args.perspectives,
            test_fraction=args.test_fraction,
            aspects=tuple(a.strip() for a in args.aspects.split(",")) if args.aspects else None,
            variant=args.variant,
            workers=args.workers or default_workers(),
            sensor=args.sensor,
            version=RENDER_VERSION if args.generator_version is None else args.generator_version,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        f"rendered {args.scenes} scenes x {args.perspectives} perspectives into {root} "
        f"in {time.perf_counter() - t0:.1f} s; contact sheet: {root / 'contact_sheet.png'}"
    )
    return 0


def _add_check_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check-data",
        help="scan a dataset and list every missing or malformed file",
        description="Read every file of a TransCG- or ClearPose-layout dataset and print each problem "
        "found (missing files, unreadable or truncated PNGs, non-16-bit depth, bad calibration, "
        "mismatched sizes, raw depth in other units, which train refuses too), then a summary. Exit "
        "status 1 when there are problems.",
    )
    p.add_argument("root", help="dataset root directory")
    p.add_argument("--format", choices=("transcg", "clearpose"), default="transcg", help="dataset layout")
    p.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=(0.3, 1.5),
        help="the model's plane range in metres: some raw depth must lie in it, and ground truth outside "
        "it is reported (default: 0.3 1.5)",
    )
    p.add_argument("--threads", type=int, help="parallel readers (default: one per CPU core)")
    p.add_argument(
        "--stats",
        action="store_true",
        help="also print the depth sensor's statistics (holes, see-through and correct returns in the "
        "mask, holes outside it and around it) beside the ranges measured on real RealSense D435 frames",
    )
    p.add_argument("--stats-figure", metavar="PNG", help="with --stats: their histograms over the views")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_check_data)


def _check_data(args: argparse.Namespace) -> int:
    from tdc_jax.data.check import check_dataset

    lo, hi = args.depth_range
    if not 0.0 <= lo < hi:
        print(
            f"error: --depth-range MIN MAX must satisfy 0 <= MIN < MAX (metres), got {lo:g} {hi:g}",
            file=sys.stderr,
        )
        return 2
    if args.threads is not None and args.threads < 1:
        print(f"error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    # Refused before the scan, which can take minutes on a full dataset.
    if (args.stats or args.stats_figure) and args.format != "transcg":
        print("error: --stats reads the TransCG layout only", file=sys.stderr)
        return 2
    if args.stats_figure and Path(args.stats_figure).is_dir():
        print(
            f"error: --stats-figure {args.stats_figure} is a directory; give the PNG file to write, "
            f"e.g. {Path(args.stats_figure) / 'sensor_stats.png'}",
            file=sys.stderr,
        )
        return 2
    report = check_dataset(
        args.root, args.format, progress=not args.no_progress, threads=args.threads, depth_range=(lo, hi)
    )
    for line in report.problems + report.notes:
        print(line)
    print(report.summary())
    if args.stats or args.stats_figure:
        from tdc_jax.data import stats

        rows = stats.transcg_view_stats(args.root, progress=not args.no_progress)
        print(f"sensor statistics over {len(rows)} camera views:")
        print(stats.format_table(stats.summarize(rows)))
        if args.stats_figure:
            print(f"wrote {stats.sensor_stats_figure(rows, args.stats_figure, title=Path(args.root).name)}")
    return 0 if report.ok else 1


def _refuse_existing_out(out: Path, overwrite: bool) -> None:
    """--out must be new (or empty) unless --overwrite: results of an earlier run are not clobbered."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(
            f"--out {out} already exists and is not empty; pass --overwrite to replace its files"
        )


def add_network_arguments(p: argparse.ArgumentParser, required: bool = True) -> None:
    """--workdir [--step] or --pretrained [NAME]: where the network comes from (see `network_from_args`;
    with required=False, neither means the default pretrained network)."""
    source = p.add_mutually_exclusive_group(required=required)
    source.add_argument("--workdir", help="training run directory (holds checkpoints/)")
    source.add_argument(
        "--pretrained",
        nargs="?",
        const="",
        metavar="NAME",
        help="a pretrained network instead of --workdir: the name of one shipped with tdc-jax (default: the "
        "default one), or a folder holding one (a path with a '/', e.g. ./mynet)",
    )
    p.add_argument("--step", type=int, help="with --workdir: checkpoint step (default: the latest)")


def network_from_args(args: argparse.Namespace, check=None, module: bool = True) -> tuple:
    """(model in eval mode, its TrainConfig, what the outputs say of it: {workdir, step, config} or
    {pretrained, config}) from --pretrained or --workdir/--step; check(config), if given, runs before a
    checkpoint is restored (cheap input checks fail before the slow load). module=False: the network
    comes as its `inference.Network` (a pretrained one with no module built: predict's warm start)."""
    if args.pretrained is not None or args.workdir is None:  # neither given: the default network
        if args.step is not None:
            raise ValueError("--step applies to --workdir, not to --pretrained")
        from tdc_jax import pretrained

        name = args.pretrained or pretrained.DEFAULT_NAME
        model, config = (pretrained.load if module else pretrained.load_network)(name)
        if check is not None:
            check(config)
        return model, config, {"pretrained": name, "config": config.name}
    from tdc_jax.train.checkpoint import Checkpointer, load_run

    checkpointer = Checkpointer.of_run(args.workdir)
    try:
        step, config = checkpointer.step_and_config(args.step)
    finally:
        checkpointer.close()
    if check is not None:
        check(config)
    model, config, step = load_run(args.workdir, step)
    if not module:
        from tdc_jax.inference import Network

        model = Network.of(model)
    return model, config, {"workdir": str(Path(args.workdir).absolute()), "step": step, "config": config.name}


def _network_label(run: dict) -> str:
    return f"pretrained {run['pretrained']}" if "pretrained" in run else f"{run['config']} step {run['step']}"


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score a trained run on a test set (TransCG metrics) and write depth / error images",
        description="Load a checkpoint of --workdir and report RMSE, REL, MAE and delta accuracies over the "
        "transparent mask for the restored depth, both branches and the raw input depth. Default data: the "
        "run's own test split (for the built-in synthetic set, its cached render). Writes OUT/metrics.json "
        "and OUT/images/ (default OUT: WORKDIR/eval/<dataset>-<split>-step<N>). --frames DIR instead scores "
        "camera frames with ground truth at the camera's resolution, completed as predict completes them, "
        "fed the mask given and the network's own, single view and with a source view.",
    )
    _allow_negative_sizes(p)
    add_network_arguments(p)
    p.add_argument("--data", help="dataset root directory (default: the run's own data)")
    p.add_argument(
        "--dataset",
        choices=("transcg", "clearpose", "synthetic"),
        help="layout of --data (default: transcg when --data is given, else the run's dataset)",
    )
    p.add_argument(
        "--split", default="test", help="split to score (default: test; ClearPose also set1_test, ...)"
    )
    p.add_argument(
        "--category",
        help="ClearPose test category (e.g. heavy_occlusion), or 'all': each of the "
        "six and their mean (default: every test scene at once)",
    )
    p.add_argument("--extrinsic", help="TransCG T_camera2_camera1.npy when not at its standard place")
    p.add_argument(
        "--frames",
        help="instead of --data: camera frames with ground truth, one folder per frame (rgb.png or .jpg, "
        "depth.png, gt.png, intrinsics.json, optionally mask.png and a source view; docs/usage.md), "
        "completed as predict completes them",
    )
    _add_camera_arguments(p)
    p.add_argument(
        "--out",
        help="output directory (default: WORKDIR/eval/<dataset>-<split>-step<N>; needed with --pretrained "
        "and --frames)",
    )
    p.add_argument("--batch-size", type=int, help="batch size (default: the run's eval_batch_size)")
    p.add_argument("--max-batches", type=int, help="score only the first N batches")
    p.add_argument("--max-images", type=int, default=8, help="images written to OUT/images (default: 8)")
    p.add_argument("--overwrite", action="store_true", help="write into an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    if args.frames is not None:
        return _evaluate_frames(args)
    from tdc_jax.train.checkpoint import Checkpointer, CorruptCheckpointError
    from tdc_jax.train.evaluate import evaluate_run, format_metrics_table, format_result

    dataset = args.dataset or ("transcg" if args.data else None)
    try:
        if args.batch_size is not None and args.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
        if args.max_batches is not None and args.max_batches < 1:
            raise ValueError(f"--max-batches must be >= 1, got {args.max_batches}")
        if args.max_images < 0:
            raise ValueError(f"--max-images must be >= 0, got {args.max_images}")
        network = None
        if args.pretrained is not None:
            if not args.out:
                raise ValueError(
                    "--pretrained needs --out (a network shipped in the package has no run directory)"
                )
            if not args.data:  # its config's data.root is relative: it would render a training set here
                raise ValueError("--pretrained needs the data to score: give --data DIR (or --frames DIR)")
            out = Path(args.out)
            _refuse_existing_out(out, args.overwrite)
            network = network_from_args(args)
            step = None
        else:
            checkpointer = Checkpointer.of_run(args.workdir)
            try:
                step, config = checkpointer.step_and_config(args.step)
            finally:
                checkpointer.close()
            if args.out:
                out = Path(args.out)
            else:
                name = "-".join(x for x in (dataset or config.data.dataset, args.split, args.category) if x)
                out = Path(args.workdir) / "eval" / f"{name}-step{step}"
            _refuse_existing_out(out, args.overwrite)
        report = evaluate_run(
            args.workdir,
            out,
            network=network,
            step=step,
            dataset=dataset,
            root=args.data,
            split=args.split,
            category=args.category,
            extrinsic_path=args.extrinsic,
            batch_size=args.batch_size,
            max_batches=args.max_batches,
            max_images=args.max_images,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except CorruptCheckpointError as e:
        print(f"error: {e}; evaluate another checkpoint with --step", file=sys.stderr)
        return 2
    print(
        f"{_network_label(report)} on {report['dataset']} {report['split']}"
        f"{' ' + report['category'] if report['category'] else ''} ({report['num_samples']} samples, "
        f"{report['root']}):"
    )
    if "categories" in report:
        for name, result in report["categories"].items():
            print(f"\n{name} ({result['num_samples']} samples):\n{format_result(result)}")
        n = len(report["categories"])
        print(f"\nmean of the {n} categories:\n{format_metrics_table(report['mean'])}")
    else:
        print(format_result(report))
    images = f" and {out / 'images'}" if args.max_images else ""
    print(f"wrote {out / 'metrics.json'}{images}")
    return 0


def _evaluate_frames(args: argparse.Namespace) -> int:
    """`evaluate --frames`: the network's completions of camera frames scored against their ground truth."""
    from tdc_jax import predict as pred
    from tdc_jax.cache import enable_compilation_cache
    from tdc_jax.train.evaluate import format_result

    dataset_flags = {"--data": args.data, "--dataset": args.dataset, "--category": args.category,
                     "--extrinsic": args.extrinsic, "--batch-size": args.batch_size,
                     "--max-batches": args.max_batches, "--split": args.split != "test"}  # fmt: skip
    try:
        if given := [flag for flag, value in dataset_flags.items() if value]:
            raise ValueError(f"{', '.join(given)} apply to a dataset (--data), not to --frames")
        if not args.out:
            raise ValueError("--frames needs --out (where metrics.json and images/ go)")
        if args.max_images < 0:
            raise ValueError(f"--max-images must be >= 0, got {args.max_images}")
        _check_camera_arguments(args)
        out = Path(args.out)
        if Path(args.frames).resolve() in out.resolve().parents:
            raise ValueError(
                f"--out {out} is inside --frames {args.frames}: a later run would take it for a frame"
            )
        pred.refuse_out_holding_inputs(out, pred.frame_folders(args.frames))
        _refuse_existing_out(out, args.overwrite)
        enable_compilation_cache()
        network, _, run = network_from_args(args, module=False)
        report = pred.evaluate_frames(
            network,
            args.frames,
            out,
            depth_scale=args.depth_scale,
            source_depth_scale=args.source_depth_scale,
            work_size=args.work_size,
            max_images=args.max_images,
            extra_info=run,
            progress=not args.no_progress,
        )
    except (ValueError, OSError, RuntimeError) as e:
        return _refused(e, "evaluate another checkpoint")
    n = report["num_frames"]
    print(f"{_network_label(run)} on {n} frame{'s' if n != 1 else ''} of {args.frames}:")
    print("\n".join([format_result(report), *pred.frames_summary_lines(report)]))
    print(f"wrote {out / 'metrics.json'}" + (f" and {out / 'images'}" if args.max_images else ""))
    return 1 if report["frames_failed"] else 0


def _add_camera_arguments(p: argparse.ArgumentParser) -> None:
    """predict's and evaluate --frames' camera flags (see `_check_camera_arguments`)."""
    p.add_argument(
        "--work-size",
        type=_parse_size,
        help="WxH the network runs at (default: the camera's aspect ratio within the trained size)",
    )
    p.add_argument(
        "--depth-scale",
        type=float,
        default=1000.0,
        help="depth units per metre (default: 1000 = millimetres; TransCG L515: 4000)",
    )
    p.add_argument(
        "--source-depth-scale",
        type=float,
        help="units per metre of the source view's depth (default: --depth-scale)",
    )


def _check_camera_arguments(args: argparse.Namespace) -> None:
    """Refuse bad camera flags before the model loads (with frames, each frame would fail alike)."""
    from tdc_jax import camera, predict

    camera.check_depth_scale(args.depth_scale)
    if args.source_depth_scale is not None:
        camera.check_depth_scale(args.source_depth_scale, "--source-depth-scale")
    if args.work_size is not None:
        predict.check_work_size(args.work_size)


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict",
        help="complete the depth of your own RGB-D frames with a trained run (camera resolution, points)",
        description="Complete the raw depth of a camera frame (--rgb, --depth, --intrinsics) at the camera's "
        "resolution: the raw depth is kept outside the transparent mask, the network's depth fills the mask. "
        "The mask is predicted unless --mask is given. With --source images the multi-view depth is "
        "delivered, their poses T_src_ref (X_src = T @ X_ref, metres) given with --pose or estimated from "
        "--source-depth; without, the single-view depth. --frames DIR --gap K does this for every "
        "NNNNNN-color.png / NNNNNN-depth.png frame of a folder (ClearPose naming), paired with the frame K "
        "later (without --gap, single view; a frame whose pose cannot be estimated falls back to single "
        "view, with a warning; a frame that cannot be read or completed is skipped and named, exit 1). "
        "The network runs at the camera's aspect ratio within its trained size (--work-size overrides; "
        "a stretched, enlarged or tiny one gets a warning). Writes OUT/depth.png (uint16, the input's "
        "depth units), depth.npy (metres), points.ply, colour PNGs, mask_pred.png (a predicted mask) and "
        "prediction.json (which case ran).",
    )
    _allow_negative_sizes(p)
    add_network_arguments(p)
    p.add_argument("--rgb", help="reference colour image (PNG, JPEG or any format OpenCV reads)")
    p.add_argument("--depth", help="reference raw depth: 16-bit PNG (--depth-scale) or .npy")
    p.add_argument(
        "--intrinsics",
        required=True,
        help="3x3 intrinsics at the image's size: .npy, .txt, .json ([[..]], {fx,fy,cx,cy}, or a "
        "RealSense dump with fx fy ppx ppy)",
    )
    p.add_argument("--mask", help="transparent-object mask PNG (non-zero = transparent; default: predicted)")
    p.add_argument("--source", action="append", default=[], help="source colour image, repeatable")
    p.add_argument(
        "--source-depth",
        action="append",
        default=[],
        help="raw depth of each --source, to estimate its pose (instead of --pose)",
    )
    p.add_argument(
        "--source-intrinsics",
        action="append",
        default=[],
        help="intrinsics of the source views: once (shared) or once per --source (default: "
        "--intrinsics; required for a source of another size)",
    )
    p.add_argument(
        "--pose",
        action="append",
        default=[],
        help="T_src_ref 4x4 (or 3x4) per --source, in the order of --source (.npy/.json/.txt)",
    )
    p.add_argument("--frames", help="folder of NNNNNN-color.png / NNNNNN-depth.png frames (instead of --rgb)")
    p.add_argument(
        "--gap", type=int, help="with --frames: pair frame i with frame i+GAP (default: single view)"
    )
    _add_camera_arguments(p)
    p.add_argument(
        "--no-keep-raw",
        dest="keep_raw",
        action="store_false",
        help="deliver the network's full depth map, not the raw depth outside the mask",
    )
    p.add_argument("--ply-stride", type=int, default=1, help="points.ply: every N-th pixel in x and y")
    p.add_argument("--min-inliers", type=int, default=30, help="fewest PnP inliers for an estimated pose")
    p.add_argument("--out", required=True, help="output directory (with --frames: one folder per frame)")
    p.add_argument("--overwrite", action="store_true", help="write into an existing non-empty --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_predict)


def _corrupt_checkpoint(e: BaseException) -> bool:
    """Whether e is train.checkpoint's CorruptCheckpointError, without importing that module (orbax and
    grain: 1 s of a pretrained prediction's start, which never loads a checkpoint)."""
    module = sys.modules.get("tdc_jax.train.checkpoint")
    return module is not None and isinstance(e, module.CorruptCheckpointError)


def _refused(e: Exception, retry: str) -> int:
    """Exit status 2 with the one line of an error that ends predict or evaluate --frames before any frame
    runs; a corrupt checkpoint's says to `retry` with --step. Other RuntimeErrors are bugs: raised."""
    if isinstance(e, RuntimeError) and not _corrupt_checkpoint(e):
        raise e
    print(f"error: {e}" + (f"; {retry} with --step" if isinstance(e, RuntimeError) else ""), file=sys.stderr)
    return 2


def _predict(args: argparse.Namespace) -> int:
    from tdc_jax import predict as pred
    from tdc_jax.cache import enable_compilation_cache

    out = Path(args.out)
    common = {
        "intrinsics": args.intrinsics,
        "depth_scale": args.depth_scale,
        "source_depth_scale": args.source_depth_scale,
        "source_intrinsics": args.source_intrinsics,
    }
    try:
        for flag, value, least in (
            ("--ply-stride", args.ply_stride, 1),
            ("--min-inliers", args.min_inliers, 6),
        ):
            if value < least:
                raise ValueError(f"{flag} must be >= {least}, got {value}")
        _check_camera_arguments(args)
        if args.frames is not None:
            if args.rgb or args.depth or args.mask or args.source or args.source_depth or args.pose:
                raise ValueError("--frames replaces --rgb, --depth, --mask, --source, --source-depth, --pose")
            jobs = [
                pred.FrameJob(
                    color.name.split("-")[0],
                    out / color.name.split("-")[0],
                    {
                        "rgb": color,
                        "depth": depth,
                        "sources": [src] if src else [],
                        "source_depths": [src_depth] if src_depth else [],
                        **common,
                    },
                )
                for color, depth, src, src_depth in pred.frame_pairs(args.frames, args.gap)
            ]
        elif args.rgb is None or args.depth is None:
            raise ValueError("give --rgb and --depth (or --frames DIR)")
        elif args.gap is not None:
            raise ValueError("--gap applies to --frames")
        else:
            files = {"rgb": args.rgb, "depth": args.depth, "mask": args.mask, "sources": args.source,
                     "source_depths": args.source_depth, "poses": args.pose, **common}  # fmt: skip
            jobs = [pred.FrameJob(Path(args.rgb).stem, out, files)]
        pred.refuse_out_holding_inputs(out, [p for job in jobs for p in job.paths()])
        _refuse_existing_out(out, args.overwrite)
        # A lone frame is read and checked before the (slower) model load. Frames are read one by one as
        # they run, so a bad first frame is skipped and reported like any later one.
        first = pred.read_inputs(**jobs[0].files) if args.frames is None else None
        enable_compilation_cache()  # a second process on the same camera shape loads the network's program

        def check(cfg) -> None:
            if first is not None:
                pred.check_inputs(**first, depth_range=(cfg.model.depth_min, cfg.model.depth_max))

        model, config, run = network_from_args(args, check, module=False)
    except (ValueError, OSError, RuntimeError) as e:
        return _refused(e, "use another checkpoint")
    done, failed = pred.predict_frames(
        model,
        jobs,
        first=first,
        extra_info=run,
        progress=not args.no_progress,
        keep_raw=args.keep_raw,
        ply_stride=args.ply_stride,
        min_inliers=args.min_inliers,
        work_size=args.work_size,
        single_view_fallback=args.frames is not None,
    )
    if args.frames is not None:
        print(
            f"completed {len(done)} of {len(jobs)} frames with {_network_label(run)} into {out}/NNNNNN/"
            + (f"; failed: {', '.join(failed)}" if failed else "")
        )
        return 1 if failed else 0
    if failed:
        return 2
    info = done[jobs[0].name]
    w, h = info["image_size"]
    poses = "" if info["views"] == "single" else f", {info['pose_source']} pose"
    inliers = [e["inliers"] for e in info["pose_estimates"] if e]
    print(
        f"completed depth {w}x{h} ({info['views']}-view, {info['mask_source']} mask{poses}"
        f"{f', PnP inliers {inliers}' if inliers else ''}) with {_network_label(run)}; wrote "
        f"{out}/depth.png ({info['depth_units_per_metre']:g} units/m), depth.npy (m), points.ply "
        f"({info['num_points']} points)"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:  # train stops on its own signal handler; the others end here
        again = "; rerun the same command to resume" if args.command == "render" else ""
        print(f"\ninterrupted: tdc-jax {args.command} stopped{again}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
