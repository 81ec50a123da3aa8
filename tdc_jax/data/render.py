"""A physically rendered synthetic transparent-object dataset in the TransCG layout.

Scenes are tabletops with 1-8 glass objects (bottles, cups, wine glasses, jars, vases, bowls, flasks,
boxes, prisms; hollow with real walls, some holding water) and opaque distractors, seen by a two-camera
rig drawn per scene (D435-, L515- or generic-like intrinsics, 4:3 or 16:9) from tabletop-robot
viewpoints (`tdc_jax.data.synth`). Rendered with Mitsuba 3:

- RGB: path tracing (dielectrics refract and reflect), `spp` samples per pixel in two halves whose
  difference sets the denoiser's strength, fireflies and invalid samples clamped, sRGB-encoded with an
  auto exposure; a blank (one flat colour) image is an error naming the view.
- Ground truth: one `aov` pass, one sample at each pixel centre: z-depth with the glass as a surface,
  the transparent mask, shading normals (depth{c}-gt-sn.png).
- Raw depth: the same pass without the glass, through the simulated sensor of `synth.sensor` (holes,
  see-through and correct returns on glass, stereo shadow, edge, dark and metal dropout, z^2 noise), in
  the camera's PNG units (D435 mm, L515 quarter mm). As in TransCG, depth{c}-gt.png is the rendered depth
  on the transparent mask and the raw depth elsewhere. With `sensor="stereo"` (opt-in) the raw depth
  off the glass comes from an active-stereo simulation instead (`synth.active_stereo`: a projected dot
  pattern, two IR renders 50 mm apart, StereoSGBM with a left-right check) and on the glass from the
  statistical sensor; such a render records "sensor": "stereo" in its settings (render_config.json,
  metadata.json, each render.json). A render without that key used the statistical sensor.

Layout: TransCG's, with each scene's own calibration (sceneN/camera_intrinsics/, sceneN/T_camera2_camera1.npy:
the rig is drawn per scene), which `TransCG` reads before the root's.

Everything is a function of `seed` (scene s uses generator seed (seed, s)), the version and the Mitsuba
variant. With `workers` > 1 scenes render in that many processes, each in its own process group, so a
Ctrl-C reaches only the parent, which stops the workers (the CLI and the built-in set use one per core; a
script that asks for several needs multiprocessing's `if __name__ == "__main__":` guard). Mitsuba
catches SIGINT itself and returns a partial image: every render pass checks `should_stop()` and
discards it, so the command exits 130 with nothing partial written. Files are written atomically, and
each perspective ends with `render.json`: the render settings and the SHA-256 of its ten files. A
perspective counts as done only when its record matches its files and settings; a resumed render
verifies every record and re-renders what does not match. The root metadata.json, written last, is what
makes the folder a dataset.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import hashlib
import io as io_bytes
import json
import multiprocessing
import multiprocessing.resource_tracker
import os
import signal
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tdc_jax.data import io
from tdc_jax.data.synth import active_stereo
from tdc_jax.data.synth import mitsuba_scene as mis
from tdc_jax.data.synth.scene import (
    EYE_CLEARANCE_M,
    image_shape,
    sample_perspective,
    sample_rig,
    sample_scene,
)
from tdc_jax.data.synth.sensor import simulate_sensor
from tdc_jax.data.transcg import DEPTH_SCALE, EXTRINSIC_NAME, INTRINSICS_NAMES
from tdc_jax.files import write_bytes

PathLike = str | os.PathLike

RENDER_VERSION = 8  # bump when the scene generator changes: a resumed render must not mix versions
# The versions this code renders. Version 6 (2026-12-22) changed meshes, shape order, assets, objects,
# cameras and the ground truth, so versions 4 and 5 (the shipped `tabletop` network's data, the study's)
# can no longer be rendered again. Version 7 (2026-12-24) keeps the wall behind every object and the
# cameras in front of it and out of the shelf; its scenes without such a defect are version 6's, bit for bit.
# Version 8 (2026-12-25) changed only the colour pass (`colour_pass`): glass that looks like glass.
VERSIONS = (6, 7, RENDER_VERSION)
VIEW_FILES = ("rgb{c}.png", "depth{c}.png", "depth{c}-gt.png", "depth{c}-gt-mask.png", "depth{c}-gt-sn.png")
RECORD_NAME = "render.json"
MAX_PIXELS = (
    4096 * 4096
)  # per image: larger renders would need tens of GB; refused before anything is written
ASPECT_CHOICES = ("4:3", "16:9")
# Raw-depth sensors: the first, the default, is not written into the settings (a default render's files
# stay those of before the choice existed); another is, as "sensor".
SENSORS = ("statistical", "stereo")


def sensor_setting(sensor: str) -> dict[str, str]:
    """The settings entry of `sensor`: none for the default, {"sensor": sensor} for another."""
    return {} if sensor == SENSORS[0] else {"sensor": sensor}


def _srgb(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def finite(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rgb with its non-finite pixels (a path tracer's invalid samples) zeroed, float32; where they were)."""
    bad = ~np.isfinite(rgb).all(-1)
    return np.where(bad[..., None], 0.0, rgb).astype(np.float32), bad


