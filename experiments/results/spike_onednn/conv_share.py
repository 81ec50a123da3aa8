"""What share of TDCNet's time XLA spends in convolutions (issue 13's spike: what an AMX conv could save).

    python experiments/results/spike_onednn/conv_share.py [--preset paper] [--dtype bfloat16] [--batch-size 4]
        [--no-train]

Traces one inference (batch 1) and one train step with jax.profiler and sums, per program, the time of the
thunks (XLA CPU's executed ops, named after HLO instructions) whose instruction is a convolution or a
fusion containing one. Thunks run on one thread each, so their sum can exceed wall time when XLA runs two
at once; the share is of the summed thunk time.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import tempfile
import time
from collections import defaultdict

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402

from tdc_jax.losses import LossWeights  # noqa: E402
from tdc_jax.model import ModelConfig, TDCNet, example_batch  # noqa: E402
from tdc_jax.train.state import TrainState  # noqa: E402
from tdc_jax.train.step import make_train_step  # noqa: E402

COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$")
INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?\b([a-z\-]+)\(")
OP_NAME = re.compile(r'op_name="([^"]*)"')
CALLS = re.compile(r"(?:calls|to_apply|body|condition)=%?([\w.\-]+)|branch_computations=\{([^}]*)\}")


def conv_instructions(hlo: str) -> set[str]:
    """Names of instructions that are convolutions or call (transitively) a computation containing one."""
    direct, calls, current = defaultdict(bool), defaultdict(list), None
    owner = {}
    for line in hlo.splitlines():
        if m := COMPUTATION.match(line):
            current = m.group(1)
        elif (m := INSTRUCTION.match(line)) and current:
            name, op = m.groups()
            owner[name] = current
            direct[name] = op == "convolution"
            for one, many in CALLS.findall(line):
                calls[name] += [s.strip().lstrip("%") for s in (one or many).split(",")]
    comp_has = defaultdict(bool)
    for name, is_conv in direct.items():  # computations with a direct convolution
        comp_has[owner[name]] |= is_conv
    changed = True
    while changed:  # propagate through calls
        changed = False
        for name, callees in calls.items():
            if any(comp_has[c] for c in callees) and not comp_has[owner[name]]:
                comp_has[owner[name]] = changed = True
    return {n for n in direct if direct[n] or any(comp_has[c] for c in calls[n])}


def thunk_times(fn) -> dict[str, float]:
    """Seconds per thunk name over one traced call of `fn`."""
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            fn()
        data = jax.profiler.ProfileData.from_file(glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0])
        times = defaultdict(float)
        for plane in data.planes:
            for line in plane.lines:
                if line.name.startswith(("tf_XLAEigen", "tf_XLAPjRtCpuClient")):
                    for event in line.events:
                        times[event.name] += event.duration_ns / 1e9
    return times


def report(label: str, compiled, fn) -> None:
    fn()  # warm-up
    start = time.perf_counter()
    times = thunk_times(fn)
    wall = time.perf_counter() - start
    convs = conv_instructions(compiled.as_text())
    conv = sum(t for name, t in times.items() if name in convs)
    wrappers = ("ThreadpoolListener", "ThunkExecutor", "SlinkyThreadPool")  # enclose or wait, not work
    total = sum(t for name, t in times.items() if not name.startswith(wrappers))
    print(
        f"{label}: wall {wall:.2f} s (traced), thunks {total:.2f} s, in convolutions {conv:.2f} s "
        f"({100 * conv / total:.0f}%), load {os.getloadavg()[0]:.2f}"
    )
    # The JAX operation behind each of the slowest thunks, from the HLO metadata.
    op_names = {}
    for line in compiled.as_text().splitlines():
        if (m := INSTRUCTION.match(line)) and (o := OP_NAME.search(line)):
            op_names[m.group(1)] = o.group(1)
    slowest = [kv for kv in sorted(times.items(), key=lambda kv: -kv[1]) if not kv[0].startswith(wrappers)]
    for name, t in slowest[:8]:
        tag = "conv " if name in convs else "     "
        print(f"    {t:7.3f} s  {tag}{name}  {op_names.get(name, '')[-90:]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--no-train", action="store_true")
    args = parser.parse_args()
    cfg = ModelConfig.preset(args.preset, dtype=args.dtype)
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    print(f"{args.preset}, dtype {args.dtype}, {cfg.image_size}, load {os.getloadavg()}")
    if not args.no_train:
        graphdef, params, rest = nnx.split(net, nnx.Param, ...)
        tx = optax.adam(1e-4)
        step = jax.jit(make_train_step(graphdef, tx, optax.constant_schedule(1e-4), LossWeights()))
        state = TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=tx.init(params))
        batch = example_batch(args.batch_size, cfg.num_source_views, cfg.image_size)
        compiled = step.lower(state, batch, jax.random.key(0)).compile()
        report(
            f"train step, batch {args.batch_size}",
            compiled,
            lambda: jax.block_until_ready(compiled(state, batch, jax.random.key(0))),
        )
    net.eval()
    graphdef, state = nnx.split(net)
    fwd = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b)["depth"])
    batch1 = example_batch(1, cfg.num_source_views, cfg.image_size, seed=1)
    compiled = fwd.lower(state, batch1).compile()
    report("inference, batch 1", compiled, lambda: jax.block_until_ready(compiled(state, batch1)))


if __name__ == "__main__":
    main()
