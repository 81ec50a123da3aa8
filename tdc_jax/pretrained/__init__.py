"""Networks shipped inside the package: no training, no download.

    from tdc_jax import pretrained
    model, config = pretrained.load()            # the default, "tabletop"; eval mode
    result = tdc_jax.predict.complete(model, ...)

Each lives in `tdc_jax/pretrained/<name>/`: `weights.npz` (every parameter and BatchNorm statistic by
its path in the network, float32), `config.json` (the TrainConfig it was trained with), `manifest.json`
(the SHA-256 of both, checked on every load, and where the weights came from) and `MODEL_CARD.md`.
`python -m tdc_jax.pretrained export RUN NAME` writes one from a training run directory. A folder of
the same files elsewhere loads too, given by its path (`load("./mynet")`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
DEFAULT_NAME = "tabletop"
FILES = ("weights.npz", "config.json")


class PretrainedError(ValueError):
    """A pretrained network that is missing, unknown, damaged, or does not match its checksums or fit its
    config."""


def names() -> list[str]:
    """The shipped networks (folders holding a manifest.json)."""
    return sorted(p.parent.name for p in HERE.glob("*/manifest.json"))


def folder(name: str | os.PathLike | None = None) -> Path:
    """The folder of network `name`: a shipped network's name (default DEFAULT_NAME), or a path (holding a
    "/", or a PathLike) to a folder holding a manifest.json (a network copied elsewhere); PretrainedError if
    there is none."""
    if name is not None and not isinstance(name, str | os.PathLike):
        raise TypeError(
            f"the pretrained network must be given by name or folder (a str or a path), not {name!r}"
        )
    name = name or DEFAULT_NAME
    d = HERE / name if isinstance(name, str) and "/" not in name else Path(name)
    if not (d / "manifest.json").is_file():
        have = ", ".join(names()) or "none"
        raise PretrainedError(
            f"no pretrained network {str(name)!r}: no {d / 'manifest.json'} (shipped: {have}; or give the "
            "path of a folder holding one)"
        )
    return d


def _remedy(d: Path) -> str:
    """What to do about a network folder that cannot be used: a shipped one comes with the package."""
    if d.parent == HERE:
        return "reinstall tdc-jax"
    return "copy the folder again, or export the network anew (python -m tdc_jax.pretrained export RUN NAME)"


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verified_folder(name: str | os.PathLike | None = None) -> Path:
    """`folder(name)` after checking every file against the SHA-256 in its manifest.json."""
    d = folder(name)
    path = d / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except ValueError as e:
        raise PretrainedError(f"{path} is not JSON ({e}): {_remedy(d)}") from e
    sums = manifest.get("sha256") if isinstance(manifest, dict) else None
    if not isinstance(sums, dict):
        raise PretrainedError(
            f"{path} has no 'sha256' entry (the SHA-256 of {' and '.join(FILES)}), so nothing can be "
            f"checked: {_remedy(d)}"
        )
    for f in FILES:
        if not (d / f).is_file():
            raise PretrainedError(f"{d / f} is missing: {_remedy(d)}")
        if f not in sums:
            raise PretrainedError(f"{path} has no SHA-256 of {f} in its 'sha256' entry: {_remedy(d)}")
        if sums[f] != sha256(d / f):
            raise PretrainedError(
                f"{d / f} does not match the SHA-256 in {path} (a damaged or changed file): {_remedy(d)}"
            )
    return d


def weights_file(name: str | os.PathLike | None = None) -> Path:
    """The verified weights.npz of network `name`: what `TrainConfig.init_from` takes to fine-tune it
    (`tdc-jax train --set init_from=pretrained:NAME`)."""
    return verified_folder(name) / "weights.npz"


def _misfit(d: Path, problem: str) -> PretrainedError:
    return PretrainedError(
        f"{d / 'weights.npz'} does not fit the network of {d / 'config.json'} ({problem}); one of the two "
        f"was changed after the export (an edited config.json?): {_remedy(d)}"
    )


def load(name: str | os.PathLike | None = None) -> tuple[Any, Any]:
    """(TDCNet in eval mode on the first local device, its TrainConfig) of network `name` (see `folder`)."""
    from flax import nnx

    from tdc_jax.inference import set_weights, weights_problem
    from tdc_jax.model import TDCNet

    network, config = load_network(name)
    model = TDCNet(config.model, rngs=nnx.Rngs(0))
    if (problem := weights_problem(model, network.weights)) is not None:
        raise network.misfit(problem)
    set_weights(model, network.weights)
    model.eval()
    return model, config


def load_network(name: str | os.PathLike | None = None) -> tuple[Any, Any]:
    """(`inference.Network`, TrainConfig) of network `name` (see `folder`): what `predict.complete` runs,
    without building the module (a process whose programs are cached never builds it: 2-5 s saved; weights
    that do not fit the config are found when a program is traced)."""
    from tdc_jax.inference import Network, read_weights
    from tdc_jax.train.config import TrainConfig

    d = verified_folder(name)
    try:
        config = TrainConfig.from_dict(json.loads((d / "config.json").read_text()))
    except (ValueError, TypeError) as e:
        raise PretrainedError(f"{d / 'config.json'} is not a training config ({e}): {_remedy(d)}") from e
    try:
        weights = read_weights(d / "weights.npz")
    except ValueError as e:  # names the file
        raise PretrainedError(f"{e}: {_remedy(d)}") from e
    return Network(config.model, weights, misfit=functools.partial(_misfit, d)), config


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
