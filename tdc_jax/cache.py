"""Where tdc-jax keeps what it can rebuild (synthetic renders, compiled XLA programs, CPU kernels)."""

from __future__ import annotations

import os
from pathlib import Path


def user_cache_dir() -> Path:
    """$TDC_JAX_CACHE_DIR, else $XDG_CACHE_HOME/tdc-jax, else ~/.cache/tdc-jax."""
    if os.environ.get("TDC_JAX_CACHE_DIR"):
        return Path(os.environ["TDC_JAX_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "tdc-jax"
