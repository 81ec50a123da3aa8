"""TransCG (Fang et al., RA-L 2022) as a grain random-access source of two-view samples.

Layout::

    ROOT/metadata.json                       {"train": [scene ids], "test": [...], "perspective_num", ...}
    ROOT/camera_intrinsics/1-camIntrinsics-D435.npy, 2-camIntrinsics-L515.npy   (3, 3) at the image size
    ROOT/T_camera2_camera1.npy               (4, 4), X_L515 = T @ X_D435 (or under calibration/, where
                                             TransCG's tooling keeps it, or camera_intrinsics/)
    ROOT/sceneN/metadata.json                {"D435_valid_perspective_list", "L515_valid_perspective_list",
                                              "type": "cluttered" | "isolated", "split"}
    ROOT/sceneN/P/rgb{c}.png depth{c}.png depth{c}-gt.png depth{c}-gt-mask.png   c = 1 (D435), 2 (L515)

One sample per perspective valid for both cameras: reference = camera 1 (D435), source = camera 2 (L515).
Conventions follow TransCG's own loader: depth / 1000 (D435) or / 4000 (L515); raw depth outside
`depth_range` set to 0; nearest-neighbour resize of depth and masks. Ground truth is not clipped (TransCG's
320x240 configs use 0-10 m, which drops no valid pixel), so every pixel of mask & (gt > 0) is scored.
We resize RGB by area averaging (TransCG uses nearest), sample nearest pixels at their centres and scale
the intrinsics to the output size (TransCG leaves them at 1280x720).

Isolated scenes: TransCG's loader keeps them (it reads every valid perspective of every scene in the
split) and differs only in its training loss mask, which for isolated scenes is every pixel with valid
ground truth rather than the transparent mask. This paper computes all losses and metrics on the
transparent mask, and the mask is also a network input, so we keep isolated scenes and use
mask = gt-mask & (gt > 0) for every scene (TransCG's evaluation mask); `include_isolated=False` drops them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from tdc_jax.data import io

PathLike = str | os.PathLike

CAMERAS = {1: "D435", 2: "L515"}
DEPTH_SCALE = {1: 1000.0, 2: 4000.0}  # integer PNG units per metre
INTRINSICS_NAMES = {
    1: ("1-camIntrinsics-D435.npy", "camIntrinsics-D435.npy"),
    2: ("2-camIntrinsics-L515.npy", "camIntrinsics-L515.npy"),
}
EXTRINSIC_NAME = "T_camera2_camera1.npy"
EXTRINSIC_FOLDERS = (".", "calibration", "camera_intrinsics")  # under ROOT, in the order looked at


def view_files(persp_dir: Path, cam: int) -> dict[str, Path]:
    """The four PNGs the reader needs for camera `cam` of one perspective folder."""
    return {
        "rgb": persp_dir / f"rgb{cam}.png",
        "depth": persp_dir / f"depth{cam}.png",
        "gt": persp_dir / f"depth{cam}-gt.png",
        "mask": persp_dir / f"depth{cam}-gt-mask.png",
    }


def _id(value: Any, path: Path, field: str) -> int:
    """A scene or perspective id: a non-negative int (or a string of digits, as folder names are)."""
    if isinstance(value, str) and value.isdigit():
        return int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise io.DatasetError(path, f"'{field}' holds {value!r}, which is not an id (a non-negative int)")
    return value


def _id_list(obj: dict[str, Any], path: Path, field: str) -> list[int]:
    if field not in obj:
        raise io.DatasetError(path, f"has no '{field}' list")
    if not isinstance(obj[field], list):
        raise io.DatasetError(path, f"'{field}' must be a list of ids, got {obj[field]!r}")
    return [_id(v, path, field) for v in obj[field]]


def split_scene_ids(meta: dict[str, Any], meta_path: Path, split: str) -> list[int]:
    """The scene ids the root metadata.json lists under `split` ("train" or "test"), validated."""
    return _id_list(meta, meta_path, split)


def read_scene_metadata(path: Path) -> dict[str, Any]:
    """A scene's metadata.json -> {"split": str | None, "type": "cluttered" | "isolated",
    "perspectives": {camera: [valid perspective ids]}}; DatasetError naming the file and the bad field."""
    meta = io.read_json(path, "TransCG scene metadata.json")
    split = meta.get("split")
    if split is not None and split not in ("train", "test"):
        raise io.DatasetError(path, f"'split' must be 'train' or 'test', got {split!r}")
    scene_type = meta.get("type", "cluttered")
    if scene_type not in ("cluttered", "isolated"):
        raise io.DatasetError(path, f"'type' must be 'cluttered' or 'isolated', got {scene_type!r}")
    perspectives = {c: _id_list(meta, path, f"{name}_valid_perspective_list") for c, name in CAMERAS.items()}
    return {"split": split, "type": scene_type, "perspectives": perspectives}


def sample_perspectives(scene: dict[str, Any]) -> list[int]:
    """Perspectives valid for both cameras (one sample each), in camera 1's order."""
    both = set(scene["perspectives"][2])
    return [p for p in scene["perspectives"][1] if p in both]


