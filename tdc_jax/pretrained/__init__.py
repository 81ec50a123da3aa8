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


def weights_file(name: str | None = None) -> Path:
    """The verified weights.npz of shipped network `name`: what `TrainConfig.init_from` takes to fine-tune
    it (`tdc-jax train --set init_from=pretrained:NAME`)."""
    return verified_folder(name) / "weights.npz"


def load(name: str | None = None) -> tuple[Any, Any]:
    """(TDCNet in eval mode on the first local device, its TrainConfig) of shipped network `name`."""
    from flax import nnx

    from tdc_jax.inference import set_weights
    from tdc_jax.model import TDCNet

    network, config = load_network(name)
    model = TDCNet(config.model, rngs=nnx.Rngs(0))
    try:
        set_weights(model, network.weights)
    except ValueError as e:
        raise PretrainedError(f"{folder(name) / 'weights.npz'} does not fit its config.json: {e}") from e
    model.eval()
    return model, config


def load_network(name: str | None = None) -> tuple[Any, Any]:
    """(`inference.Network`, TrainConfig) of shipped network `name`: what `predict.complete` runs, without
    building the module (a process whose programs are cached never builds it: 2-5 s saved)."""
    from tdc_jax.inference import Network, read_weights
    from tdc_jax.train.config import TrainConfig

    d = verified_folder(name)
    config = TrainConfig.from_dict(json.loads((d / "config.json").read_text()))
    return Network(config.model, read_weights(d / "weights.npz")), config


__all__ = [
    "DEFAULT_NAME",
    "PretrainedError",
    "folder",
    "load",
    "load_network",
    "names",
    "verified_folder",
    "weights_file",
]
