"""The estimated pose of a real two-camera frame against its given extrinsic: rotation (degrees) and
translation (mm) errors, and the time the estimate takes.

    python experiments/pose_real.py REF_DIR

REF_DIR holds the TransCG sample's files: rgb1.png, depth1.png (1000 units per metre), intrinsics1.json,
mask1_derived.png (the reference), rgb2.png, depth2.png (4000 units per metre), intrinsics2.json (the
source) and T_camera2_camera1.npy (T_src_ref). The pose is estimated without and with the source depth.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def _K(path: Path) -> np.ndarray:
    k = json.loads(path.read_text())
    return np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("ref_dir", help="folder with the TransCG sample's two views and T_camera2_camera1.npy")
    args = p.parse_args(argv)

    from tdc_jax import pose

    d = Path(args.ref_dir)
    rgb = [cv2.imread(str(d / f"rgb{i}.png"))[..., ::-1] for i in (1, 2)]
    depth = [
        cv2.imread(str(d / f"depth{i}.png"), cv2.IMREAD_UNCHANGED) / s for i, s in ((1, 1000.0), (2, 4000.0))
    ]
    K = [_K(d / f"intrinsics{i}.json") for i in (1, 2)]
    mask = cv2.imread(str(d / "mask1_derived.png"), cv2.IMREAD_GRAYSCALE) > 0
    T = np.load(d / "T_camera2_camera1.npy")
    print(
        f"given: {pose.rotation_angle_deg(T[:3, :3]):.2f} deg, {1000 * np.linalg.norm(T[:3, 3]):.0f} mm apart"
    )
    for label, depth_src in (("without source depth", None), ("with source depth", depth[1])):
        t0 = time.perf_counter()
        try:
            est = pose.estimate_pose(rgb[0], depth[0], K[0], rgb[1], K[1], exclude=mask, depth_src=depth_src)
        except pose.PoseEstimationError as e:
            print(f"{label}: refused in {time.perf_counter() - t0:.2f} s: {e}")
            continue
        took = time.perf_counter() - t0  # the first run finds the SIFT features, the second reuses them
        E = est.T_src_ref
        angle = pose.rotation_angle_deg(E[:3, :3] @ T[:3, :3].T)
        shift = 1000 * np.linalg.norm(E[:3, 3] - T[:3, 3])
        print(
            f"{label}: rotation {angle:.2f} deg, translation {shift:.1f} mm off, {took:.2f} s;", est.summary()
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
