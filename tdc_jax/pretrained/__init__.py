"""Networks shipped inside the package: no training, no download.

    from tdc_jax import pretrained
    model, config = pretrained.load()            # the default, "tabletop"; eval mode
    result = tdc_jax.predict.complete(model, ...)

Each lives in `tdc_jax/pretrained/<name>/`: `weights.npz` (every parameter and BatchNorm statistic by
its path in the network, float32), `config.json` (the TrainConfig it was trained with), `manifest.json`
(the SHA-256 of both, checked on every load, and where the weights came from) and `MODEL_CARD.md`.
`python -m tdc_jax.pretrained export RUN NAME` writes one from a training run directory.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_NAME = "tabletop"
FILES = ("weights.npz", "config.json")


class PretrainedError(ValueError):
    """A shipped network that is missing, unknown or does not match its checksums."""


def names() -> list[str]:
    """The shipped networks (folders holding a manifest.json)."""
    return sorted(p.parent.name for p in HERE.glob("*/manifest.json"))


def folder(name: str | None = None) -> Path:
    """The folder of shipped network `name` (default DEFAULT_NAME); PretrainedError if there is none."""
    name = name or DEFAULT_NAME
    d = HERE / name
    if not (d / "manifest.json").is_file():
        have = ", ".join(names()) or "none"
        raise PretrainedError(f"no pretrained network {name!r} in {HERE} (shipped: {have})")
    return d


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verified_folder(name: str | None = None) -> Path:
    """`folder(name)` after checking every file against the SHA-256 in its manifest.json."""
    d = folder(name)
    try:
        manifest = json.loads((d / "manifest.json").read_text())
    except ValueError as e:
        raise PretrainedError(f"{d / 'manifest.json'} is not JSON ({e})") from e
    for f in FILES:
        want = (manifest.get("sha256") or {}).get(f)
        if not (d / f).is_file():
            raise PretrainedError(f"{d / f} is missing: reinstall tdc-jax")
        if want != sha256(d / f):
            raise PretrainedError(
                f"{d / f} does not match the SHA-256 in {d / 'manifest.json'} (a damaged or changed file): "
                "reinstall tdc-jax"
            )
    return d


def load(name: str | None = None) -> tuple[Any, Any]:
    """(TDCNet in eval mode on the first local device, its TrainConfig) of shipped network `name`."""
    from flax import nnx

    from tdc_jax.model import TDCNet
    from tdc_jax.train.config import TrainConfig

    d = verified_folder(name)
    config = TrainConfig.from_dict(json.loads((d / "config.json").read_text()))
    model = TDCNet(config.model, rngs=nnx.Rngs(0))
    with np.load(d / "weights.npz", allow_pickle=False) as weights:
        arrays = {k: weights[k] for k in weights.files}
    flat = state_arrays(model)
    missing, unknown = sorted(set(flat) - set(arrays)), sorted(set(arrays) - set(flat))
    if missing or unknown:
        raise PretrainedError(
            f"{d / 'weights.npz'} does not fit the network of its config.json: missing {missing[:3]}, "
            f"unknown {unknown[:3]}"
        )
    state = nnx.state(model)
    for path, var in nnx.to_flat_state(state):
        key = ".".join(map(str, path))
        if key in flat:
            if arrays[key].shape != flat[key].shape:
                raise PretrainedError(
                    f"{d / 'weights.npz'}: {key} has shape {arrays[key].shape}, the network {flat[key].shape}"
                )
            var.set_value(np.asarray(arrays[key], np.float32))
    nnx.update(model, state)
    model.eval()
    return model, config


def state_arrays(model: Any) -> dict[str, np.ndarray]:
    """{dotted path: float32 array} of every parameter and BatchNorm statistic of `model`."""
    from flax import nnx

    return {
        ".".join(map(str, path)): np.asarray(var.get_value(), np.float32)
        for path, var in nnx.to_flat_state(nnx.state(model))
        if isinstance(var, nnx.Param | nnx.BatchStat)
    }


__all__ = ["DEFAULT_NAME", "PretrainedError", "folder", "load", "names", "state_arrays", "verified_folder"]
