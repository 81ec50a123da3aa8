"""`python -m experiments.bench NAME [--quick] [--json OUT] [options]`: runs one benchmark of the suite
(`experiments/bench/__init__.py`) and writes its run record and figures to OUT."""

from __future__ import annotations

import argparse
import ast
import importlib
import json
import os
import sys
import textwrap
from pathlib import Path

from experiments.bench import BENCHMARKS
from experiments.bench.common import run_record
from tdc_jax.files import write_json

HERE = Path(__file__).parent


def listing() -> str:
    """Each benchmark's first docstring line and its "Takes here" paragraph, read without importing it."""
    lines = [__doc__, ""]
    for name in BENCHMARKS:
        doc = ast.get_docstring(ast.parse((HERE / f"{name}.py").read_text()))
        takes = next((p for p in doc.split("\n\n") if p.startswith("Takes here")), "Takes here: not stated")
        what = " ".join(doc.split("\n\n")[0].split())
        lines += textwrap.wrap(f"{name}: {what}", 100, subsequent_indent="    ")
        lines += textwrap.wrap(" ".join(takes.split()), 100, initial_indent="    ", subsequent_indent="    ")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(listing())
        return 0
    if argv[0] not in BENCHMARKS:
        if argv[0].startswith("-"):
            problem = f"a benchmark NAME is required before the options, got {argv[0]!r} first"
        else:
            problem = f"unknown benchmark {argv[0]!r}"
        print(f"error: {problem} (the benchmarks are listed below)", file=sys.stderr)
        print(listing(), file=sys.stderr)
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(f"experiments.bench.{name}")
    parser = argparse.ArgumentParser(
        prog=f"python -m experiments.bench {name}",
        description=module.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny shapes, one repeat: that it runs, not what it measures"
    )
    parser.add_argument("--json", help="write the run record and the figures here")
    module.add_arguments(parser)
    if "--quick" in rest:
        parser.set_defaults(**module.QUICK)  # options given explicitly still win
    args = parser.parse_args(rest)
    record = run_record(name, rest)

    def save(figures: dict) -> None:
        if args.json:
            write_json(args.json, {**record, **figures, "load_average_end": os.getloadavg()})

    args.record = record  # a figure's caption names its date and commit
    args.save = save  # a long benchmark saves what it has measured so far (scaling's grid)
    figures = module.run(args)
    save(figures)
    print(json.dumps(figures, indent=1, default=str))
    if "refused" in figures:
        print(figures["refused"], file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
