"""How far a render's colour image is from a converged one, inside the glass and elsewhere: render
version 7's colour pass (8 bounces, Russian roulette from the 5th, firefly clamp) and version 8's (16
bounces, no roulette, a median instead of the clamp), both at the set's 8 samples, against 64 samples
at 24 bounces without roulette, at the reference's exposure, in sRGB levels.

    python experiments/glass_look.py 80 15 54 4 131 --out docs/images/glass_look.png

Camera 1 of perspective 0 of each scene of seed 0 (version 7's scene and pose; scenes without glass in
view are skipped). Writes OUT: per scene the reference, version 7 and version 8 side by side. Takes
about 40 s a scene on the 2-core machine (the reference is 30 s of it). Measured 2026-12-25 on these
five scenes: inside the glass RMS 65.7 -> 38.9 levels, mean -43.5 -> -19.5 (too dark); elsewhere
20.5 -> 16.6; render time 1.27x.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tdc_jax.data import render
from tdc_jax.data.synth import mitsuba_scene as mis
from tdc_jax.data.synth.scene import sample_perspective, sample_scene
from tdc_jax.files import write_png

SPP = 8
PASSES = {f"version {v}": render.colour_pass(v) for v in (7, 8)}  # as `render._render_view` runs them


def view(scene_id: int, seed: int):
    """(Mitsuba scene with its path-tracing sensor first, glass mask (H, W)) of the scene's first view."""
    config = {"seed": seed, "image_size": [320, 240], "aspects": ["4:3", "16:9"]}
    rig = render.scene_rig(config, scene_id)
    rng = np.random.default_rng([seed, scene_id])
    scene = sample_scene(rng, wall_behind_objects=True)
    C1 = sample_perspective(rng, scene, np.linalg.inv(rig["T21"]), render.EYE_CLEARANCE_M)
    size = tuple(rig["size"])
    sensors = [mis.sensor(C1, rig["K1"], size, SPP), mis.sensor(C1, rig["K1"], size)]
    full, owner = mis.build_scene(scene, sensors, with_glass=True)
    _, obj, _ = mis.aov_pass(full, 1, owner, C1)
    return full, np.isin(obj, [i for i, o in enumerate(scene["objects"]) if o["glass"]])


def halves(full, spp: int, max_depth: int, rr_depth: int) -> list[np.ndarray]:
    return [mis.render_rgb(full, 0, spp // 2, 11 + k, max_depth, rr_depth) for k in (0, 1)]


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    """Prints and returns, per colour pass, the mean over scenes of (RMS in the glass, RMS elsewhere,
    glass mean error, render seconds)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenes", nargs="+", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="the picture (PNG)")
    args = p.parse_args(argv)
    mis.mitsuba("scalar_rgb", threads=1)
    errors: dict[str, list[tuple[float, ...]]] = {name: [] for name in PASSES}
    rows = []
    for scene_id in args.scenes:
        full, glass = view(scene_id, args.seed)
        if glass.mean() < 0.01:
            print(f"scene{scene_id}: no glass in view, skipped")
            continue
        ra, rb = halves(full, 64, 24, 24)
        k = render.exposure(render.clamp_fireflies((ra + rb) / 2))
        ref = render._srgb(render.finite((ra + rb) / 2)[0] * k)
        row = [ref]
        for name, colour in PASSES.items():
            t = time.perf_counter()
            a, b = halves(full, SPP, colour.max_depth, colour.rr_depth(colour.max_depth))
            seconds = time.perf_counter() - t
            img = render.develop(colour.clean(a), colour.clean(b), median=colour.median, k=k)
            e = img.astype(np.float32) - ref
            rms = [float(np.sqrt((e[m] ** 2).mean())) for m in (glass, ~glass)]
            errors[name].append((*rms, float(e[glass].mean()), seconds))
            row.append(img)
        rows.append(np.concatenate([r[:180] for r in row], 1))
        print(f"scene{scene_id}: glass {glass.mean():.1%} of the view", flush=True)
    means = {name: np.mean(e, axis=0).tolist() for name, e in errors.items()}
    for name, m in means.items():
        print(f"{name}: RMS glass {m[0]:.1f}, elsewhere {m[1]:.1f} levels; glass {m[2]:+.1f}; {m[3]:.2f} s")
    write_png(args.out, np.concatenate(rows, 0))
    print(f"wrote {args.out}: per scene the 64-sample reference, version 7, version 8")
    return means


if __name__ == "__main__":
    main()
