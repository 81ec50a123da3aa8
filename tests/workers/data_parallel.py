"""One training step of the smoke network on 4 devices and on 1, from the same state and batch.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/workers/data_parallel.py

No arguments; needs exactly 4 (fake CPU) devices. Prints one JSON line: the two losses, the largest
difference of the gradients (all-reduced over 4 devices vs computed on one), of the BatchNorm statistics
and of the updated parameters, the gradient scale and the number of parameter arrays. Also the gradients'
rounding floor: the largest difference between one device's gradients and its own on the same batch in
another sample order (the same sum in another order, as the 4 devices' all-reduce is).
"""

from __future__ import annotations

import json

import jax
import numpy as np
import optax
from jax.sharding import Mesh

from tdc_jax.model import example_batch
from tdc_jax.train import distributed
from tdc_jax.train.config import load_config
from tdc_jax.train.state import create_train_state, make_optimizer, train_graphdef
from tdc_jax.train.step import jit_train_step, make_train_step


def one_step(config, devices):
    """A function of a batch: (host copy of the state after one step from the initial state, loss), with
    the batch sharded over `devices`; compiled once."""
    mesh = Mesh(np.asarray(devices), ("data",))
    tx, schedule = make_optimizer(config, config.steps)
    repl = distributed.replicated(mesh)
    step = make_train_step(train_graphdef(config.model), tx, schedule, config.loss)
    fn = jit_train_step(step, repl, distributed.batch_sharding(mesh))

    def run(batch):
        global_batch = distributed.to_global(batch, mesh)
        assert len(global_batch["rgb_ref"].sharding.device_set) == len(devices)
        state = create_train_state(config, tx, repl)  # the step donates it
        state, metrics = fn(state, global_batch, jax.device_put(jax.random.key(0), repl))
        return jax.device_get(state), float(metrics["loss"])

    return run


def max_diff(a, b) -> float:
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return max(float(np.max(np.abs(np.float64(x) - np.float64(y)))) for x, y in pairs)


def adam(state) -> optax.ScaleByAdamState:
    def is_adam(x):
        return isinstance(x, optax.ScaleByAdamState)

    return next(s for s in jax.tree.leaves(state.opt_state, is_leaf=is_adam) if is_adam(s))


ORDERS = ((1, 0, 3, 2), (2, 3, 0, 1), (3, 2, 1, 0))  # the batch's samples reordered

if __name__ == "__main__":
    assert jax.device_count() == 4, jax.devices()
    config = load_config("smoke")
    batch = example_batch(4, config.model.num_source_views, config.model.image_size)
    on_one = one_step(config, jax.devices()[:1])
    (four, loss_four), (one, loss_one) = one_step(config, jax.devices())(batch), on_one(batch)
    reordered = (on_one(jax.tree.map(lambda x, o=o: x[list(o)], batch))[0] for o in ORDERS)
    grad_floor = max(max_diff(adam(s).mu, adam(one).mu) * 10 for s in reordered)
    # Adam's first update is lr * g / (|g| + eps): where |g| is within the rounding floor its sign is noise,
    # so parameters are compared where the gradient (10 x Adam's first moment) clearly exceeds it.
    grads = jax.tree.map(lambda m: 10 * np.asarray(m), adam(one).mu)
    leaves = list(
        zip(jax.tree.leaves(four.params), jax.tree.leaves(one.params), jax.tree.leaves(grads), strict=True)
    )
    compared = [np.abs(g) > 3 * grad_floor + 1e-5 for _, _, g in leaves]
    param_diff = max(
        float(np.max(np.where(c, np.abs(np.float64(a) - np.float64(b)), 0.0)))
        for (a, b, _), c in zip(leaves, compared, strict=True)
    )
    print(
        json.dumps(
            {
                "loss": [loss_four, loss_one],
                "grad_diff": max_diff(adam(four).mu, adam(one).mu) * 10,
                "grad_scale": max(float(np.max(np.abs(g))) for g in jax.tree.leaves(grads)),
                "grad_floor": grad_floor,
                "batch_stats_diff": max_diff(four.rest, one.rest),
                "param_diff": param_diff,
                "params_compared": sum(int(c.sum()) for c in compared) / sum(c.size for c in compared),
                "n": len(jax.tree.leaves(four.params)),
            }
        )
    )
