"""The one place that turns a data config into a grain random-access source.

Training, validation, `tdc-jax evaluate` and the tests all call `build`, so a split is read the same way
everywhere: the model's image size, depth range and number of source views, the dataset's own options.

With `dataset = "synthetic"` (the default) the built-in set is rendered once by `tdc_jax.data.render`
into `<user cache>/synthetic/<hash of the render parameters and renderer version>` and reused by later
runs. The user cache is `tdc_jax.cache.user_cache_dir()`: $TDC_JAX_CACHE_DIR, else
$XDG_CACHE_HOME/tdc-jax, else ~/.cache/tdc-jax.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path
from typing import Any

from tdc_jax.cache import user_cache_dir

DATASETS = ("synthetic", "transcg", "clearpose")


def synthetic_render_params(data: Any, model: Any) -> dict[str, Any]:
    """The arguments of `render_dataset` for the synthetic set of `data` (rendered at the model's size)."""
    from tdc_jax.data.render import RENDER_VERSION, sensor_setting

    # The default sensor left out, as in render_config.json: the cached sets keep their names.
    return sensor_setting(data.synthetic_sensor) | {
        "num_scenes": data.synthetic_scenes,
        "image_size": tuple(data.synthetic_size or model.image_size),
        "spp": data.synthetic_spp,
        "seed": data.synthetic_seed,
        "perspectives_per_scene": data.synthetic_perspectives,
        "aspects": data.synthetic_aspects,
        "test_fraction": data.synthetic_test_fraction,
        "version": data.synthetic_version or RENDER_VERSION,
    }


@functools.cache
def _say_once(line: str) -> None:
    """Print `line` the first time only (the train and the val source both read the set)."""
    print(line)


def synthetic_root(data: Any, model: Any, *, progress: bool = True) -> Path:
    """Render the synthetic set once (JAX process 0; the others wait) and return its root directory.

    An explicit `data.root` is used as the render's directory; otherwise a cache directory named by the
    render parameters and the renderer's version (a changed renderer renders a new set). With
    `data.synthetic_version` None, a `data.root` that already holds a render of an older version this
    code still renders is read as that version (said once), so a run trained on it keeps working.
    """
    import jax

    from tdc_jax.data.io import read_json
    from tdc_jax.data.render import VERSIONS, default_workers, render_dataset

    params = synthetic_render_params(data, model)
    if data.root:
        root = Path(data.root)
        if data.synthetic_version is None and (root / "render_config.json").is_file():
            held = read_json(root / "render_config.json", "render config").get("version")
            if held != params["version"] and held in VERSIONS:
                newest = params["version"]
                _say_once(f"{root}: a render of the generator's version {held} (the newest is {newest})")
                params["version"] = held
    else:
        key = json.dumps(params, sort_keys=True)  # holds the render version
        root = user_cache_dir() / "synthetic" / hashlib.sha1(key.encode()).hexdigest()[:12]
    if jax.process_index() == 0:
        # Resumable: a finished set is only checked, an interrupted one is completed; one process per core.
        render_dataset(root, **params, workers=default_workers(), progress=progress)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("tdc-jax synthetic set rendered")
    return root


def build(
    data: Any,
    model: Any,
    split: str,
    *,
    dataset: str | None = None,
    root: str | Path | None = None,
    category: str | None = None,
    extrinsic_path: str | Path | None = None,
    progress: bool = True,
) -> Any:
    """The grain source of `split`, read at `model`'s image size, depth range and source-view count.

    data: a DataConfig (tdc_jax.train.config); model: a ModelConfig.
    dataset, root, extrinsic_path: read another dataset than `data`'s (None = `data`'s own; an explicit
        root of the same dataset replaces its root, and then its extrinsic is not assumed either).
    category: a ClearPose test category (ClearPose only). progress: the built-in set's render bar.
    """
    dataset = dataset or data.dataset
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {dataset!r}")
    if category is not None and dataset != "clearpose":
        raise ValueError(f"a test category selects ClearPose scenes; dataset is {dataset!r}")
    own = dataset == data.dataset and root is None
    if root is None:
        if dataset == "synthetic":
            root = synthetic_root(data, model, progress=progress)
        elif own and data.root:
            root = data.root
        else:
            raise ValueError(f"dataset {dataset!r} needs a root directory")
    common = dict(image_size=model.image_size, depth_range=(model.depth_min, model.depth_max))
    if dataset == "clearpose":
        from tdc_jax.data.clearpose import ClearPose

        return ClearPose(
            root,
            split=split,
            category=category,
            frame_gap=data.frame_gap,
            num_source_views=model.num_source_views,
            **common,
        )
    from tdc_jax.data.transcg import TransCG

    if extrinsic_path is None and own:
        extrinsic_path = data.extrinsic_path
    return TransCG(
        root,
        split=split,
        extrinsic_path=extrinsic_path,
        resize=data.resize,
        both_cameras=data.both_cameras,
        **common,
    )


__all__ = ["DATASETS", "build", "synthetic_render_params", "synthetic_root"]
