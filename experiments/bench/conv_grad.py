"""Where a train step's convolution time goes on this backend, and what the fast weight gradients
(`tdc_jax.model.conv`: the C++ kernel, the tap form) save: a census of every 2D convolution in the step
(a benchmark, not a test).

    python -m experiments.bench conv_grad --json experiments/results/conv_grad_paper_amd.json
    python -m experiments.bench conv_grad --preset small --batch 1 --repeats 1
    python -m experiments.bench conv_grad --preset pretrained:v2   # a config's network at its crop size

The train step (batch --batch, the preset's image size; for a config name, `tdc_jax/configs/`, its network
at its training crop size) is traced with XLA's own weight gradients and
every forward convolution in it is collected, with how often it occurs (folded 3D convs included). Each
distinct one is then timed alone, jitted, median of --repeats after a warm-up: its forward, XLA's input
gradient, and the weight gradient three ways: XLA's, the tap form's and the C++ kernel's (where the CPU
kernels could be built). `weight_grad_auto` totals the one the default mode picks for each. Totals are
count-weighted sums of those times; the step itself also has everything else, and XLA may overlap
programs inside it, so they are a breakdown, not the step's wall time. `--top` rows are printed, the
largest XLA weight gradients first; `--limit N` times only the first N distinct convolutions.

Takes here: about 2-3 min for `paper` at batch 4 on the 2-core AMD machine (2026-12-17, 09:09-09:11
UTC), about 3 min for `pretrained:v2` (57 distinct convolutions) on the AVX2-only AMD machine; --quick:
the `smoke` config (the `tiny` network), batch 1, 1 repeat, 3 convolutions.
"""

from __future__ import annotations

import argparse
import collections

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax import lax

from experiments.bench.common import median_seconds
from tdc_jax import kernels
from tdc_jax.losses import LossWeights
from tdc_jax.model import PRESETS, ModelConfig, TDCNet, example_batch
from tdc_jax.model.conv import (
    weight_grad,
    weight_grad_kernel,
    weight_grad_path,
    weight_grad_taps,
    weight_grad_xla,
)
from tdc_jax.train.config import load_config
from tdc_jax.train.state import TrainState
from tdc_jax.train.step import make_train_step

NEEDS = ()
QUICK = {"preset": "smoke", "batch": 1, "repeats": 1, "limit": 3}  # a config: its network and crop
_FORWARD_SPECS = ((0, 3, 1, 2), (3, 2, 0, 1))  # NHWC input, HWIO kernel: a forward conv, not a gradient


def forward_convs(cfg: ModelConfig, batch_size: int) -> collections.Counter:
    """{(x shape, kernel shape, dtype, strides, padding, dilation): count} over the train step's jaxpr."""
    graphdef, params, rest = nnx.split(TDCNet(cfg, rngs=nnx.Rngs(0)), nnx.Param, ...)
    tx = optax.adam(1e-4)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=tx.init(params))
    batch = example_batch(batch_size, cfg.num_source_views, cfg.image_size)
    with weight_grad("xla"):
        step = make_train_step(graphdef, tx, optax.constant_schedule(1e-4), LossWeights())
        jaxpr = jax.make_jaxpr(step)(state, batch, jax.random.key(0))
    found: collections.Counter = collections.Counter()

    def walk(jp) -> None:
        for eqn in jp.eqns:
            p = eqn.params
            if eqn.primitive.name == "conv_general_dilated":
                dn = p["dimension_numbers"]
                if (dn.lhs_spec, dn.rhs_spec) == _FORWARD_SPECS and p["lhs_dilation"] == (1, 1):
                    x, w = (v.aval for v in eqn.invars)
                    key = (
                        x.shape,
                        w.shape,
                        str(x.dtype),
                        p["window_strides"],
                        p["padding"],
                        p["rhs_dilation"],
                    )
                    found[key] += 1
            for sub in jax.extend.core.jaxprs_in_params(p):
                walk(sub)

    walk(jaxpr.jaxpr)
    return found


