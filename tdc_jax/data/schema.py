"""The sample / batch contract: what every reader returns, the pipeline batches and the network reads.

A *sample* is a dict of numpy arrays (one reference view and V source views); a *batch* is the same dict
with a leading batch axis B on every entry (`sample_id` becomes a (B,) array of str). Conventions:

- images are RGB float32 in [0, 1], (H, W, 3); depth is float32 metres, 0 = no measurement;
- intrinsics are 3x3 pixel matrices at the returned image size, pixel centres at integer coordinates
  (pixel (0, 0) is the centre of the top-left pixel);
- poses map reference-camera points to source-camera points: X_src = T_src_ref @ X_ref (metres).

This module is numpy-free and JAX-free: grain workers, readers and the network all import it.
"""

from __future__ import annotations

from typing import TypedDict


class Sample(TypedDict):
    """One training / evaluation sample (add a leading B axis for a batch).

    rgb_ref:   (H, W, 3) float32 in [0, 1], the reference view.
    rgb_src:   (V, H, W, 3) float32 in [0, 1], the source views.
    depth_raw: (H, W) float32 metres, the sensor's depth (wrong or missing on transparent objects), zeroed
               outside the model's plane range.
    depth_gt:  (H, W) float32 metres, ground truth (0 = invalid), every valid pixel kept.
    mask:      (H, W) bool, transparent-object pixels with valid ground truth: the pixels the loss and
               the metrics cover.
    K_ref:     (3, 3) float32 intrinsics of the reference view at (W, H).
    K_src:     (V, 3, 3) float32 intrinsics of the source views at (W, H).
    T_src_ref: (V, 4, 4) float32 rigid transforms, X_src = T_src_ref[v] @ X_ref.
    sample_id: str, e.g. "scene12/40" (host only: never enters jit).
    """

    rgb_ref: object
    rgb_src: object
    depth_raw: object
    depth_gt: object
    mask: object
    K_ref: object
    K_src: object
    T_src_ref: object
    sample_id: str


# The numeric entries of a sample: what goes into jit (everything but the string "sample_id").
ARRAY_KEYS: tuple[str, ...] = (
    "rgb_ref",
    "rgb_src",
    "depth_raw",
    "depth_gt",
    "mask",
    "K_ref",
    "K_src",
    "T_src_ref",
)
# What the network reads (no ground truth). "mask" may be left out when the network predicts its own.
MODEL_INPUT_KEYS: tuple[str, ...] = ("rgb_ref", "rgb_src", "depth_raw", "K_ref", "K_src", "T_src_ref")
# What scoring a prediction needs besides the network's outputs.
SCORING_KEYS: tuple[str, ...] = ("rgb_ref", "depth_raw", "depth_gt", "mask")

__all__ = ["ARRAY_KEYS", "MODEL_INPUT_KEYS", "SCORING_KEYS", "Sample"]
