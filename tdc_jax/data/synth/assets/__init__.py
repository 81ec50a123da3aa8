"""Photographs and HDR environments shipped with the renderer (CC0 or public domain: LICENSES.md), so the
synthetic set looks and is lit like real rooms on every machine, offline."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).parent
PHOTOS = ("brick", "grass", "gravel", "coffee", "chelsea", "astronaut", "rocket", "camera", "text")
HDRIS = ("city", "courtyard", "forest", "interior", "night", "studio", "sunrise", "sunset")


@functools.cache
def photo(name: str) -> np.ndarray:
    """A photograph (H, W, 3) float32 linear RGB in [0, 1] (sRGB decoded with gamma 2.2)."""
    path = ROOT / "photos" / f"{name}.jpg"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"renderer asset {path} is missing or unreadable: reinstall tdc-jax")
    return ((img[..., ::-1].astype(np.float32) / 255.0) ** 2.2).copy()


def hdri_path(name: str) -> Path:
    path = ROOT / "hdri" / f"{name}.exr"
    if not path.is_file():
        raise FileNotFoundError(f"renderer asset {path} is missing: reinstall tdc-jax")
    return path