def find_intrinsics(root: Path, cam: int) -> Path:
    """Path of camera `cam`'s intrinsics file (current name first, then the older unnumbered one)."""
    for name in INTRINSICS_NAMES[cam]:
        p = root / "camera_intrinsics" / name
        if p.is_file():
            return p
    raise FileNotFoundError(
        f"intrinsics of camera {cam} ({CAMERAS[cam]}) not found: looked for "
        + ", ".join(str(root / "camera_intrinsics" / n) for n in INTRINSICS_NAMES[cam])
    )


def scene_calibration(
    root: Path, scene_dir: Path, extrinsic_path: PathLike | None = None
) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """({camera: K at full resolution}, T_camera2_camera1) of one scene: the scene folder's own
    calibration (our renders draw a rig per scene: scene_dir/camera_intrinsics/, scene_dir/
    T_camera2_camera1.npy) where it has one, else the dataset's (ROOT/camera_intrinsics/, ...)."""
    own = scene_dir / "camera_intrinsics"
    K = {
        c: io.read_npy_matrix(find_intrinsics(scene_dir if own.is_dir() else root, c), "intrinsics")
        for c in CAMERAS
    }
    T_own = scene_dir / EXTRINSIC_NAME
    T_path = T_own if extrinsic_path is None and T_own.is_file() else find_extrinsic(root, extrinsic_path)
    return K, io.read_npy_matrix(T_path, "rigid")


def find_extrinsic(root: Path, extrinsic_path: PathLike | None = None) -> Path:
    """Path of T_camera2_camera1.npy: the explicit path, else the first of ROOT/, ROOT/calibration/,
    ROOT/camera_intrinsics/ that holds it."""
    if extrinsic_path is not None:
        return io.require_file(extrinsic_path, "extrinsic T_camera2_camera1 (--extrinsic)")
    candidates = [(root / folder / EXTRINSIC_NAME) for folder in EXTRINSIC_FOLDERS]
    for p in candidates:
        if p.is_file():
            return p
    raise FileNotFoundError(
        "the D435->L515 extrinsic T_camera2_camera1.npy was not found (looked at "
        + ", ".join(str(p) for p in candidates)
        + "); TransCG's download may keep it elsewhere: pass its path (tdc-jax evaluate --extrinsic, "
        "tdc-jax train --set data.extrinsic_path=..., extrinsic_path= in Python)"
    )


RESIZE_MODES = ("stretch", "crop")


def aspect_crop(size: tuple[int, int], target: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, w, h): the centred window of an image of `size` (W, H) with `target`'s aspect ratio."""
    w, h = size
    tw, th = target
    if w * th > h * tw:  # wider than the target: crop the width
        cw = max(1, round(h * tw / th))
        return (w - cw) // 2, 0, cw, h
    ch = max(1, round(w * th / tw))
    return 0, (h - ch) // 2, w, ch


