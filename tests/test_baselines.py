"""The `fill` baseline: nearest valid raw pixel outside the mask, worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from tdc_jax.baselines import nearest_fill


def test_nearest_fill_takes_the_nearest_trusted_pixel():
    raw = np.array([[1.0, 1.0, 0.0, 2.0, 2.0]], np.float32)
    mask = np.array([[False, False, True, True, False]])
    # Pixel 2 (mask) is nearest to pixel 1 (1.0); pixel 3 (mask, raw 2.0 not trusted) nearest to pixel 4.
    np.testing.assert_array_equal(nearest_fill(raw, mask), [[1.0, 1.0, 1.0, 2.0, 2.0]])


def test_nearest_fill_fills_raw_holes_and_keeps_trusted_pixels():
    rng = np.random.default_rng(0)
    raw = rng.uniform(0.5, 1.0, (6, 7)).astype(np.float32)
    raw[2, 3] = 0.0
    mask = np.zeros((6, 7), bool)
    mask[4:, :2] = True
    out = nearest_fill(raw, mask)
    trusted = (raw > 0) & ~mask
    np.testing.assert_array_equal(out[trusted], raw[trusted])
    assert out[2, 3] > 0 and (out > 0).all()
    batched = nearest_fill(np.stack([raw, raw]), np.stack([mask, mask]))
    np.testing.assert_array_equal(batched[1], out)


def test_nearest_fill_without_any_trusted_pixel_and_bad_shapes():
    assert not nearest_fill(np.zeros((3, 3)), np.zeros((3, 3), bool)).any()
    with pytest.raises(ValueError, match="must both be"):
        nearest_fill(np.zeros((3, 3)), np.zeros((3, 4), bool))
