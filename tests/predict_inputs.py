"""Shared by the predict tests: a two-view RGB-D scene of exact geometry and the `tdc-jax predict` command
line for a folder holding it.

The scene is a textured slanted plane rendered analytically (ray-plane intersection per pixel, the texture
sampled in the plane's own coordinates), seen by a reference and a source camera with a known relative
pose; a disk in the reference view has no raw depth and is the transparent mask.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

PLANE_POINT = np.array([0.0, 0.0, 0.8])  # metres, reference camera frame
PLANE_NORMAL = np.array([0.25, -0.15, -1.0]) / np.linalg.norm([0.25, -0.15, -1.0])
TEXTURE_PX = 1024
TEXTURE_METRES = 1.4  # the texture covers [-0.7, 0.7] m of the plane in both in-plane directions


def intrinsics(h: int, w: int) -> np.ndarray:
    f = 0.95 * w
    return np.array([[f, 0.0, (w - 1) / 2 + 1.5], [0.0, f, (h - 1) / 2 - 2.0], [0.0, 0.0, 1.0]])


def relative_pose() -> np.ndarray:
    """T_src_ref: 4 degrees about a tilted axis, 6 cm mostly sideways."""
    axis = np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])
    R, _ = cv2.Rodrigues(axis * np.radians(4.0))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [-0.055, 0.012, 0.02]
    return T


def _texture(seed: int = 0) -> np.ndarray:
    """Blob texture (TEXTURE_PX², 3) float32 in [0, 255]: blurred noise at two scales."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((TEXTURE_PX, TEXTURE_PX, 3), np.float32)
    for sigma, weight in ((3.0, 1.0), (10.0, 1.5)):
        noise = rng.normal(size=tex.shape).astype(np.float32)
        blurred = cv2.GaussianBlur(noise, (0, 0), sigma)
        tex += weight * blurred / blurred.std()
    return np.clip(128 + 40 * tex, 0, 255)


def render_plane(K: np.ndarray, T_cam_ref: np.ndarray, h: int, w: int, texture: np.ndarray):
    """The plane seen by a camera at T_cam_ref (X_cam = T @ X_ref): RGB uint8 (h, w, 3), depth (h, w) m."""
    R, t = T_cam_ref[:3, :3], T_cam_ref[:3, 3]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1 in the camera
    centre = -R.T @ t
    rays = rays_cam @ R  # R^T applied to each ray: reference-frame directions
    lam = ((PLANE_POINT - centre) @ PLANE_NORMAL) / (rays @ PLANE_NORMAL)  # = depth, since ray z_cam = 1
    X = centre + lam[..., None] * rays
    e1 = np.cross(PLANE_NORMAL, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(PLANE_NORMAL, e1)
    px_per_m = TEXTURE_PX / TEXTURE_METRES
    s = ((X - PLANE_POINT) @ e1) * px_per_m + (TEXTURE_PX - 1) / 2
    r = ((X - PLANE_POINT) @ e2) * px_per_m + (TEXTURE_PX - 1) / 2
    rgb = cv2.remap(texture, s.astype(np.float32), r.astype(np.float32), cv2.INTER_LINEAR)
    return np.round(rgb).astype(np.uint8), lam.astype(np.float32)


def two_view_scene(h: int = 240, w: int = 320) -> dict:
    """rgb_ref/rgb_src uint8 (h, w, 3); depth_ref_raw (0 in the disk) / depth_ref_true / depth_src metres;
    mask (the disk) bool; K (3, 3) for both cameras; T_src_ref (4, 4)."""
    K, T = intrinsics(h, w), relative_pose()
    tex = _texture()
    rgb_ref, depth_ref = render_plane(K, np.eye(4), h, w, tex)
    rgb_src, depth_src = render_plane(K, T, h, w, tex)
    yy, xx = np.mgrid[:h, :w]
    mask = (xx - 0.62 * w) ** 2 + (yy - 0.45 * h) ** 2 < (0.14 * w) ** 2
    rgb_ref = rgb_ref.copy()
    rgb_ref[mask] = (0.6 * rgb_ref[mask] + [40, 60, 70]).astype(np.uint8)  # glass: a tinted background
    raw = np.where(mask, 0.0, depth_ref).astype(np.float32)
    return {
        "rgb_ref": rgb_ref,
        "rgb_src": rgb_src,
        "depth_ref_raw": raw,
        "depth_ref_true": depth_ref,
        "depth_src": depth_src,
        "mask": mask,
        "K": K,
        "T_src_ref": T,
    }


def write_scene(d: Path, scene: dict, depth_scale: float = 1000.0) -> Path:
    """The scene as a camera user has it: rgb.png, depth.png (uint16), src.png, src_depth.png, mask.png,
    K.json ({fx, fy, cx, cy}), T.npy."""
    d.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / "rgb.png"), scene["rgb_ref"][..., ::-1])
    cv2.imwrite(str(d / "src.png"), scene["rgb_src"][..., ::-1])
    for name, depth in (("depth.png", scene["depth_ref_raw"]), ("src_depth.png", scene["depth_src"])):
        cv2.imwrite(str(d / name), np.round(depth.astype(np.float64) * depth_scale).astype(np.uint16))
    cv2.imwrite(str(d / "mask.png"), scene["mask"].astype(np.uint8) * 255)
    K = scene["K"]
    (d / "K.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}))
    np.save(d / "T.npy", scene["T_src_ref"])
    return d


def predict_cli_args(workdir: Path, frame_dir: Path, out: Path, intrinsics: str = "K.json") -> list[str]:
    """`predict` arguments for rgb, depth, mask, src PNGs, `intrinsics` and T.npy in `frame_dir`."""
    d = frame_dir
    return [
        "predict",
        "--workdir",
        str(workdir),
        "--rgb",
        str(d / "rgb.png"),
        "--depth",
        str(d / "depth.png"),
        "--mask",
        str(d / "mask.png"),
        "--source",
        str(d / "src.png"),
        "--intrinsics",
        str(d / intrinsics),
        "--pose",
        str(d / "T.npy"),
        "--out",
        str(out),
    ]


def write_frame_folder(d: Path, n: int, h: int = 96, w: int = 128) -> Path:
    """n ClearPose-named frames (NNNNNN-color.png, NNNNNN-depth.png in mm) of the plane, frame k's camera
    at relative_pose()^k from frame 0's, and intrinsics.json as a RealSense-SDK dump."""
    d.mkdir(parents=True, exist_ok=True)
    K, step, tex = intrinsics(h, w), relative_pose(), _texture()
    T = np.eye(4)
    for k in range(n):
        rgb, depth = render_plane(K, T, h, w, tex)
        cv2.imwrite(str(d / f"{k:06d}-color.png"), rgb[..., ::-1])
        cv2.imwrite(str(d / f"{k:06d}-depth.png"), np.round(depth * 1000.0).astype(np.uint16))
        T = step @ T
    dump = {"width": w, "height": h, "ppx": K[0, 2], "ppy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
            "model": "Inverse Brown Conrady", "coeffs": [0.0] * 5}  # fmt: skip
    (d / "intrinsics.json").write_text(json.dumps(dump))
    return d