def _window(img: np.ndarray, win: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, w, h = win
    return img[y0 : y0 + h, x0 : x0 + w]


def _crop_K(K: np.ndarray, win: tuple[int, int, int, int]) -> np.ndarray:
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= win[0]
    K[1, 2] -= win[1]
    return K


def load_view(
    persp_dir: Path,
    cam: int,
    image_size: tuple[int, int],
    d_min: float,
    d_max: float,
    K_full: np.ndarray,
    resize: str = "stretch",
) -> dict[str, np.ndarray]:
    """Read, validate and resize one camera's view.

    resize: "stretch" brings the whole view to image_size (TransCG's protocol: 1280x720 -> 320x240);
    "crop" first takes the centred window of image_size's aspect ratio, so nothing is stretched.

    Returns rgb (H, W, 3) float32 in [0, 1] RGB order, depth_raw (H, W) float32 metres with 0 where invalid
    or outside [d_min, d_max], depth_gt (H, W) float32 metres with 0 only where invalid (not clipped),
    mask (H, W) bool = gt-mask & (gt > 0), K (3, 3) float32 at (W, H).
    """
    files = view_files(persp_dir, cam)
    rgb8 = io.read_rgb(files["rgb"])
    raw = io.read_depth16(files["depth"])
    gt = io.read_depth16(files["gt"])
    gt_mask = io.read_mask(files["mask"])
    h, w = io.check_same_size(
        {
            files["rgb"]: rgb8.shape,
            files["depth"]: raw.shape,
            files["gt"]: gt.shape,
            files["mask"]: gt_mask.shape,
        }
    )
    if resize == "crop":
        win = aspect_crop((w, h), image_size)
        rgb8, raw, gt, gt_mask = (_window(x, win) for x in (rgb8, raw, gt, gt_mask))
        K_full, (h, w) = _crop_K(K_full, win), rgb8.shape[:2]
    # Area-averaging the uint8 image is 3x faster than in float; it costs at most half a grey level.
    rgb = io.resize_area(rgb8, image_size).astype(np.float32) * (1.0 / 255.0)
    scale = DEPTH_SCALE[cam]
    depth_raw = io.clip_depth_range(
        io.resize_nearest(raw, image_size).astype(np.float32) / scale, d_min, d_max
    )
    depth_gt = io.resize_nearest(gt, image_size).astype(np.float32) / scale
    mask = io.resize_nearest(gt_mask, image_size) & (depth_gt > 0)
    K = io.scale_intrinsics(K_full, image_size[0] / w, image_size[1] / h)
    return {
        "rgb": rgb,
        "depth_raw": depth_raw,
        "depth_gt": depth_gt,
        "mask": mask,
        "K": K.astype(np.float32),
    }


def load_source_rgb(
    persp_dir: Path, cam: int, image_size: tuple[int, int], K_full: np.ndarray, resize: str = "stretch"
) -> dict[str, np.ndarray]:
    """Only what a source view needs: rgb (H, W, 3) float32 [0, 1] and K (3, 3) scaled to (W, H)."""
    path = view_files(persp_dir, cam)["rgb"]
    rgb8 = io.read_rgb(path)
    if resize == "crop":
        win = aspect_crop((rgb8.shape[1], rgb8.shape[0]), image_size)
        rgb8, K_full = _window(rgb8, win), _crop_K(K_full, win)
    rgb = io.resize_area(rgb8, image_size).astype(np.float32) * (1.0 / 255.0)
    K = io.scale_intrinsics(K_full, image_size[0] / rgb8.shape[1], image_size[1] / rgb8.shape[0])
    return {"rgb": rgb, "K": K.astype(np.float32)}


def extrinsic_disagreement(
    persp_dir: Path, K_full: dict[int, np.ndarray], T_21: np.ndarray, size: tuple[int, int] = (320, 240)
) -> float:
    """Median |depth2 - z| (metres) when camera 1's raw depth is moved by T_21 and looked up in camera 2.

    Raw depth off the glass is what both sensors measure well, so with the right T_21 and intrinsics the
    two agree to sensor noise; NaN when no point lands on valid camera-2 depth.
    """
    views = [load_view(persp_dir, c, size, 0.05, 10.0, K_full[c]) for c in (1, 2)]
    d1, d2 = (np.where(v["mask"], 0.0, v["depth_raw"]) for v in views)
    v, u = np.nonzero(d1 > 0)
    X = np.linalg.inv(views[0]["K"].astype(np.float64)) @ np.stack([u, v, np.ones_like(u)]) * d1[v, u]
    Xs = T_21[:3, :3] @ X + T_21[:3, 3:]
    front = Xs[2] > 1e-3
    p = views[1]["K"].astype(np.float64) @ Xs[:, front]
    u2, v2 = np.rint(p[0] / p[2]).astype(int), np.rint(p[1] / p[2]).astype(int)
    inside = (u2 >= 0) & (u2 < size[0]) & (v2 >= 0) & (v2 < size[1])
    z2 = d2[v2[inside], u2[inside]]
    err = np.abs(z2 - Xs[2, front][inside])[z2 > 0]
    return float(np.median(err)) if err.size else float("nan")


class TransCG:
    """Grain random-access source of TransCG two-view samples (the sample dicts of `tdc_jax.data.pipeline`).

    Args:
        root: dataset root (the folder holding metadata.json).
        split: "train" or "test" (scene lists from the root metadata.json, checked against each scene's own).
        image_size: output (W, H); 320x240 is the paper's TransCG setting.
        depth_range: (d_min, d_max) metres: raw depth outside it becomes 0 (ground truth is not clipped).
        extrinsic_path: explicit T_camera2_camera1.npy when it is not under root.
        scenes: optional subset of scene ids (must belong to the split).
        include_isolated: keep scenes whose metadata type is "isolated" (TransCG keeps them).
        resize: "stretch" (TransCG's protocol) or "crop" (the centred window of image_size's aspect
            first; for sets that mix 4:3 and 16:9 views).
        both_cameras: two samples per perspective, each camera once the reference (the other its
            source, T inverted); False: camera 1 (D435) is the reference, as in TransCG.

    Each scene's calibration is its own folder's where it has one (`scene_calibration`).

    Sample keys: rgb_ref (H, W, 3), rgb_src (1, H, W, 3), depth_raw, depth_gt (H, W) metres, mask (H, W) bool,
    K_ref (3, 3), K_src (1, 3, 3), T_src_ref (1, 4, 4) (= T_camera2_camera1), sample_id "sceneN/P" (with
    both_cameras: "sceneN/P/camC").
    """

    def __init__(
        self,
        root: PathLike,
        split: str = "train",
        image_size: tuple[int, int] = (320, 240),
        depth_range: tuple[float, float] = (0.3, 1.5),
        extrinsic_path: PathLike | None = None,
        scenes: list[int] | None = None,
        include_isolated: bool = True,
        resize: str = "stretch",
        both_cameras: bool = False,
    ):
        if split not in ("train", "test"):
            raise ValueError(f"TransCG split must be 'train' or 'test', got {split!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"TransCG root directory not found: {self.root}")
        self.split = split
        self.image_size = io.validate_image_size(image_size)
        self.d_min, self.d_max = io.validate_depth_range(depth_range)

        meta_path = self.root / "metadata.json"
        meta = io.read_json(meta_path, "TransCG root metadata.json")
        split_scenes = split_scene_ids(meta, meta_path, split)
        if scenes is not None:
            unknown = sorted(set(int(s) for s in scenes) - set(split_scenes))
            if unknown:
                raise ValueError(f"scenes {unknown} are not in the {split!r} split of {meta_path}")
            split_scenes = [s for s in split_scenes if s in set(int(x) for x in scenes)]

        if resize not in RESIZE_MODES:
            raise ValueError(f"TransCG resize must be one of {RESIZE_MODES}, got {resize!r}")
        self.resize, self.both_cameras = resize, bool(both_cameras)
        self.calibration: dict[int, tuple[dict[int, np.ndarray], np.ndarray]] = {}

        self.scene_types: dict[int, str] = {}
        self._items: list[tuple[int, int, int]] = []  # (scene, perspective, reference camera)
        for sid in split_scenes:
            scene_dir = self.root / f"scene{sid}"
            if not scene_dir.is_dir():
                raise FileNotFoundError(f"scene folder listed in {meta_path} not found: {scene_dir}")
            smeta_path = scene_dir / "metadata.json"
            smeta = read_scene_metadata(smeta_path)
            if smeta["split"] not in (None, split):
                raise io.DatasetError(
                    smeta_path,
                    f"scene is listed under '{split}' in {meta_path} but its own split is '{smeta['split']}'",
                )
            self.calibration[sid] = scene_calibration(self.root, scene_dir, extrinsic_path)
            self.scene_types[sid] = smeta["type"]
            if smeta["type"] == "isolated" and not include_isolated:
                continue
            persps = sample_perspectives(smeta)
            present = {e.name for e in os.scandir(scene_dir) if e.is_dir()}
            missing = [p for p in persps if str(p) not in present]
            if missing:
                raise FileNotFoundError(
                    f"{smeta_path} lists perspectives whose folders are missing in {scene_dir}: "
                    f"{missing[:10]}" + (" ..." if len(missing) > 10 else "")
                )
            self._items.extend((sid, p, c) for p in persps for c in ((1, 2) if both_cameras else (1,)))

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"TransCG index {index} out of range for {len(self)} samples")
        sid, p, ref_cam = self._items[index]
        src_cam = 3 - ref_cam
        persp_dir = self.root / f"scene{sid}" / str(p)
        K_full, T_21 = self.calibration[sid]
        T = T_21 if ref_cam == 1 else np.linalg.inv(T_21)
        ref = load_view(
            persp_dir, ref_cam, self.image_size, self.d_min, self.d_max, K_full[ref_cam], self.resize
        )
        src = load_source_rgb(persp_dir, src_cam, self.image_size, K_full[src_cam], self.resize)
        return {
            "rgb_ref": ref["rgb"],
            "rgb_src": src["rgb"][None],
            "depth_raw": ref["depth_raw"],
            "depth_gt": ref["depth_gt"],
            "mask": ref["mask"],
            "K_ref": ref["K"],
            "K_src": src["K"][None],
            "T_src_ref": T.astype(np.float32)[None],
            "sample_id": f"scene{sid}/{p}" + (f"/cam{ref_cam}" if self.both_cameras else ""),
        }

    def __repr__(self) -> str:
        return (
            f"TransCG(root={str(self.root)!r}, split={self.split!r}, samples={len(self)}, "
            f"image_size={self.image_size})"
        )
