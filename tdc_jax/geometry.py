"""Pure, differentiable multi-view geometry: plane sweep, soft-argmin, variance cost, normals, intrinsics.

Conventions used throughout:
- Images are channels-last, `(H, W, C)`. Pixel `(u, v)` = (column, row); pixel centres sit at integer
  coordinates, so pixel (0, 0) is the centre of the top-left pixel and the image spans `[-0.5, W - 0.5]`.
- Cameras look down +z; `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
- `T_src_ref (4, 4)` maps points of the reference camera into the source camera: `X_src = T_src_ref @ X_ref`.
- Every function is unbatched and pure: batch with `jax.vmap`. Coordinates are computed in float32 even
  when images or features are bfloat16 (in float64 when the camera inputs are float64 under `jax_enable_x64`).

From tdc_jax this module imports only `tdc_jax.kernels` (the CPU gradient kernel, which needs nothing but
jax), so other JAX projects can use it on its own.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

from tdc_jax import kernels

Array = jax.Array

# Points closer than this to the source camera plane count as behind it (also avoids dividing by ~0).
_MIN_Z = 1e-6
# A projection this close (in pixels) outside the span of pixel centres still counts as inside, so that the
# float32 rounding of K^-1 then K does not drop the border pixels of an identity warp.
_EDGE_TOLERANCE_PX = 1e-3
# A pixel coordinate whose four bilinear taps are all outside any image.
_OUTSIDE_UV = -4.0


def _check_shape(name: str, x: Array, shape: Sequence[int | None]) -> None:
    """Raises a ValueError naming `name` unless `x.shape` matches `shape` (None = any size)."""
    got = tuple(jnp.shape(x))
    if len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape, strict=True)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {got}")


def _check_floating(name: str, x: Array) -> None:
    """Raises a ValueError naming `name` unless `x` has a floating-point dtype (checked when traced)."""
    dtype = jnp.result_type(x)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(
            f"{name} must have a floating-point dtype, got {dtype}: bilinear weights would be rounded to "
            f"{dtype} and the samples come out 0; cast it first, e.g. {name}.astype(jnp.float32)"
        )


def _coord_dtype(*xs: Array) -> jnp.dtype:
    """float32, or wider if a camera input is wider: pixel coordinates need at least float32 precision."""
    return jnp.result_type(jnp.float32, *(jnp.result_type(x) for x in xs))


def depth_hypotheses(d_min: float, d_max: float, n: int) -> Array:
    """`n` fronto-parallel plane depths spaced uniformly over `[d_min, d_max]`, both ends included.

    Returns `(n,)` float32 metres.
    """
    if int(n) != n or n < 2:
        raise ValueError(f"n (number of depth planes) must be an integer >= 2, got {n!r}")
    if isinstance(d_min, int | float) and isinstance(d_max, int | float) and not 0 < d_min < d_max:
        raise ValueError(f"depth range must satisfy 0 < d_min < d_max, got d_min={d_min}, d_max={d_max}")
    return jnp.linspace(d_min, d_max, int(n), dtype=jnp.float32)


def scale_intrinsics(K: Array, sx: float, sy: float) -> Array:
    """Intrinsics of an image resized by `sx` in x and `sy` in y (e.g. 1280 -> 320 is `sx = 0.25`).

    With pixel centres at integer coordinates a resize maps `u -> (u + 0.5) * sx - 0.5`, so
    `fx' = sx * fx`, `cx' = (cx + 0.5) * sx - 0.5` (and the same in y). `K (..., 3, 3)`.
    """
    if jnp.shape(K)[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {tuple(jnp.shape(K))}")
    dtype = _coord_dtype(K)
    scale = jnp.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]], dtype)
    return scale @ jnp.asarray(K, dtype)


def invert_rigid(T: Array) -> Array:
    """Inverse of a rigid transform `T (..., 4, 4) = [R t; 0 1]`: `[R^T, -R^T t; 0 1]` (no matrix inverse)."""
    if jnp.shape(T)[-2:] != (4, 4):
        raise ValueError(f"T must have shape (..., 4, 4), got {tuple(jnp.shape(T))}")
    R, t = T[..., :3, :3], T[..., :3, 3:]
    R_inv = jnp.swapaxes(R, -1, -2)
    top = jnp.concatenate([R_inv, -R_inv @ t], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], T.dtype), (*T.shape[:-2], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def _pixel_rays(K: Array, hw: tuple[int, int], dtype: jnp.dtype) -> Array:
    """`K^-1 [u, v, 1]` for every pixel of an `hw` image: `(H, W, 3)` rays with z = 1."""
    h, w = hw
    K = jnp.asarray(K, dtype)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def backproject(depth: Array, K: Array) -> Array:
    """Camera-frame points of a z-depth map: `depth (H, W)` metres, `K (3, 3)` -> `points (H, W, 3)`."""
    _check_shape("depth", depth, (None, None))
    _check_shape("K", K, (3, 3))
    dtype = _coord_dtype(depth, K)
    return _pixel_rays(K, depth.shape, dtype) * jnp.asarray(depth, dtype)[..., None]


def project(points: Array, K: Array) -> tuple[Array, Array]:
    """Pixel coordinates of camera-frame points `(..., 3)` -> `(uv (..., 2), z (...))`.

    `uv` is only meaningful where `z > 0`; elsewhere it is finite but arbitrary (safe to differentiate).
    """
    _check_shape("K", K, (3, 3))
    dtype = _coord_dtype(points, K)
    points, K = jnp.asarray(points, dtype), jnp.asarray(K, dtype)
    z = points[..., 2]
    z_safe = jnp.where(z > _MIN_Z, z, 1.0)
    p = points @ K.T
    return p[..., :2] / z_safe[..., None], z


def _sample_xla(image: Array, uv: Array) -> Array:
    """The values of `bilinear_sample`, as four XLA gathers."""
    hs, ws, c = image.shape
    # Clip far-away coordinates first so the integer cast cannot overflow; they sample zeros anyway.
    u = jnp.clip(uv[..., 0], -2.0, ws + 1.0)
    v = jnp.clip(uv[..., 1], -2.0, hs + 1.0)
    u0f, v0f = jnp.floor(u), jnp.floor(v)
    fu, fv = u - u0f, v - v0f
    u0, v0 = u0f.astype(jnp.int32), v0f.astype(jnp.int32)
    flat = image.reshape(hs * ws, c)

    def tap(du: int, dv: int, weight: Array) -> Array:
        uu, vv = u0 + du, v0 + dv
        in_image = (uu >= 0) & (uu < ws) & (vv >= 0) & (vv < hs)
        index = jnp.clip(vv, 0, hs - 1) * ws + jnp.clip(uu, 0, ws - 1)
        weight = jnp.where(in_image, weight, 0.0).astype(image.dtype)
        return flat[index] * weight[..., None]

    return (
        tap(0, 0, (1 - fu) * (1 - fv))
        + tap(1, 0, fu * (1 - fv))
        + tap(0, 1, (1 - fu) * fv)
        + tap(1, 1, fu * fv)
    )


def _sample_grad_xla(image: Array, uv: Array, cotangent: Array) -> tuple[Array, Array]:
    return jax.vjp(_sample_xla, image, uv)[1](cotangent)


SECOND_DERIVATIVE_UNSUPPORTED = (
    "second derivatives of geometry.bilinear_sample / plane_sweep (jax.hessian, a jvp or grad of their "
    "gradient) are not supported with the CPU gradient kernel, which has no derivative of its own; set "
    "TDC_JAX_CPU_KERNELS=0 before tracing to use XLA's gradient of the gathers, which is differentiable "
    "(slower), or differentiate on a GPU or TPU, which always use it"
)


@jax.custom_jvp
def _sample_grad_cpu(image: Array, uv: Array, cotangent: Array) -> tuple[Array, Array]:
    """The gradient in one pass of tdc_jax/kernels' C++ handler (float32, or float64 under x64)."""
    dtype = jnp.promote_types(image.dtype, uv.dtype)
    dtype = dtype if dtype in (jnp.float32, jnp.float64) else jnp.dtype(jnp.float32)
    c = image.shape[-1]
    grad_image, grad_uv = jax.ffi.ffi_call(
        "tdc_bilinear_sample_grad",
        (jax.ShapeDtypeStruct(image.shape, dtype), jax.ShapeDtypeStruct((uv.size // 2, 2), dtype)),
        vmap_method="broadcast_all",
    )(image.astype(dtype), uv.reshape(-1, 2).astype(dtype), cotangent.reshape(-1, c).astype(dtype))
    return grad_image.astype(image.dtype), grad_uv.reshape(uv.shape).astype(uv.dtype)


@_sample_grad_cpu.defjvp
def _sample_grad_cpu_jvp(primals: tuple, tangents: tuple) -> tuple:
    # Reached only when the gradient itself is differentiated: without this JAX says that an FFI call
    # cannot be differentiated, which does not say what to do.
    raise NotImplementedError(SECOND_DERIVATIVE_UNSUPPORTED)


@jax.custom_vjp
def _sample(image: Array, uv: Array) -> Array:
    return _sample_xla(image, uv)


def _sample_fwd(image: Array, uv: Array) -> tuple[Array, tuple[Array, Array]]:
    return _sample_xla(image, uv), (image, uv)


def _sample_bwd(residuals: tuple[Array, Array], cotangent: Array) -> tuple[Array, Array]:
    # XLA's own gradient of the gathers is a scatter-add per tap, slow on the CPU; where the C++ kernel could
    # be built, CPU lowerings use it and other platforms keep XLA's (fast there).
    if kernels.use_cpu_kernels():
        return jax.lax.platform_dependent(
            *residuals, cotangent, cpu=_sample_grad_cpu, default=_sample_grad_xla
        )
    return _sample_grad_xla(*residuals, cotangent)


_sample.defvjp(_sample_fwd, _sample_bwd)


def bilinear_sample(image: Array, uv: Array) -> tuple[Array, Array]:
    """Samples `image (Hs, Ws, C)` at pixel coordinates `uv (..., 2)` (u = column, v = row).

    Pixel centres are at integer coordinates; taps outside the image contribute zero (like
    `grid_sample(padding_mode="zeros", align_corners=True)`). Returns `(values (..., C), inside (...))`
    where `inside` means `0 <= u <= Ws - 1` and `0 <= v <= Hs - 1` (to within 1e-3 px), i.e. all four taps
    exist.

    The forward pass is a 4-tap XLA gather (which XLA fuses into its consumers). The gradient (to `image`
    and to `uv`) is reverse-mode only (`jax.grad`, `vjp`, `jacrev`; not `jvp`/`jacfwd`): on the CPU it is
    one pass of a C++ kernel (`tdc_jax.kernels`), elsewhere XLA's scatter-add. Second derivatives
    (`jax.hessian`) need XLA's: through the kernel they are a NotImplementedError that says to set
    `TDC_JAX_CPU_KERNELS=0`. `image` must be floating point (a ValueError otherwise). A NaN
    coordinate samples NaN and gets a NaN coordinate gradient (the kernel adds nothing for it to the image
    gradient; XLA's gradient may put NaN there too).
    """
    image = jnp.asarray(image)
    _check_shape("image", image, (None, None, None))
    _check_floating("image", image)
    uv = jnp.asarray(uv, _coord_dtype(uv))
    if uv.ndim < 1 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {uv.shape}")
    hs, ws, _ = image.shape
    u, v = uv[..., 0], uv[..., 1]
    tol = _EDGE_TOLERANCE_PX
    inside = (u >= -tol) & (u <= ws - 1 + tol) & (v >= -tol) & (v <= hs - 1 + tol)
    return _sample(image, uv), inside


def plane_sweep(
    src: Array,
    K_ref: Array,
    K_src: Array,
    T_src_ref: Array,
    depths: Array,
    out_hw: tuple[int, int] | None = None,
) -> tuple[Array, Array]:
    """Warps a source image or feature map onto fronto-parallel planes of the reference camera.

    For reference pixel `p` and plane depth `d`, the 3D point `X_ref = d K_ref^-1 p` is moved into the source
    camera (`X_src = T_src_ref X_ref`), projected with `K_src`, and `src` is sampled there bilinearly
    (this is the plane-induced homography `K_src (R + t n^T / d) K_ref^-1` with `n = (0, 0, 1)`).

    Args:
      src: `(Hs, Ws, C)` source image or features (any float dtype, which the output keeps; an integer
        image is a ValueError).
      K_ref: `(3, 3)` reference intrinsics at the output resolution.
      K_src: `(3, 3)` source intrinsics at the resolution of `src`.
      T_src_ref: `(4, 4)` rigid transform, reference-camera points -> source-camera points.
      depths: `(D,)` plane depths in the reference camera (metres, z-depth).
      out_hw: `(H, W)` of the reference view; defaults to the source size `(Hs, Ws)`.

    Returns:
      `warped (D, H, W, C)`: zeros where the projection is outside the source or behind its camera;
      `valid (D, H, W)` bool: the projection lies in front of the source camera and inside the source image
      (within the span of its pixel centres, where all four bilinear taps exist, to within 1e-3 px).

    Pure and unbatched (`jax.vmap` over a batch or over source views); differentiable (reverse mode, see
    `bilinear_sample`) in `src`, the intrinsics, the pose and `depths`. The homography is written per plane
    under `jax.vmap` over `depths`.
    """
    _check_shape("src", src, (None, None, None))
    _check_floating("src", src)
    _check_shape("K_ref", K_ref, (3, 3))
    _check_shape("K_src", K_src, (3, 3))
    _check_shape("T_src_ref", T_src_ref, (4, 4))
    _check_shape("depths", depths, (None,))
    if out_hw is None:
        out_hw = src.shape[:2]
    if len(out_hw) != 2 or any(int(s) != s or s < 1 for s in out_hw):
        raise ValueError(f"out_hw must be a pair of positive ints (H, W), got {out_hw!r}")
    out_hw = (int(out_hw[0]), int(out_hw[1]))
    src = jnp.asarray(src)

    dtype = _coord_dtype(K_ref, K_src, T_src_ref, depths)
    T = jnp.asarray(T_src_ref, dtype)
    R, t = T[:3, :3], T[:3, 3]
    rotated_rays = _pixel_rays(K_ref, out_hw, dtype) @ R.T  # (H, W, 3): R K_ref^-1 p, shared by every plane

    def project_one_plane(depth: Array) -> tuple[Array, Array]:
        return project(depth * rotated_rays + t, K_src)

    uv, z = jax.vmap(project_one_plane)(jnp.asarray(depths, dtype))  # (D, H, W, 2), (D, H, W)
    in_front = z > _MIN_Z
    # Points behind the camera sample far outside the image (zeros, zero gradient) rather than being masked
    # afterwards: that saves a pass over the (D, H, W, C) volume forwards and over its cotangent backwards.
    uv = jnp.where(in_front[..., None], uv, _OUTSIDE_UV)
    # All planes are sampled by one gather, so the backward pass is one pass over all of them rather than
    # the batched scatter (one output per plane, then summed) that a sampler under vmap would become.
    warped, inside = bilinear_sample(src, uv)
    return warped, inside & in_front


def soft_argmin(prob: Array, depths: Array, axis: int = -3) -> Array:
    """Expected depth `sum_i depths_i * prob_i` along `axis` (soft-argmin, Kendall et al. 2017).

    `prob (..., D, H, W)` for the default `axis=-3`; `depths (D,)`. Returns `prob` without that axis.
    """
    _check_shape("depths", depths, (None,))
    ndim = jnp.ndim(prob)
    if not -ndim <= axis < ndim:
        raise ValueError(f"axis {axis} is out of range for prob of shape {tuple(jnp.shape(prob))}")
    axis %= ndim
    if prob.shape[axis] != depths.shape[0]:
        raise ValueError(
            f"prob has {prob.shape[axis]} planes along axis {axis} (shape {tuple(prob.shape)}) "
            f"but depths has {depths.shape[0]}"
        )
    shape = [1] * ndim
    shape[axis] = depths.shape[0]
    return jnp.sum(prob * depths.reshape(shape).astype(prob.dtype), axis=axis)


def variance_cost(ref_feat: Array, warped_feats: Array) -> Array:
    """MVSNet's variance cost volume over the reference and `V` warped source views.

    `ref_feat (H, W, C)` (broadcast over the planes) and `warped_feats (V, D, H, W, C)` ->
    `(D, H, W, C)`: `mean_v(f_v^2) - mean_v(f_v)^2` over the `V + 1` views.
    """
    _check_shape("ref_feat", ref_feat, (None, None, None))
    _check_shape("warped_feats", warped_feats, (None, None, *ref_feat.shape))
    n = warped_feats.shape[0] + 1
    total = ref_feat[None] + jnp.sum(warped_feats, axis=0)
    total_sq = jnp.square(ref_feat)[None] + jnp.sum(jnp.square(warped_feats), axis=0)
    mean = total / n
    return total_sq / n - jnp.square(mean)


def depth_to_normals(depth: Array, K: Array) -> Array:
    """Unit surface normals of a z-depth map from neighbour differences of its back-projected points.

    `depth (H, W)` metres (`<= 0` is invalid), `K (3, 3)` -> `(H, W, 3)` float32 normals in the camera frame,
    oriented towards the camera (a fronto-parallel plane gives `(0, 0, -1)`). The normal at a pixel is
    `normalize(cross(P[v+1] - P[v-1], P[u+1] - P[u-1]))` (central differences); it is zero where the pixel or
    one of its four neighbours has invalid depth, on the one-pixel image border, and where the differences
    are degenerate. The normalisation is safe to differentiate everywhere.
    """
    points = backproject(depth, K)
    du = jnp.zeros_like(points).at[:, 1:-1].set(points[:, 2:] - points[:, :-2])
    dv = jnp.zeros_like(points).at[1:-1, :].set(points[2:, :] - points[:-2, :])
    normal = jnp.cross(dv, du)
    valid = jnp.asarray(depth) > 0
    neighbours_valid = (
        jnp.zeros_like(valid)
        .at[1:-1, 1:-1]
        .set(valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1])
    )
    norm_sq = jnp.sum(jnp.square(normal), axis=-1)
    ok = neighbours_valid & (norm_sq > 1e-20)
    inv_norm = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, norm_sq, 1.0)), 0.0)
    return normal * inv_norm[..., None]
