"""Random tabletop scenes, camera rigs and viewpoints, as plain data.

A scene: 1-8 glass objects (standing, lying, touching, occluding each other; bottles and jars with labels
and caps) and 0-7 opaque objects (books, phones, mugs, cans, bottles, boxes; many black, glossy or metal)
on a table textured with a photograph or a procedural pattern; in some scenes a wall behind or a second
surface (a shelf-like block); light from a photographed HDR environment (70%) or a constant term, plus
1-3 rectangular area lights of random size, colour temperature and intensity.

A rig (drawn per scene): camera 1 and camera 2 with intrinsics drawn around a RealSense D435's, an
L515's or (at 4:3) a Kinect v1's, or (at 16:9) a generic camera's; camera 2 5-25 cm beside camera 1,
converging. A viewpoint as people hold a camera: half of them close (0.28-0.6 m, one object filling up to
half of the view), the rest 0.6-1.35 m; looking down 20-90 degrees, rolled up to 10 degrees.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from tdc_jax.data.synth import assets, objects

# Focal length / image width of each camera model at each aspect, from their published calibrations:
# D435 colour 927 px at 1280x720 (its 640x480 mode: 615 px), L515 colour 902 px at 1280x720 (4:3: 600 px
# at 640); "generic" is a Kinect v1 at 4:3 (525 px at 640x480) and a wider camera at 16:9, drawn +-8%.
CAMERA_MODELS = {
    "D435": {"16:9": 927.17 / 1280, "4:3": 615.0 / 640},
    "L515": {"16:9": 902.40 / 1280, "4:3": 600.0 / 640},
    "generic": {"16:9": 0.7, "4:3": 525.0 / 640},
}
ASPECTS = {"4:3": 3 / 4, "16:9": 9 / 16}


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world (4, 4) in the OpenCV convention (x right, y down, z forward) looking at target."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight along `up`
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def image_shape(width: int, aspect: str) -> tuple[int, int]:
    """(W, H) of an image `width` wide at `aspect` ("4:3" or "16:9"), H even."""
    return width, 2 * round(width * ASPECTS[aspect] / 2)


def intrinsics(model: str, aspect: str, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """K (3, 3) at `size` drawn around `model`'s calibration: focal length within 4%, principal point
    within 2% of the size around the centre; square pixels (Mitsuba's pinhole has one focal length)."""
    w, h = size
    f = CAMERA_MODELS[model][aspect] * w * rng.uniform(0.96, 1.04)
    if model == "generic":
        f *= rng.uniform(0.92, 1.08)
    cx, cy = (w - 1) / 2 + rng.uniform(-0.02, 0.02) * w, (h - 1) / 2 + rng.uniform(-0.02, 0.02) * h
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def sample_rig(width: int, aspects: tuple[str, ...], rng: np.random.Generator) -> dict[str, Any]:
    """A two-camera rig: image size, models, K1, K2 and T_21 (X_cam2 = T_21 @ X_cam1).

    Camera 2 sits 5-25 cm to the right or left of camera 1 (up to 3 cm off in height and depth) and turns
    to look at a point 0.5-1.0 m in front of camera 1, with a small roll."""
    aspect = str(aspects[int(rng.integers(len(aspects)))])
    size = image_shape(width, aspect)
    models = [str(rng.choice(tuple(CAMERA_MODELS))) for _ in range(2)]
    K1, K2 = (intrinsics(m, aspect, size, rng) for m in models)
    side = 1.0 if rng.random() < 0.7 else -1.0
    centre2 = np.array([side * rng.uniform(0.05, 0.25), rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)])
    C21 = look_at(centre2, np.array([0.0, 0.0, rng.uniform(0.5, 1.0)]), up=(0.0, -1.0, 0.0))
    C21[:3, :3] = C21[:3, :3] @ rot_z(rng.uniform(-0.05, 0.05))
    return {
        "aspect": aspect,
        "size": list(size),
        "models": models,
        "K1": K1,
        "K2": K2,
        "T21": np.linalg.inv(C21),
    }


