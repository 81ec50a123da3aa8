"""Test-session setup shared by every test file.

JAX's persistent compilation cache points at one temporary directory for the whole session and is exported
through the environment, so subprocesses (multi-device, multi-process and resume tests) reuse what earlier
tests compiled instead of compiling the same tiny programs again.
"""

from __future__ import annotations

import os
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="tdc-jax-test-cache-")
# Cache even small, fast-compiling programs: the tests are made of them.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# Keep the test run on the CPU even where an accelerator is visible: shapes and tolerances assume it.
os.environ.setdefault("JAX_PLATFORMS", "cpu")


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto` (pyproject's addopts): one worker per core, at most four. Most test time is XLA compiling
    tiny programs on one thread, so two cores run two files at once; more workers than four mostly add
    memory, since each holds its own JAX runtime and the slowest file bounds the run anyway."""
    return max(1, min(os.cpu_count() or 1, 4))
