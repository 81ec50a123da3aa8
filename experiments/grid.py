"""The upsampling grid of trained networks: the spectral peak of `depth_single` and `depth_multi` at the
sub-pixel upsamplings' periods on a featureless, constant-depth scene, where any pattern is an artefact.

    python -m experiments.grid runs/study/*-lr0.001-seed* pretrained:tabletop \
        --json experiments/results/grid.json

Periods at full resolution: 2 and 4 px (the single-view decoder's 2x levels) and 8 px (the cost
volume's 1/8 -> 1/4 step, then x4). A peak is the power at the period's frequency over the median power
of its neighbours (the larger of the x and y spectra): about 1 for a map with no pattern there; the
amplitude (mm) is that sinusoid's, i.e. how deep the grid is. Runs
are grouped by the name before "-seedN" (the study's run directories) and reported as mean and max over
the seeds. `tests/test_model.py` uses the same scene and measure on untrained networks.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tdc_jax.files import write_json

PERIODS = (2, 4, 8)
MAPS = ("depth_single", "depth_multi")


def flat_scene(w: int, h: int) -> dict[str, np.ndarray]:
    """A grey, constant-depth (0.8 m) scene seen by two cameras 10 cm apart: nothing in it has a period."""
    K = np.array([[0.8 * w, 0, (w - 1) / 2], [0, 0.8 * w, (h - 1) / 2], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[0, 3] = 0.1
    grey = np.full((1, h, w, 3), 0.5, np.float32)
    return {
        "rgb_ref": grey,
        "rgb_src": grey[:, None],
        "depth_raw": np.full((1, h, w), 0.8, np.float32),
        "mask": np.zeros((1, h, w), bool),
        "K_ref": K[None],
        "K_src": K[None, None],
        "T_src_ref": T[None, None],
    }


def _at_period(m: np.ndarray, period: int):
    """For the x then the y spectrum of `m` less its mean (power averaged over the other axis): (the
    power at `period` pixels' frequency, its neighbours' median power, the frequency index, the length)."""
    m = np.asarray(m, np.float64) - np.mean(m)
    for axis in (1, 0):
        power = (np.abs(np.fft.rfft(m, axis=axis)) ** 2).mean(axis=1 - axis)
        n = m.shape[axis]
        f = round(n / period)
        neighbours = np.r_[power[max(1, f - 4) : f - 1], power[f + 2 : f + 5]]
        yield power[f], np.median(neighbours), f, n


def spectral_peak(m: np.ndarray, period: int) -> float:
    """Power of map `m` (H, W) at the frequency of `period` pixels over the median power of its
    neighbours, the larger of the x and y spectra: about 1 for a map with no pattern at that period."""
    return float(max(p / (med + 1e-30) for p, med, _, _ in _at_period(m, period)))


def amplitude(m: np.ndarray, period: int) -> float:
    """Amplitude (in m's units) of a sinusoid at `period` pixels along x or y, the larger, from the power
    there above its neighbours' median (the map's own content at that frequency): how deep a grid is,
    where `spectral_peak` says how much it stands out."""
    return float(
        max(  # a cosine of amplitude A: |X_f| = A n / 2 (A n at the Nyquist frequency)
            np.sqrt(max(p - med, 0.0)) * (1 if 2 * f == n else 2) / n
            for p, med, f, n in _at_period(m, period)
        )
    )


def grid_peaks(model) -> dict[str, float]:
    """{"MAP@PERIOD": peak, "MAP@PERIOD_mm": amplitude in mm} of `model` (a TDCNet, eval mode) on the flat
    scene at its working size."""
    from tdc_jax.inference import forward_maps

    w, h = model.config.image_size
    maps = forward_maps(model, flat_scene(w, h))
    out = {}
    for k in MAPS:
        m = np.asarray(maps[k][0])
        for p in PERIODS:
            out[f"{k}@{p}"] = spectral_peak(m, p)
            out[f"{k}@{p}_mm"] = 1000 * amplitude(m, p)
    return out


def _load(spec: str):
    """(name, model, step) of a run directory, or of a shipped network named `pretrained:NAME`."""
    if spec.startswith("pretrained:"):
        from tdc_jax import pretrained

        model, _ = pretrained.load(spec.partition(":")[2] or None)
        return spec, model, None  # its training history is in its model card
    from tdc_jax.train.checkpoint import load_run

    model, _, step = load_run(Path(spec))
    return Path(spec).name, model, step


def main(argv: Sequence[str] | None = None) -> dict[str, dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "runs", nargs="+", help="run directories (their latest checkpoint) or pretrained:NAME"
    )
    parser.add_argument("--json", type=Path, help="write the peaks here")
    args = parser.parse_args(argv)
    per_run: dict[str, dict[str, float]] = {}
    for spec in args.runs:
        name, model, step = _load(spec)
        peaks = grid_peaks(model)
        per_run[name] = {"step": step, **peaks}
        worst = max((k for k in peaks if not k.endswith("_mm")), key=peaks.__getitem__)
        print(
            f"{name} (step {step}): largest peak {peaks[worst]:.1f} ({worst}, {peaks[worst + '_mm']:.2f} mm)"
        )
    groups: dict[str, list[dict[str, float]]] = {}
    for name, peaks in per_run.items():
        groups.setdefault(re.sub(r"-seed\d+$", "", name), []).append(peaks)
    keys = [f"{k}@{p}" for k in MAPS for p in PERIODS]
    summary = {
        g: {
            k: {"mean": float(np.mean([r[k] for r in rs])), "max": float(np.max([r[k] for r in rs]))}
            for k in keys
        }
        | {f"{k}_mm": float(np.mean([r[f"{k}_mm"] for r in rs])) for k in keys}
        | {"runs": len(rs)}
        for g, rs in groups.items()
    }
    print("peak over its neighbours, mean (max) over the runs; amplitude in mm, mean")
    print("| variant | runs | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for g, s in summary.items():
        cells = (f"{s[k]['mean']:.1f} (max {s[k]['max']:.1f}), {s[k + '_mm']:.2f} mm" for k in keys)
        print(f"| {g} | {s['runs']} | " + " | ".join(cells) + " |")
    result = {"runs": per_run, "variants": summary}
    if args.json:
        write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
