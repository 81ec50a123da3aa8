"""The `tdc-jax` command line: a thin front over the library.

Each subcommand is registered by one `_add_<name>(subparsers)` function that declares its arguments and
sets `handler`; handlers import the library lazily so `tdc-jax --help` stays instant.
"""

from __future__ import annotations

import argparse
import sys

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
    _add_render(sub)
    _add_check_data(sub)
    return parser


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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=_check_data)


def _check_data(args: argparse.Namespace) -> int:
    from tdc_jax.data.check import check_dataset

    report = check_dataset(args.root, args.format, progress=not args.no_progress)
    for line in report.problems:
        print(line)
    print(report.summary())
    return 0 if report.ok else 1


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
