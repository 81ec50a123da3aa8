"""TransCG metrics (docs/design.md) and our signed bias, against values worked out by hand."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from tdc_jax.metrics import METRIC_KEYS, REPORTED_KEYS, MetricAccumulator, depth_metrics, per_image_metrics

# Image 0: the gt = 0 pixel is not scored. Scored pixels: (gt, pred) = (1, 1.04), (2, 2.5), (0.5, 0.45).
#   errors 0.04, 0.5, -0.05 -> rmse = sqrt((0.0016 + 0.25 + 0.0025) / 3), mae = 0.59 / 3,
#   rel = (0.04/1 + 0.5/2 + 0.05/0.5) / 3 = 0.39 / 3; ratios 1.04, 1.25 (exact in binary), 1.111...
#   delta_1.05: 1/3, delta_1.10: 1/3, delta_1.25: 2/3 (1.25 itself fails the strict <); bias = 0.49 / 3.
# Image 1: mask leaves out one pixel. Scored: (1, 1), (1, 1), (1, 1.2) -> rmse = sqrt(0.04 / 3),
#   mae = rel = bias = 0.2 / 3; ratios 1, 1, 1.2 -> delta_1.05 = delta_1.10 = 2/3, delta_1.25 = 1.
# Image 2: empty mask -> left out, counted in num_empty.
GT = np.array([[[1.0, 2.0], [0.5, 0.0]], [[1.0, 1.0], [1.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]]], np.float32)
PRED = np.array([[[1.04, 2.5], [0.45, 9.0]], [[1.0, 1.0], [1.2, 5.0]], [[3.0, 3.0], [3.0, 3.0]]], np.float32)
MASK = np.array([[[1, 1], [1, 1]], [[1, 1], [1, 0]], [[0, 0], [0, 0]]], bool)
IMG0 = {
    "rmse": math.sqrt(0.2541 / 3),
    "mae": 0.59 / 3,
    "rel": 0.39 / 3,
    "delta_1.05": 100 / 3,
    "delta_1.10": 100 / 3,
    "delta_1.25": 200 / 3,
    "bias": 0.49 / 3,
}
IMG1 = {
    "rmse": math.sqrt(0.04 / 3),
    "mae": 0.2 / 3,
    "rel": 0.2 / 3,
    "delta_1.05": 200 / 3,
    "delta_1.10": 200 / 3,
    "delta_1.25": 100.0,
    "bias": 0.2 / 3,
}


def test_keys():
    assert METRIC_KEYS == ("rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25")  # TransCG's
    assert REPORTED_KEYS == (*METRIC_KEYS, "bias")


def test_per_image_hand_values():
    out = per_image_metrics(PRED, GT, MASK)
    np.testing.assert_array_equal(np.asarray(out["valid"]), [True, True, False])
    for k in REPORTED_KEYS:
        v = np.asarray(out[k])
        assert v.shape == (3,)
        np.testing.assert_allclose(v[:2], [IMG0[k], IMG1[k]], rtol=1e-5, err_msg=k)
        assert np.isnan(v[2]), k


def test_depth_metrics_average_excludes_empty():
    out = depth_metrics(PRED, GT, MASK)
    assert out["num_images"] == 2 and out["num_empty"] == 1
    for k in REPORTED_KEYS:
        assert isinstance(out[k], float)
        assert out[k] == pytest.approx((IMG0[k] + IMG1[k]) / 2, rel=1e-5), k


def test_single_image_hw_input_and_jit():
    out = depth_metrics(PRED[1], GT[1], MASK[1])
    assert out["num_images"] == 1 and out["num_empty"] == 0
    for k in REPORTED_KEYS:
        assert out[k] == pytest.approx(IMG1[k], rel=1e-5), k
    jitted = jax.jit(per_image_metrics)(PRED, GT, MASK)
    eager = per_image_metrics(PRED, GT, MASK)
    for k in (*REPORTED_KEYS, "valid"):
        np.testing.assert_array_equal(np.asarray(jitted[k]), np.asarray(eager[k]))


def test_strict_threshold_and_nonpositive_prediction():
    gt = np.array([[2.0, 1.25, 2.0, 1.0]], np.float32)
    pred = np.array([[2.5, 1.0, -2.0, 0.0]], np.float32)  # ratios 1.25, 1.25 (both exact in binary), -, -
    out = depth_metrics(pred, gt, np.ones_like(gt, bool))
    assert out["delta_1.25"] == 0.0  # exactly 1.25 fails "< 1.25"; <= 0 predictions always fail
    assert out["mae"] == pytest.approx((0.5 + 0.25 + 4.0 + 1.0) / 4, rel=1e-6)


def test_accumulator_over_batches_equals_one_batch():
    acc = MetricAccumulator()
    acc.update(per_image_metrics(PRED[:1], GT[:1], MASK[:1]))
    acc.update(per_image_metrics(PRED[1:], GT[1:], MASK[1:]))
    whole = depth_metrics(PRED, GT, MASK)
    res = acc.result()
    assert res["num_images"] == 2 and res["num_empty"] == 1
    for k in REPORTED_KEYS:
        assert res[k] == pytest.approx(whole[k], rel=1e-9), k


def test_all_empty_gives_nan_and_counts():
    out = depth_metrics(PRED[2:], GT[2:], MASK[2:])
    assert out["num_images"] == 0 and out["num_empty"] == 1
    assert all(math.isnan(out[k]) for k in REPORTED_KEYS)


def test_matches_loop_reference_on_random_data():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.3, 1.5, (4, 6, 5)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.2] = 0.0
    pred = (gt + rng.normal(0, 0.05, gt.shape)).astype(np.float32)
    mask = rng.random(gt.shape) < 0.6
    out = per_image_metrics(pred, gt, mask)
    for b in range(4):
        m = mask[b] & (gt[b] > 0)
        p, g = pred[b][m].astype(np.float64), gt[b][m].astype(np.float64)
        r = np.maximum(p / g, g / p)
        ref = {
            "rmse": np.sqrt(np.mean((p - g) ** 2)),
            "mae": np.mean(np.abs(p - g)),
            "rel": np.mean(np.abs(p - g) / g),
            "delta_1.05": 100 * np.mean(r < 1.05),
            "delta_1.10": 100 * np.mean(r < 1.10),
            "delta_1.25": 100 * np.mean(r < 1.25),
            "bias": np.mean(p - g),
        }
        for k in REPORTED_KEYS:
            assert float(out[k][b]) == pytest.approx(ref[k], rel=1e-4, abs=1e-4), (b, k)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="same shape"):
        per_image_metrics(PRED, GT[:, :1], MASK)
    with pytest.raises(ValueError, match=r"\(H, W\) or \(B, H, W\)"):
        per_image_metrics(PRED[None], GT[None], MASK[None])


def test_bias_is_signed_and_cancels_where_rmse_does_not():
    gt = np.ones((1, 4), np.float32)
    near = depth_metrics(gt - 0.1, gt, np.ones_like(gt, bool))
    assert near["bias"] == pytest.approx(-0.1, rel=1e-5) and near["rmse"] == pytest.approx(0.1, rel=1e-5)
    both = depth_metrics(np.array([[0.9, 1.1, 0.9, 1.1]], np.float32), gt, np.ones_like(gt, bool))
    assert both["bias"] == pytest.approx(0.0, abs=1e-6) and both["rmse"] == pytest.approx(0.1, rel=1e-5)
