"""tdc_jax.geometry against independent float64 NumPy computations written here."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from tdc_jax import geometry

RNG = np.random.default_rng(0)


def intrinsics(f: float, cx: float, cy: float, fy: float | None = None) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f if fy is None else fy, cy], [0.0, 0.0, 1.0]])


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (NumPy or jnp, differentiable away from zero)."""
    xp = jnp if isinstance(rotvec, jax.Array) else np
    theta = xp.sqrt(xp.sum(rotvec**2))
    k = rotvec / theta
    kx = xp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return xp.eye(3) + xp.sin(theta) * kx + (1 - xp.cos(theta)) * kx @ kx


def rigid(rotvec, t) -> np.ndarray:
    xp = jnp if isinstance(rotvec, jax.Array) else np
    top = xp.concatenate([rodrigues(rotvec), xp.reshape(t, (3, 1))], axis=1)
    return xp.concatenate([top, xp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)


def numpy_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Float64 bilinear sampling with zero padding, pixel centres at integers; a plain loop over taps."""
    hs, ws, _ = img.shape
    out = np.zeros((*u.shape, img.shape[2]))
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            w = (1 - np.abs(u - uu)) * (1 - np.abs(v - vv))
            inside = (uu >= 0) & (uu < ws) & (vv >= 0) & (vv < hs)
            out += np.where(inside, w, 0.0)[..., None] * img[np.clip(vv, 0, hs - 1), np.clip(uu, 0, ws - 1)]
    return out


def numpy_plane_sweep(src, K_ref, K_src, T, depths, out_hw):
    """Reference warp in float64: back-project each pixel onto the plane, move, project, sample."""
    h, w = out_hw
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    rays = pix @ np.linalg.inv(K_ref).T
    warped, valid, coords = [], [], []
    for d in depths:
        X = d * rays @ T[:3, :3].T + T[:3, 3]
        p = X @ K_src.T
        z = X[..., 2]
        us, vs = p[..., 0] / z, p[..., 1] / z
        ok = (z > 0) & (us >= 0) & (us <= src.shape[1] - 1) & (vs >= 0) & (vs <= src.shape[0] - 1)
        warped.append(np.where((z > 0)[..., None], numpy_bilinear(src, us, vs), 0.0))
        valid.append(ok)
        coords.append((us, vs, z))
    return np.stack(warped), np.stack(valid), coords


def test_depth_hypotheses_uniform_with_both_ends():
    d = geometry.depth_hypotheses(0.3, 1.5, 45)
    assert d.shape == (45,) and d.dtype == jnp.float32
    np.testing.assert_allclose(d[0], 0.3, rtol=1e-6)
    np.testing.assert_allclose(d[-1], 1.5, rtol=1e-6)
    np.testing.assert_allclose(np.diff(d), 1.2 / 44, rtol=1e-4)


def test_identity_pose_returns_source_on_every_plane():
    src = RNG.random((9, 13, 4)).astype(np.float32)
    K = intrinsics(11.0, 6.3, 4.1)
    warped, valid = geometry.plane_sweep(src, K, K, np.eye(4), geometry.depth_hypotheses(0.3, 1.5, 5))
    assert warped.shape == (5, 9, 13, 4) and valid.shape == (5, 9, 13)
    assert bool(valid.all())
    # Equal up to the float32 rounding of the pixel coordinates (K^-1 then K): ~1e-7.
    np.testing.assert_allclose(warped, np.broadcast_to(src, warped.shape), atol=2e-6)


@pytest.mark.parametrize("disparity", [2.0, 1.37])
def test_sideways_translation_shifts_by_f_b_over_d(disparity):
    f, d = 20.0, 0.8
    b = disparity * d / f  # source camera b metres to the right: X_src = X_ref - (b, 0, 0)
    src = RNG.random((7, 16, 3)).astype(np.float32)
    K = intrinsics(f, 7.5, 3.0)
    T = np.eye(4)
    T[0, 3] = -b
    warped, valid = geometry.plane_sweep(src, K, K, T, np.array([d], np.float32))
    v, u = np.mgrid[0:7, 0:16].astype(np.float64)
    expected = numpy_bilinear(src.astype(np.float64), u - disparity, v)
    np.testing.assert_allclose(warped[0], expected, atol=1e-5)
    np.testing.assert_array_equal(valid[0], (u - disparity >= 0) & (v >= 0))
    if disparity == 2.0:  # an integer disparity is a pure shift
        np.testing.assert_allclose(warped[0, :, 2:], src[:, :-2], atol=1e-5)


def test_random_pose_and_intrinsics_match_numpy_reference():
    src = RNG.random((20, 24, 3))
    K_src = intrinsics(22.0, 11.7, 9.2, fy=23.5)
    K_ref = intrinsics(18.0, 8.1, 6.4, fy=17.0)
    T = rigid(np.array([0.08, -0.25, 0.05]), np.array([0.12, -0.03, 0.04]))
    depths = np.array([0.4, 0.7, 1.1, 1.5])
    out_hw = (14, 17)  # the reference has its own size
    warped, valid = geometry.plane_sweep(
        src.astype(np.float32), K_ref, K_src, T, depths.astype(np.float32), out_hw=out_hw
    )
    exp_warped, exp_valid, coords = numpy_plane_sweep(src, K_ref, K_src, T, depths, out_hw)
    assert warped.shape == (4, *out_hw, 3)
    np.testing.assert_allclose(warped, exp_warped, atol=2e-4)
    # valid may only differ where float32 puts a coordinate on the other side of an image edge.
    near_edge = np.stack(
        [
            (np.abs(us) < 1e-3) | (np.abs(us - 23) < 1e-3) | (np.abs(vs) < 1e-3) | (np.abs(vs - 19) < 1e-3)
            for us, vs, _ in coords
        ]
    )
    assert not np.any((np.asarray(valid) != exp_valid) & ~near_edge)
    assert 0 < exp_valid.sum() < exp_valid.size  # the case exercises both inside and outside


def test_points_behind_the_source_camera_are_invalid_and_zero():
    src = RNG.random((10, 10, 2)).astype(np.float32)
    K = intrinsics(5.0, 4.5, 4.5)
    # Rotate the source camera 100 degrees about y: much of the reference frustum ends up behind it.
    T = rigid(np.array([0.0, np.deg2rad(100.0), 0.0]), np.array([0.0, 0.0, 0.3]))
    depths = np.array([0.5, 1.0], np.float32)
    warped, valid = geometry.plane_sweep(src, K, K, T, depths)
    _, exp_valid, coords = numpy_plane_sweep(src.astype(np.float64), K, K, T, depths, (10, 10))
    behind = np.stack([z <= 0 for _, _, z in coords])
    assert behind.any()
    assert not np.asarray(valid)[behind].any()
    assert np.all(np.asarray(warped)[behind] == 0)
    np.testing.assert_array_equal(valid, exp_valid)


def test_gradients_wrt_source_depths_pose_and_intrinsics():
    # float64 (x64) so central differences are precise; the same code runs in float32 by default.
    with jax.enable_x64(True):
        src = jnp.asarray(RNG.random((8, 9, 2)))
        K = jnp.asarray(intrinsics(9.0, 4.2, 3.7))
        rotvec = jnp.array([0.05, -0.08, 0.03])
        t = jnp.array([0.06, 0.01, -0.02])
        depths = jnp.array([0.61, 0.93])
        weights = jnp.asarray(RNG.random((2, 8, 9, 2)))

        @jax.jit
        def loss(src, rotvec, t, depths, K):
            warped, _ = geometry.plane_sweep(src, K, K, rigid(rotvec, t), depths)
            return jnp.sum(warped * weights)

        assert loss(src, rotvec, t, depths, K).dtype == jnp.float64
        tol = dict(order=1, modes=["rev"], eps=1e-6, atol=1e-5, rtol=1e-5)
        check_grads(lambda s: loss(s, rotvec, t, depths, K), (src,), **tol)
        check_grads(lambda d: loss(src, rotvec, t, d, K), (depths,), **tol)
        check_grads(lambda r, tt: loss(src, r, tt, depths, K), (rotvec, t), **tol)
        check_grads(lambda k: loss(src, rotvec, t, depths, k), (K,), **tol)


def test_float32_gradient_is_finite_and_nonzero():
    src = jnp.asarray(RNG.random((8, 9, 2)), jnp.float32)
    K = jnp.asarray(intrinsics(9.0, 4.2, 3.7), jnp.float32)
    T = jnp.asarray(rigid(np.array([0.05, -0.08, 0.03]), np.array([0.06, 0.01, -0.02])), jnp.float32)
    grad_fn = jax.jit(jax.grad(lambda s, T, d: jnp.sum(geometry.plane_sweep(s, K, K, T, d)[0]), (0, 1, 2)))
    grads = grad_fn(src, T, jnp.array([0.61, 0.93], jnp.float32))
    for g in grads:
        assert g.dtype == jnp.float32 and np.isfinite(g).all() and np.abs(g).sum() > 0


def test_bfloat16_source_keeps_dtype_and_matches_float32():
    src = RNG.random((6, 8, 3)).astype(np.float32)
    K = intrinsics(8.0, 3.5, 2.5)
    T = rigid(np.array([0.02, 0.03, -0.01]), np.array([0.05, 0.0, 0.0]))
    depths = geometry.depth_hypotheses(0.5, 1.0, 3)
    w32, v32 = geometry.plane_sweep(src, K, K, T, depths)
    w16, v16 = geometry.plane_sweep(jnp.asarray(src, jnp.bfloat16), K, K, T, depths)
    assert w16.dtype == jnp.bfloat16
    np.testing.assert_array_equal(v16, v32)
    np.testing.assert_allclose(np.asarray(w16, np.float32), w32, atol=3e-2)


def test_soft_argmin_of_one_hot_is_that_plane():
    depths = geometry.depth_hypotheses(0.3, 1.5, 6)
    idx = RNG.integers(0, 6, size=(2, 4, 5))
    one_hot = jax.nn.one_hot(idx, 6, axis=-3)  # (2, 6, 4, 5)
    np.testing.assert_allclose(geometry.soft_argmin(one_hot, depths), np.asarray(depths)[idx], rtol=1e-6)
    last = jnp.moveaxis(one_hot, -3, -1)
    np.testing.assert_allclose(
        geometry.soft_argmin(last, depths, axis=-1), np.asarray(depths)[idx], rtol=1e-6
    )


def test_variance_cost_is_the_variance_over_all_views():
    ref = RNG.random((3, 4, 2))
    warped = RNG.random((2, 5, 3, 4, 2))
    cost = geometry.variance_cost(jnp.asarray(ref, jnp.float32), jnp.asarray(warped, jnp.float32))
    stacked = np.concatenate([np.broadcast_to(ref, (1, 5, 3, 4, 2)), warped], axis=0)
    np.testing.assert_allclose(cost, stacked.var(axis=0), atol=1e-6)


def test_backproject_inverts_projection():
    K = intrinsics(30.0, 10.2, 7.9, fy=28.0)
    depth = RNG.uniform(0.3, 1.5, size=(15, 20))
    points = geometry.backproject(depth.astype(np.float32), K)
    uv, z = geometry.project(points, K)
    v, u = np.mgrid[0:15, 0:20]
    np.testing.assert_allclose(z, depth, rtol=1e-6)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-4)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-4)


def test_normals_of_a_tilted_plane():
    K = intrinsics(25.0, 12.0, 9.0)
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    v, u = np.mgrid[0:19, 0:25].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = -1.0 / (rays @ n)  # points X = depth * ray on the plane n . X = -1
    depth[4, 7] = 0.0  # one invalid pixel
    normals = np.asarray(geometry.depth_to_normals(depth.astype(np.float32), K))
    interior = np.zeros((19, 25), bool)
    interior[1:-1, 1:-1] = True
    holes = np.zeros_like(interior)
    holes[[4, 3, 5, 4, 4], [7, 7, 7, 6, 8]] = True  # (4, 7) and the four pixels that use it as a neighbour
    good = interior & ~holes
    np.testing.assert_allclose(normals[good], np.broadcast_to(n, normals[good].shape), atol=1e-4)
    assert np.all(normals[~good] == 0)


def test_scale_intrinsics_moves_projections_with_the_resize():
    K = intrinsics(927.17, 651.32, 349.62, fy=927.37)
    K2 = np.asarray(geometry.scale_intrinsics(K, 0.25, 1 / 3))
    X = np.array([0.1, -0.05, 0.9])
    u, v = (K @ X)[:2] / X[2]
    u2, v2 = (K2 @ X)[:2] / X[2]
    np.testing.assert_allclose([u2, v2], [(u + 0.5) * 0.25 - 0.5, (v + 0.5) / 3 - 0.5], rtol=1e-6)


def test_invert_rigid():
    T = rigid(np.array([0.3, -0.1, 0.7]), np.array([0.2, -0.4, 1.0])).astype(np.float32)
    np.testing.assert_allclose(geometry.invert_rigid(T) @ T, np.eye(4), atol=1e-6)
    batched = np.stack([T, np.eye(4, dtype=np.float32)])
    np.testing.assert_allclose(
        geometry.invert_rigid(batched) @ batched, np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-6
    )


def test_vmap_over_batch_equals_loop_and_jit_traces_once():
    b = 3
    src = jnp.asarray(RNG.random((b, 6, 7, 2)), jnp.float32)
    K = jnp.asarray(np.stack([intrinsics(7.0 + i, 3.0, 2.5) for i in range(b)]), jnp.float32)
    T = jnp.asarray(
        np.stack([rigid(np.array([0.01, 0.02 * i, 0.0]), np.array([0.05, 0.0, 0.01])) for i in range(b)]),
        jnp.float32,
    )
    depths = geometry.depth_hypotheses(0.5, 1.2, 4)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(src, K, T):
        return jax.vmap(geometry.plane_sweep, in_axes=(0, 0, 0, 0, None))(src, K, K, T, depths)

    warped, valid = batched(src, K, T)
    batched(src + 1.0, K, T)  # same shapes: no second trace
    for i in range(b):
        w_i, v_i = geometry.plane_sweep(src[i], K[i], K[i], T[i], depths)
        # The two programs fuse differently: a float32 rounding of the projected coordinates (~1e-6 px)
        # moves a sample by up to that times the image's slope between pixels (up to 1 here).
        np.testing.assert_allclose(warped[i], w_i, atol=1e-5)
        np.testing.assert_array_equal(valid[i], v_i)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(src=np.zeros((4, 4))), r"src must have shape \(\*, \*, \*\), got \(4, 4\)"),
        (dict(K_ref=np.eye(4)), r"K_ref must have shape \(3, 3\), got \(4, 4\)"),
        (dict(K_src=np.eye(3)[None]), r"K_src must have shape \(3, 3\), got \(1, 3, 3\)"),
        (dict(T_src_ref=np.eye(3)), r"T_src_ref must have shape \(4, 4\), got \(3, 3\)"),
        (dict(depths=np.ones((2, 2))), r"depths must have shape \(\*\), got \(2, 2\)"),
        (dict(out_hw=(4,)), r"out_hw must be a pair"),
        (dict(src=np.zeros((4, 5, 2), np.uint8)), r"src must have a floating-point dtype, got uint8"),
        (dict(src=np.zeros((4, 5, 2), np.int32)), r"src must have a floating-point dtype, got int32"),
    ],
)
def test_bad_shapes_raise_named_value_errors(kwargs, message):
    args = dict(
        src=np.zeros((4, 5, 2)), K_ref=np.eye(3), K_src=np.eye(3), T_src_ref=np.eye(4), depths=np.ones(3)
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        jax.jit(geometry.plane_sweep, static_argnames="out_hw")(**args)


def test_an_integer_image_is_refused_not_sampled_to_zeros():
    # Bilinear weights cast to an integer dtype are 0: the samples would all be 0, with no error.
    with pytest.raises(ValueError, match=r"image must have a floating-point dtype, got int32.*astype"):
        geometry.bilinear_sample(jnp.ones((3, 4, 1), jnp.int32), jnp.array([[1.5, 1.5]]))
    values, _ = geometry.bilinear_sample(jnp.ones((3, 4, 1), jnp.float16), jnp.array([[1.5, 1.5]]))
    assert values.dtype == jnp.float16 and float(values[0, 0]) == 1.0


def test_mismatched_shapes_in_other_functions():
    with pytest.raises(ValueError, match="prob has 4 planes"):
        geometry.soft_argmin(jnp.zeros((4, 3, 3)), jnp.zeros(5))
    with pytest.raises(ValueError, match="warped_feats must have shape"):
        geometry.variance_cost(jnp.zeros((3, 4, 2)), jnp.zeros((1, 5, 3, 4, 3)))
    with pytest.raises(ValueError, match="depth must have shape"):
        geometry.backproject(jnp.zeros((1, 3, 4)), jnp.eye(3))
    with pytest.raises(ValueError, match="n .number of depth planes"):
        geometry.depth_hypotheses(0.3, 1.5, 1)


def test_numpy_scale_intrinsics_of_the_data_code_agrees():
    from tdc_jax.data import io

    K = np.array([[927.17, 0.3, 651.32], [0.0, 927.37, 349.62], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(
        io.scale_intrinsics(K, 0.25, 1 / 3), geometry.scale_intrinsics(K, 0.25, 1 / 3), rtol=1e-6
    )
