"""The Mitsuba 3 scene of a sampled description, and its passes: path-traced RGB and one-sample-per-pixel
AOVs (positions, shape indices, shading normals).

Variant: Mitsuba's vectorised `llvm_ad_rgb` when a libLLVM of version 16 or newer is found (Dr.Jit's code
fails instruction selection with LLVM 15, `fmaximum`, and refuses 14), else the CPU `scalar_rgb`. Each
variant is deterministic from the seed; the two draw different samples, so a render records its variant.
"""

from __future__ import annotations

import collections
import functools
import glob
import math
import os
import re
from typing import Any

import numpy as np

from tdc_jax.data.synth import assets, objects
from tdc_jax.data.synth.scene import rot_z

VARIANTS = ("auto", "scalar_rgb", "llvm_ad_rgb")
# What "auto" resolves to when set: CI pins scalar_rgb, the variant every fresh machine gets.
VARIANT_ENV = "TDC_JAX_MITSUBA_VARIANT"
_CV_TO_MI = np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV camera (x right, y down) -> Mitsuba (x left, y up)
_LLVM_GLOBS = (
    "/usr/lib/*-linux-gnu/libLLVM-*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
)

_mi: Any = None
_warnings: collections.Counter[str] = collections.Counter()


def _install_warning_counter(mi) -> None:
    """Route Mitsuba's log through a counter: a render's warnings (e.g. one per invalid sample) are
    summarised by `take_warnings`, not printed one line each. Errors still raise as exceptions."""

    class Counting(mi.Appender):
        def append(self, level, text):
            if level >= mi.LogLevel.Warn:
                # "2026-... WARN  [file:line] function: message" -> the message, numbers blanked
                _warnings[re.sub(r"[-+]?\d[\d.e+-]*|nan|inf", "#", text.split("] ", 1)[-1])[:120]] += 1

        def log_progress(self, *args):
            pass

    logger = mi.logger()
    logger.clear_appenders()
    logger.add_appender(Counting())


def take_warnings() -> dict[str, int]:
    """{message: count} of the Mitsuba warnings logged in this process since the last call."""
    out = dict(_warnings)
    _warnings.clear()
    return out


def find_libllvm() -> str | None:
    """A libLLVM of version >= 16 for Dr.Jit: $DRJIT_LIBLLVM_PATH if set, else the newest on the system."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    found = []
    for pattern in _LLVM_GLOBS:
        for path in glob.glob(pattern):
            m = re.search(r"LLVM[-.]?(\d+)", os.path.basename(path)) or re.search(r"llvm-(\d+)", path)
            if m and int(m.group(1)) >= 16:
                found.append((int(m.group(1)), path))
    return max(found)[1] if found else None


def resolve_variant(variant: str) -> str:
    """The Mitsuba variant to render with; ValueError for an unknown one or an LLVM variant without LLVM."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    lib = find_libllvm()
    if variant == "auto":
        forced = os.environ.get(VARIANT_ENV)
        if forced:
            if forced not in VARIANTS[1:]:
                raise ValueError(f"{VARIANT_ENV} must be one of {VARIANTS[1:]}, got {forced!r}")
            return resolve_variant(forced)
        return "llvm_ad_rgb" if lib else "scalar_rgb"
    if variant == "llvm_ad_rgb" and lib is None:
        raise ValueError(
            "variant llvm_ad_rgb needs libLLVM 16 or newer (LLVM 15 crashes Dr.Jit's code): install one "
            "(Debian 12: apt install libllvm19) or set DRJIT_LIBLLVM_PATH; or use --variant scalar_rgb"
        )
    return variant


def mitsuba(variant: str = "scalar_rgb", threads: int | None = None):
    """Mitsuba in `variant` (resolved; switched if another was set before in this process), with `threads`
    render threads (None: all cores)."""
    global _mi
    if variant == "llvm_ad_rgb":
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", find_libllvm() or "")
    import drjit
    import mitsuba as mi

    if mi.variant() != variant:
        mi.set_variant(variant)
    if _mi is None:
        _install_warning_counter(mi)
    if threads:
        drjit.set_thread_count(int(threads))
    _mi = mi
    return _mi


