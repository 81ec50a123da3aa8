"""Spike (issue 13): a bfloat16 2D convolution through oneDNN (AMX) as an XLA FFI call, against XLA and torch.

    python experiments/results/spike_onednn/bench_conv.py [--onednn PREFIX] [--repeats 7] [--quick]
        [--profile]

Builds conv2d_onednn.cc against oneDNN under PREFIX (PREFIX/include, PREFIX/lib; default: this Python's
prefix, where `pip install onednn onednn-devel` puts them), checks it against lax.conv_general_dilated in
float32, then times forward and forward+backward (the VJP for input and weights, given a cotangent) of
XLA float32 and bfloat16, the oneDNN call and PyTorch's conv2d, interleaved in one run. `--profile` instead
prints oneDNN's own per-primitive times (ONEDNN_VERBOSE) for one forward+backward: the layout reorders.
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

SOURCE = Path(__file__).with_name("conv2d_onednn.cc")
TARGET = "tdc_conv2d_onednn"
DIMS = ("NHWC", "HWIO", "NHWC")


def build_and_register(prefix: Path) -> None:
    """Compiles the FFI handler against oneDNN under `prefix` and registers it with XLA."""
    config = (prefix / "include/oneapi/dnnl/dnnl_config.h").read_text()
    if "DNNL_CPU_RUNTIME DNNL_RUNTIME_SYCL" in config:
        # PyPI's `onednn` 2026.x is a SYCL build: its CPU engine is a SYCL device, which the OpenCL ICD
        # loader only finds if pointed at Intel's CPU runtime (its .icd file names a non-existent path).
        os.environ.setdefault("OCL_ICD_FILENAMES", str(prefix / "lib/libintelocl.so"))
    out = Path(tempfile.mkdtemp(prefix="spike-onednn-")) / "conv2d_onednn.so"
    # --disable-new-dtags: an RPATH (not RUNPATH) also finds libdnnl's own dependencies (tbb, sycl) in
    # prefix/lib. -z now: bind every oneDNN symbol at load, before torch (which bundles its own oneDNN) loads.
    command = ["g++", "-O2", "-std=c++17", "-shared", "-fPIC", f"-I{jax.ffi.include_dir()}"]
    command += [f"-I{prefix}/include", str(SOURCE), f"-L{prefix}/lib", "-ldnnl"]
    command += [f"-Wl,--disable-new-dtags,-rpath,{prefix}/lib,-z,now", "-o", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0:  # XLA's headers warn a lot; show the output only on failure
        sys.exit(f"{' '.join(command)} failed:\n{result.stderr[-3000:]}")
    library = ctypes.cdll.LoadLibrary(str(out))
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.TdcConv2dOnednn), platform="cpu")


def _call(op: int, a, b, shape, any_layout: bool):
    out = jax.ShapeDtypeStruct(shape, jnp.bfloat16)
    return jax.ffi.ffi_call(TARGET, out)(a, b, op=np.int64(op), any_layout=np.int64(any_layout))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv_onednn(x, w, any_layout=True):
    """SAME, stride-1 convolution of bfloat16 x (N,H,W,C) with w (K,K,C,O) through oneDNN."""
    return _call(0, x, w, (*x.shape[:3], w.shape[3]), any_layout)


def _conv_fwd(x, w, any_layout):
    return conv_onednn(x, w, any_layout), (x, w)


def _conv_bwd(any_layout, res, g):
    x, w = res
    return _call(1, g, w, x.shape, any_layout), _call(2, x, g, w.shape, any_layout)


conv_onednn.defvjp(_conv_fwd, _conv_bwd)


def conv_xla(x, w):
    return lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=DIMS)


def with_vjp(conv):
    """x, w, g -> (y, dx, dw): forward and backward of one convolution, as a training step runs them."""

    def run(x, w, g):
        y, vjp = jax.vjp(conv, x, w)
        return (y, *vjp(g))

    return run


def check() -> None:
    """Max abs and relative (to the largest reference value) errors against float32 XLA on the same
    bfloat16-rounded data, for the oneDNN call and, for scale, XLA's own bfloat16 convolution."""
    rng = np.random.default_rng(0)
    for n, h, w, c, o, k in [(2, 24, 32, 16, 24, 3), (2, 24, 32, 64, 64, 3), (1, 17, 9, 32, 16, 1)]:
        shapes = [(n, h, w, c), (k, k, c, o), (n, h, w, o)]
        x, wt, g = (jnp.asarray(rng.standard_normal(s), jnp.bfloat16) for s in shapes)
        f32 = [a.astype(jnp.float32) for a in (x, wt, g)]
        with jax.default_matmul_precision("highest"):
            ref = jax.jit(with_vjp(conv_xla))(*f32)
        for name, conv in [
            ("onednn any", conv_onednn),
            ("onednn fixed", lambda a, b: conv_onednn(a, b, False)),
            ("xla bf16", conv_xla),
        ]:
            got = jax.jit(with_vjp(conv))(x, wt, g)
            errors = []
            for label, r, v in zip(("y", "dx", "dw"), ref, got, strict=True):
                err = float(jnp.max(jnp.abs(v.astype(jnp.float32) - r)))
                errors.append(f"{label} {err:.3g} ({err / float(jnp.max(jnp.abs(r))):.2e})")
            print(f"check {k}x{k} {c}->{o} at {n}x{h}x{w}, {name:12s}: max abs (rel) " + ", ".join(errors))


