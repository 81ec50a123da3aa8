"""Iterators over grain sources for training and evaluation (the sources come from tdc_jax.data.sources).

train_iterator(source, config, local_batch_size)  endless, shuffled, checkpointable (training)
eval_batches(source, batch_size, max_batches)     one ordered, unaugmented pass (validation, evaluate)
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

from tdc_jax.train.config import TrainConfig


def total_steps(config: TrainConfig, train_size: int) -> int:
    """`config.steps`, or ceil(epochs * train_size / batch_size) when the recipe is given in epochs."""
    if config.epochs is None:
        return config.steps
    return max(1, -(-int(round(config.epochs * train_size)) // config.batch_size))


def train_iterator(source: Any, config: TrainConfig, local_batch_size: int) -> Any:
    """Endless shuffled, augmented (if configured) iterator of this process's batches; checkpointable.
    The source must hold at least one global batch (`loop.open_run` checks it first)."""
    from tdc_jax.data.pipeline import make_dataset

    dataset = make_dataset(
        source,
        batch_size=local_batch_size,
        seed=config.seed,
        shuffle=True,
        augment=config.data.augment,
        flip_prob=config.data.flip_prob,
        crop_size=config.data.crop_size,
        border_prob=config.data.border_prob,
        border_right_prob=config.data.border_right_prob,
        rgb_augment=config.data.rgb_augment,
        depth_dropout_prob=config.data.depth_dropout_prob,
        depth_scale_range=config.data.depth_scale_range,
        depth_range=(config.model.depth_min, config.model.depth_max),
        num_epochs=None,
        drop_remainder=True,
        shard_by_process=True,
        num_workers=config.data.num_workers,
    )
    return iter(dataset)


def eval_batches(source: Any, batch_size: int, max_batches: int | None = None) -> Iterator[dict[str, Any]]:
    """One ordered, unaugmented pass over `source` (the last batch may be short), at most `max_batches`."""
    from tdc_jax.data.pipeline import make_dataset

    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    if max_batches is not None and max_batches < 1:
        raise ValueError(f"the number of batches to score must be >= 1, got {max_batches}")
    dataset = make_dataset(
        source,
        batch_size=batch_size,
        seed=0,
        shuffle=False,
        augment=False,
        num_epochs=1,
        drop_remainder=False,
        shard_by_process=False,
        num_workers=0,
    )
    return itertools.islice(iter(dataset), max_batches)
