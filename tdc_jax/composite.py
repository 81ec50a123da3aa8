"""The network's depth at the model's resolution -> the delivered depth at the camera's resolution.

The network is trained on the transparent mask only (the loss covers nothing else), so its values outside
the mask are arbitrary. Hence:
- outside the mask, where the raw depth is valid, the delivered depth is the raw depth, exactly;
- inside the mask it is the network's depth upsampled bilinearly (pixel-centre aligned) with only the
  network pixels that were inside the mask it was fed as support ("normalised" interpolation: weights
  bilinear x in-mask, renormalised). Near the mask's edge the plain bilinear upsampling would blend in the
  network's untrained outside-mask values (or, when those follow the raw input, the background depth),
  smearing the object's rim towards the background. Where no in-mask network pixel lies within reach
  (a sliver of the full-resolution mask that vanished at the model's size), plain bilinear is used;
- outside the mask where the raw depth is a hole, the network's depth upsampled plainly.
`keep_raw=False` delivers the network's full map upsampled plainly.
numpy + cv2 only.
"""

from __future__ import annotations

import cv2
import numpy as np


def upsample_bilinear(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(h, w) float -> (H, W) float32, bilinear with pixel centres aligned (cv2's half-pixel convention)."""
    h, w = hw
    x = np.asarray(x, np.float32)
    if x.shape == (h, w):
        return x.copy()
    return cv2.resize(x, (w, h), interpolation=cv2.INTER_LINEAR)


def upsample_within(depth: np.ndarray, support: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Bilinear upsampling of depth (h, w) to hw = (H, W) using only the pixels where `support` (h, w)
    is True; NaN where none of the four neighbours is supported."""
    weight = upsample_bilinear(np.asarray(support, np.float32), hw)
    value = upsample_bilinear(np.where(support, depth, 0.0), hw)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(weight > 1e-6, value / weight, np.nan).astype(np.float32)


def composite_depth(
    network_depth: np.ndarray,
    network_mask: np.ndarray,
    raw_depth: np.ndarray,
    mask: np.ndarray,
    keep_raw: bool = True,
) -> np.ndarray:
    """The delivered depth (H, W) float32 metres (see the module docstring).

    network_depth (h, w) metres and network_mask (h, w) bool: the network's output and the mask it was fed;
    raw_depth (H, W) metres (0 = no measurement, any range) and mask (H, W) bool at the camera's size.
    """
    hw = raw_depth.shape
    plain = upsample_bilinear(network_depth, hw)
    if not keep_raw:
        return plain
    inside = upsample_within(network_depth, network_mask, hw)
    inside = np.where(np.isnan(inside), plain, inside)
    raw_valid = raw_depth > 0
    return np.where(mask, inside, np.where(raw_valid, raw_depth, plain)).astype(np.float32)


def upsample_mask(prob: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A mask probability (h, w) in [0, 1] -> bool (H, W): bilinear, then > 0.5 (smooth edges, no blocks)."""
    return upsample_bilinear(prob, hw) > 0.5


__all__ = ["composite_depth", "upsample_bilinear", "upsample_mask", "upsample_within"]
