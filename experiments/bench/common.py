"""What every benchmark shares: timing, memory, the matmul ceiling, the run record at the head of each JSON
(UTC date, command, machine, commit, load) and the calibrated network the eval-mode comparisons use."""

from __future__ import annotations

import datetime
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]  # the repository: `python -m experiments.bench` runs from here
TORCH_THREADS = 2  # the thread count of XLA's CPU client on the 2-core project machines
MATMUL_N = 2048


# ---- timing ---------------------------------------------------------------------------------------


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    """(first call's seconds, seconds of `repeats` further calls)."""
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times[0], times[1:]


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of `fn()` over `repeats` calls, after one untimed warm-up (JAX compiles there)."""
    return statistics.median(timed(fn, repeats)[1])


# ---- memory ---------------------------------------------------------------------------------------


def peak_rss_gib() -> float:
    """This process's RSS high-water mark (VmHWM). Not getrusage's ru_maxrss: Linux carries that across
    fork + exec, so a worker would report at least its parent's peak."""
    with open("/proc/self/status") as f:
        kib = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    return kib / 2**20


def rss_gib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


# ---- the matmul ceiling ---------------------------------------------------------------------------


def jax_matmul_gflops(dtype: str, repeats: int = 5) -> float:
    """GFLOP/s of an N^3 matmul in XLA: float32, or bfloat16 inputs accumulated in float32."""
    import jax
    import jax.numpy as jnp

    x = jax.random.normal(jax.random.key(0), (MATMUL_N, MATMUL_N), jnp.float32).astype(dtype)
    mm = jax.jit(lambda a, b: jax.lax.dot(a, b, preferred_element_type=jnp.float32))
    return 2 * MATMUL_N**3 / median_seconds(lambda: mm(x, x).block_until_ready(), repeats) / 1e9


def torch_matmul_gflops(dtype: str, repeats: int = 5) -> float:
    """GFLOP/s of an N^3 matmul in PyTorch, float32 or bfloat16 (oneDNN accumulates in float32)."""
    import torch

    x = torch.randn(MATMUL_N, MATMUL_N).to(getattr(torch, dtype))
    return 2 * MATMUL_N**3 / median_seconds(lambda: torch.mm(x, x), repeats) / 1e9


# ---- the run record -------------------------------------------------------------------------------


def machine() -> dict:
    import flax
    import jax
    import jaxlib

    cpu = next(
        (line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
        platform.processor(),
    )
    flags = next((line for line in open("/proc/cpuinfo") if line.startswith("flags")), "").split()
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "amx": "amx_bf16" in flags,
        # What decides the float32 and bfloat16 rates here (PyTorch's bfloat16 needs avx512_bf16 or amx).
        "isa": [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags],
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "flax": flax.__version__,
        "numpy": np.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        info["torch"] = None
    return info


def commit() -> str | None:
    """The checkout's commit, with "+changes" when tracked files differ from it (None outside git)."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout

    try:
        head = git("rev-parse", "--short", "HEAD").strip()
        return head + ("+changes" if git("status", "--porcelain", "--untracked-files=no").strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def run_record(name: str, argv: list[str]) -> dict:
    """The head of every benchmark JSON: UTC date, the command that reproduces it, machine, commit, load."""
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(["python -m experiments.bench", name, *argv]),
        "machine": machine(),
        "commit": commit(),
        "load_average_start": os.getloadavg(),
    }


# ---- the calibrated network -----------------------------------------------------------------------


def calibrate_batch_stats(model, batch: Mapping[str, np.ndarray]) -> None:
    """Sets every BatchNorm's running statistics of the Flax `model` to the batch statistics of `batch`
    (one train-mode forward with momentum 0), then puts it in eval mode.

    A fresh network's running averages (mean 0, var 1) leave eval-mode activations unnormalised, so
    residual stages grow them by orders of magnitude; calibrated statistics make the eval comparison one
    of a realistic network, and make the loaded statistics matter.
    """
    from flax import nnx

    norms = [m for _, m in nnx.iter_graph(model) if isinstance(m, nnx.BatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.momentum = 0.0
    model.train()
    nnx.jit(lambda net, b: net(b)["depth"])(model, batch)
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    model.eval()


def calibrated_model(cfg, seed: int = 0):
    """A Flax TDCNet of `cfg` (parameters from `seed`), BatchNorm statistics of batch `seed`, eval mode."""
    from flax import nnx

    from tdc_jax.model import TDCNet, example_batch

    model = TDCNet(cfg, rngs=nnx.Rngs(seed))
    calibrate_batch_stats(model, example_batch(2, 1, cfg.image_size, seed=seed))
    return model
