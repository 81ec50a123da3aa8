"""Relative pose from two RGB-D frames (tdc_jax.pose) on a scene of exact geometry (predict_inputs)."""

from __future__ import annotations

import numpy as np
import pytest
from predict_inputs import two_view_scene

from tdc_jax import pose


@pytest.fixture(scope="module")
def scene():
    s = two_view_scene(240, 320)
    # As a camera delivers it: depth in whole millimetres.
    for k in ("depth_ref_raw", "depth_src"):
        s[k] = np.round(s[k] * 1000.0) / 1000.0
    return s


def _estimate(s, **kw):
    return pose.estimate_pose(
        s["rgb_ref"], s["depth_ref_raw"], s["K"], s["rgb_src"], s["K"], exclude=s["mask"],
        depth_src=s["depth_src"], **kw,
    )  # fmt: skip


def test_estimated_pose_is_within_half_a_degree_and_half_a_centimetre(scene):
    est = _estimate(scene)
    T = scene["T_src_ref"]
    angle = pose.rotation_angle_deg(est.T_src_ref[:3, :3] @ T[:3, :3].T)
    shift = np.linalg.norm(est.T_src_ref[:3, 3] - T[:3, 3])
    assert angle < 0.5 and shift < 0.005, (angle, shift)
    assert est.inliers >= pose.MIN_INLIERS and est.inliers <= est.matches
    assert est.reprojection_px < 1.0
    assert est.depth_residual_m is not None and est.depth_residual_m < 0.005  # the source depth agrees
    np.testing.assert_allclose(est.T_src_ref[3], [0, 0, 0, 1])


def test_wrong_depth_becomes_outliers_and_too_few_inliers_are_refused_with_the_count(scene):
    # A third of the reference depth 30% too far (outside the mask): those matches are RANSAC outliers.
    wrong = scene["depth_ref_raw"].copy()
    wrong[:, :100] *= 1.3
    est = _estimate(dict(scene, depth_ref_raw=wrong))
    T = scene["T_src_ref"]
    assert pose.rotation_angle_deg(est.T_src_ref[:3, :3] @ T[:3, :3].T) < 0.5
    assert np.linalg.norm(est.T_src_ref[:3, 3] - T[:3, 3]) < 0.005
    assert est.inliers < 0.85 * est.matches
    need = est.matches - 1
    expected = rf"src\.png: only {est.inliers} PnP inliers of {est.matches} matches \(need at least {need}\)"
    with pytest.raises(pose.PoseEstimationError, match=expected):
        _estimate(dict(scene, depth_ref_raw=wrong), min_inliers=need, name="src.png")


def test_featureless_or_depthless_frames_are_refused(scene):
    flat = dict(scene, rgb_src=np.full_like(scene["rgb_src"], 128))
    with pytest.raises(pose.PoseEstimationError, match="too few features.*0 in the source image"):
        _estimate(flat)
    # No reference depth outside the mask: no 3D points to match.
    holes = dict(scene, depth_ref_raw=np.where(scene["mask"], scene["depth_ref_raw"], 0.0))
    with pytest.raises(pose.PoseEstimationError, match="only 0 feature matches have reference raw depth"):
        _estimate(holes)


def test_sample_depth_is_bilinear_and_refuses_edges_and_holes():
    depth = np.array([[1.0, 1.02, 0.0], [1.04, 1.03, 2.0], [2.0, 2.0, 2.0]])
    uv = np.array([[0.5, 0.5], [0.25, 0.0], [1.5, 0.5], [0.5, 1.5]])
    # bilinear inside a smooth 2x2 block; 0 for a block with a hole or a depth edge
    np.testing.assert_allclose(pose.sample_depth(depth, uv), [1.0225, 1.005, 0.0, 0.0])
    assert pose.sample_depth(np.ones((3, 3)), np.array([[0.25, 0.75]]))[0] == pytest.approx(1.0)
