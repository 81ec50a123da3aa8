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
    del sub  # subcommands are registered here as they land: _add_<name>(sub)
    return parser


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