def clamp_fireflies(rgb: np.ndarray, factor: float = 4.0) -> np.ndarray:
    """Replace pixels brighter than `factor` x their 3x3 median (+ 0.05) by that median: the sparkle a
    few samples per pixel leave on glass, which no camera shows (render versions before 8). A non-finite
    pixel counts as a firefly: it is zeroed before the median, then replaced by it."""
    rgb, bad = finite(rgb)
    med = cv2.medianBlur(np.ascontiguousarray(rgb), 3)
    lum, lum_med = rgb.mean(-1), med.mean(-1)
    return np.where((bad | (lum > factor * lum_med + 0.05))[..., None], med, rgb)


def exposure(linear: np.ndarray) -> float:
    """Auto exposure: the factor that brings the 99th percentile of the finite values to 0.85."""
    finite = linear[np.isfinite(linear)]
    return 0.85 / max(float(np.percentile(finite, 99)) if finite.size else 0.0, 1e-3)


@dataclasses.dataclass(frozen=True)
class ColourPass:
    """How a render version makes its colour images (`colour_pass`)."""

    max_depth: int  # the path length limit a render of this version records by default
    roulette: bool  # Russian roulette from bounce 5 (Mitsuba's default), else none before max_depth
    median: bool  # `develop`'s median of the mean image, else each half's `clamp_fireflies`

    def rr_depth(self, max_depth: int) -> int:
        return 5 if self.roulette else max_depth

    def clean(self, half: np.ndarray) -> np.ndarray:
        """One half-render made finite (and firefly-clamped where this pass clamps) for `develop`."""
        return finite(half)[0] if self.median else clamp_fireflies(half)


def colour_pass(version: int) -> ColourPass:
    """Render version 8 on: paths to 16 bounces without Russian roulette, and a 3x3 median of the mean
    image in place of the firefly clamp. Before it the glass came out dark and speckled: against 64
    samples at 24 bounces (`experiments/glass_look.py`, 5 views of seed 0) its pixels were 44 sRGB levels
    too dark, RMS 66 levels (the rest 20); now 20 too dark, RMS 39 (the rest 17), for 1.27x the render
    time. Dark glitter on glass is what a real keyboard looks like: the mask head marked one on a real
    frame, with or without the raw depth's cues (docs/study.md)."""
    return ColourPass(16, False, True) if version >= 8 else ColourPass(8, True, False)