def time_conv(key, repeats: int) -> dict:
    x_shape, w_shape, dtype, strides, padding, dilation = key
    kx, kw, kg = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(kx, x_shape, dtype)
    w = jax.random.normal(kw, w_shape, dtype)

    def conv(x, w):
        dn = ("NHWC", "HWIO", "NHWC")
        return lax.conv_general_dilated(x, w, strides, padding, rhs_dilation=dilation, dimension_numbers=dn)

    g = jax.random.normal(kg, jax.eval_shape(conv, x, w).shape, dtype)
    flop = 2 * g.size * w_shape[0] * w_shape[1] * w_shape[2]
    fns = {
        "forward": (jax.jit(conv), (x, w)),
        "input_grad_xla": (jax.jit(lambda x, w, g: jax.vjp(lambda x: conv(x, w), x)[1](g)[0]), (x, w, g)),
    }
    ways = {"xla": weight_grad_xla, "taps": weight_grad_taps}
    if kernels.use_cpu_kernels() and dtype == "float32":
        ways["kernel"] = weight_grad_kernel
    for way, fn in ways.items():
        fns[f"weight_grad_{way}"] = (
            jax.jit(lambda x, g, fn=fn: fn(x, g, w_shape, strides, padding, dilation)),
            (x, g),
        )
    row = {
        name: median_seconds(lambda fn=fn, args=args: jax.block_until_ready(fn(*args)), repeats)
        for name, (fn, args) in fns.items()
    }
    row["gflop_per_conv"] = flop / 1e9
    row["path_in_auto"] = weight_grad_path(w_shape, dtype, "auto")
    return row


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper", help="a network preset or a config name (pretrained:v2)")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--top", type=int, default=12, help="rows printed")
    parser.add_argument("--limit", type=int, help="time only the first N distinct convolutions")


def run(args: argparse.Namespace) -> dict:
    if args.preset in PRESETS:
        cfg = ModelConfig.preset(args.preset)
    else:
        train_cfg = load_config(args.preset)
        cfg = train_cfg.model.replace(image_size=train_cfg.data.crop_size or train_cfg.model.image_size)
    census = forward_convs(cfg, args.batch)
    if args.limit is not None:
        census = collections.Counter(dict(list(census.items())[: args.limit]))
    print(
        f"{args.preset} {cfg.width}x{cfg.height}, batch {args.batch}: {sum(census.values())} forward convs, "
        f"{len(census)} distinct; timing each (backend {jax.default_backend()})",
        flush=True,
    )
    rows = []
    for i, (key, count) in enumerate(census.items()):
        rows.append(
            {
                "x": key[0],
                "kernel": key[1],
                "dtype": key[2],
                "strides": key[3],
                "padding": key[4],
                "dilation": key[5],
                "count": count,
                **time_conv(key, args.repeats),
            }
        )
        print(f"  {i + 1}/{len(census)}", end="\r", flush=True)
    parts = ["forward", "input_grad_xla", "weight_grad_xla", "weight_grad_taps"]
    parts += ["weight_grad_kernel"] if all("weight_grad_kernel" in r for r in rows) else []
    totals = {p: sum(r["count"] * r[p] for r in rows) for p in parts}
    totals["weight_grad_auto"] = sum(r["count"] * r[f"weight_grad_{r['path_in_auto']}"] for r in rows)
    rows.sort(key=lambda r: -r["count"] * r["weight_grad_xla"])
    print(f"count, x, kernel, stride, dilation | ms: {', '.join(parts)} | GFLOP/s: the same")
    for r in rows[: args.top]:
        ms = [r[p] * 1e3 for p in parts]
        rate = [r["gflop_per_conv"] / r[p] for p in parts]
        print(
            f"{r['count']:3d} {str(r['x']):>19} {str(r['kernel']):>16} "
            f"{r['strides'][0]} {r['dilation'][0]} | "
            + " ".join(f"{v:7.1f}" for v in ms)
            + " | "
            + " ".join(f"{v:4.0f}" for v in rate)
        )
    print("count-weighted totals, s: " + ", ".join(f"{k} {v:.2f}" for k, v in totals.items()))
    return {
        "preset": args.preset,
        "image_size": cfg.image_size,
        "batch": args.batch,
        "repeats": args.repeats,
        "totals_s": totals,
        "convs": rows,
    }
