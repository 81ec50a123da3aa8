"""Export a training run's network into the package as a shipped pretrained network.

    python -m tdc_jax.pretrained export RUN NAME [--step N]

Writes tdc_jax/pretrained/NAME/{weights.npz, config.json, manifest.json} atomically (the manifest last,
with the SHA-256 of the other two, the run, its step and the date); MODEL_CARD.md is written by hand
beside them from the measured figures. Refuses a folder that holds another network unless --overwrite.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import sys
from pathlib import Path

import numpy as np

from tdc_jax.files import write_bytes, write_text
from tdc_jax.inference import weights_of
from tdc_jax.pretrained import FILES, HERE, sha256

MAX_BYTES = 25 * 2**20  # the package's budget for one network


def export(run: str | Path, name: str, step: int | None = None, overwrite: bool = False) -> Path:
    """Write run `run`'s checkpoint (latest, or `step`) as shipped network `name`; returns its folder."""
    from tdc_jax.train.checkpoint import load_run

    if not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"pretrained name {name!r}: use letters, digits, '-' and '_'")
    out = HERE / name
    if (out / "manifest.json").is_file() and not overwrite:
        raise FileExistsError(f"{out} already holds a pretrained network: pass --overwrite to replace it")
    model, config, step = load_run(run, step)
    buf = io.BytesIO()
    np.savez_compressed(buf, **weights_of(model))
    if buf.tell() > MAX_BYTES:
        raise ValueError(
            f"the weights take {buf.tell() / 2**20:.1f} MiB, over the {MAX_BYTES >> 20} MiB budget"
        )
    write_bytes(out / "weights.npz", buf.getvalue())
    write_text(out / "config.json", json.dumps(config.to_dict(), indent=1))
    manifest = {
        "sha256": {f: sha256(out / f) for f in FILES},
        "run": str(Path(run).resolve().name),
        "step": int(step),
        "steps_planned": int(config.steps),
        "exported": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    write_text(out / "manifest.json", json.dumps(manifest, indent=1))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tdc_jax.pretrained", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("export", help="write a run's network into tdc_jax/pretrained/NAME")
    e.add_argument("run", help="training run directory")
    e.add_argument("name", help="name of the shipped network (a folder of tdc_jax/pretrained)")
    e.add_argument("--step", type=int, help="checkpoint step (default: the latest)")
    e.add_argument("--overwrite", action="store_true", help="replace the network already shipped as NAME")
    args = p.parse_args(argv)
    try:
        out = export(args.run, args.name, args.step, args.overwrite)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    size = sum((out / f).stat().st_size for f in FILES)
    print(f"exported {args.run} as {out} ({size / 2**20:.2f} MiB)")
    return 0
