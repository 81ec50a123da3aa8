"""Coloured point clouds from a depth map: back-projection and a binary little-endian PLY writer.

The PLY holds one vertex per valid (depth > 0, finite) pixel: `x y z` float32 metres in the camera's frame
(x right, y down, z forward: OpenCV's convention, pixel centres at integer coordinates) and
`red green blue` uchar. numpy only, written atomically through tdc_jax.files.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tdc_jax import files

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def depth_to_points(
    depth: np.ndarray, K: np.ndarray, rgb: np.ndarray, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres, intrinsics K (3, 3) at that size, rgb uint8 (H, W, 3) -> points (N, 3) float32
    and colours (N, 3) uint8 of every `stride`-th pixel in x and y whose depth is valid, row-major order."""
    if stride < 1:
        raise ValueError(f"--ply-stride must be >= 1, got {stride}")
    depth = np.asarray(depth)
    if rgb.shape[:2] != depth.shape:
        raise ValueError(f"rgb {rgb.shape[:2]} and depth {depth.shape} differ in size")
    z = depth[::stride, ::stride]
    valid = np.isfinite(z) & (z > 0)
    v, u = np.nonzero(valid)  # row-major; in the strided grid, stride * v is the pixel row
    K = np.asarray(K, np.float64)
    # Each row's y and each column's x part in float64, then per point only float32 products.
    ys = ((np.arange(z.shape[0]) * stride - K[1, 2]) / K[1, 1]).astype(np.float32)
    xs = ((np.arange(z.shape[1]) * stride - K[0, 2]) / K[0, 0]).astype(np.float32)
    skew = np.float32(K[0, 1] / K[0, 0])
    zf = z[valid].astype(np.float32)
    y = ys[v]
    points = np.empty((len(zf), 3), np.float32)
    points[:, 0] = (xs[u] - skew * y) * zf
    points[:, 1] = y * zf
    points[:, 2] = zf
    return points, np.ascontiguousarray(rgb[::stride, ::stride][valid], np.uint8)


def ply_bytes(points: np.ndarray, colors: np.ndarray) -> bytes:
    """Binary little-endian PLY of points (N, 3) float and colours (N, 3) uint8."""
    n = len(points)
    vertices = np.empty(n, _VERTEX)
    for i, k in enumerate(("x", "y", "z")):
        vertices[k] = points[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vertices[k] = colors[:, i]
    header = "\n".join(
        [
            "ply",
            "format binary_little_endian 1.0",
            "comment tdc-jax depth completion, metres, camera frame (x right, y down, z forward)",
            f"element vertex {n}",
            *(f"property {'float' if k in ('x', 'y', 'z') else 'uchar'} {k}" for k in _VERTEX.names),
            "end_header",
        ]
    )
    return (header + "\n").encode("ascii") + vertices.tobytes()


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray) -> Path:
    return files.write_bytes(path, ply_bytes(points, colors))


__all__ = ["depth_to_points", "ply_bytes", "write_ply"]
