"""CPU kernels for XLA, compiled at first use against the installed jaxlib's FFI headers.

Two gradients that XLA's CPU backend computes slowly, each explained in its source's header comment:
- `bilinear_sample_grad_cpu.cc`: the gradient of bilinear sampling (the plane sweep) in one pass;
- `conv_weight_grad_cpu.cc`: the weight gradient of a 2D convolution (tdc_jax.model.conv).

`cpu_kernels_available()` builds both with the system C++ compiler (`$CXX`, else `c++`, `g++` or
`clang++`) into one library in a cache directory, loads it and registers its XLA FFI targets;
`use_cpu_kernels()` is what callers ask at trace time. The cache key (a hash in the file name) covers the
sources and their header, the compiler's path, version and flags, and the jaxlib version, so a new jaxlib,
compiler or source rebuilds. A missing compiler or a failed build warns once (with the compiler's message)
and returns False: callers then use XLA's own gradients, which compute the same values more slowly. A
build is loaded once before it goes into the cache, so the cache holds only libraries that load; a cached
file that does not (truncated, garbage, another library) is named in a warning, moved aside to
`<name>.unloadable-<YYYYmmddTHHMMSS>` and rebuilt.

Loading a shared library runs its code, so the cache is trusted only when it is this user's own: the
directory is created owner-only (0o700), and a cache directory or library that is a symbolic link, belongs
to another user or is writable by others is never loaded. Then the library is built, with a warning, into a
private temporary directory for this process (removed at exit) and the cache is left untouched.

Environment:
- `TDC_JAX_CPU_KERNELS=0` (or false, no, off) turns the kernels off and 1 (true, yes, on; the default)
  on; any other value is a ValueError naming the variable. Callers fall back to XLA; it is read at trace
  time, so it applies to functions traced after it is set.
- Builds are kept under `tdc_jax.cache.user_cache_dir() / "kernels"` ($TDC_JAX_CACHE_DIR, else
  $XDG_CACHE_HOME/tdc-jax, else ~/.cache/tdc-jax).
"""

from __future__ import annotations

import atexit
import ctypes
import functools
import hashlib
import os
import shutil
import stat
import subprocess
import tempfile
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax
import jaxlib

from tdc_jax.cache import user_cache_dir

_HERE = Path(__file__).parent
SOURCES = (_HERE / "bilinear_sample_grad_cpu.cc", _HERE / "conv_weight_grad_cpu.cc")
HEADERS = (_HERE / "parallel_chunks.h",)
LIBRARY = "tdc_jax_cpu_kernels"
# FFI target name -> exported handler symbol.
TARGETS = {"tdc_bilinear_sample_grad": "TdcBilinearSampleGrad", "tdc_conv_weight_grad": "TdcConvWeightGrad"}
_FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp-simd")


# TDC_JAX_CPU_KERNELS's accepted values.
_SWITCH = dict.fromkeys(("1", "true", "yes", "on"), True) | dict.fromkeys(("0", "false", "no", "off"), False)


def env_choice(name: str, choices: Sequence[str], default: str) -> str:
    """Environment variable `name`, stripped and lower-cased (`default` when unset or empty); a ValueError
    naming the variable, its value and the accepted ones when it is anything else."""
    value = os.environ.get(name, "").strip().lower() or default
    if value not in choices:
        raise ValueError(f"{name}={os.environ[name]!r}: expected one of {', '.join(choices)}")
    return value


def enabled() -> bool:
    """`TDC_JAX_CPU_KERNELS`: False for 0/false/no/off, True for 1/true/yes/on or unset."""
    return _SWITCH[env_choice("TDC_JAX_CPU_KERNELS", tuple(_SWITCH), "1")]


def _compiler() -> str | None:
    found = (shutil.which(name) for name in (os.environ.get("CXX"), "c++", "g++", "clang++") if name)
    return next((path for path in found if path), None)


