"""XLA flags tdc-jax sets before JAX starts its CPU backend (imported first by `tdc_jax/__init__.py`).

XLA's CPU YNNPACK fusions (jaxlib 0.10.2, where they are on by default) computed the `paper` network's
fused depth wrong when `depth_multi` was not itself an output of the jitted function: up to 0.5-1.1 m off
at most pixels of `jax.jit(lambda s, b: nnx.merge(g, s)(b)["depth"])`, while the same function
returning `depth_multi` too was right (to 1e-7 of the eager result). Turning the YNN fusions off made the
two agree. So tdc-jax turns them off unless told otherwise: `TDC_JAX_XLA_YNN_FUSIONS=1` keeps XLA's
default, and an `XLA_FLAGS` that already names the flag is left alone. `tests/test_model.py` holds the
case. Measured on the 2-core AMD machine: train step about 9% slower, inference about 20% faster.

The wrong result comes from the `reduce` fusion type alone: with `=reduce` the fused depth was 1.09 m off,
with `=-reduce` (the default list less `reduce`), `=dot`, `=eltwise`, `=individual_dot` or
`=individual_convolution` it was right. All of them stay off, not only `reduce`: in worker processes
alternated on the AMD machine, `=-reduce` made the float32 train step 9% slower than none (7.60 and 8.01 s
against 6.94 and 7.31 s) and the bfloat16 one 17% slower (8.32 against 7.12 s).
"""

from __future__ import annotations

import os
import sys
import warnings

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"


def turn_off_ynn_fusions() -> bool:
    """Adds `--xla_cpu_experimental_ynn_fusion_type=` to XLA_FLAGS; False where it was not added (asked
    not to, already named, or too late: a JAX backend had started, which the warning says)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("TDC_JAX_XLA_YNN_FUSIONS", "").strip() == "1" or YNN_FLAG in flags:
        return False
    bridge = sys.modules.get("jax._src.xla_bridge")
    if bridge is not None and getattr(bridge, "_backends", None):
        warnings.warn(
            "tdc_jax was imported after JAX started its backends, so XLA's CPU YNN fusions stay on; they "
            "computed the fused depth wrong in some jitted programs (tdc_jax/_xla_flags.py). Import "
            f"tdc_jax first, or set XLA_FLAGS={YNN_FLAG}= yourself",
            stacklevel=3,
        )
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {YNN_FLAG}=".strip()
    return True


turn_off_ynn_fusions()
