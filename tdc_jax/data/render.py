"""A physically rendered synthetic transparent-object dataset in the exact TransCG layout.

Each scene is a textured table-top with 1-6 glass objects (spheres, solid cylinders, cups, bottles, boxes;
dielectrics of random index of refraction), 0-3 opaque distractors and random lighting, seen from several
perspectives by a fixed two-camera rig like TransCG's (camera 1 "D435", camera 2 "L515": different
intrinsics, 10-25 cm baseline, converging rotation). Rendered with Mitsuba 3's CPU `scalar_rgb` variant:

- RGB: path tracing (dielectrics refract and reflect), `spp` samples per pixel, sRGB-encoded.
- Ground truth: one `aov` pass, one sample at each pixel centre: the hit position gives z-depth with the
  glass as a surface (we use positions, not `dd.y`, which Mitsuba measures from the near-clip plane),
  `shape_index` gives the transparent mask, shading normals give depth{c}-gt-sn.png.
- Raw depth, a simulated sensor: the same pass on the scene with the glass removed gives what a depth
  camera sees through glass; on each glass object the sensor either sees that background or nothing, with
  random dropout blobs on and near the glass, speckle dropout everywhere, depth-dependent Gaussian noise
  and the PNG unit's quantisation (D435 mm, L515 quarter mm). As in TransCG, depth{c}-gt.png is the
  rendered depth on the transparent mask and the raw depth elsewhere.

Everything is a function of `seed` (scene s uses generator seed (seed, s)); a render is resumable: a
perspective whose ten PNGs exist is not rendered again, and files are written atomically (temp + rename),
so an interrupted run leaves no half-written image. The root metadata.json, written last, is what makes
the folder a dataset `TransCG(root)` reads.
"""

from __future__ import annotations

import io as io_bytes
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tdc_jax.data import io
from tdc_jax.data.transcg import DEPTH_SCALE, EXTRINSIC_NAME, INTRINSICS_NAMES
from tdc_jax.files import write_bytes

PathLike = str | os.PathLike

RENDER_VERSION = 3  # bump when the scene generator changes: a resumed render must not mix versions
VIEW_FILES = ("rgb{c}.png", "depth{c}.png", "depth{c}-gt.png", "depth{c}-gt-mask.png", "depth{c}-gt-sn.png")
# TransCG's published calibration at 1280x720, the template of our rig.
_D435 = (927.17, 651.32, 349.62)
_L515 = (902.403, 650.961, 365.441)
_CV_TO_MI = np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV camera (x right, y down) -> Mitsuba (x left, y up)

_mi: Any = None


def _mitsuba():
    """Import Mitsuba once, in the CPU scalar variant (its LLVM variant crashed on the project machine)."""
    global _mi
    if _mi is None:
        import mitsuba

        mitsuba.set_variant("scalar_rgb")
        _mi = mitsuba
    return _mi


