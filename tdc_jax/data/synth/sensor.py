"""A simulated active-stereo depth camera (RealSense-like) that fails on glass, fitted to measured
RealSense D435 statistics (1280x720, glass bottles on tabletops; ranges per frame):

- inside the transparent mask: holes 22-75%, see-through (raw behind the surface by > 1 cm) 15-47% with
  a median 2.4-5.7 cm behind, correct (within 1 cm) 5-37%, in front <= 1%;
- outside it: holes 2-27%; in a 7-pixel ring (at 1280 wide) around the objects 4-20%.

How each is made (all drawn from `rng`, so a view's raw depth is a function of its seed):
- glass, per object: a smooth random field splits its pixels into holes, see-through and correct returns
  in drawn proportions; see-through depth is the surface plus a few centimetres (the IR pattern matched
  on the far wall and through it), never past the background behind;
- the stereo shadow: a pixel the second imager (to the right) cannot see past a nearer opaque object is
  lost, a band on the left of near objects as wide as their disparity step (glass lets the pattern
  through; before render version 5 it cast the shadow too);
- edge dropout at depth discontinuities and at grazing surfaces; dropout on dark and metal surfaces;
  low-frequency blotches of lost depth; speckle;
- noise growing with z^2, spatially correlated over a pixel or two; the PNG unit's quantisation is the
  writer's rounding.
"""

from __future__ import annotations

import cv2
import numpy as np

# The measured ranges (fractions; metres for the median see-through offset), for stats and tests.
MEASURED = {
    "mask_hole": (0.22, 0.75),
    "mask_see_through": (0.15, 0.47),
    "mask_see_through_median_m": (0.024, 0.057),
    "mask_correct": (0.05, 0.37),
    "mask_front": (0.0, 0.01),
    "outside_hole": (0.02, 0.27),
    "ring_hole": (0.04, 0.20),
    "mask_cover": (0.03, 0.13),
}
STEREO_BASELINE_M = 0.05  # D435's depth imagers (50 mm); the shadow band scales with it
# What differs by render version (`render.RENDER_VERSION`); dropout ranges are (low, high) of a per-view
# uniform draw. Version 4 (the first pretrained network's training set) let glass cast the stereo shadow
# like an opaque object: the ring around the objects lost 19.8% of its pixels on average over that set's
# 3,000 views, at the top of the measured 4-20% (the shadow alone covered 12-23% of the ring). The
# projector's pattern and the second imager see through glass, so from version 5 only opaque surfaces
# cast it. Only the versions this code renders are kept; 7 changed the scenes and 8 the colour, not the
# sensor.
_V6_SENSOR = {"edge_dropout": (0.05, 0.35), "near_glass_dropout": (0.0, 0.05), "glass_casts_shadow": False}
SENSOR_PARAMS = {6: _V6_SENSOR, 7: _V6_SENSOR, 8: _V6_SENSOR}


