"""The train state (a pytree of arrays) and the pieces that build it: optimizer, graph definition, init.

The network is split once with `nnx.split(model, nnx.Param, ...)`: the static `GraphDef` stays outside jit,
the arrays travel in `TrainState` (what the step donates and Orbax saves). Every process initialises the
same parameters from `config.seed` and places them replicated on the mesh; `jax.eval_shape` of the same
init function gives the abstract state for restores without computing anything.

Init runs eagerly rather than under `jax.jit`: XLA took minutes on this CPU to compile the hundreds of
random initialisers of the network as one program, while op-by-op they take seconds.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from tdc_jax.inference import set_weights
from tdc_jax.model import ModelConfig, TDCNet
from tdc_jax.train.config import TrainConfig


@struct.dataclass
class TrainState:
    """Everything that changes during training.

    step: () int32, optimizer steps done; params: the nnx.Param arrays; rest: every other model variable
    (BatchNorm statistics, ...); opt_state: optax state over `params`.
    """

    step: jax.Array
    params: nnx.State
    rest: nnx.State
    opt_state: optax.OptState


def make_optimizer(
    config: TrainConfig, total_steps: int
) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Adam (the paper's optimizer) with the config's schedule and optional global-norm clipping: linear
    warm-up to `learning_rate` over `warmup_steps`, then constant or cosine decay to 0 at `total_steps`."""
    peak, clip = config.learning_rate, config.grad_clip_norm
    warmup = min(config.warmup_steps, max(total_steps - 1, 0))
    if config.lr_schedule == "cosine":
        schedule = optax.warmup_cosine_decay_schedule(0.0, peak, warmup, max(total_steps, warmup + 1), 0.0)
    elif warmup == 0:
        schedule = optax.constant_schedule(peak)
    else:
        schedule = optax.join_schedules(
            [optax.linear_schedule(0.0, peak, warmup), optax.constant_schedule(peak)], [warmup]
        )
    parts = [optax.clip_by_global_norm(clip)] if clip else []
    return optax.chain(*parts, optax.adam(schedule)), schedule


def _build(model_config: ModelConfig, seed: jax.Array | int) -> TDCNet:
    model = TDCNet(model_config, rngs=nnx.Rngs(seed))
    model.train()
    return model


@functools.lru_cache(maxsize=16)
def train_graphdef(model_config: ModelConfig) -> nnx.GraphDef:
    """The static structure of the network in train mode (no arrays are allocated)."""
    graphdef, _, _ = nnx.split(nnx.eval_shape(lambda: _build(model_config, 0)), nnx.Param, ...)
    return graphdef


def make_init_fn(
    config: TrainConfig, tx: optax.GradientTransformation, weights: Mapping[str, np.ndarray] | None = None
) -> Callable[[], TrainState]:
    """A pure function () -> TrainState (seeded by config.seed, or holding `weights`, in
    `inference.weights_of`'s layout, with a fresh optimizer); jit or eval_shape it."""

    def init() -> TrainState:
        model = _build(config.model, config.seed)
        if weights is not None:
            set_weights(model, weights)
        _, params, rest = nnx.split(model, nnx.Param, ...)
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=tx.init(params))

    return init


def create_train_state(
    config: TrainConfig,
    tx: optax.GradientTransformation,
    sharding: jax.sharding.Sharding,
    weights: Mapping[str, np.ndarray] | None = None,
) -> TrainState:
    """Initialise the state (eagerly, identically on every process; from `weights` when given) and place
    it with `sharding` (replicated over the mesh in data parallelism; it may span devices of several
    processes)."""
    host = jax.device_get(make_init_fn(config, tx, weights)())

    def place(x: np.ndarray) -> jax.Array:
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(place, host)


def abstract_train_state(
    config: TrainConfig, tx: optax.GradientTransformation, sharding: jax.sharding.Sharding
) -> TrainState:
    """Shapes, dtypes and shardings of the state, without computing it (the target of a restore)."""
    shapes = jax.eval_shape(make_init_fn(config, tx))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), shapes)


def merge_model(graphdef: nnx.GraphDef, state: TrainState, *, train: bool) -> TDCNet:
    """The network holding `state`'s arrays, in train or eval mode."""
    model = nnx.merge(graphdef, state.params, state.rest, copy=True)
    if not train:
        model.eval()
    return model
