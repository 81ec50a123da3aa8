"""Lay out one TransCG perspective as a frame folder that `tdc-jax evaluate --frames` scores.

    python experiments/frames_layout.py SRC_DIR OUT_DIR [--copy]

SRC_DIR is a TransCG perspective: camera 1 (the reference) as rgb1.png, depth1.png, depth1-gt.png, its
mask (TransCG's depth1-gt-mask.png, else mask1_derived.png) and intrinsics1.json; camera 2 (the source)
as rgb2.png, depth2.png, intrinsics2.json, with T_camera2_camera1.npy (X_cam2 = T @ X_cam1, TransCG's
extrinsic: T_src_ref for this pair). OUT_DIR/<name of SRC_DIR>/ gets the frame folder of docs/usage.md
as symbolic links to those files (--copy: copies). Camera 2's depth becomes source_depth.png, which
evaluate uses only without T_src_ref.npy (to estimate the pose): TransCG's L515 stores 4000 units per
metre, so that needs --source-depth-scale 4000.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

# frame-folder name -> the TransCG names it may come from (the first present wins); None: optional
LAYOUT: dict[str, tuple[tuple[str, ...], bool]] = {
    "rgb.png": (("rgb1.png",), True),
    "depth.png": (("depth1.png",), True),
    "gt.png": (("depth1-gt.png",), True),
    "intrinsics.json": (("intrinsics1.json",), True),
    "mask.png": (("depth1-gt-mask.png", "mask1_derived.png"), False),
    "source_rgb.png": (("rgb2.png",), False),
    "source_depth.png": (("depth2.png",), False),
    "source_intrinsics.json": (("intrinsics2.json",), False),
    "T_src_ref.npy": (("T_camera2_camera1.npy",), False),
}


def lay_out(src: Path, out: Path, copy: bool = False) -> Path:
    """Make out/<src's name>/ (which must not exist) from the perspective in src; returns that folder."""
    picks: dict[str, Path] = {}
    for name, (candidates, required) in LAYOUT.items():
        found = next((src / c for c in candidates if (src / c).is_file()), None)
        if found is not None:
            picks[name] = found
        elif required:
            raise FileNotFoundError(f"{src}: none of {', '.join(candidates)} (needed for {name})")
    if "source_rgb.png" in picks and "source_intrinsics.json" not in picks:
        raise FileNotFoundError(f"{src}: rgb2.png without intrinsics2.json (camera 2's intrinsics)")
    frame = out / src.resolve().name
    if frame.exists():
        raise FileExistsError(f"{frame} exists; remove it or choose another OUT_DIR")
    frame.mkdir(parents=True)
    for name, path in picks.items():
        if copy:
            shutil.copyfile(path, frame / name)
        else:
            os.symlink(path.resolve(), frame / name)
    return frame


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src_dir", type=Path, help="a TransCG perspective folder (rgb1.png, depth1.png, ...)")
    p.add_argument("out_dir", type=Path, help="the --frames folder to put its frame folder in")
    p.add_argument("--copy", action="store_true", help="copy the files instead of linking them")
    args = p.parse_args(argv)
    try:
        frame = lay_out(args.src_dir, args.out_dir, args.copy)
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {frame} ({', '.join(sorted(q.name for q in frame.iterdir()))})")
    print(f"score it: tdc-jax evaluate --pretrained --frames {args.out_dir} --out EVAL_DIR")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