def develop(
    half_a: np.ndarray, half_b: np.ndarray, median: bool = True, k: float | None = None
) -> np.ndarray:
    """Two independent renders of a view at half the samples each (linear, finite) -> the sRGB image of
    their mean (uint8), denoised by non-local means as strongly as the render is noisy.

    `median` (render version 8 on): the mean image's 3x3 median first, in linear light, where the versions
    before clamped each half's fireflies (`clamp_fireflies`), which took the energy glass gets from its
    few bright paths and left it dark. k: the exposure factor (default: `exposure` of the mean image).

    Their difference measures the noise at no extra cost: half its standard deviation is the mean
    image's, in sRGB levels. At 8 samples it ranged from 11 to 37 levels over views (an HDR environment
    beside area lights is the noisiest); a denoiser strength of 0.8x that came closest to a 128-sample
    render of the same view (against a fixed strength of 4: 27.0 vs 27.5, 45.9 vs 55.5 levels RMS)."""
    mean = (half_a + half_b) / 2
    if median:
        mean = cv2.medianBlur(np.ascontiguousarray(mean, np.float32), 3)
    k = exposure(mean) if k is None else k
    a8, b8 = _srgb(half_a * k), _srgb(half_b * k)
    sigma = float(np.std(a8.astype(np.float32) - b8.astype(np.float32))) / 2
    h = float(np.clip(0.8 * sigma, 3.0, 20.0))
    return cv2.fastNlMeansDenoisingColored(_srgb(mean * k), None, h, h, 5, 15)


BLANK_SPREAD = 2  # uint8 levels: a colour image whose every channel spans fewer is blank (one flat colour)


def blank_image_problem(rgb8: np.ndarray) -> str | None:
    """Why a uint8 colour image is blank (None when it is not): one flat colour, black or not."""
    pixels = rgb8.reshape(-1, rgb8.shape[-1]).astype(np.int64)
    spread = int((pixels.max(0) - pixels.min(0)).max())
    if spread < BLANK_SPREAD:
        return f"it is one flat colour (every pixel within {spread} of {pixels[0].tolist()})"
    return None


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


def _view_names() -> list[str]:
    return [f.format(c=c) for c in (1, 2) for f in VIEW_FILES]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def perspective_problem(persp_dir: Path, settings: dict[str, Any]) -> str | None:
    """Why `persp_dir` is not a complete perspective of a render with `settings` (None when it is): its
    render.json is missing or unreadable, records other settings, or a file's checksum differs."""
    record_path = persp_dir / RECORD_NAME
    if not record_path.is_file():
        return f"no {RECORD_NAME} (not rendered, or interrupted)"
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError) as e:
        return f"unreadable {RECORD_NAME} ({e})"
    if not isinstance(record, dict) or record.get("settings") != settings:
        return f"{RECORD_NAME} records other render settings"
    for name, digest in (record.get("files") or {}).items():
        f = persp_dir / name
        if not f.is_file():
            return f"{name} is missing"
        if _sha256(f) != digest:
            return f"{name} does not match its checksum in {RECORD_NAME}"
    if sorted(record.get("files") or {}) != sorted(_view_names()):
        return f"{RECORD_NAME} does not list the ten view files"
    return None


def _split_scenes(num_scenes: int, test_fraction: float) -> tuple[list[int], list[int]]:
    n_test = 0 if num_scenes < 2 else min(num_scenes - 1, max(1, round(test_fraction * num_scenes)))
    ids = list(range(1, num_scenes + 1))
    return ids[: num_scenes - n_test], ids[num_scenes - n_test :]


def scene_rig(config: dict[str, Any], scene_id: int) -> dict[str, Any]:
    """The camera rig of scene `scene_id` of a render (drawn from (seed, scene_id, 0))."""
    rng = np.random.default_rng([config["seed"], scene_id, 0])
    w, h = config["image_size"]
    aspects = tuple(config["aspects"]) if config["aspects"] else ("4:3" if w / h < 1.55 else "16:9",)
    rig = sample_rig(w, aspects, rng)
    if not config["aspects"]:  # one fixed size: the caller's, whatever its exact aspect
        rig["size"] = [w, h]
        for k in ("K1", "K2"):
            rig[k][1, 2] = rig[k][1, 2] - (image_shape(w, aspects[0])[1] - h) / 2
    return rig


