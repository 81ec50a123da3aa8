"""Relative pose of two RGB-D frames with OpenCV: T_src_ref (X_src = T @ X_ref, metres).

SIFT features matched with Lowe's ratio test; each reference keypoint gets a 3D point from the reference
raw depth (bilinear where its four neighbours agree, so points lie on the surface at sub-pixel keypoint
positions), away from the transparent mask (raw depth is wrong there: that is what the network completes);
PnP with RANSAC against the source keypoints, then rounds of Levenberg-Marquardt refinement, each
re-selecting the inliers: reprojection error under 2 px and, where the source frame has raw depth, the
point's depth predicted in the source camera within 5% of it.
numpy + cv2 only.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import threading

import cv2
import numpy as np

MIN_INLIERS = 30
RATIO = 0.75  # Lowe's ratio test
REPROJECTION_PX = 2.0  # RANSAC inlier threshold in source pixels
MASK_MARGIN_PX = 3  # keypoints this close to the transparent mask are not used (mixed-depth edges)
DEPTH_AGREEMENT = 0.05  # relative: an inlier's depth predicted in the source camera vs the source's raw depth
REFINE_ROUNDS = 3
# Features are found on images whose longer side is at most this (keypoints mapped back to full
# resolution), the MAX_FEATURES strongest of each: the whole estimate on two textured 1280x720 frames took
# 5.9-6.5 s at full resolution with every feature (5,300 per image), 1.4-1.6 s so (the 2-core CPU at a
# load average of 7; the translation 0.04 mm further off, of 20 mm).
FEATURE_MAX_SIDE = 640
MAX_FEATURES = 2000
# A source depth this many times the depth the RANSAC pose predicts (or its inverse) is in other units.
UNITS_RATIO = 1.25


class PoseEstimationError(ValueError):
    """Too few matches or inliers to trust a relative pose; the message names the frames and the count."""


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """T_src_ref (4, 4) float64; matches: ratio-test matches with a reference 3D point; inliers: RANSAC
    inliers; reprojection_px: RMS reprojection error of the inliers after refinement; depth_residual_m:
    median |z predicted - source raw depth| over the inliers with source depth (None without source depth)."""

    T_src_ref: np.ndarray
    matches: int
    inliers: int
    reprojection_px: float
    depth_residual_m: float | None

    def summary(self) -> dict:
        return {
            "matches": self.matches,
            "inliers": self.inliers,
            "reprojection_px": self.reprojection_px,
            "depth_residual_m": self.depth_residual_m,
        }


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY)


_FEATURES: collections.OrderedDict[bytes, tuple[np.ndarray, np.ndarray | None]] = collections.OrderedDict()
_FEATURES_KEPT = 4  # a frame sequence: frame k's source is frame k + gap's reference
_FEATURES_LOCK = threading.Lock()


def _features(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The MAX_FEATURES strongest SIFT keypoints (N, 2) at full-resolution pixel coordinates (pixel
    centres at integers) and their descriptors, found at most FEATURE_MAX_SIDE px on the longer side.
    The last few images' are kept, by content: along a sequence every image is a source and then a
    reference (SIFT is a quarter of a frame's time at 1280x720)."""
    rgb = np.ascontiguousarray(rgb)
    h = hashlib.blake2b(repr((rgb.shape, rgb.dtype.str)).encode(), digest_size=16)
    h.update(rgb.data)
    key = h.digest()
    with _FEATURES_LOCK:
        if key in _FEATURES:
            _FEATURES.move_to_end(key)
            return _FEATURES[key]
    found = _find_features(rgb)
    with _FEATURES_LOCK:
        _FEATURES[key] = found
        while len(_FEATURES) > _FEATURES_KEPT:
            _FEATURES.popitem(last=False)
    return found