# ----------------------------------------------------------------------------------------------- geometry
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


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_rig(
    image_size: tuple[int, int], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fixed two-camera rig: (K1, K2, T_21) with X_cam2 = T_21 @ X_cam1.

    Intrinsics are TransCG's D435 / L515 calibration brought to (W, H) (square pixels: Mitsuba's pinhole has
    one focal length) with a few percent of random variation; camera 2 sits 10-25 cm to the right of camera 1
    and turns to look at a point 0.6-0.9 m in front of it, with a small roll.
    """
    w, h = image_size

    def intrinsics(f, cx, cy):
        f = f * w / 1280.0 * rng.uniform(0.97, 1.03)
        return np.array(
            [[f, 0.0, (cx + 0.5) * w / 1280.0 - 0.5], [0.0, f, (cy + 0.5) * h / 720.0 - 0.5], [0.0, 0.0, 1.0]]
        )

    K1, K2 = intrinsics(*_D435), intrinsics(*_L515)
    baseline = rng.uniform(0.10, 0.25)
    centre2 = np.array([baseline, rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)])
    converge = np.array([0.0, 0.0, rng.uniform(0.6, 0.9)])
    C21 = look_at(centre2, converge, up=(0.0, -1.0, 0.0))  # camera 2 in camera-1 coordinates (y down)
    roll = rng.uniform(-0.05, 0.05)
    C21[:3, :3] = C21[:3, :3] @ np.array(
        [[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]]
    )
    return K1, K2, np.linalg.inv(C21)


def lathe(profile: np.ndarray, segments: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of revolution about z of a profile (N, 2) of (r, z) that starts and ends on the axis.

    Returns vertices (V, 3) float32 and faces (F, 3) uint32 wound so that normals point outward.
    """
    if profile[0, 0] != 0.0 or profile[-1, 0] != 0.0:
        raise ValueError(f"a lathe profile must start and end on the axis (r = 0), got {profile.tolist()}")
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    inner = profile[1:-1]
    verts = [np.array([[0.0, 0.0, profile[0, 1]]])]
    for r, z in inner:
        verts.append(np.concatenate([r * ring, np.full((segments, 1), z)], axis=1))
    verts.append(np.array([[0.0, 0.0, profile[-1, 1]]]))
    V = np.concatenate(verts).astype(np.float32)
    n_rings, top = len(inner), len(V) - 1
    j, j1 = np.arange(segments), (np.arange(segments) + 1) % segments
    faces = [np.stack([np.zeros(segments, int), 1 + j1, 1 + j], 1)]  # bottom fan
    for k in range(n_rings - 1):
        a, b = 1 + k * segments, 1 + (k + 1) * segments
        faces += [np.stack([a + j, a + j1, b + j1], 1), np.stack([a + j, b + j1, b + j], 1)]
    last = 1 + (n_rings - 1) * segments
    faces.append(np.stack([last + j, last + j1, np.full(segments, top)], 1))  # top fan
    F = np.concatenate(faces).astype(np.int64)
    # Orientation check by signed volume: dielectrics need outward normals to know inside from outside.
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    if np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() < 0:
        F = F[:, ::-1]
    return V, F.astype(np.uint32)


def _profile(kind: str, radius: float, height: float, rng: np.random.Generator) -> np.ndarray:
    r, h = radius, height
    if kind == "cylinder":
        return np.array([[0, 0], [r, 0], [r, h], [0, h]], float)
    if kind == "cup":
        t, rb = rng.uniform(0.003, 0.006), r * rng.uniform(0.7, 1.0)
        return np.array([[0, 0], [rb, 0], [r, h], [r - t, h], [rb - t, t], [0, t]], float)
    if kind == "bottle":  # hollow, open at the neck: up the outside, over the lip, down the inside
        neck, t = r * rng.uniform(0.3, 0.45), rng.uniform(0.002, 0.004)
        outer = [[r, 0.55 * h], [r * 0.8, 0.68 * h], [neck, 0.8 * h], [neck, h]]
        inner = [[x - t, z] for x, z in outer[::-1]]
        return np.array([[0, 0], [r, 0], *outer, *inner, [r - t, t], [0, t]], float)
    raise ValueError(f"no lathe profile for object kind {kind!r}")


# ------------------------------------------------------------------------------------------ scene sampling
GLASS_KINDS = ("sphere", "cylinder", "cup", "bottle", "box")
OPAQUE_KINDS = ("sphere", "box", "cylinder")


