"""Where tdc-jax keeps what it can rebuild (synthetic renders, compiled XLA programs, CPU kernels).

`enable_compilation_cache` is here, below training and prediction, because both turn it on: a second
process on the same shapes loads its programs instead of compiling them.
"""

from __future__ import annotations

import os
from pathlib import Path


def user_cache_dir() -> Path:
    """$TDC_JAX_CACHE_DIR, else $XDG_CACHE_HOME/tdc-jax, else ~/.cache/tdc-jax."""
    if os.environ.get("TDC_JAX_CACHE_DIR"):
        return Path(os.environ["TDC_JAX_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "tdc-jax"


def enable_compilation_cache() -> str:
    """Turn on JAX's persistent compilation cache (kept if already configured, e.g. by
    $JAX_COMPILATION_CACHE_DIR); default `<user cache>/jax`. Returns the directory."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if not current:
        current = str(user_cache_dir() / "jax")
        jax.config.update("jax_compilation_cache_dir", current)
    return current
