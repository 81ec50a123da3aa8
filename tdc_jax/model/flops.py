"""Forward FLOPs of the network by XLA's cost analysis, from shapes only (no parameters are allocated).

    forward_gflop(config)                       # the whole eval-mode forward, one frame
    forward_gflop(config, part="single_view")   # the single-view branch alone

The figure is `jax.jit(f).lower(...).compile().cost_analysis()["flops"]` of the eval-mode program at
batch 1 with `config.num_source_views` source views, in GFLOP (1e9). `compiled=False` analyses the
lowered program before XLA's optimisations instead: seconds rather than a compile, within a few percent
(tests use it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax.model import conv
from tdc_jax.model.config import ModelConfig
from tdc_jax.model.example_batch import example_batch
from tdc_jax.model.network import TDCNet

PARTS = ("network", "single_view")


def _abstract(tree):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.asarray(x).dtype), tree)


def forward_gflop(config: ModelConfig, part: str = "network", *, compiled: bool = True) -> float:
    """GFLOP of one eval-mode forward frame of `part` ("network" or "single_view")."""
    if part not in PARTS:
        raise ValueError(f"forward_gflop: part={part!r}, expected one of {PARTS}")
    net = nnx.eval_shape(lambda: TDCNet(config, rngs=nnx.Rngs(0)))
    net.eval()
    graphdef, state = nnx.split(net)
    batch = _abstract(example_batch(1, config.num_source_views, config.image_size))

    def forward(state, batch):
        model = nnx.merge(graphdef, state)
        if part == "single_view":
            return model.single_view(batch["rgb_ref"], batch["depth_raw"], batch["mask"])
        return model(batch)

    lowered = jax.jit(forward).lower(state, batch)
    return gflop(lowered.compile() if compiled else lowered)


def work_gflop(make_fn, *args) -> float:
    """GFLOP of the work of `make_fn()` (a factory of a fresh, unjitted function) on `args`, by XLA's
    cost analysis of the lowered program traced with XLA's own convolution weight gradients.

    Why: the CPU's fast weight gradients (`model/conv.py`) hide work from the count: XLA counts a loop's
    body once (the tap form's scan over the kernel taps: 28% too little for the `paper` train step) and a
    custom call (the C++ kernel) not at all. A fresh function,
    because jax.jit reuses a function's earlier trace whatever the mode was then.
    """
    with conv.weight_grad("xla"):
        return gflop(jax.jit(make_fn()).lower(*args))


def gflop(program) -> float:
    """GFLOP of a lowered or compiled JAX program by XLA's cost analysis (NaN where it gives none)."""
    cost = program.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax returned one dict per computation
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan"))) / 1e9