def smooth_field(shape: tuple[int, int], cells: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth random field (H, W) float32 in [0, 1] with about `cells` blobs across the image."""
    h, w = shape
    ch, cw = max(2, round(cells * h / max(h, w))), max(2, round(cells * w / max(h, w)))
    return cv2.resize(rng.random((ch, cw)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC).clip(
        0, 1
    )


def _split_by_rank(field: np.ndarray, region: np.ndarray, fractions: tuple[float, ...]) -> list[np.ndarray]:
    """Masks of `region` whose `field` ranks fall in consecutive `fractions` of it (lowest first)."""
    vals = field[region]
    if vals.size == 0:
        return [np.zeros_like(region) for _ in fractions]
    cuts = np.quantile(vals, np.clip(np.cumsum((0.0, *fractions)), 0.0, 1.0))
    return [region & (field >= lo) & (field < hi) for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]


def stereo_shadow(z: np.ndarray, fx: float, baseline: float = STEREO_BASELINE_M) -> np.ndarray:
    """(H, W) bool: pixels the right imager cannot see, left of nearer surfaces.

    With disparity d = fx b / z, pixel x is hidden when some x' in (x, x + max step] has d(x') - d(x) >
    x' - x (the nearer surface covers x's ray in the right image)."""
    d = np.where(z > 0, fx * baseline / np.maximum(z, 1e-6), 0.0)
    hidden = np.zeros(z.shape, bool)
    step = int(np.ceil(d.max() - d[z > 0].min())) if (z > 0).any() else 0
    for s in range(1, min(step, z.shape[1] - 1) + 1):
        hidden[:, :-s] |= d[:, s:] - d[:, :-s] > s
    return hidden & (z > 0)


def depth_edges(z: np.ndarray, rel_step: float = 0.03) -> np.ndarray:
    """(H, W) bool: pixels next to a depth step larger than `rel_step` of their depth, or next to a miss."""
    zp = np.pad(z, 1, mode="edge")
    nb = np.stack([zp[:-2, 1:-1], zp[2:, 1:-1], zp[1:-1, :-2], zp[1:-1, 2:]])
    return (np.abs(nb - z).max(axis=0) > rel_step * np.maximum(z, 1e-3)) & (z > 0)


def simulate_sensor(
    z_gt: np.ndarray,
    z_bg: np.ndarray,
    obj: np.ndarray,
    glass_ids: np.ndarray,
    lossy_ids: np.ndarray,
    luminance: np.ndarray,
    normals: np.ndarray,
    fx: float,
    rng: np.random.Generator,
    version: int = max(SENSOR_PARAMS),
) -> np.ndarray:
    """Raw depth (H, W) metres, 0 where the sensor returns nothing.

    z_gt: rendered z-depth with the glass; z_bg: with the glass removed (what the pattern meets through
    it); obj: object index hit per pixel (-1 for the surroundings); glass_ids / lossy_ids: indices of
    glass objects and of opaque ones whose surface loses depth (metal, black glossy plastic); luminance:
    the rendered RGB's luminance (H, W) in [0, 1] (a stand-in for IR
    albedo); normals: camera-frame unit normals (H, W, 3); fx: focal length in pixels; version: the
    render version whose SENSOR_PARAMS apply.
    """
    params = SENSOR_PARAMS[version]
    h, w = z_gt.shape
    scale = w / 1280.0  # the statistics were measured at 1280 wide: pixel widths scale with the image
    glass = np.isin(obj, glass_ids) & (z_gt > 0)
    raw = np.where(glass, 0.0, z_gt)

    # Glass, object by object: correct returns, see-through, holes.
    for k in np.unique(obj[glass]):
        region = glass & (obj == k)
        correct_f, through_f = rng.uniform(0.04, 0.34), rng.uniform(0.17, 0.47)
        correct, through = _split_by_rank(
            smooth_field((h, w), rng.uniform(12, 40), rng), region, (correct_f, through_f)
        )
        raw[correct] = z_gt[correct]
        offset = rng.uniform(0.02, 0.065) * (0.5 + smooth_field((h, w), 20, rng))
        behind = np.minimum(z_gt + offset, np.where(z_bg > 0, z_bg, np.inf))
        raw[through] = np.where(np.isfinite(behind[through]), behind[through], 0.0)

    # Outside the glass: the stereo shadow, edges and grazing angles, dark and metal surfaces, blotches.
    shadowing = np.where(glass, z_gt, raw) if params["glass_casts_shadow"] else z_bg
    lost = stereo_shadow(shadowing, fx * 0.75)  # the IR imagers' wider field: shorter fx
    edges = depth_edges(z_gt) & (rng.random((h, w)) < rng.uniform(*params["edge_dropout"]))
    k = max(1, round(3 * scale)) | 1
    lost |= cv2.dilate(edges.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    facing = np.abs(normals[..., 2])
    lost |= (facing < 0.15) & (rng.random((h, w)) < 0.6)
    dark = luminance < rng.uniform(0.02, 0.1)
    lost |= dark & (smooth_field((h, w), 30, rng) < 0.5)
    lossy = np.isin(obj, lossy_ids)
    lost |= lossy & (smooth_field((h, w), 25, rng) < rng.uniform(0.2, 0.6))
    lost |= smooth_field((h, w), rng.uniform(4, 16), rng) < rng.uniform(0.0, 0.12)
    near = cv2.dilate(glass.astype(np.uint8), np.ones((k + 2, k + 2), np.uint8)) > 0
    lost |= near & ~glass & (rng.random((h, w)) < rng.uniform(*params["near_glass_dropout"]))
    lost |= rng.random((h, w)) < 0.003
    raw[lost & ~glass] = 0.0

    # Noise sigma = c z^2 (1-3 mm at 1 m), correlated over a pixel or two; out-of-range returns drop.
    white = cv2.GaussianBlur(
        rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), max(0.6, 1.5 * scale * 4)
    )
    white /= max(float(white.std()), 1e-6)
    raw = np.where(raw > 0, raw + white * rng.uniform(0.001, 0.003) * raw**2, 0.0)
    raw[(raw < 0.2) | (raw > 4.0)] = 0.0
    return raw
