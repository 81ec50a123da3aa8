"""CPU kernels for XLA, compiled at first use against the installed jaxlib's FFI headers.

`bilinear_sample_grad_cpu.cc` is the gradient of bilinear sampling in one pass (see its header comment for
why XLA's own gradient is slow on the CPU). `cpu_kernels_available()` builds it with the system C++
compiler (`$CXX`, else `c++`, `g++` or `clang++`) into a cache directory, loads it and registers it as an
XLA FFI target; `use_cpu_kernels()` is what callers ask at trace time. The cache key covers the source,
the compiler's path and flags, and the jaxlib version, so a new jaxlib or source rebuilds. A missing
compiler or a failed build warns once (with the compiler's message) and returns False: callers then use
XLA's own gradient, which computes the same values more slowly.

Environment:
- `TDC_JAX_CPU_KERNELS=0` turns the kernels off (callers fall back to XLA; read at trace time, so it
  applies to functions traced after it is set).
- Builds are kept under `tdc_jax.cache.user_cache_dir() / "kernels"` ($TDC_JAX_CACHE_DIR, else
  $XDG_CACHE_HOME/tdc-jax, else ~/.cache/tdc-jax).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jaxlib

from tdc_jax.cache import user_cache_dir

SOURCE = Path(__file__).with_name("bilinear_sample_grad_cpu.cc")
# FFI target name -> exported handler symbol.
TARGETS = {"tdc_bilinear_sample_grad": "TdcBilinearSampleGrad"}
_FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp-simd")


def enabled() -> bool:
    """False when `TDC_JAX_CPU_KERNELS` is set to 0/false/no/off."""
    return os.environ.get("TDC_JAX_CPU_KERNELS", "1").strip().lower() not in {"0", "false", "no", "off"}


def _compiler() -> str | None:
    found = (shutil.which(name) for name in (os.environ.get("CXX"), "c++", "g++", "clang++") if name)
    return next((path for path in found if path), None)


def build(compiler: str) -> Path:
    """Compiles the kernels (or finds them in the cache) and returns the shared library's path.

    Writes the library under a temporary name and renames it into place, so processes building at the same
    time never load a half-written file. Raises RuntimeError with the compiler's output if the build fails.
    """
    command = [compiler, *_FLAGS, f"-I{jax.ffi.include_dir()}"]
    key = hashlib.sha256(
        b"\0".join([SOURCE.read_bytes(), " ".join(command).encode(), jaxlib.__version__.encode()])
    ).hexdigest()[:16]
    target = user_cache_dir() / "kernels" / f"{SOURCE.stem}-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        partial = Path(tmp) / target.name
        result = subprocess.run(
            [*command, str(SOURCE), "-o", str(partial)], capture_output=True, text=True, check=False
        )
        if result.returncode != 0:
            raise RuntimeError(
                f"{' '.join([*command, str(SOURCE)])} failed (exit {result.returncode}):\n"
                f"{result.stderr.strip()[-2000:]}"
            )
        os.replace(partial, target)
    return target


def use_cpu_kernels() -> bool:
    """Whether code traced now should use the CPU kernels: enabled, JAX's default backend is the CPU, and
    they could be built (the first call builds them)."""
    return enabled() and jax.default_backend() == "cpu" and cpu_kernels_available()


@functools.cache
def cpu_kernels_available() -> bool:
    """Builds, loads and registers the CPU kernels once per process; False (with a warning) if it cannot."""
    compiler = _compiler()
    if compiler is None:
        warnings.warn(
            "tdc_jax: no C++ compiler found ($CXX, c++, g++ or clang++), so plane-sweep gradients on the CPU "
            "use XLA's slower scatter; install g++ (or set CXX) for the fast kernel",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    try:
        library = ctypes.cdll.LoadLibrary(str(build(compiler)))
    except (RuntimeError, OSError) as error:
        warnings.warn(
            "tdc_jax: building the CPU gradient kernel failed, so plane-sweep gradients on the CPU use "
            f"XLA's slower scatter.\n{error}",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    for name, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
    return True