def _mat(m: np.ndarray):
    return _mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def _bsdf(o: dict[str, Any]) -> dict[str, Any]:
    if o["glass"]:
        base: dict[str, Any] = {"int_ior": o["ior"], "ext_ior": 1.0}
        if o["tint"] is not None:
            base["specular_transmittance"] = {"type": "rgb", "value": o["tint"]}
        if o["roughness"] > 0:
            return {"type": "roughdielectric", "distribution": "ggx", "alpha": o["roughness"], **base}
        return {"type": "dielectric", **base}
    color = {"type": "rgb", "value": o["color"]}
    if o["look"] == "metal":
        return {"type": "roughconductor", "alpha": o["roughness"], "specular_reflectance": color}
    if o["look"] == "plastic":
        return {"type": "roughplastic", "alpha": o["roughness"], "diffuse_reflectance": color}
    return {"type": "diffuse", "reflectance": color}


def object_to_world(o: dict[str, Any]) -> np.ndarray:
    """(4, 4) from the object's frame (standing on z = 0, axis along z) to the world: lying objects turn
    90 degrees about x and rest on their widest radius; then yaw and (x, y)."""
    M = np.eye(4)
    if o["lying"]:
        r = max(p[0] for p in o["profile"]) if o["profile"] else o["radius"]
        M = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, r], [0, 0, 0, 1]], float)
        M[:3, 3] += M[:3, :3] @ [0, 0, -o["height"] / 2] * [0, 1, 0]  # centre the length over (x, y)
    place = np.eye(4)
    place[:3, :3] = rot_z(o["yaw"])
    place[:3, 3] = [o["x"], o["y"], 0.0]
    return place @ M


def _mesh(name: str, profile, segments: int, to_world: np.ndarray, bsdf: dict[str, Any], smooth: bool):
    mi = _mi
    V, F = objects.lathe(np.asarray(profile, float), segments)
    V = (V @ to_world[:3, :3].T + to_world[:3, 3]).astype(np.float32)
    mesh = mi.Mesh(name, vertex_count=len(V), face_count=len(F), has_vertex_normals=smooth)
    params = mi.traverse(mesh)
    params["vertex_positions"] = type(params["vertex_positions"])(V.ravel())
    params["faces"] = type(params["faces"])(F.ravel())
    params.update()
    if smooth:
        mesh.recompute_vertex_normals()
    mesh.set_bsdf(mi.load_dict(bsdf))
    return mesh


# Half extents (x, y) of the cuboid kinds, as multiples of their `radius`; z is half their height.
_CUBOIDS = {"box": (1.0, 0.8), "book": (1.0, 1.4), "phone": (1.0, 2.1)}
# Flat faces and sharp rims keep face normals.
_FLAT_SHADED = ("prism", "cup", "mug", "can", "cap", "cylinder")


def object_shapes(o: dict[str, Any], name: str) -> dict[str, Any]:
    """{shape id: Mitsuba shape} of one object (a lathe mesh, a cuboid, a sphere or a label's open tube;
    plus its water)."""
    M, bsdf = object_to_world(o), _bsdf(o)
    if o["kind"] == "sphere":
        centre = [o["x"], o["y"], o["radius"]]
        return {name: {"type": "sphere", "center": centre, "radius": o["radius"], "bsdf": bsdf}}
    if o["kind"] in _CUBOIDS:
        fx, fy = _CUBOIDS[o["kind"]]
        half = np.diag([o["radius"] * fx, o["radius"] * fy, o["height"] / 2, 1.0])
        half[2, 3] = o["height"] / 2
        return {name: {"type": "cube", "to_world": _mat(M @ half), "bsdf": bsdf}}
    if o["kind"] == "label":  # seen from inside through the glass too: paper on both sides
        p0, p1 = (M @ [0.0, 0.0, z, 1.0] for z in (o["z0"], o["z0"] + o["height"]))
        tube = {"type": "cylinder", "p0": p0[:3].tolist(), "p1": p1[:3].tolist(), "radius": o["radius"]}
        return {name: tube | {"bsdf": {"type": "twosided", "bsdf": bsdf}}}
    smooth = o["kind"] not in _FLAT_SHADED
    shapes = {name: _mesh(name, o["profile"], o["segments"], M, bsdf, smooth)}
    if o.get("water"):
        water = {"type": "dielectric", "int_ior": 1.33, "ext_ior": 1.0}
        shapes[name + "w"] = _mesh(name + "w", o["water"], o["segments"], M, water, True)
    return shapes


def sensor(C_cv: np.ndarray, K: np.ndarray, image_size: tuple[int, int], spp: int = 0) -> dict[str, Any]:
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