# ----------------------------------------------------------------------------------------------- textures
def _noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    return cv2.resize(
        rng.random((cells, cells)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC
    )


def photo_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A random crop of a shipped photograph (`assets.PHOTOS`), at a random scale, mirrored or turned,
    tinted, sometimes grey: (size, size, 3) float32 linear reflectance in [0, 0.95]."""
    img = assets.photo(str(rng.choice(assets.PHOTOS)))
    h, w = img.shape[:2]
    side = int(rng.uniform(0.35, 1.0) * min(h, w))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = cv2.resize(img[y : y + side, x : x + side], (size, size), interpolation=cv2.INTER_AREA)
    crop = np.rot90(crop, int(rng.integers(4)))[:, :: 1 if rng.random() < 0.5 else -1]
    if rng.random() < 0.2:
        crop = np.repeat(crop.mean(-1, keepdims=True), 3, axis=-1)
    tint = rng.uniform(0.7, 1.0, 3) * rng.uniform(0.75, 1.2)
    return np.clip(crop * tint, 0.0, 0.95).astype(np.float32)


def texture(rng: np.random.Generator, size: int = 256, photo: float = 0.0) -> np.ndarray:
    """A random surface texture (size, size, 3) float32 in [0, 1]: with probability `photo` a photograph
    (`photo_texture`); else, in random colours, multi-scale noise, stripes, checks, a cloth-like weave,
    wood-like grain, or a plain surface with faint noise."""
    if rng.random() < photo:
        return photo_texture(rng, size)
    c0, c1 = rng.uniform(0.03, 0.9, 3), rng.uniform(0.03, 0.9, 3)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    style = str(rng.choice(("noise", "stripes", "checks", "weave", "wood", "plain")))
    if style == "noise":  # fractal: octaves of halving amplitude
        t = sum(0.5**k * _noise(rng, size, 4 * 2**k) for k in range(5)) / 1.94
    elif style == "stripes":
        f, a = rng.uniform(3, 20), rng.uniform(0, math.pi)
        t = 0.5 + 0.5 * np.sign(np.sin(2 * math.pi * f * (xx * math.cos(a) + yy * math.sin(a))))
    elif style == "checks":
        n = int(rng.integers(3, 16))
        t = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
    elif style == "weave":
        n = rng.uniform(20, 60)
        warp = 0.5 + 0.5 * np.sin(2 * math.pi * n * xx)
        weft = 0.5 + 0.5 * np.sin(2 * math.pi * n * yy)
        over = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
        t = over * warp + (1 - over) * weft
    elif style == "wood":
        rings = rng.uniform(8, 25)
        wobble = 0.15 * _noise(rng, size, 6)
        t = 0.5 + 0.5 * np.sin(2 * math.pi * rings * (yy + wobble + 0.03 * _noise(rng, size, 32)))
        t = t**2
    else:
        c1, t = c0, np.zeros((size, size), np.float32)
    t = np.clip(t + rng.normal(0, rng.uniform(0.01, 0.06), t.shape), 0, 1)[..., None]
    return (c0 * (1 - t) + c1 * t).astype(np.float32)


def blackbody_rgb(kelvin: float) -> list[float]:
    """Approximate linear RGB of a black body at `kelvin` (2700-6500 K), normalised to max 1."""
    t = kelvin / 100.0
    r = 1.0 if t <= 66 else 1.29 * (t - 60) ** -0.1332
    g = 0.39 * math.log(t) - 0.631 if t <= 66 else 1.13 * (t - 60) ** -0.0755
    b = 1.0 if t >= 66 else (0.543 * math.log(t - 10) - 1.196 if t > 19 else 0.0)
    rgb = np.clip([r, g, b], 0.0, None) ** 2.2  # sRGB-ish -> linear
    return (rgb / rgb.max()).tolist()


# -------------------------------------------------------------------------------------------------- scenes
def _place(objs: list[dict[str, Any]], rng: np.random.Generator) -> None:
    """Positions and yaws on the table, clustered; objects may touch (gap 0) but do not intersect."""
    placed: list[tuple[float, float, float]] = []
    spread = rng.uniform(0.12, 0.3)
    for o in objs:
        fp = objects.footprint(o)
        for _ in range(200):
            x, y = rng.uniform(-spread, spread, 2)
            gap = 0.0 if rng.random() < 0.3 else rng.uniform(0.002, 0.05)
            if all(math.hypot(x - px, y - py) >= fp + pr + gap for px, py, pr in placed):
                break
        else:
            x, y = rng.uniform(-0.5, 0.5, 2)  # crowded: put it further out rather than intersect
        placed.append((float(x), float(y), fp))
        o["x"], o["y"], o["yaw"] = float(x), float(y), float(rng.uniform(0, 2 * math.pi))


def sample_scene(rng: np.random.Generator, wall_behind_objects: bool = True) -> dict[str, Any]:
    """A random scene description (plain data: JSON-able apart from the texture arrays). A wall stands
    behind every object (`wall_behind_objects`; render version 6 let it cut through crowded ones)."""
    n_glass = int(rng.choice(np.arange(1, 9), p=[0.08, 0.14, 0.18, 0.18, 0.15, 0.11, 0.09, 0.07]))
    glass = [
        objects.sample_glass(str(rng.choice(objects.GLASS_KINDS, p=objects.GLASS_WEIGHTS)), rng)
        for _ in range(n_glass)
    ]
    opaque = [objects.sample_opaque(rng) for _ in range(int(rng.integers(0, 8)))]
    objs = glass + opaque
    _place(objs, rng)
    for i, g in enumerate(glass):  # labels and caps go where their bottle stands
        objs += [a | {k: g[k] for k in ("x", "y", "yaw")} for a in objects.sample_attachments(g, i, rng)]
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        az, r = rng.uniform(0, 2 * math.pi), rng.uniform(0.0, 1.2)
        lights.append(
            {
                # Above the highest camera (1.6 m): a light between the camera and the table would hide it.
                "position": [r * math.cos(az), r * math.sin(az), float(rng.uniform(1.8, 2.8))],
                "size": [float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.1, 1.0))],
                "yaw": float(rng.uniform(0, math.pi)),
                "color": blackbody_rgb(float(rng.uniform(2700, 6500))),
                "intensity": float(rng.uniform(2.0, 14.0)),
            }
        )
    wall = None
    if rng.random() < 0.45:
        wall = {"distance": float(rng.uniform(0.3, 1.0)), "yaw": float(rng.uniform(0, 2 * math.pi))}
        if wall_behind_objects:  # _place's crowded fallback reaches 0.5 m: 7 of seed 0's 137 walls cut one
            normal = rot_z(wall["yaw"])[:2, 1]
            placed = glass + opaque  # not the labels and caps, which sit on their bottles
            reach = max(float(np.dot([o["x"], o["y"]], normal)) + objects.footprint(o) for o in placed)
            wall["distance"] = max(wall["distance"], reach + 0.01)
    shelf = None
    if rng.random() < 0.2:
        shelf = {
            "x": float(rng.uniform(-0.5, 0.5)),
            "y": float(rng.uniform(0.35, 0.6)) * (1 if rng.random() < 0.5 else -1),
            "size": [
                float(rng.uniform(0.15, 0.5)),
                float(rng.uniform(0.1, 0.3)),
                float(rng.uniform(0.03, 0.25)),
            ],
            "yaw": float(rng.uniform(0, math.pi)),
        }
    hdri = None
    if rng.random() < 0.7:
        hdri = {
            "name": str(rng.choice(assets.HDRIS)),
            "yaw": float(rng.uniform(0, 2 * math.pi)),
            "mean_radiance": float(rng.uniform(0.1, 0.8)),
        }
    return {
        "objects": objs,
        "table_texture": texture(rng, photo=0.5),
        "wall_texture": texture(rng, photo=0.6),
        "floor_texture": texture(rng, photo=0.5),
        "shelf_texture": texture(rng, photo=0.5),
        "hdri": hdri,
        "table_uv_scale": float(rng.uniform(1.0, 6.0)),
        "table_half_size": [float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.4, 0.8))],
        "table_height": float(rng.uniform(0.6, 0.9)),
        "ambient": [float(a) for a in rng.uniform(0.05, 0.5) * rng.uniform(0.85, 1.0, 3)],
        "lights": lights,
        "wall": wall,
        "shelf": shelf,
    }


# Render version 6 drew poses without this: 77 of seed 0's 3,000 views had an eye behind the wall and saw
# only its back (6 from 1-15 cm, where the simulated sensor measures nothing).
EYE_CLEARANCE_M = 0.05  # from the wall's plane and the shelf block


def _eye_is_clear(eye: np.ndarray, scene: dict[str, Any], clearance: float) -> bool:
    """Whether the eye is `clearance` in front of the wall (if any) and outside the shelf block (if any)
    grown by `clearance`."""
    if (w := scene["wall"]) is not None and float(eye @ rot_z(w["yaw"])[:, 1]) > w["distance"] - clearance:
        return False
    if (s := scene["shelf"]) is None:
        return True
    local = rot_z(s["yaw"]).T @ (eye - np.array([s["x"], s["y"], s["size"][2] / 2]))
    return bool(np.any(np.abs(local) > np.array(s["size"]) / 2 + clearance))


def sample_perspective(
    rng: np.random.Generator,
    scene: dict[str, Any],
    camera2_in_camera1: np.ndarray | None = None,
    clearance: float | None = None,
) -> np.ndarray:
    """Camera-1-to-world (4, 4), looking down 20-90 degrees, rolled by up to 10 degrees. Half the views
    are close-ups, 0.28-0.6 m from one glass object (at least twice its height away, so it fills up to
    about half of the view); the others 0.6-1.35 m from a point of the object cluster.

    With `clearance` (metres; render version 7), a pose is drawn again until camera 1's eye, and camera
    2's at `camera2_in_camera1` (4, 4) if given, are `clearance` in front of the wall and outside the shelf
    block grown by it; a pose clear on its first draw is the one version 6 (no clearance) drew."""
    rig = [np.eye(4)] + ([camera2_in_camera1] if camera2_in_camera1 is not None else [])
    for _ in range(1000):
        C = _draw_perspective(rng, scene)
        if clearance is None or all(_eye_is_clear((C @ T)[:3, 3], scene, clearance) for T in rig):
            return C
    raise RuntimeError("no viewpoint clear of the wall and shelf in 1000 draws")  # seed 0 needed at most 6


def _draw_perspective(rng: np.random.Generator, scene: dict[str, Any]) -> np.ndarray:
    """One draw of sample_perspective's pose, blocked or not."""
    glass = [o for o in scene["objects"] if o["glass"]] or scene["objects"]
    pick = glass[int(rng.integers(len(glass)))]
    centre = np.mean([[o["x"], o["y"]] for o in glass], axis=0)
    close = rng.random() < 0.5
    xy = centre + (1.0 if close else rng.uniform(0.0, 1.0)) * (np.array([pick["x"], pick["y"]]) - centre)
    target = np.array([*(xy + rng.uniform(-0.03, 0.03, 2)), rng.uniform(0.02, 0.1)])
    # Nearer than 0.28 m a D435 measures nothing; beyond 1.35 m the far objects leave the planes' 1.5 m.
    if close:
        near = min(max(0.28, 2.0 * pick["height"]), 0.55)
        dist = rng.uniform(near, 0.6)
    else:
        dist = rng.uniform(0.6, 1.35)
    az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(20, 90))
    eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    C = look_at(eye, target)
    C[:3, :3] = C[:3, :3] @ rot_z(math.radians(rng.uniform(-10, 10)))
    return C