def _render_view(mi_scenes, owners, idx: int, C: np.ndarray, K: np.ndarray, scene, cfg, vrng, view_name):
    """One camera view: (rgb uint8, raw m, z_gt m, mask, normals); RuntimeError naming `view_name` when
    its colour image comes out blank."""
    full, empty = mi_scenes
    seed, half = int(vrng.integers(2**31 - 1)), max(1, cfg["spp"] // 2)
    colour, depth = colour_pass(cfg["version"]), cfg["max_depth"]
    rr_depth = colour.rr_depth(depth)
    halves = [colour.clean(mis.render_rgb(full, idx, half, seed + k, depth, rr_depth)) for k in (0, 1)]
    z_gt, obj, n_cam = mis.aov_pass(full, idx + 1, owners[0], C)
    z_bg, _, _ = mis.aov_pass(empty, idx + 1, owners[1], C)
    rgb8 = develop(*halves, median=colour.median)
    if (problem := blank_image_problem(rgb8)) is not None:
        raise RuntimeError(f"{view_name}: the rendered colour image is blank: {problem}")
    objs = scene["objects"]
    glass_ids = np.array([i for i, o in enumerate(objs) if o["glass"]], int)
    lossy_ids = np.array([i for i, o in enumerate(objs) if not o["glass"] and o["sensor_dropout"]], int)
    # A glass object's label is part of its mask (TransCG's masks cover the whole object, stickers too),
    # though the sensor sees it as opaque.
    parts = [i for i, o in enumerate(objs) if o.get("part_of") is not None and objs[o["part_of"]]["glass"]]
    raw = simulate_sensor(
        z_gt,
        z_bg,
        obj,
        glass_ids,
        lossy_ids,
        rgb8.mean(-1) / 255.0,
        n_cam,
        float(K[0, 0]),
        vrng,
        cfg["version"],
    )
    if cfg.get("sensor") == "stereo":  # off the glass, the stereo match; its own generator, from the view's
        glass = np.isin(obj, glass_ids) & (z_gt > 0)
        raw = active_stereo.simulate_active_stereo(scene, C, K, raw, glass, np.random.default_rng([seed, 2]))
    mask = np.isin(obj, [*glass_ids, *parts]) & (z_gt > 0)
    return rgb8, raw, z_gt, mask, n_cam


def render_scene(
    root: Path, scene_id: int, config: dict[str, Any], on_view: Callable[[], None] | None = None
):
    """Render scene `scene_id`'s missing perspectives, its calibration and metadata; returns the number of
    perspectives rendered."""
    from tdc_jax.files import write_png

    scene_dir = root / f"scene{scene_id}"
    P = config["perspectives_per_scene"]
    rig = scene_rig(config, scene_id)
    rng = np.random.default_rng([config["seed"], scene_id])
    fixed = config["version"] >= 7  # version 6 let walls cut objects and cameras stand behind walls
    scene = sample_scene(rng, wall_behind_objects=fixed)
    T12 = np.linalg.inv(rig["T21"])  # camera 2 to camera 1
    clearance = EYE_CLEARANCE_M if fixed else None
    poses = [sample_perspective(rng, scene, T12, clearance) for _ in range(P)]  # camera-1-to-world
    cams = [(C1, C1 @ T12) for C1 in poses]
    settings = {k: config[k] for k in sorted(config)}
    todo = [p for p in range(P) if perspective_problem(scene_dir / str(p), settings) is not None]
    for stale in [*scene_dir.glob(".*.tmp"), *scene_dir.glob("camera_intrinsics/.*.tmp")]:
        stale.unlink(missing_ok=True)  # an atomic write's temp file, left by a killed render
    calib = scene_dir / "camera_intrinsics"
    _write_npy_atomic(calib / INTRINSICS_NAMES[1][0], rig["K1"])
    _write_npy_atomic(calib / INTRINSICS_NAMES[2][0], rig["K2"])
    _write_npy_atomic(scene_dir / EXTRINSIC_NAME, rig["T21"])
    if todo:
        # One render thread: with several, the scalar variant's samples depend on which thread took which
        # block (measured: two renders in one process differed); parallelism comes from `workers`.
        mis.mitsuba(config["variant"], threads=1)
        size = tuple(rig["size"])
        sensors = []  # per perspective and camera: a path-tracing sensor, then a pixel-centre AOV sensor
        for C1, C2 in cams:
            for C, K in ((C1, rig["K1"]), (C2, rig["K2"])):
                sensors += [mis.sensor(C, K, size, config["spp"]), mis.sensor(C, K, size)]
        full, owner_full = mis.build_scene(scene, sensors, with_glass=True)
        empty, owner_empty = mis.build_scene(scene, sensors, with_glass=False)
    for p in todo:
        persp_dir = scene_dir / str(p)
        (persp_dir / RECORD_NAME).unlink(missing_ok=True)  # the record is written last, after the files
        for stale in persp_dir.glob(".*.tmp"):  # an atomic write's temp file, left by a killed render
            stale.unlink(missing_ok=True)
        # Per-view generator: a resumed render draws the same noise for a view whatever was done before.
        vrng = np.random.default_rng([config["seed"], scene_id, p, 1])
        for c in (1, 2):
            K = rig[f"K{c}"]
            rgb8, raw, z_gt, mask, n_cam = _render_view(
                (full, empty),
                (owner_full, owner_empty),
                4 * p + 2 * (c - 1),
                cams[p][c - 1],
                K,
                scene,
                config,
                vrng,
                f"scene{scene_id}/{p}/rgb{c}.png",
            )
            raw_u = _to_units(raw, c)
            write_png(persp_dir / f"rgb{c}.png", rgb8)
            write_png(persp_dir / f"depth{c}.png", raw_u)
            # The rendered depth everywhere (TransCG has it on the objects and the raw depth elsewhere):
            # a render knows the true depth of every pixel, holes included, so a network can learn it all.
            write_png(persp_dir / f"depth{c}-gt.png", _to_units(z_gt, c))
            write_png(persp_dir / f"depth{c}-gt-mask.png", mask.astype(np.uint8))
            write_png(persp_dir / f"depth{c}-gt-sn.png", _normal_png(n_cam))
        record = {"settings": settings, "files": {n: _sha256(persp_dir / n) for n in _view_names()}}
        _write_text_atomic(persp_dir / RECORD_NAME, json.dumps(record, indent=1))
        if on_view is not None:
            on_view()
    n_glass = sum(o["glass"] for o in scene["objects"])
    smeta = {
        "type": "isolated" if n_glass == 1 and len(scene["objects"]) == 1 else "cluttered",
        "split": config["splits"][str(scene_id)],
        "D435_valid_perspective_list": list(range(P)),
        "L515_valid_perspective_list": list(range(P)),
        "camera_models": rig["models"],
        "aspect": rig["aspect"],
        "image_size": rig["size"],
        "objects": [
            {k: o[k] for k in ("kind", "glass", "radius", "height", "x", "y", "lying")}
            | {"water": bool(o["water"])}
            for o in scene["objects"]
        ],
        "camera1_to_world": [C1.tolist() for C1, _ in cams],
    }
    _write_text_atomic(scene_dir / "metadata.json", json.dumps(smeta, indent=1))
    return len(todo)


def _validate_settings(config: dict[str, Any]) -> None:
    for name, lo in (("num_scenes", 1), ("spp", 1), ("perspectives_per_scene", 1)):
        v = config[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or int(v) != v or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        config[name] = int(v)
    if int(config["seed"]) != config["seed"] or config["seed"] < 0:
        raise ValueError(f"seed must be an integer >= 0, got {config['seed']!r}")
    if not 0.0 <= config["test_fraction"] < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {config['test_fraction']}")
    w, h = config["image_size"]
    if w * h > MAX_PIXELS:
        raise ValueError(f"image size {w}x{h} is over the limit of {MAX_PIXELS} pixels (4096x4096)")
    bad = [a for a in config["aspects"] or () if a not in ASPECT_CHOICES]
    if bad or (config["aspects"] is not None and not config["aspects"]):
        raise ValueError(f"aspects must be a non-empty list of {ASPECT_CHOICES}, got {config['aspects']!r}")


def _open_render_dir(root: Path, config: dict[str, Any]) -> Path:
    """Claim `root` for a render with these (validated) settings: a new or empty directory gets
    render_config.json; one holding it must hold the same settings. Anything else is refused, so a real
    dataset given by mistake never gets new files."""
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
            diff = {k: (old.get(k), config.get(k)) for k in old | config if old.get(k) != config.get(k)}
            if "splits" in diff:  # one entry per scene: name only which scenes moved
                old_splits, new_splits = old.get("splits") or {}, config["splits"]
                moved = sorted(
                    (s for s in old_splits | new_splits if old_splits.get(s) != new_splits.get(s)), key=int
                )
                diff["splits"] = (
                    f"{len(moved)} scenes differ ({', '.join(moved[:5])}{', ...' if len(moved) > 5 else ''})"
                )
            raise ValueError(
                f"{root} holds a render with other settings {diff} (old, new): use another "
                "out_dir or delete this one"
            )
    else:
        _write_text_atomic(cfg_path, json.dumps(config, indent=1))
    return root


def _worker_init(variant: str) -> None:
    """Each worker: its own process group (a terminal's Ctrl-C reaches only the parent, so Mitsuba never
    catches it and returns a partial image), killed if the parent dies, one render thread."""
    os.setpgrp()
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    mis.mitsuba(variant, threads=1)


def _render_task(args) -> tuple[int, dict[str, int]]:
    """In a worker: render one scene; (perspectives rendered, the Mitsuba warnings it logged)."""
    root, scene_id, config = args
    return render_scene(Path(root), scene_id, config), mis.take_warnings()


def warning_summary(counts: dict[str, int]) -> str | None:
    """One line for the Mitsuba warnings of a render (None when there were none)."""
    if not counts:
        return None
    top = sorted(counts.items(), key=lambda kv: -kv[1])
    kinds = "; ".join(f"{n} x {msg!r}" for msg, n in top[:3]) + ("; ..." if len(top) > 3 else "")
    return f"render: Mitsuba logged {sum(counts.values())} warnings ({kinds})"


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@contextlib.contextmanager
def _sigint_held():
    """SIGINT held for the block, then delivered. A Ctrl-C while the worker pool starts would cut a
    worker's start-up data (its EOFError traceback on the terminal) and leave the pool unterminated.
    Held by a recording handler, since any thread may catch a process's SIGINT and Python then runs the
    handler in the main thread; blocked too, so the workers inherit it blocked (their own process group
    keeps a terminal's Ctrl-C from them anyway). The resource tracker first: starting it unblocks SIGINT."""
    multiprocessing.resource_tracker.ensure_running()
    previous = signal.getsignal(signal.SIGINT)
    # Only where a handler of Python's can be set and restored, and the signal is not ignored anyway.
    hold = threading.current_thread() is threading.main_thread() and callable(previous)
    caught: list[int] = []
    if hold:
        signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if hold:
            signal.signal(signal.SIGINT, previous)
            if caught:
                signal.raise_signal(signal.SIGINT)  # to the handler it was meant for


def _render_scenes(root: Path, todo_scenes: list[int], config: dict[str, Any], workers: int, bar) -> None:
    """Render `todo_scenes` in `workers` processes (1: in this one), advancing `bar` (closed at the end);
    Mitsuba's warnings are summarised in one line on stderr. Ctrl-C stops the workers and re-raises."""
    warnings: collections.Counter[str] = collections.Counter()
    n_workers = max(1, min(int(workers), len(todo_scenes) or 1))
    pool = None
    try:
        if todo_scenes and n_workers > 1:
            ctx = multiprocessing.get_context("spawn")  # fork would copy the caller's threads (JAX's)
            with _sigint_held():
                pool = ctx.Pool(n_workers, initializer=_worker_init, initargs=(config["variant"],))
        if pool is not None:
            tasks = [(str(root), s, config) for s in todo_scenes]
            for n, counts in pool.imap_unordered(_render_task, tasks):
                bar.update(n)
                warnings.update(counts)
            pool.close()
            pool.join()
        else:
            mis.take_warnings()  # only this render's
            for s in todo_scenes:
                render_scene(root, s, config, on_view=lambda: bar.update(1))
            warnings.update(mis.take_warnings())
    except BaseException:
        if pool is not None:
            pool.terminate()
            pool.join()
        raise
    finally:
        bar.close()
        if (line := warning_summary(warnings)) is not None:
            print(line, file=sys.stderr)


def _scenes_to_render(root: Path, config: Mapping[str, Any]) -> tuple[list[int], int]:
    """(the scenes with a perspective or their metadata missing, the perspectives already complete)."""
    settings = {k: config[k] for k in sorted(config)}
    P, todo, done = config["perspectives_per_scene"], [], 0
    for s in range(1, config["num_scenes"] + 1):
        n_ok = sum(perspective_problem(root / f"scene{s}" / str(p), settings) is None for p in range(P))
        done += n_ok
        if n_ok < P or not (root / f"scene{s}" / "metadata.json").is_file():
            todo.append(s)
    return todo, done


def render_dataset(
    out_dir: PathLike,
    num_scenes: int,
    image_size: tuple[int, int] = (160, 120),
    spp: int = 16,
    seed: int = 0,
    perspectives_per_scene: int = 4,
    *,
    aspects: tuple[str, ...] | None = None,
    variant: str = "auto",
    workers: int = 1,
    version: int = RENDER_VERSION,
    test_fraction: float = 0.2,
    max_depth: int | None = None,
    sensor: str = SENSORS[0],
    progress: bool = True,
    contact_sheet: bool = True,
) -> Path:
    """Render (or finish rendering) a synthetic TransCG-layout dataset; returns its root.

    Args:
        out_dir: dataset root to create or resume.
        num_scenes: scenes scene1..sceneN; the last round(test_fraction * N) (at least 1 when N >= 2) form
            the test split.
        image_size: (W, H) of every image when `aspects` is None; else W, with each scene's H from its
            aspect (320 wide: 320x240 at 4:3, 320x180 at 16:9).
        spp: path-tracing samples per pixel of the RGB images.
        seed: everything rendered is a function of it (and of the Mitsuba variant).
        perspectives_per_scene: rig poses per scene (folders 0..P-1).
        aspects: image shapes drawn per scene, e.g. ("4:3", "16:9"); None: all at image_size.
        variant: Mitsuba variant, "auto" (llvm_ad_rgb where libLLVM >= 16 is found, else scalar_rgb).
        workers: render processes (1: in this process); the result does not depend on it.
        version: the generator's version, one of VERSIONS (an older one re-renders an older set exactly).
        max_depth: path length limit (glass needs several bounces); None: the version's, 8 before
            version 8 and 16 from it (`colour_pass`).
        sensor: what makes the raw depth, one of SENSORS: "statistical" (`synth.sensor`) or "stereo"
            (`synth.active_stereo`; measured at 160x120: 3.3x the render time; recorded in the settings).
        progress: show a tqdm bar (views, with rate and ETA).
        contact_sheet: write ROOT/contact_sheet.png (RGB, raw, ground truth, mask of the first views).

    Resuming with other settings raises ValueError (the folder's render_config.json records them).
    Ctrl-C stops the workers and raises KeyboardInterrupt; every perspective kept is complete.
    """
    from tqdm.auto import tqdm

    w, h = io.validate_image_size(image_size)
    num_scenes_ok = isinstance(num_scenes, int) and not isinstance(num_scenes, bool) and num_scenes >= 1
    if version not in VERSIONS:
        raise ValueError(f"render version {version!r}: this code renders versions {VERSIONS}")
    if sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")
    config = {
        "version": version,
        "num_scenes": num_scenes,
        "image_size": [w, h],
        "spp": spp,
        "seed": int(seed) if isinstance(seed, int | float) else seed,
        "perspectives_per_scene": perspectives_per_scene,
        "test_fraction": float(test_fraction),
        "max_depth": int(max_depth or colour_pass(version).max_depth),
        "aspects": list(aspects) if aspects is not None else None,
        "variant": mis.resolve_variant(variant),
    } | sensor_setting(sensor)
    _validate_settings(config)
    train, test = _split_scenes(config["num_scenes"], test_fraction) if num_scenes_ok else ([], [])
    config["splits"] = {str(s): ("train" if s in train else "test") for s in train + test}
    root = _open_render_dir(Path(out_dir), config)
    num_scenes, P = config["num_scenes"], config["perspectives_per_scene"]

    todo_scenes, done = _scenes_to_render(root, config)
    bar = tqdm(
        total=num_scenes * P,
        initial=done,
        unit="persp",
        desc="render",
        disable=not progress or not todo_scenes,  # a complete set shows no bar on every reuse
        dynamic_ncols=True,
    )
    _render_scenes(root, todo_scenes, config, workers, bar)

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
    if contact_sheet and (todo_scenes or not (root / "contact_sheet.png").is_file()):
        write_contact_sheet(root)
    return root


def write_contact_sheet(
    root: PathLike,
    max_views: int = 8,
    d_range: tuple[float, float] = (0.3, 1.5),
    *,
    seed: int | None = None,
    out: PathLike | None = None,
) -> Path:
    """A contact sheet, one row per camera-1 view: RGB, raw depth, ground truth, mask and the camera-2 RGB,
    read back from the written files; views of other shapes are letterboxed to the first view's width.

    seed None: the first perspectives of the first scenes; else `max_views` random ones drawn from `seed`.
    Written to `out` (default ROOT/contact_sheet.png).
    """
    from tdc_jax.files import write_png
    from tdc_jax.visualize import colorize_depth, image_grid

    root = Path(root)
    meta = io.read_json(root / "metadata.json", "dataset metadata.json")
    views = [(s, p) for s in meta["train"] + meta["test"] for p in range(meta["perspective_num"])]
    if seed is not None:
        pick = np.random.default_rng(seed).choice(len(views), size=min(max_views, len(views)), replace=False)
        views = [views[i] for i in sorted(pick)]
    rows, labels, width = [], [], None
    for s, p in views[:max_views]:
        d = root / f"scene{s}" / str(p)
        raw = io.read_depth16(d / "depth1.png") / DEPTH_SCALE[1]
        gt = io.read_depth16(d / "depth1-gt.png") / DEPTH_SCALE[1]
        panels = [
            io.read_rgb(d / "rgb1.png"),
            colorize_depth(raw, *d_range),
            colorize_depth(gt, *d_range),
            np.repeat(io.read_mask(d / "depth1-gt-mask.png")[..., None] * np.uint8(255), 3, axis=-1),
            io.read_rgb(d / "rgb2.png"),
        ]
        width = width or panels[0].shape[1]
        rows.append([_letterbox(x, width) for x in panels])
        labels.append([f"scene{s}/{p} rgb1", "raw depth1", "gt depth1", "mask1", "rgb2"])
    return write_png(Path(out) if out else root / "contact_sheet.png", image_grid(rows, labels))


def _letterbox(img: np.ndarray, width: int) -> np.ndarray:
    """`img` scaled to `width` and padded with black to a 4:3 height."""
    h, w = img.shape[:2]
    img = cv2.resize(img, (width, round(h * width / w)), interpolation=cv2.INTER_AREA) if w != width else img
    target = round(width * 3 / 4)
    pad = max(0, target - img.shape[0])
    return np.pad(img, [(pad // 2, pad - pad // 2), (0, 0)] + [(0, 0)] * (img.ndim - 2))