def _texture(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A random table/background texture (size, size, 3) float32 in [0, 1]: blotches, stripes or checks
    mixed with fine noise, so stereo matching has something to hold on to."""
    c0, c1 = rng.uniform(0.05, 0.9, 3), rng.uniform(0.05, 0.9, 3)
    style = rng.integers(3)
    yy, xx = np.mgrid[0:size, 0:size] / size
    if style == 0:
        low = cv2.resize(rng.random((8, 8)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
        t = np.clip(low, 0, 1)
    elif style == 1:
        f, a = rng.uniform(4, 16), rng.uniform(0, math.pi)
        t = 0.5 + 0.5 * np.sin(2 * math.pi * f * (xx * math.cos(a) + yy * math.sin(a)))
    else:
        n = int(rng.integers(4, 12))
        t = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float64)
    t = np.clip(t + rng.normal(0, 0.15, t.shape), 0, 1)[..., None]
    return (c0 * (1 - t) + c1 * t).astype(np.float32)


def sample_scene(rng: np.random.Generator) -> dict[str, Any]:
    """A random scene description (plain data: JSON-able apart from the texture arrays)."""
    placed: list[tuple[float, float, float]] = []

    def place(footprint: float) -> tuple[float, float]:
        for _ in range(100):
            x, y = rng.uniform(-0.22, 0.22, 2)
            if all(math.hypot(x - px, y - py) > footprint + pr + 0.01 for px, py, pr in placed):
                placed.append((x, y, footprint))
                return float(x), float(y)
        placed.append((x, y, footprint))  # crowded table: allow an overlap rather than loop forever
        return float(x), float(y)

    def new_object(kind: str, radius: float, height: float, footprint: float) -> dict[str, Any]:
        """The fields every object has; draws its position, then its yaw (the draw order fixes the scene)."""
        x, y = place(footprint)
        return {
            "kind": kind,
            "radius": radius,
            "height": height,
            "x": x,
            "y": y,
            "yaw": float(rng.uniform(0, 2 * math.pi)),
        }

    objects = []
    for _ in range(int(rng.integers(1, 7))):
        kind = str(rng.choice(GLASS_KINDS))
        radius, height = float(rng.uniform(0.025, 0.06)), float(rng.uniform(0.06, 0.2))
        objects.append(
            {
                **new_object(kind, radius, height, radius * (1.45 if kind == "box" else 1.0)),
                "ior": float(rng.uniform(1.33, 1.55)),
                "profile": _profile(kind, radius, height, rng).tolist()
                if kind in ("cylinder", "cup", "bottle")
                else None,
                "glass": True,
            }
        )
    for _ in range(int(rng.integers(0, 4))):
        kind = str(rng.choice(OPAQUE_KINDS))
        radius, height = float(rng.uniform(0.02, 0.05)), float(rng.uniform(0.03, 0.12))
        objects.append(
            {
                **new_object(kind, radius, height, radius * 1.45),
                "color": rng.uniform(0.05, 0.95, 3).tolist(),
                "profile": _profile("cylinder", radius, height, rng).tolist() if kind == "cylinder" else None,
                "glass": False,
            }
        )
    return {
        "objects": objects,
        "table_texture": _texture(rng),
        "wall_texture": _texture(rng),
        "table_uv_scale": float(rng.uniform(1.5, 5.0)),
        "ambient": float(rng.uniform(0.15, 0.6)),
        "light": {
            "position": [float(v) for v in (*rng.uniform(-0.8, 0.8, 2), rng.uniform(0.6, 1.5))],
            "intensity": float(rng.uniform(0.5, 2.5)),
        },
        "wall_distance": float(rng.uniform(0.9, 1.4)),
        "wall_yaw": float(rng.uniform(0, 2 * math.pi)),
    }


def sample_perspective(rng: np.random.Generator, scene: dict[str, Any]) -> np.ndarray:
    """Camera-1-to-world (4, 4): looking at the object cluster from 25-70 deg elevation, 0.45-0.95 m away."""
    xy = np.mean([[o["x"], o["y"]] for o in scene["objects"]], axis=0) + rng.uniform(-0.05, 0.05, 2)
    target = np.array([xy[0], xy[1], rng.uniform(0.02, 0.08)])
    az, el, dist = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(25, 70)), rng.uniform(0.45, 0.95)
    eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return look_at(eye, target)


# ------------------------------------------------------------------------------------------- Mitsuba scene
def _mat(m: np.ndarray):
    mi = _mitsuba()
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def _object_shape(o: dict[str, Any], name: str):
    """Mitsuba shape (dict or Mesh object) for one scene object, standing on the table at (x, y)."""
    mi = _mitsuba()
    if o["glass"]:
        bsdf = {"type": "dielectric", "int_ior": o["ior"], "ext_ior": 1.0}
    else:
        bsdf = {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": o["color"]}}
    place = np.eye(4)
    place[:3, :3] = _rot_z(o["yaw"])
    place[:3, 3] = [o["x"], o["y"], 0.0]
    if o["kind"] == "sphere":
        place[2, 3] = o["radius"]
        return {"type": "sphere", "center": place[:3, 3].tolist(), "radius": o["radius"], "bsdf": bsdf}
    if o["kind"] == "box":
        half = np.diag([o["radius"], o["radius"] * 0.8, o["height"] / 2, 1.0])
        place[2, 3] = o["height"] / 2
        return {"type": "cube", "to_world": _mat(place @ half), "bsdf": bsdf}
    V, F = lathe(np.asarray(o["profile"], float))
    V = (V @ place[:3, :3].T + place[:3, 3]).astype(np.float32)
    mesh = mi.Mesh(name, vertex_count=len(V), face_count=len(F), has_vertex_normals=o["kind"] != "cup")
    params = mi.traverse(mesh)
    params["vertex_positions"] = type(params["vertex_positions"])(V.ravel())
    params["faces"] = type(params["faces"])(F.ravel())
    params.update()
    if o["kind"] != "cup":  # smooth walls; the cup's sharp rim keeps flat faces
        mesh.recompute_vertex_normals()
    mesh.set_bsdf(mi.load_dict(bsdf))
    return mesh


def _sensor(C_cv: np.ndarray, K: np.ndarray, image_size: tuple[int, int], spp: int = 0) -> dict[str, Any]:
    """Mitsuba pinhole matching K exactly (pixel centres at integers).

    spp = 0: one sample at each pixel centre (stratified, no jitter) for the AOV passes; spp > 0: an
    independent sampler for path tracing (the stratified one would round spp up to a square).
    """
    w, h = image_size
    return {
        "type": "perspective",
        "fov": math.degrees(2 * math.atan(w / 2 / K[0, 0])),
        "fov_axis": "x",
        # Measured: Mitsuba's principal point is at ((W-1)/2 - ppx*W, (H-1)/2 - ppy*H) in pixel-centre units.
        "principal_point_offset_x": ((w - 1) / 2 - K[0, 2]) / w,
        "principal_point_offset_y": ((h - 1) / 2 - K[1, 2]) / h,
        "near_clip": 0.01,
        "far_clip": 50.0,
        "to_world": _mat(C_cv @ _CV_TO_MI),
        "film": {
            "type": "hdrfilm",
            "width": w,
            "height": h,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": spp}
        if spp > 0
        else {"type": "stratified", "sample_count": 1, "jitter": False},
    }


def build_scene(scene: dict[str, Any], sensors: list[dict[str, Any]], with_glass: bool):
    """Mitsuba scene of a sampled description; returns (scene, {shape id: is_glass})."""
    mi = _mitsuba()
    table = np.diag([1.2, 1.2, 1.0, 1.0])
    uv = scene["table_uv_scale"]
    wall = np.eye(4)
    wall[:3, :3] = _rot_z(scene["wall_yaw"]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    wall[:3, 3] = _rot_z(scene["wall_yaw"]) @ np.array([0.0, scene["wall_distance"], 0.6])
    wall = wall @ np.diag([1.5, 0.8, 1.0, 1.0])
    d: dict[str, Any] = {
        "type": "scene",
        "table": {
            "type": "rectangle",
            "to_world": _mat(table),
            "bsdf": {
                "type": "diffuse",
                "reflectance": {
                    "type": "bitmap",
                    "bitmap": mi.Bitmap(scene["table_texture"]),
                    "raw": True,
                    "to_uv": mi.ScalarTransform4f().scale([uv, uv, 1.0]),
                },
            },
        },
        "wall": {
            "type": "rectangle",
            "to_world": _mat(wall),
            "bsdf": {
                "type": "twosided",
                "bsdf": {
                    "type": "diffuse",
                    "reflectance": {
                        "type": "bitmap",
                        "bitmap": mi.Bitmap(scene["wall_texture"]),
                        "raw": True,
                    },
                },
            },
        },
        "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": scene["ambient"]}},
        "light": {
            "type": "point",
            "position": scene["light"]["position"],
            "intensity": {"type": "rgb", "value": scene["light"]["intensity"]},
        },
    }
    glass_ids = {"table": False, "wall": False}
    for i, o in enumerate(scene["objects"]):
        if o["glass"] and not with_glass:
            continue
        name = f"obj{i:02d}"
        d[name] = _object_shape(o, name)
        glass_ids[name] = bool(o["glass"])
    for k, s in enumerate(sensors):
        d[f"sensor{k:03d}"] = s
    return mi.load_dict(d), glass_ids


def _aov_pass(mi_scene, sensor: int, glass_ids: dict[str, bool], C_cv: np.ndarray):
    """One centre sample per pixel -> (z-depth (H, W) metres, 0 = miss; glass (H, W) bool; camera-frame
    normals (H, W, 3) facing the camera)."""
    mi = _mitsuba()
    integ = mi.load_dict({"type": "aov", "aovs": "p:position,si:shape_index,nn:sh_normal"})
    out = np.array(mi.render(mi_scene, integrator=integ, sensor=sensor, spp=1), dtype=np.float64)
    pos, si, nrm = out[..., 0:3], np.rint(out[..., 3]).astype(np.int64), out[..., 4:7]
    hit = si > 0  # measured: shape_index is 1 + the shape's index in scene.shapes(), 0 where the ray missed
    W2C = np.linalg.inv(C_cv)
    p_cam = pos @ W2C[:3, :3].T + W2C[:3, 3]
    z = np.where(hit & (p_cam[..., 2] > 0), p_cam[..., 2], 0.0)
    is_glass = np.array([False] + [glass_ids[s.id()] for s in mi_scene.shapes()])
    glass = is_glass[np.clip(si, 0, len(is_glass) - 1)] & (z > 0)
    n_cam = nrm @ W2C[:3, :3].T
    flip = np.einsum("hwc,hwc->hw", n_cam, p_cam) > 0  # make normals face the camera
    n_cam = np.where(flip[..., None], -n_cam, n_cam) * (z > 0)[..., None]
    return z, glass, n_cam


def simulate_sensor(
    z_gt: np.ndarray, z_bg: np.ndarray, glass: np.ndarray, cam: int, rng: np.random.Generator
) -> np.ndarray:
    """Raw depth (H, W) metres of a depth camera that fails on glass.

    Each connected glass region is seen through (the background depth), lost (0) or partly both; random
    dropout blobs fall on and near the glass; 0.3% speckle dropout everywhere; depth-dependent noise.
    """
    h, w = z_gt.shape
    raw = np.where(glass, z_bg, z_gt)
    n, labels = cv2.connectedComponents(glass.astype(np.uint8), connectivity=8)
    for k in range(1, n):
        region = labels == k
        mode = rng.random()
        if mode < 0.3:
            raw[region] = 0.0  # nothing returns
        elif mode < 0.5:  # half the object sees through, half is lost
            blob = cv2.resize(rng.random((4, 4)).astype(np.float32), (w, h)) > 0.5
            raw[region & blob] = 0.0
    k_near = max(3, int(round(0.03 * w)) | 1)
    near = cv2.dilate(glass.astype(np.uint8), np.ones((k_near, k_near), np.uint8)) > 0
    blobs = cv2.resize(rng.random((max(2, h // 8), max(2, w // 8))).astype(np.float32), (w, h)) > 0.65
    raw[near & blobs] = 0.0
    raw[rng.random((h, w)) < 0.003] = 0.0
    sigma = 0.001 + 0.002 * raw**2 if cam == 1 else 0.0008 + 0.001 * raw
    raw = np.where(raw > 0, raw + rng.normal(0.0, 1.0, raw.shape) * sigma, 0.0)
    return np.maximum(raw, 0.0)


def _srgb(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def _to_units(depth_m: np.ndarray, cam: int) -> np.ndarray:
    """Metres -> the camera's 16-bit PNG units (rounding is the sensor's quantisation)."""
    return np.clip(np.round(depth_m * DEPTH_SCALE[cam]), 0, 65535).astype(np.uint16)


def _normal_png(n_cam: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) -> uint8 RGB, (n + 1) / 2 * 255; black where undefined."""
    valid = np.linalg.norm(n_cam, axis=-1, keepdims=True) > 0
    return np.where(valid, np.round((n_cam + 1.0) * 127.5), 0).astype(np.uint8)


