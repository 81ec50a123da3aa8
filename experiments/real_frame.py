"""A real frame through the pretrained network, as one picture: RGB, raw depth, the completed depth, the
predicted transparent mask, and the completed point cloud seen from two other angles.

    python experiments/real_frame.py FRAME_DIR --out docs/images/kinect_wg.png [--pretrained NAME]
    python experiments/real_frame.py FRAME_DIR --out kinect_run.png --workdir RUN [--step N]

FRAME_DIR holds rgb.png (or .jpg), raw_depth_mm.png (16-bit millimetres) and intrinsics.json (fx, fy, cx,
cy), e.g. the Kinect v1 frame of two glass cups the team keeps beside the project (no ground truth: this
is for looking at, not scoring). Single view, mask predicted. Takes about 20 s here (import, load,
compile, one frame).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tdc_jax.cli import add_network_arguments, network_from_args


def render_points(
    points: np.ndarray, colors: np.ndarray, K: np.ndarray, size: tuple[int, int], yaw_deg: float
):
    """The point cloud (N, 3 camera metres) turned by `yaw_deg` about the vertical axis through its median
    point and splatted back through K (nearest point wins, 2x2 splats), black where nothing lands."""
    w, h = size
    centre = np.median(points, axis=0)
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    X = (points - centre) @ R.T + centre
    front = X[:, 2] > 0.05
    X, c = X[front], colors[front]
    u = np.rint(K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]).astype(int)
    img = np.zeros((h, w, 3), np.uint8)
    zbuf = np.full((h, w), np.inf)
    order = np.argsort(-X[:, 2])  # far first: nearer points overwrite them
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
        uu, vv = u[order] + du, v[order] + dv
        ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        img[vv[ok], uu[ok]] = c[order][ok]
        zbuf[vv[ok], uu[ok]] = X[order][ok, 2]
    return img


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("frame_dir", help="folder with rgb.png, raw_depth_mm.png, intrinsics.json")
    p.add_argument("--out", required=True, help="the picture to write (PNG)")
    add_network_arguments(p, required=False)
    args = p.parse_args(argv)

    from tdc_jax.files import write_png
    from tdc_jax.predict import complete, read_inputs
    from tdc_jax.visualize import colorize_depth, image_grid

    d = Path(args.frame_dir)
    rgb_path = next((d / n for n in ("rgb.png", "rgb.jpg") if (d / n).is_file()), d / "rgb.png")
    t0 = time.perf_counter()
    model, config, _ = network_from_args(args)
    inputs = read_inputs(rgb_path, d / "raw_depth_mm.png", d / "intrinsics.json")
    result = complete(model, **inputs)
    h, w = result.depth.shape
    lo, hi = config.model.depth_min, config.model.depth_max
    raw = np.where(result.raw_depth > 0, result.raw_depth, 0)
    mask_rgb = result.rgb.copy()
    mask_rgb[result.mask] = (0.4 * mask_rgb[result.mask] + [0, 150, 255]).clip(0, 255)
    row1 = [result.rgb, colorize_depth(raw, lo, hi), colorize_depth(result.depth, lo, hi)]
    views = [render_points(result.points, result.colors, result.K, (w, h), a) for a in (-35, 35)]
    row2 = [mask_rgb, *views]
    labels = [
        ["RGB", "raw depth (0.25-2 m)", "completed depth"],
        ["predicted mask", "point cloud, turned -35 deg", "point cloud, turned +35 deg"],
    ]
    out = write_png(args.out, image_grid([row1, row2], labels))
    share = float(result.mask.mean())
    # Where it lies, in tenths of the width left to right: a sensor's invalid margins show up at the ends.
    tenths = " ".join(f"{float(part.mean()):.1%}" for part in np.array_split(result.mask, 10, axis=1))
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s; predicted mask {share:.1%} of the image")
    print(f"  of each tenth of the width, left to right: {tenths}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
