"""`python -m tdc_jax.model --summary paper [--flops]`: a table of the network's modules and parameter
counts; with --flops also the forward GFLOP per frame (XLA's cost analysis of the compiled program): the
whole network, the single-view branch alone and the mask head's share."""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict

import numpy as np
from flax import nnx

from tdc_jax.model.config import PRESETS, ModelConfig
from tdc_jax.model.flops import forward_gflop
from tdc_jax.model.network import TDCNet


def parameter_table(config: ModelConfig, depth: int = 2) -> list[tuple[str, int]]:
    """(module path, parameter count) rows for modules up to `depth` levels deep, then ("total", n).

    Shapes only (nnx.eval_shape): no parameters are allocated.
    """
    net = nnx.eval_shape(lambda: TDCNet(config, rngs=nnx.Rngs(0)))
    counts: dict[str, int] = defaultdict(int)
    total = 0
    for path, var in nnx.to_flat_state(nnx.state(net, nnx.Param)):
        n = int(np.prod(var.get_value().shape))
        total += n
        parts = [str(p) for p in path[:-1]]  # the last element names the variable (kernel, bias, ...)
        for d in range(1, min(depth, len(parts)) + 1):
            counts[".".join(parts[:d])] += n
    return [*sorted(counts.items(), key=lambda kv: _natural_key(kv[0])), ("total", total)]


def _natural_key(name: str) -> list:
    return [int(p) if p.isdigit() else p for p in name.split(".")]


def format_table(config: ModelConfig, rows: list[tuple[str, int]], title: str) -> str:
    w, h = config.image_size
    lines = [
        f"TDCNet {title}: {w}x{h}, {config.num_planes} planes in [{config.depth_min}, {config.depth_max}] m, "
        f"V={config.num_source_views}, injection={config.injection}, "
        f"cost_regularizer={config.resolved_cost_regularizer}, refinement={config.refinement}, "
        f"mask_head={config.mask_head}, dtype={config.dtype}",
        f"{'module':<34}{'parameters':>14}",
        "-" * 48,
    ]
    for name, n in rows:
        indent = "  " * name.count(".") if name != "total" else ""
        if name == "total":
            lines.append("-" * 48)
        lines.append(f"{indent + name:<34}{n:>14,}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tdc_jax.model", description=__doc__)
    parser.add_argument(
        "--summary",
        metavar="PRESET",
        choices=sorted(PRESETS),
        required=True,
        help=f"print the module/parameter table of a preset ({', '.join(sorted(PRESETS))})",
    )
    parser.add_argument("--depth", type=int, default=2, help="module nesting levels to list (default 2)")
    parser.add_argument(
        "--flops", action="store_true", help="also the forward GFLOP per frame (compiles: a minute for paper)"
    )
    args = parser.parse_args(argv)
    config = ModelConfig.preset(args.summary)
    print(format_table(config, parameter_table(config, args.depth), f'preset "{args.summary}"'))
    if args.flops:
        print(format_flops(config), flush=True)
    return 0


def format_flops(config: ModelConfig) -> str:
    """Forward GFLOP per frame: whole network, single-view branch, and the mask head's share."""
    total = forward_gflop(config)
    lines = [
        f"forward GFLOP per frame (batch 1, V={config.num_source_views}):",
        f"  network              {total:10.3f}",
        f"  single-view branch   {forward_gflop(config, 'single_view'):10.3f}",
    ]
    if config.mask_head:
        without = forward_gflop(config.replace(mask_head=False))
        share = 100 * (total / without - 1)
        lines.append(f"  without mask head    {without:10.3f}  (mask head: {share:.2f}%)")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