# --------------------------------------------------------------------------------------------------- files
def _write_bytes_if_changed(path: Path, data: bytes) -> None:
    """Atomic write (temp file + rename), skipped when the file already holds exactly `data`: re-running
    a finished render then touches nothing, so readers of the set (other processes) are never disturbed."""
    if path.is_file() and path.read_bytes() == data:
        return
    write_bytes(path, data)


def _write_text_atomic(path: Path, text: str) -> None:
    _write_bytes_if_changed(path, text.encode())


def _write_npy_atomic(path: Path, arr: np.ndarray) -> None:
    buf = io_bytes.BytesIO()
    np.save(buf, arr)
    _write_bytes_if_changed(path, buf.getvalue())


def _view_paths(persp_dir: Path) -> list[Path]:
    return [persp_dir / f.format(c=c) for c in (1, 2) for f in VIEW_FILES]


def _perspective_done(persp_dir: Path) -> bool:
    return all(p.is_file() for p in _view_paths(persp_dir))


def _split_scenes(num_scenes: int, test_fraction: float) -> tuple[list[int], list[int]]:
    n_test = 0 if num_scenes < 2 else min(num_scenes - 1, max(1, round(test_fraction * num_scenes)))
    ids = list(range(1, num_scenes + 1))
    return ids[: num_scenes - n_test], ids[num_scenes - n_test :]