def untrusted_reason(path: Path) -> str | None:
    """Why `path` (a cache directory or library; links are not followed) is not safe to load code from,
    or None when it belongs to this user and only this user can write it."""
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        return "is a symbolic link"
    if st.st_uid != os.getuid():
        return f"belongs to another user (uid {st.st_uid}; this process runs as uid {os.getuid()})"
    if st.st_mode & 0o022:
        return f"is writable by other users (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def _private_cache_dir() -> Path:
    """user_cache_dir()/kernels, created (or tightened, when ours) to owner-only permissions."""
    cache = user_cache_dir() / "kernels"
    cache.mkdir(parents=True, exist_ok=True, mode=0o700)
    st = os.lstat(cache)
    if not stat.S_ISLNK(st.st_mode) and st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) != 0o700:
        cache.chmod(0o700)  # one made before the cache was private
    return cache


def _cache_key(command: list[str]) -> str:
    """Hash of the kernel sources and headers, the compile command, the compiler's version and the jaxlib
    version."""
    version = subprocess.run([command[0], "--version"], capture_output=True, text=True, check=False).stdout
    sources = [path.read_bytes() for path in (*SOURCES, *HEADERS)]
    parts = [*sources, " ".join(command).encode(), version.encode(), jaxlib.__version__.encode()]
    return hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]


def load_problem(path: Path) -> str | None:
    """Why the library at `path` cannot serve the kernels (it does not load, or lacks a handler), or None."""
    try:
        library = ctypes.CDLL(str(path))
    except OSError as error:
        return str(error)
    missing = [symbol for symbol in TARGETS.values() if not hasattr(library, symbol)]
    return f"it does not export {', '.join(missing)}" if missing else None


def build(compiler: str) -> Path:
    """Compiles the kernels (or finds them in the cache) and returns the shared library's path.

    Writes the library under a temporary name, checks that it loads, and renames it into place, so
    processes building at the same time never load a half-written file and the cache holds only libraries
    that load. A cached file that does not load is moved aside (warning naming it) and rebuilt. An untrusted
    cache (see `untrusted_reason`) is warned about and bypassed: the library is built into a private
    temporary directory instead. Raises RuntimeError with the compiler's output if the build fails, or
    with the loader's message if the built library does not load.
    """
    command = [compiler, *_FLAGS, f"-I{jax.ffi.include_dir()}"]
    name = f"{LIBRARY}-{_cache_key(command)}.so"
    cache = _private_cache_dir()
    target = cache / name
    bad, reason = cache, untrusted_reason(cache)
    if reason is None and os.path.lexists(target):
        bad, reason = target, untrusted_reason(target)
        if reason is None:
            problem = load_problem(target)
            if problem is None:
                return target
            aside = target.with_name(f"{name}.unloadable-{time.strftime('%Y%m%dT%H%M%S')}")
            os.replace(target, aside)
            warnings.warn(
                f"tdc_jax: the cached CPU kernel library {target} does not load ({problem}); moved it "
                f"aside to {aside.name} and rebuilding it",
                RuntimeWarning,
                stacklevel=2,
            )
    if reason is not None:
        private = Path(tempfile.mkdtemp(prefix="tdc-jax-kernels-"))  # 0o700, ours
        atexit.register(shutil.rmtree, private, ignore_errors=True)
        warnings.warn(
            f"tdc_jax: not loading the CPU kernel from the cache: {bad} {reason}; building it into {private} "
            "for this process instead (remove or fix the cache entry to use the cache again)",
            RuntimeWarning,
            stacklevel=2,
        )
        target = private / name
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        partial = Path(tmp) / target.name
        result = subprocess.run(
            [*command, *map(str, SOURCES), "-o", str(partial)], capture_output=True, text=True, check=False
        )
        if result.returncode != 0:
            raise RuntimeError(
                f"{' '.join([*command, *map(str, SOURCES)])} failed (exit {result.returncode}):\n"
                f"{result.stderr.strip()[-2000:]}"
            )
        problem = load_problem(partial)
        if problem is not None:
            raise RuntimeError(f"{' '.join(command)} built a library that does not load: {problem}")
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
            "tdc_jax: no C++ compiler found ($CXX, c++, g++ or clang++), so plane-sweep and convolution "
            "gradients on the CPU use XLA's slower ones; install g++ (or set CXX) for the fast kernels",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    try:
        library = ctypes.cdll.LoadLibrary(str(build(compiler)))
    except (RuntimeError, OSError) as error:
        warnings.warn(
            "tdc_jax: building the CPU gradient kernels failed, so plane-sweep and convolution gradients on "
            f"the CPU use XLA's slower ones.\n{error}",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    for name, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
    return True
