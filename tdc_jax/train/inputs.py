"""Data wiring for training: the sources a TrainConfig names, and the train / validation iterators.

With `data.dataset = "synthetic"` (the default) the built-in set is rendered once by `tdc_jax.data.render`
into `<user cache>/synthetic/<hash of the render parameters and renderer version>` and reused by later
runs; its test scenes are the validation set. The user cache is `tdc_jax.cache.user_cache_dir()`:
$TDC_JAX_CACHE_DIR, else $XDG_CACHE_HOME/tdc-jax, else ~/.cache/tdc-jax.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax

from tdc_jax.cache import user_cache_dir
from tdc_jax.train.config import TrainConfig


def synthetic_render_params(config: TrainConfig) -> dict[str, Any]:
    """The arguments of `render_dataset` for the config's synthetic set (rendered at the model's size)."""
    d = config.data
    return {
        "num_scenes": d.synthetic_scenes,
        "image_size": tuple(config.model.image_size),
        "spp": d.synthetic_spp,
        "seed": d.synthetic_seed,
        "perspectives_per_scene": d.synthetic_perspectives,
    }


def synthetic_root(config: TrainConfig) -> Path:
    """Render the synthetic set once (process 0; the others wait) and return its root directory."""
    from tdc_jax.data.render import RENDER_VERSION, render_dataset

    params = synthetic_render_params(config)
    if config.data.root:
        root = Path(config.data.root)
    else:
        # The renderer's version is part of the name: a changed renderer renders a new set.
        key = json.dumps({**params, "render_version": RENDER_VERSION}, sort_keys=True)
        digest = hashlib.sha1(key.encode()).hexdigest()[:12]
        root = user_cache_dir() / "synthetic" / digest
    if jax.process_index() == 0:
        # Resumable: a finished set is only checked, an interrupted one is completed.
        render_dataset(root, **params)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("tdc-jax synthetic set rendered")
    return root


def make_sources(config: TrainConfig) -> tuple[Any, Any]:
    """(train source, validation source) for `config.data` at the model's image size and depth range."""
    d, m = config.data, config.model
    depth_range = (m.depth_min, m.depth_max)
    if d.dataset == "clearpose":
        from tdc_jax.data.clearpose import ClearPose

        common = dict(frame_gap=d.frame_gap, image_size=m.image_size, depth_range=depth_range)
        return (
            ClearPose(d.root, split=d.train_split, **common),
            ClearPose(d.root, split=d.val_split, category=d.clearpose_val_category, **common),
        )
    from tdc_jax.data.transcg import TransCG

    root = synthetic_root(config) if d.dataset == "synthetic" else Path(d.root)
    common = dict(image_size=m.image_size, depth_range=depth_range, extrinsic_path=d.extrinsic_path)
    return TransCG(root, split=d.train_split, **common), TransCG(root, split=d.val_split, **common)


def total_steps(config: TrainConfig, train_size: int) -> int:
    """`config.steps`, or ceil(epochs * train_size / batch_size) when the recipe is given in epochs."""
    if config.epochs is None:
        return config.steps
    return max(1, -(-int(round(config.epochs * train_size)) // config.batch_size))


def train_iterator(source: Any, config: TrainConfig, local_batch_size: int) -> Any:
    """Endless shuffled, augmented (if configured) iterator of this process's batches; checkpointable."""
    from tdc_jax.data.pipeline import make_dataset

    if len(source) < config.batch_size:
        raise ValueError(
            f"the training set has {len(source)} samples, fewer than batch_size={config.batch_size}"
        )
    dataset = make_dataset(
        source,
        batch_size=local_batch_size,
        seed=config.seed,
        shuffle=True,
        augment=config.data.augment,
        flip_prob=config.data.flip_prob,
        num_epochs=None,
        drop_remainder=True,
        shard_by_process=True,
        num_workers=config.data.num_workers,
    )
    return iter(dataset)
