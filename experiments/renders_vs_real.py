"""Rendered views beside real frames at the same scale: colour and raw depth of each, one row a frame, the
real ones first, so their look, range and holes can be compared by eye.

    python experiments/renders_vs_real.py --renders DATA_DIR --frames FRAME_DIR [FRAME_DIR ...] \
        --out docs/images/renders_vs_real.png [--views 6] [--seed 0]

DATA_DIR is a `tdc-jax render` set (TransCG layout; camera-1 views drawn from `--seed`). A FRAME_DIR holds
a colour image (rgb.png / rgb.jpg / rgb1.png), raw depth (depth.png / depth1.png / raw_depth_mm.png, 16-bit
millimetres) and optionally a mask (mask.png / mask1_derived.png): the real D435 TransCG perspective and
the Kinect frame the team keeps beside the project both read as they are. Every image is scaled to 320
pixels wide and the depth coloured over one range (0.3-1.5 m, the planes'), black where it is missing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

WIDTH = 320
RANGE_M = (0.3, 1.5)


def _first(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def real_frame(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(rgb uint8, raw depth metres, mask or None) of a real frame folder; ValueError naming what is
    missing."""
    from tdc_jax.data import io

    rgb_path = _first(folder, ("rgb.png", "rgb.jpg", "rgb1.png"))
    depth_path = _first(folder, ("depth.png", "depth1.png", "raw_depth_mm.png"))
    if rgb_path is None or depth_path is None:
        raise ValueError(
            f"{folder}: needs a colour image (rgb.png, rgb.jpg or rgb1.png) and raw depth "
            "(depth.png, depth1.png or raw_depth_mm.png, 16-bit millimetres)"
        )
    mask_path = _first(folder, ("mask.png", "mask1_derived.png"))
    rgb = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)[..., ::-1]
    mask = io.read_mask(mask_path) if mask_path is not None else None
    return rgb, io.read_depth16(depth_path) / 1000.0, mask


def rendered_views(root: Path, n: int, seed: int):
    """`n` camera-1 views of a render drawn from `seed`: (label, rgb, raw metres, mask)."""
    from tdc_jax.data import io
    from tdc_jax.data.transcg import DEPTH_SCALE

    persps = sorted(root.glob("scene*/[0-9]*/render.json"))
    if not persps:
        raise ValueError(
            f"{root}: no rendered perspective (render.json) found: is it a `tdc-jax render` set?"
        )
    pick = np.random.default_rng(seed).choice(len(persps), size=min(n, len(persps)), replace=False)
    for i in sorted(pick):
        d = persps[i].parent
        raw = io.read_depth16(d / "depth1.png") / DEPTH_SCALE[1]
        yield (
            f"render {d.parent.name}/{d.name}",
            io.read_rgb(d / "rgb1.png"),
            raw,
            io.read_mask(d / "depth1-gt-mask.png"),
        )


def _row(label: str, rgb, raw, mask):
    from tdc_jax.visualize import colorize_depth

    h = round(rgb.shape[0] * WIDTH / rgb.shape[1])
    size = (WIDTH, h)
    cells = [
        cv2.resize(rgb, size, interpolation=cv2.INTER_AREA),
        colorize_depth(cv2.resize(raw, size, interpolation=cv2.INTER_NEAREST), *RANGE_M),
    ]
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
        cells.append(np.repeat(m[..., None] * np.uint8(255), 3, axis=-1))
    return cells, [label, "raw depth (0.3-1.5 m)", "mask"][: len(cells)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--renders", required=True, help="a tdc-jax render set")
    p.add_argument("--frames", nargs="+", required=True, help="real frame folders")
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--views", type=int, default=6, help="rendered views (default 6)")
    p.add_argument("--seed", type=int, default=0, help="which rendered views (default 0)")
    args = p.parse_args(argv)

    from tdc_jax.files import write_png
    from tdc_jax.visualize import image_grid

    rows, labels = [], []
    try:
        for folder in map(Path, args.frames):
            cells, names = _row(f"real {folder.name}", *real_frame(folder))
            rows.append(cells)
            labels.append(names)
        for label, *view in rendered_views(Path(args.renders), args.views, args.seed):
            cells, names = _row(label, *view)
            rows.append(cells)
            labels.append(names)
    except (ValueError, OSError) as e:
        raise SystemExit(f"error: {e}") from None
    print(write_png(Path(args.out), image_grid(rows, labels)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