def _find_features(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    gray = _gray(rgb)
    s = min(1.0, FEATURE_MAX_SIDE / max(gray.shape))
    if s < 1.0:
        size = (max(1, round(gray.shape[1] * s)), max(1, round(gray.shape[0] * s)))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    kp, des = cv2.SIFT_create(nfeatures=MAX_FEATURES).detectAndCompute(gray, None)
    scale = np.array([rgb.shape[1] / gray.shape[1], rgb.shape[0] / gray.shape[0]])
    uv = (np.array([k.pt for k in kp], np.float64).reshape(-1, 2) + 0.5) * scale - 0.5
    return uv, des


def sample_depth(depth: np.ndarray, uv: np.ndarray, max_rel_step: float = 0.05) -> np.ndarray:
    """Depth (H, W) at sub-pixel points uv (N, 2) (pixel centres at integers): bilinear where the four
    neighbours are valid and within `max_rel_step` of each other, else 0 (a hole or a depth edge)."""
    h, w = depth.shape
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    d = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], axis=1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    ok = inside & (d.min(axis=1) > 0) & (d.max(axis=1) <= d.min(axis=1) * (1 + max_rel_step))
    return np.where(ok, (d * wts).sum(axis=1), 0.0)


def backproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels uv (N, 2) at depths z (N,) -> camera points (N, 3): X = z * K^-1 [u, v, 1]."""
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T
    return rays * z[:, None]


def estimate_pose(
    rgb_ref: np.ndarray,
    depth_ref: np.ndarray,
    K_ref: np.ndarray,
    rgb_src: np.ndarray,
    K_src: np.ndarray,
    *,
    exclude: np.ndarray | None = None,
    depth_src: np.ndarray | None = None,
    min_inliers: int = MIN_INLIERS,
    name: str = "source view",
) -> PoseEstimate:
    """T_src_ref of two RGB-D frames.

    rgb_ref, rgb_src: uint8 (H, W, 3) RGB (sizes may differ); depth_ref, depth_src: float (H, W) metres
    (0 = no measurement); K_ref, K_src (3, 3) at each image's size; exclude: bool (H, W) of the reference,
    pixels whose raw depth must not be used (the transparent mask). Raises PoseEstimationError naming
    `name` and the count when fewer than `min_inliers` survive.
    """
    K_ref = np.asarray(K_ref, np.float64)
    K_src = np.asarray(K_src, np.float64)
    min_inliers = max(min_inliers, 6)  # the least PnP with RANSAC and its refinement work with
    kp_r, des_r = _features(rgb_ref)
    kp_s, des_s = _features(rgb_src)
    if des_r is None or des_s is None or len(kp_r) < 2 or len(kp_s) < 2:
        raise PoseEstimationError(
            f"{name}: too few features to estimate the pose ({len(kp_r)} in the reference, {len(kp_s)} in "
            f"the source image; at least {min_inliers} matches are needed): give the pose with --pose"
        )
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_r, des_s, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    uv_r = kp_r[[m.queryIdx for m in good]].reshape(-1, 2)
    uv_s = kp_s[[m.trainIdx for m in good]].reshape(-1, 2)
    z = sample_depth(np.asarray(depth_ref, np.float64), uv_r)
    if exclude is not None and exclude.any():
        near = cv2.dilate(exclude.astype(np.uint8), np.ones((2 * MASK_MARGIN_PX + 1,) * 2, np.uint8)) > 0
        px = np.clip(np.round(uv_r).astype(int), 0, [exclude.shape[1] - 1, exclude.shape[0] - 1])
        z = np.where(near[px[:, 1], px[:, 0]], 0.0, z)
    keep = z > 0
    obj, img = backproject(uv_r[keep], z[keep], K_ref), uv_s[keep]
    n = len(obj)
    if n < min_inliers:
        raise PoseEstimationError(
            f"{name}: only {n} feature matches have reference raw depth outside the mask (need at least "
            f"{min_inliers}); the frames overlap too little or lack texture: give the pose with --pose"
        )
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj,
        img,
        K_src,
        None,
        iterationsCount=2000,
        reprojectionError=REPROJECTION_PX,
        confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP,
    )
    count = 0 if inl is None else len(inl)
    z_src = sample_depth(np.asarray(depth_src, np.float64), img) if depth_src is not None else None
    units = ""
    if ok and count >= 6:  # refine whenever RANSAC found a pose; the count is checked after
        keep = np.zeros(n, bool)
        keep[inl[:, 0]] = True
        # RANSAC can settle on a compromise pose that takes in part of a wrongly measured region; the
        # source depth exposes those points (their depth in the source camera disagrees), and the refined
        # pose then re-selects the inliers by reprojection.
        for _ in range(REFINE_ROUNDS):
            if keep.sum() < 6:  # too few left to refine on (the count is refused below)
                break
            rvec, tvec = cv2.solvePnPRefineLM(obj[keep], img[keep], K_src, None, rvec, tvec)
            R, _ = cv2.Rodrigues(rvec)
            proj = (obj @ R.T + tvec[:, 0]) @ K_src.T
            err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - img, axis=1)
            keep = err < REPROJECTION_PX
            if z_src is not None:
                units = units or _units_hint(proj[keep, 2], z_src[keep])
                keep &= (z_src == 0) | (np.abs(proj[:, 2] - z_src) < DEPTH_AGREEMENT * z_src)
        count = int(keep.sum())
    if not ok or count < min_inliers:
        raise PoseEstimationError(
            f"{name}: only {count} PnP inliers of {n} matches (need at least {min_inliers}); the pose cannot "
            f"be trusted: {units or 'give it with --pose, or use frames closer together'}"
        )
    rvec, tvec = cv2.solvePnPRefineLM(obj[keep], img[keep], K_src, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, tvec[:, 0]
    cam = obj[keep] @ R.T + tvec[:, 0]
    proj = cam @ K_src.T
    rms = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:] - img[keep]) ** 2, axis=1))))
    residual = None
    if z_src is not None and (z_src[keep] > 0).any():
        has = z_src[keep] > 0
        residual = float(np.median(np.abs(cam[has, 2] - z_src[keep][has])))
    return PoseEstimate(T, n, count, rms, residual)


def _units_hint(z_pred: np.ndarray, z_src: np.ndarray) -> str:
    """What to say when the source's raw depth is UNITS_RATIO or more times the depth the pose predicts
    at the matches that reproject well (median over those with source depth), else ""."""
    has = z_src > 0
    if has.sum() < 6:
        return ""
    ratio = float(np.median(z_src[has] / z_pred[has]))
    if 1 / UNITS_RATIO < ratio < UNITS_RATIO:
        return ""
    return (
        f"the source depth is {ratio:.3g} times the depth the matches put there, so it is likely in other "
        "units than the reference depth: set --source-depth-scale (units per metre of --source-depth)"
    )


def sweep_fit(
    rgb_ref: np.ndarray,
    K_ref: np.ndarray,
    rgb_src: np.ndarray,
    K_src: np.ndarray,
    poses: list[np.ndarray],
    depth_range: tuple[float, float],
    planes: int = 32,
    window: int = 5,
) -> list[float]:
    """How well each pose in `poses` (T_src_ref) explains the source image by a plane sweep: the source's
    grey image warped onto the reference through `planes` fronto-parallel planes (uniform in inverse depth
    over depth_range), absolute differences averaged over `window` x `window` px, the best plane per pixel,
    then the mean over the pixels every pose sees in the source. Lower is better (0 = exact). rgb float in
    [0, 1] or uint8, (H, W, 3) each at its K's size."""
    gray_r, gray_s = (np.asarray(x, np.float32).mean(axis=-1) for x in (rgb_ref, rgb_src))
    h, w = gray_r.shape
    K_ref, K_src = np.asarray(K_ref, np.float64), np.asarray(K_src, np.float64)
    K_inv, n = np.linalg.inv(K_ref), np.array([[0.0, 0.0, 1.0]])
    inv_depths = np.linspace(1.0 / depth_range[1], 1.0 / depth_range[0], planes)
    best = []
    for T in poses:
        R, t = T[:3, :3], T[:3, 3:]
        cost = np.full((h, w), np.inf, np.float32)
        for inv_d in inv_depths:  # reference pixel -> source pixel through the plane z = d
            H = K_src @ (R + t @ n * inv_d) @ K_inv
            flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            warped = cv2.warpPerspective(gray_s, H, (w, h), flags=flags, borderValue=np.nan)
            c = cv2.blur(np.abs(warped - gray_r), (window, window))
            cost = np.fmin(cost, c)  # NaN (outside the source) loses to any value
        best.append(cost)
    seen = np.all([np.isfinite(c) for c in best], axis=0)
    return [float(c[seen].mean()) if seen.any() else float("nan") for c in best]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of a rotation matrix (3, 3)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


__all__ = [
    "MIN_INLIERS",
    "PoseEstimate",
    "PoseEstimationError",
    "backproject",
    "estimate_pose",
    "rotation_angle_deg",
    "sample_depth",
    "sweep_fit",
]
