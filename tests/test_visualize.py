"""Colour maps, atomic PNG writing, contact sheets and the loss-curve plot."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tdc_jax import visualize as vis


def test_colorize_depth_shape_invalid_black_and_ordering():
    depth = np.array([[0.0, 0.3, 0.9], [1.5, np.nan, 3.0]], np.float32)
    rgb = vis.colorize_depth(depth, 0.3, 1.5)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], 0)  # invalid (0) -> black
    np.testing.assert_array_equal(rgb[1, 1], 0)  # NaN -> black
    assert rgb[0, 1].any() and rgb[1, 0].any()  # valid pixels are never black in turbo
    np.testing.assert_array_equal(rgb[1, 2], rgb[1, 0])  # beyond d_max clips to the d_max colour
    # turbo: near is blue-ish, far is red-ish (RGB order, not cv2's BGR)
    assert rgb[0, 1, 2] > rgb[0, 1, 0]
    assert rgb[1, 0, 0] > rgb[1, 0, 2]


def test_colorize_depth_rejects_bad_args():
    with pytest.raises(ValueError, match="d_max > d_min"):
        vis.colorize_depth(np.ones((2, 2)), 1.0, 1.0)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        vis.colorize_depth(np.ones((2, 2, 1)), 0.3, 1.5)


def test_colorize_confidence_and_error():
    conf = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    c = vis.colorize_confidence(conf)
    assert c.shape == (3, 4, 3) and c.dtype == np.uint8
    # viridis brightens monotonically: luminance of 1.0 > luminance of 0.0
    assert c[2, 3].astype(int).sum() > c[0, 0].astype(int).sum()

    err = np.array([[0.0, 0.05], [0.1, 0.5]], np.float32)
    mask = np.array([[True, True], [True, False]])
    e = vis.colorize_error(err, 0.1, mask=mask)
    assert e.shape == (2, 2, 3)
    np.testing.assert_array_equal(e[1, 1], 0)  # outside the mask -> black
    assert e[0, 0].any()  # zero error inside the mask is not black
    assert e[1, 0].astype(int).sum() > e[0, 1].astype(int).sum() > e[0, 0].astype(int).sum()
    with pytest.raises(ValueError, match="max_err"):
        vis.colorize_error(err, 0.0)
    with pytest.raises(ValueError, match="mask shape"):
        vis.colorize_error(err, 0.1, mask=np.ones((3, 3), bool))


def test_image_grid_layout_and_labels():
    a = np.full((4, 6, 3), 255, np.uint8)
    b = np.zeros((2, 3), np.float32) + 1.0  # float gray in [0, 1], smaller than a
    m = np.ones((4, 6), bool)
    g = vis.image_grid([[a, b], [m]], pad=1)
    assert g.shape == (2 * 4 + 1, 2 * 6 + 1, 3) and g.dtype == np.uint8
    np.testing.assert_array_equal(g[0:4, 0:6], 255)
    np.testing.assert_array_equal(g[0:2, 7:10], 255)  # b sits top-left of its cell
    np.testing.assert_array_equal(g[2:4, 7:13], 0)  # rest of that cell is black
    np.testing.assert_array_equal(g[5:9, 7:13], 0)  # ragged row: empty cell

    gl = vis.image_grid([[a, a], [a, a]], labels=["rgb", "depth"], pad=0)
    assert gl.shape == (2 * (4 + 14), 12, 3)
    gl2 = vis.image_grid([[a], [a]], labels=[["one"], ["two"]], pad=0)
    assert gl2.shape == (2 * 18, 6, 3)
    with pytest.raises(ValueError, match="labels has 1 rows"):
        vis.image_grid([[a], [a]], labels=[["only"]])
    with pytest.raises(ValueError, match="at least one"):
        vis.image_grid([])


def test_plot_loss_curve(tmp_path):
    p = vis.plot_loss_curve(
        [0, 1, 2, 3], {"loss": [1.0, 0.5, float("nan"), 0.1], "single": [2, 1, 0.5, 0.2]}, tmp_path / "c.png"
    )
    img = cv2.imread(str(p))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    with pytest.raises(ValueError, match="has 2 values"):
        vis.plot_loss_curve([0, 1, 2], {"loss": [1.0, 2.0]}, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()