def projector(C_cv: np.ndarray, fov_x_deg: float, pattern: np.ndarray) -> dict[str, Any]:
    """Mitsuba's `projector` emitter at camera-to-world `C_cv` (OpenCV axes; principal point centred):
    `pattern` (H, W) float, the irradiance at 1 m along its axis, spread over `fov_x_deg` across (its
    height's field from its aspect), each texel sharp (nearest filtering)."""
    rgb = np.repeat(np.asarray(pattern, np.float32)[..., None], 3, axis=-1)
    return {
        "type": "projector",
        "irradiance": {"type": "bitmap", "bitmap": _mi.Bitmap(rgb), "raw": True, "filter_type": "nearest"},
        "scale": 1.0,
        "fov": float(fov_x_deg),
        "fov_axis": "x",
        "to_world": _mat(C_cv @ _CV_TO_MI),
    }


def _textured(tex: np.ndarray, uv: float = 1.0) -> dict[str, Any]:
    return {
        "type": "diffuse",
        "reflectance": {
            "type": "bitmap",
            "bitmap": _mi.Bitmap(tex),
            "raw": True,
            "to_uv": _mi.ScalarTransform4f().scale([uv, uv, 1.0]),
        },
    }


def _surroundings(scene: dict[str, Any]) -> dict[str, Any]:
    """Table, floor, optional wall and shelf, environment and area lights."""
    tx, ty = scene["table_half_size"]
    d: dict[str, Any] = {
        "table": {
            "type": "rectangle",
            "to_world": _mat(np.diag([tx, ty, 1.0, 1.0])),
            "bsdf": _textured(scene["table_texture"], scene["table_uv_scale"]),
        },
        "floor": {
            "type": "rectangle",
            "to_world": _mat(
                np.array([[4, 0, 0, 0], [0, 4, 0, 0], [0, 0, 1, -scene["table_height"]], [0, 0, 0, 1.0]])
            ),
            "bsdf": _textured(scene["floor_texture"], 8.0),
        },
    }
    if scene.get("hdri") is None:
        d["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": scene["ambient"]}}
    else:  # a photographed environment, which the glass refracts and reflects
        h = scene["hdri"]
        y_up_to_z_up = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
        yaw = np.eye(4)
        yaw[:3, :3] = rot_z(h["yaw"])
        bitmap, mean = _hdri(h["name"])
        d["ambient"] = {
            "type": "envmap",
            "bitmap": bitmap,
            "scale": h["mean_radiance"] / mean,
            "to_world": _mat(yaw @ y_up_to_z_up),
        }
    if scene["wall"] is not None:
        w = np.eye(4)
        w[:3, :3] = rot_z(scene["wall"]["yaw"]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
        w[:3, 3] = rot_z(scene["wall"]["yaw"]) @ np.array([0.0, scene["wall"]["distance"], 0.4])
        d["wall"] = {
            "type": "rectangle",
            "to_world": _mat(w @ np.diag([2.0, 1.6, 1.0, 1.0])),
            "bsdf": {"type": "twosided", "bsdf": _textured(scene["wall_texture"], 2.0)},
        }
    if scene["shelf"] is not None:
        s = scene["shelf"]
        M = np.eye(4)
        M[:3, :3] = rot_z(s["yaw"]) @ np.diag(np.array(s["size"]) / 2)
        M[:3, 3] = [s["x"], s["y"], s["size"][2] / 2]
        d["shelf"] = {"type": "cube", "to_world": _mat(M), "bsdf": _textured(scene["shelf_texture"])}
    for i, light in enumerate(scene["lights"]):
        M = np.eye(4)
        M[:3, :3] = rot_z(light["yaw"]) @ np.diag([light["size"][0] / 2, light["size"][1] / 2, 1.0])
        M[:3, :3] = M[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # face down (a rectangle emits along +z)
        M[:3, 3] = light["position"]
        radiance = (np.asarray(light["color"]) * light["intensity"]).tolist()
        d[f"light{i}"] = {
            "type": "rectangle",
            "to_world": _mat(M),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": radiance}},
        }
    return d


@functools.cache
def _hdri(name: str):
    """An environment map's bitmap and mean radiance, read once per process. Mitsuba's EXR reader waits
    on its thread pool and never returns with the one render thread we set, so it gets two meanwhile."""
    import drjit

    threads = drjit.thread_count()
    drjit.set_thread_count(max(2, threads))
    try:
        bitmap = _mi.Bitmap(str(assets.hdri_path(name)))
    finally:
        drjit.set_thread_count(threads)
    return bitmap, float(np.asarray(bitmap, np.float64).mean())


def build_scene(
    scene: dict[str, Any],
    sensors: list[dict[str, Any]],
    with_glass: bool,
    emitters: dict[str, dict[str, Any]] | None = None,
):
    """Mitsuba scene of a sampled description; returns (scene, {shape id: object index or -1}).

    emitters: {id: emitter} to light it with instead of its own environment (or constant term) and area
    lights (the active-stereo sensor's projector); None: its own."""
    d = {"type": "scene", **_surroundings(scene)}
    if emitters is not None:
        d = {k: v for k, v in d.items() if k != "ambient" and not k.startswith("light")} | emitters
    owner = {k: -1 for k in d if k != "type"}
    for i, o in enumerate(scene["objects"]):
        if o["glass"] and not with_glass:
            continue
        for sid, shape in object_shapes(o, f"obj{i:02d}").items():
            d[sid], owner[sid] = shape, i
    for k, s in enumerate(sensors):
        d[f"sensor{k:03d}"] = s
    # The loader's optimisation pass (merging identical objects) and its parallel load both reorder the
    # shapes, and so the emitters that light sampling picks from, from one load to the next: the same seed
    # then drew other samples (measured: 8 orders in 12 loads of one scene). Without them the order is
    # the dict's, and a render is a function of its seed.
    return _mi.load_dict(d, parallel=False, optimize=False), owner


def render_rgb(
    mi_scene, sensor_index: int, spp: int, seed: int, max_depth: int, rr_depth: int = 5
) -> np.ndarray:
    """Path-traced linear RGB (H, W, 3) float32; Russian roulette from bounce `rr_depth` on."""
    integ = _mi.load_dict({"type": "path", "max_depth": max_depth, "rr_depth": rr_depth})
    out = _mi.render(mi_scene, integrator=integ, sensor=sensor_index, spp=spp, seed=seed)
    _raise_if_stopped(integ)
    return np.array(out, dtype=np.float32)[..., :3]


def _raise_if_stopped(integ) -> None:
    """Mitsuba catches SIGINT during a render and returns the partial image: never let one through."""
    if integ.should_stop():
        raise KeyboardInterrupt("Mitsuba's render was interrupted; its partial image is discarded")


def _shape_aov_ids(mi_scene) -> list[int]:
    """The value the `shape_index` AOV gives each shape of `mi_scene.shapes()`, measured: in the scalar
    variants 1 + its index there; in the JIT (llvm) variants its registry id, which depends on every shape
    created before in the process (and can come in any order)."""
    if hasattr(_mi, "ShapePtr"):
        import drjit

        return [int(drjit.reinterpret_array(_mi.UInt32, _mi.ShapePtr(s))[0]) for s in mi_scene.shapes()]
    return list(range(1, len(mi_scene.shapes()) + 1))


def aov_pass(mi_scene, sensor_index: int, owner: dict[str, int], C_cv: np.ndarray):
    """One centre sample per pixel -> z-depth (H, W) metres (0 = miss), the object index hit (H, W) int
    (-1 = surroundings or miss), camera-frame normals (H, W, 3) facing the camera."""
    integ = _mi.load_dict({"type": "aov", "aovs": "p:position,si:shape_index,nn:sh_normal"})
    out = np.array(_mi.render(mi_scene, integrator=integ, sensor=sensor_index, spp=1), dtype=np.float64)
    _raise_if_stopped(integ)
    pos, si, nrm = out[..., 0:3], np.rint(out[..., 3]).astype(np.int64), out[..., 4:7]
    hit = si > 0  # 0 where the ray missed
    W2C = np.linalg.inv(C_cv)
    p_cam = pos @ W2C[:3, :3].T + W2C[:3, 3]
    z = np.where(hit & (p_cam[..., 2] > 0), p_cam[..., 2], 0.0)
    lookup = np.full(max(max(_shape_aov_ids(mi_scene)), int(si.max())) + 1, -2)
    lookup[0] = -1
    for aov_id, shape in zip(_shape_aov_ids(mi_scene), mi_scene.shapes(), strict=True):
        lookup[aov_id] = owner[shape.id()]
    obj = np.where(z > 0, lookup[np.clip(si, 0, None)], -1)
    if (obj == -2).any():
        raise RuntimeError(f"the shape_index AOV holds values no shape has: {sorted(set(si[obj == -2]))[:5]}")
    n_cam = nrm @ W2C[:3, :3].T
    flip = np.einsum("hwc,hwc->hw", n_cam, p_cam) > 0  # make normals face the camera
    n_cam = np.where(flip[..., None], -n_cam, n_cam) * (z > 0)[..., None]
    return z, obj, n_cam
