"""Datasets: validated file reading (`io`), the TransCG and ClearPose readers, the Mitsuba renderer of a
synthetic TransCG-layout set (`render`), the grain input pipeline (`pipeline`) and `check` (scan a dataset
for problems). numpy / cv2 / scipy / Mitsuba only: no JAX, so grain workers can pickle everything here.

`from tdc_jax.data import TransCG, ClearPose` works; the names below are imported on first use (PEP 562
module `__getattr__`), so `import tdc_jax.data` pulls in neither Mitsuba nor grain.
"""

from __future__ import annotations

import importlib
from typing import Any

# public name -> the submodule that defines it
_LAZY = {
    "TransCG": "transcg",
    "ClearPose": "clearpose",
    "DatasetError": "io",
    "check_dataset": "check",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