def contenders(n, h, w, c, o, k):
    """name -> (forward, forward+backward), each a no-argument function that blocks until done."""
    import torch  # after build_and_register (-z now); see there

    torch.set_num_threads(2)
    rng = np.random.default_rng(1)
    x, wt, g = (rng.standard_normal(s, dtype=np.float32) for s in [(n, h, w, c), (k, k, c, o), (n, h, w, o)])
    jaxes = {
        "xla f32": (conv_xla, jnp.float32),
        "xla bf16": (conv_xla, jnp.bfloat16),
        "onednn bf16 any": (conv_onednn, jnp.bfloat16),
        "onednn bf16 fixed": (lambda a, b: conv_onednn(a, b, False), jnp.bfloat16),
    }
    out = {}
    for name, (conv, dtype) in jaxes.items():
        args = [jnp.asarray(a, dtype) for a in (x, wt, g)]
        fwd, both = jax.jit(conv), jax.jit(with_vjp(conv))
        out[name] = (
            lambda fwd=fwd, args=args: fwd(*args[:2]).block_until_ready(),
            lambda both=both, args=args: jax.block_until_ready(both(*args)),
        )
    layouts = [("channels_last", torch.channels_last), ("nchw", torch.contiguous_format)]
    for dtype_name, dtype in [("f32", torch.float32), ("bf16", torch.bfloat16)]:
        for layout_name, layout in layouts:
            tx, tg = (torch.from_numpy(a).permute(0, 3, 1, 2).to(dtype) for a in (x, g))
            tw = torch.from_numpy(wt).permute(3, 2, 0, 1).to(dtype)
            tx, tw, tg = (t.contiguous(memory_format=layout) for t in (tx, tw, tg))
            tx.requires_grad_(True)
            tw.requires_grad_(True)

            def fwd(tx=tx, tw=tw):
                with torch.no_grad():
                    torch.nn.functional.conv2d(tx, tw, padding=k // 2)

            def both(tx=tx, tw=tw, tg=tg):
                y = torch.nn.functional.conv2d(tx, tw, padding=k // 2)
                torch.autograd.grad(y, (tx, tw), tg)

            out[f"torch {dtype_name} {layout_name}"] = (fwd, both)
    return out


def bench(n, h, w, c, o, k, repeats: int) -> list[dict]:
    """Median seconds per call over `repeats` samples, the contenders interleaved within each sample; a
    sample averages enough calls to last about 0.2 s."""
    pairs = contenders(n, h, w, c, o, k)
    fns = {(name, mode): f for name, pair in pairs.items() for mode, f in enumerate(pair)}
    calls = {}
    for key, f in fns.items():
        f()  # compile, build primitives, warm caches
        start = time.perf_counter()
        f()
        calls[key] = max(1, round(0.2 / (time.perf_counter() - start)))
    samples = {key: [] for key in fns}
    for _ in range(repeats):
        for key, f in fns.items():
            start = time.perf_counter()
            for _ in range(calls[key]):
                f()
            samples[key].append((time.perf_counter() - start) / calls[key])
    flops = 2 * n * h * w * c * o * k * k
    rows = []
    for (name, mode), times in samples.items():
        seconds = statistics.median(times)
        rows.append({"name": name, "mode": ("fwd", "fwd+bwd")[mode], "ms": 1e3 * seconds})
        rows[-1]["gflops"] = flops * (1, 3)[mode] / seconds / 1e9
    return rows


def profile(prefix: Path) -> None:
    """oneDNN's per-primitive times (ms) for one forward+backward of the main case, from ONEDNN_VERBOSE."""
    os.environ["ONEDNN_VERBOSE"] = "1"
    build_and_register(prefix)
    rng = np.random.default_rng(1)
    shapes = [(4, 240, 320, 64), (3, 3, 64, 64), (4, 240, 320, 64)]
    x, wt, g = (jnp.asarray(rng.standard_normal(s), jnp.bfloat16) for s in shapes)
    for any_layout in (True, False):
        step = jax.jit(with_vjp(lambda a, b, any_layout=any_layout: conv_onednn(a, b, any_layout)))
        for _ in range(3):  # the last call's lines are the steady state
            print(f"--- any_layout={any_layout}", flush=True)
            jax.block_until_ready(step(x, wt, g))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--onednn", type=Path, default=Path(sys.prefix), help="prefix with include/ and lib/")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="only the 3x3 64->64 case")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    if args.profile:
        return profile(args.onednn)
    build_and_register(args.onednn)
    import torch

    print(f"load {os.getloadavg()}; jax {jax.__version__}; torch {torch.__version__}; {platform.machine()}")
    print(f"oneDNN from {args.onednn}")
    check()
    cases = [(4, 240, 320, 64, 64, 3), (4, 240, 320, 64, 64, 1), (4, 120, 160, 32, 16, 3)]
    for case in cases[:1] if args.quick else cases:
        n, h, w, c, o, k = case
        print(f"\n{k}x{k} {c}->{o} at {n}x{h}x{w}, load {os.getloadavg()[0]:.2f} before")
        for row in bench(*case, args.repeats):
            print(f"  {row['name']:26s} {row['mode']:8s} {row['ms']:9.2f} ms {row['gflops']:8.0f} GFLOP/s")
        print(f"  load {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