def render_scene(
    scene_dir: Path,
    scene_rng_seed: list[int],
    rig: tuple[np.ndarray, np.ndarray, np.ndarray],
    image_size: tuple[int, int],
    spp: int,
    perspectives: int,
    max_depth: int = 8,
    on_view: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Render one scene's missing perspectives into scene_dir and return its scene metadata dict."""
    from tdc_jax.files import write_png

    mi = _mitsuba()
    K1, K2, T21 = rig
    rng = np.random.default_rng(scene_rng_seed)
    scene = sample_scene(rng)
    poses = [sample_perspective(rng, scene) for _ in range(perspectives)]  # camera-1-to-world
    cams = [(C1, C1 @ np.linalg.inv(T21)) for C1 in poses]
    todo = [p for p in range(perspectives) if not _perspective_done(scene_dir / str(p))]
    if todo:
        sensors = []  # per perspective and camera: a path-tracing sensor, then a pixel-centre AOV sensor
        for C1, C2 in cams:
            for C, K in ((C1, K1), (C2, K2)):
                sensors += [_sensor(C, K, image_size, spp), _sensor(C, K, image_size)]
        full, glass_ids = build_scene(scene, sensors, with_glass=True)
        empty, empty_ids = build_scene(scene, sensors, with_glass=False)
        path = mi.load_dict({"type": "path", "max_depth": max_depth})
    for p in todo:
        persp_dir = scene_dir / str(p)
        # Per-view generator: a resumed render draws the same noise for a view whatever was done before.
        vrng = np.random.default_rng([*scene_rng_seed, p])
        for c in (1, 2):
            idx, C = 4 * p + 2 * (c - 1), cams[p][c - 1]
            rgb = np.array(
                mi.render(full, integrator=path, sensor=idx, spp=spp, seed=int(vrng.integers(2**31)))
            )[..., :3]
            z_gt, glass, n_cam = _aov_pass(full, idx + 1, glass_ids, C)
            z_bg, _, _ = _aov_pass(empty, idx + 1, empty_ids, C)
            raw = _to_units(simulate_sensor(z_gt, z_bg, glass, c, vrng), c)
            mask = glass & (z_gt > 0)
            gt = np.where(mask, _to_units(z_gt, c), raw).astype(np.uint16)
            exposure = 0.85 / max(float(np.percentile(rgb, 99)), 1e-3)
            write_png(persp_dir / f"rgb{c}.png", _srgb(rgb * exposure))
            write_png(persp_dir / f"depth{c}.png", raw)
            write_png(persp_dir / f"depth{c}-gt.png", gt)
            write_png(persp_dir / f"depth{c}-gt-mask.png", mask.astype(np.uint8))
            # The normals file is written last: its presence marks the view complete (see _perspective_done).
            write_png(persp_dir / f"depth{c}-gt-sn.png", _normal_png(n_cam))
        if on_view is not None:
            on_view()
    n_glass = sum(o["glass"] for o in scene["objects"])
    return {
        "type": "isolated" if n_glass == 1 and len(scene["objects"]) == 1 else "cluttered",
        "D435_valid_perspective_list": list(range(perspectives)),
        "L515_valid_perspective_list": list(range(perspectives)),
        "objects": [
            {k: o[k] for k in ("kind", "glass", "radius", "height", "x", "y")} for o in scene["objects"]
        ],
        "camera1_to_world": [C1.tolist() for C1, _ in cams],
    }


def _open_render_dir(root: Path, config: dict[str, Any]) -> Path:
    """Validate the render settings and claim `root` for them: a new or empty directory gets
    render_config.json; one holding it must hold the same settings. Anything else is refused, so a real
    dataset given by mistake never gets new intrinsics and metadata."""
    for name, lo in (("num_scenes", 1), ("spp", 1), ("perspectives_per_scene", 1)):
        v = config[name]
        if int(v) != v or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        config[name] = int(v)
    if int(config["seed"]) != config["seed"] or config["seed"] < 0:
        raise ValueError(f"seed must be an integer >= 0, got {config['seed']!r}")
    if not 0.0 <= config["test_fraction"] < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {config['test_fraction']}")
    cfg_path = root / "render_config.json"
    if not cfg_path.is_file() and root.exists() and (not root.is_dir() or any(root.iterdir())):
        what = "is not a directory" if not root.is_dir() else "is not empty and holds no render_config.json"
        raise FileExistsError(
            f"{root} {what}: it is not a synthetic set made by tdc-jax render; choose a new or empty folder"
        )
    root.mkdir(parents=True, exist_ok=True)
    if cfg_path.is_file():
        old = io.read_json(cfg_path, "render config")
        if old != config:
            diff = {k: (old.get(k), v) for k, v in config.items() if old.get(k) != v}
            raise ValueError(
                f"{root} holds a render with other settings {diff} (old, new): use another "
                "out_dir or delete this one"
            )
    else:
        _write_text_atomic(cfg_path, json.dumps(config, indent=1))
    return root


def render_dataset(
    out_dir: PathLike,
    num_scenes: int,
    image_size: tuple[int, int] = (160, 120),
    spp: int = 16,
    seed: int = 0,
    perspectives_per_scene: int = 4,
    *,
    test_fraction: float = 0.2,
    max_depth: int = 8,
    progress: bool = True,
    contact_sheet: bool = True,
) -> Path:
    """Render (or finish rendering) a synthetic TransCG-layout dataset; returns its root.

    Args:
        out_dir: dataset root to create or resume.
        num_scenes: scenes scene1..sceneN; the last round(test_fraction * N) (at least 1 when N >= 2) form
            the test split.
        image_size: (W, H) of every image (intrinsics are written for this size).
        spp: path-tracing samples per pixel of the RGB images.
        seed: everything rendered is a function of it.
        perspectives_per_scene: rig poses per scene (folders 0..P-1).
        max_depth: path length limit (glass needs several bounces).
        progress: show a tqdm bar (views, with ETA).
        contact_sheet: write ROOT/contact_sheet.png (RGB, raw, ground truth, mask of the first views).

    Resuming with other settings raises ValueError (the folder's render_config.json records them).
    """
    from tqdm.auto import tqdm

    w, h = io.validate_image_size(image_size)
    config = {
        "version": RENDER_VERSION,
        "num_scenes": num_scenes,
        "image_size": [w, h],
        "spp": spp,
        "seed": int(seed),
        "perspectives_per_scene": perspectives_per_scene,
        "test_fraction": float(test_fraction),
        "max_depth": int(max_depth),
    }
    root = _open_render_dir(Path(out_dir), config)
    num_scenes, spp = config["num_scenes"], config["spp"]  # validated integers

    K1, K2, T21 = make_rig((w, h), np.random.default_rng([int(seed), 0]))
    _write_npy_atomic(root / "camera_intrinsics" / INTRINSICS_NAMES[1][0], K1)
    _write_npy_atomic(root / "camera_intrinsics" / INTRINSICS_NAMES[2][0], K2)
    _write_npy_atomic(root / EXTRINSIC_NAME, T21)

    train, test = _split_scenes(num_scenes, test_fraction)
    P = int(perspectives_per_scene)
    done = sum(
        _perspective_done(root / f"scene{s}" / str(p)) for s in range(1, num_scenes + 1) for p in range(P)
    )
    bar = tqdm(
        total=num_scenes * P,
        initial=done,
        unit="view",
        desc="render",
        disable=not progress or done == num_scenes * P,  # a complete set shows no bar on every reuse
        dynamic_ncols=True,
    )
    try:
        for s in range(1, num_scenes + 1):
            scene_dir = root / f"scene{s}"
            bar.set_postfix_str(f"scene{s}")
            smeta = render_scene(
                scene_dir,
                [int(seed), s],
                (K1, K2, T21),
                (w, h),
                int(spp),
                P,
                max_depth,
                on_view=lambda: bar.update(1),
            )
            smeta["split"] = "train" if s in train else "test"
            _write_text_atomic(scene_dir / "metadata.json", json.dumps(smeta, indent=1))
    finally:
        bar.close()

    def samples(ids):  # TransCG's own loader counts one sample per camera view
        return 2 * P * len(ids)

    meta = {
        "total_scenes": int(num_scenes),
        "perspective_num": P,
        "train": train,
        "test": test,
        "train_samples": samples(train),
        "test_samples": samples(test),
        "synthetic": True,
        "render_config": config,
    }
    _write_text_atomic(root / "metadata.json", json.dumps(meta, indent=1))
    if contact_sheet and (done < num_scenes * P or not (root / "contact_sheet.png").is_file()):
        write_contact_sheet(root)
    return root


def write_contact_sheet(
    root: PathLike, max_views: int = 8, d_range: tuple[float, float] = (0.3, 1.5)
) -> Path:
    """ROOT/contact_sheet.png: one row per view (first perspectives of the first scenes): RGB, raw depth,
    ground truth, mask, and the camera-2 RGB, read back from the written files."""
    from tdc_jax.files import write_png
    from tdc_jax.visualize import colorize_depth, image_grid

    root = Path(root)
    meta = io.read_json(root / "metadata.json", "dataset metadata.json")
    rows, labels = [], []
    for s in meta["train"] + meta["test"]:
        for p in range(meta["perspective_num"]):
            if len(rows) >= max_views:
                break
            d = root / f"scene{s}" / str(p)
            raw = io.read_depth16(d / "depth1.png") / DEPTH_SCALE[1]
            gt = io.read_depth16(d / "depth1-gt.png") / DEPTH_SCALE[1]
            rows.append(
                [
                    io.read_rgb(d / "rgb1.png"),
                    colorize_depth(raw, *d_range),
                    colorize_depth(gt, *d_range),
                    io.read_mask(d / "depth1-gt-mask.png"),
                    io.read_rgb(d / "rgb2.png"),
                ]
            )
            labels.append([f"scene{s}/{p} rgb1", "raw depth1", "gt depth1", "mask1", "rgb2"])
    return write_png(root / "contact_sheet.png", image_grid(rows, labels))
