"""The plane sweep: `tdc_jax.geometry.plane_sweep` against PyTorch's `grid_sample` doing the same warp.

    python -m experiments.bench geometry --repeats 30 --json experiments/results/geometry_amd.json

Prints, for the paper's 1/4-resolution cost volume at 320x240 (45 planes x 32 channels x 60x80), the median
time of the forward warp and of forward+backward (gradient w.r.t. the source features and the plane depths)
for both, measured in this one run, and the ratio JAX / PyTorch. Both compute the homography grid inside the
timed function, as a network does. On the CPU plane_sweep's gradient is tdc_jax.kernels' C++ pass; a second
row times XLA's own gradient of the gathers (TDC_JAX_CPU_KERNELS=0) in the same run. PyTorch's row is
left out, with a note, where it is not installed (pip install -e '.[bench]').

Takes here: not recorded as a whole at 30 repeats (each timed call takes 3-100 ms on the 2-core AMD
machine; compiling and the kernel's first build come on top); --quick (4 planes x 4 channels x 12x16, 1
repeat) took 13 s beside a training job on 2026-12-17. Figures: docs/performance.md.
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import median_seconds
from tdc_jax import geometry, kernels

NEEDS = ()
QUICK = {"planes": 4, "channels": 4, "hw": (12, 16), "repeats": 1}


def scene(planes: int, channels: int, h: int, w: int):
    rng = np.random.default_rng(0)
    src = rng.standard_normal((h, w, channels)).astype(np.float32)
    # TransCG's D435 calibration brought from 1280x720 to the feature resolution; a rig like TransCG's.
    K_full = np.array([[927.17, 0, 651.32], [0, 927.37, 349.62], [0, 0, 1]], np.float32)
    K = np.asarray(geometry.scale_intrinsics(K_full, w / 1280, h / 720))
    angle = np.deg2rad(20.0)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    T[:3, 3] = [-0.2, 0.01, 0.05]
    depths = np.linspace(0.3, 1.5, planes, dtype=np.float32)
    weights = rng.standard_normal((planes, h, w, channels)).astype(np.float32)
    return src, K, T, depths, weights


def bench_jax(src, K, T, depths, weights, repeats: int, cpu_kernels: bool) -> tuple[float, float]:
    """Times plane_sweep forward and forward+backward, traced here (the kernel setting applies then)."""
    os.environ["TDC_JAX_CPU_KERNELS"] = "1" if cpu_kernels else "0"
    src, K, T, depths, weights = map(jnp.asarray, (src, K, T, depths, weights))

    @jax.jit
    def forward(src, depths):
        return geometry.plane_sweep(src, K, K, T, depths)[0]

    # The cotangent is an argument: a closure would make it a 27 MB constant of the program.
    @jax.jit
    def forward_backward(src, depths, weights):
        return jax.grad(lambda s, d: jnp.sum(forward(s, d) * weights), argnums=(0, 1))(src, depths)

    fwd = median_seconds(lambda: forward(src, depths).block_until_ready(), repeats)
    bwd = median_seconds(lambda: jax.block_until_ready(forward_backward(src, depths, weights)), repeats)
    return fwd, bwd


def bench_torch(src, K, T, depths, weights, repeats: int) -> tuple[float, float]:
    import torch
    import torch.nn.functional as F

    h, w, c = src.shape
    src_t = torch.from_numpy(src).permute(2, 0, 1)[None].contiguous()  # (1, C, H, W)
    K_t, T_t = torch.tensor(K), torch.tensor(T)
    weights_t = torch.from_numpy(weights).permute(3, 0, 1, 2)[None].contiguous()  # (1, C, D, H, W)
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # (HW, 3)

    def warp(src_t, depths_t):
        rays = pix @ torch.linalg.inv(K_t).T @ T_t[:3, :3].T  # (HW, 3)
        points = depths_t[:, None, None] * rays[None] + T_t[:3, 3]  # (D, HW, 3)
        proj = points @ K_t.T
        uv = proj[..., :2] / proj[..., 2:].clamp(min=1e-6)
        grid = torch.stack([2 * uv[..., 0] / (w - 1) - 1, 2 * uv[..., 1] / (h - 1) - 1], -1)
        grid = grid.reshape(1, len(depths_t) * h, w, 2)
        out = F.grid_sample(src_t, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(1, c, len(depths_t), h, w)

    depths_t = torch.from_numpy(depths)

    def forward():
        with torch.no_grad():
            warp(src_t, depths_t)

    def forward_backward():
        s = src_t.clone().requires_grad_(True)
        d = depths_t.clone().requires_grad_(True)
        (warp(s, d) * weights_t).sum().backward()

    return median_seconds(forward, repeats), median_seconds(forward_backward, repeats)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planes", type=int, default=45)
    parser.add_argument("--channels", type=int, default=32)
    parser.add_argument("--hw", type=int, nargs=2, default=(60, 80), metavar=("H", "W"))
    parser.add_argument("--repeats", type=int, default=10)


def run(args: argparse.Namespace) -> dict:
    data = scene(args.planes, args.channels, *args.hw)
    print(
        f"plane sweep: {args.planes} planes x {args.channels} channels x {args.hw[0]}x{args.hw[1]}, "
        f"backend {jax.default_backend()}, median of {args.repeats}"
    )
    os.environ["TDC_JAX_CPU_KERNELS"] = "1"
    with_kernel = kernels.use_cpu_kernels()  # builds the kernel on first use (not timed)
    jax_fwd, jax_bwd = bench_jax(*data, args.repeats, cpu_kernels=True)
    gradient = "C++ CPU gradient" if with_kernel else "XLA's gradient: no CPU kernel"
    rows = [(f"tdc_jax plane_sweep ({gradient})", jax_fwd, jax_bwd)]
    if with_kernel:
        rows.append(("tdc_jax plane_sweep (XLA's own gradient)", *bench_jax(*data, args.repeats, False)))
    try:
        import torch

        torch_fwd, torch_bwd = bench_torch(*data, args.repeats)
        rows.append(
            (
                f"torch {torch.__version__} grid_sample ({torch.get_num_threads()} threads)",
                torch_fwd,
                torch_bwd,
            )
        )
    except ImportError:
        torch_fwd = torch_bwd = None
        print("(PyTorch is not installed: pip install -e '.[bench]' for the baseline)")
    print(f"{'':52s} {'forward':>10s} {'fwd+bwd':>10s}")
    for name, fwd, bwd in rows:
        print(f"{name:52s} {fwd * 1e3:8.1f}ms {bwd * 1e3:8.1f}ms")
    if torch_fwd is not None:
        print(f"{'ratio JAX / PyTorch':52s} {jax_fwd / torch_fwd:9.2f}x {jax_bwd / torch_bwd:9.2f}x")
    return {
        "shape": {"planes": args.planes, "channels": args.channels, "hw": list(args.hw)},
        "repeats": args.repeats,
        "rows": [{"name": n, "forward_s": f, "forward_backward_s": b} for n, f, b in rows],
    }
