"""ClearPose (Chen et al., ECCV 2022) as a grain random-access source of two-view samples.

Layout::

    ROOT/setK/sceneM/metadata.mat        keyed by 6-digit frame id: camera_intrinsics (3, 3), factor_depth,
                                         rotation_translation_matrix (3, 4) camera-to-world, poses, ...
    ROOT/setK/sceneM/NNNNNN-color.png    RGB          NNNNNN-depth.png       raw depth (16-bit)
                     NNNNNN-depth_true.png            NNNNNN-label.png       object ids, 0 = background

A sample pairs frame i (reference) with frame i + frame_gap (source) of the same scene when that frame
exists. With camera-to-world poses C, X_src = inv(C_src) @ C_ref @ X_ref. Depth is divided by the frame's
factor_depth (1000); raw depth outside depth_range becomes 0, ground truth is kept whole;
mask = (1 <= label <= CLEARPOSE_MAX_TRANSPARENT_ID) & (depth_gt > 0): the transparent objects only.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

from tdc_jax.data import io

PathLike = str | os.PathLike

# label.png ids 1-63 are ClearPose's transparent objects; the opaque YCB/HOPE distractors of some test scenes
# have larger ids. ClearPose's own loaders drop those (`labels[labels > n_classes - 1] = 0`, n_classes = 64
# in its FFB6D dataset code): they are not transparent, so they are neither network input nor scored.
CLEARPOSE_MAX_TRANSPARENT_ID = 63
# The paper's split: (set, scenes); scenes None = every scene of that set on disk.
TRAIN_SCENES = [(1, [1, 2, 3, 4])] + [(s, [1, 2, 3, 4, 5]) for s in (4, 5, 6, 7)]
TEST_CATEGORIES: dict[str, list[tuple[int, list[int] | None]]] = {
    "new_background": [(1, [5])] + [(s, [6]) for s in (4, 5, 6, 7)],
    "heavy_occlusion": [(2, None), (3, None)],
    "translucent_cover": [(8, [4]), (9, [7, 8])],
    "opaque_distractor": [(8, [1, 2, 3])],
    "filled_liquid": [(8, [6]), (9, [9, 10])],
    "non_planar": [(8, [5]), (9, [11, 12])],
}
# "Set 1" comparisons (FDCT, TransCG trained on set 1 only): our choice, since the paper does not list the
# scenes: train on set1 scenes 1-4, test on set1 scene 5.
SET1_SPLITS = {"set1_train": [(1, [1, 2, 3, 4])], "set1_test": [(1, [5])]}
SPLITS = ("train", "test", "set1_train", "set1_test")
FRAME_SUFFIXES = {"rgb": "-color.png", "depth": "-depth.png", "gt": "-depth_true.png", "label": "-label.png"}


def split_scenes(split: str, category: str | None = None) -> list[tuple[int, list[int] | None]]:
    """(set, scenes) list of a split; `category` selects one test category (None = all six)."""
    if split not in SPLITS:
        raise ValueError(f"ClearPose split must be one of {SPLITS}, got {split!r}")
    if category is not None and split != "test":
        raise ValueError(f"category is only meaningful with split='test', got split={split!r}")
    if split == "train":
        return TRAIN_SCENES
    if split in SET1_SPLITS:
        return SET1_SPLITS[split]
    if category is None:
        return [entry for cat in TEST_CATEGORIES.values() for entry in cat]
    if category not in TEST_CATEGORIES:
        raise ValueError(
            f"ClearPose category must be one of {sorted(TEST_CATEGORIES)} or None, got {category!r}"
        )
    return TEST_CATEGORIES[category]


def transparent_mask(label: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of a label map that show a transparent object (1 <= id <= 63)."""
    return (label >= 1) & (label <= CLEARPOSE_MAX_TRANSPARENT_ID)


def _pose4(rt: Any, source: Path, frame: str) -> np.ndarray:
    rt = np.asarray(rt, dtype=np.float64)
    if rt.shape not in ((3, 4), (4, 4)):
        raise io.DatasetError(
            source, f"frame {frame}: rotation_translation_matrix must be 3x4, got shape {rt.shape}"
        )
    T = np.eye(4)
    T[:3] = rt[:3]
    return io.validate_rigid(T, f"{source} (frame {frame} rotation_translation_matrix)")


def _object_poses(entry: dict[str, Any]) -> dict[int, np.ndarray]:
    """{class id: (4, 4) object-to-camera} from a frame's cls_indexes and poses (3, 4, n); {} if absent."""
    if "poses" not in entry or "cls_indexes" not in entry:
        return {}
    cls = np.atleast_1d(np.asarray(entry["cls_indexes"])).astype(int).ravel()
    poses = np.asarray(entry["poses"], dtype=np.float64)
    if poses.ndim == 2:  # one object: loadmat squeezed the trailing axis
        poses = poses[..., None]
    if poses.shape[:2] != (3, 4) or poses.shape[2] != cls.size:
        return {}
    out = {}
    for i, c in enumerate(cls):
        P = np.eye(4)
        P[:3] = poses[:, :, i]
        out[int(c)] = P
    return out


def pose_convention_residuals(frames: dict[str, dict[str, Any]], max_pairs: int = 50) -> dict[str, float]:
    """How well each reading of rotation_translation_matrix keeps objects still in the world.

    A static object's world pose is C_a @ P_a in every frame a if C is camera-to-world (what the reader
    assumes), or inv(C_a) @ P_a if C were world-to-camera. Returns the median object-position disagreement
    in metres between frame pairs under each reading ("camera_to_world", "world_to_camera") and "pairs".
    """
    ids = sorted((f for f in frames if frames[f]["objects"]), key=int)
    res: dict[str, list[float]] = {"camera_to_world": [], "world_to_camera": []}
    step = max(1, len(ids) // (max_pairs + 1))
    for a, b in zip(ids[::step], ids[step::step], strict=False):
        fa, fb = frames[a], frames[b]
        for c in set(fa["objects"]) & set(fb["objects"]):
            Pa, Pb = fa["objects"][c], fb["objects"][c]
            res["camera_to_world"].append(float(np.linalg.norm((fa["C"] @ Pa - fb["C"] @ Pb)[:3, 3])))
            wa, wb = np.linalg.inv(fa["C"]) @ Pa, np.linalg.inv(fb["C"]) @ Pb
            res["world_to_camera"].append(float(np.linalg.norm((wa - wb)[:3, 3])))
    out = {k: float(np.median(v)) if v else float("nan") for k, v in res.items()}
    out["pairs"] = len(res["camera_to_world"])
    return out


def read_scene_metadata(path: PathLike) -> dict[str, dict[str, Any]]:
    """metadata.mat -> {frame id: {"K": (3, 3), "C": (4, 4) camera-to-world, "factor_depth": float,
    "objects": {class id: (4, 4) object-to-camera}}}."""
    p = io.require_file(path, "ClearPose metadata.mat")
    try:
        mat = scipy.io.loadmat(p, simplify_cells=True)
    except (ValueError, OSError, TypeError, NotImplementedError, scipy.io.matlab.MatReadError) as e:
        raise io.DatasetError(p, f"not a readable MATLAB file ({e})") from e
    frames: dict[str, dict[str, Any]] = {}
    for key, entry in mat.items():
        if key.startswith("__"):
            continue
        if not isinstance(entry, dict):
            raise io.DatasetError(p, f"entry {key!r} is not a struct of frame fields")
        for field in ("camera_intrinsics", "rotation_translation_matrix"):
            if field not in entry:
                raise io.DatasetError(p, f"frame {key} has no '{field}'")
        frames[key] = {
            "K": io.validate_intrinsics(entry["camera_intrinsics"], f"{p} (frame {key} camera_intrinsics)"),
            "C": _pose4(entry["rotation_translation_matrix"], p, key),
            "factor_depth": float(np.asarray(entry.get("factor_depth", 1000.0)).reshape(-1)[0]),
            "objects": _object_poses(entry),
        }
    if not frames:
        raise io.DatasetError(p, "holds no frames")
    return frames


class ClearPose:
    """Grain random-access source of ClearPose frame pairs (the sample dicts of `tdc_jax.data.pipeline`).

    Args:
        root: folder holding set1 ... set9.
        split: "train" (the paper's training scenes), "test", "set1_train" or "set1_test".
        category: with split="test", one of TEST_CATEGORIES (None = all six).
        frame_gap: the source is frame i + frame_gap (the paper: 40).
        image_size: output (W, H); ClearPose is 640x480.
        depth_range: (d_min, d_max) metres: raw depth outside it becomes 0 (ground truth is not clipped).
        num_source_views: V source frames i + k * frame_gap, k = 1..V (the paper: 1); a reference frame
            is used only when all V exist.

    Scenes of the split absent on disk are skipped with one warning naming them.
    Sample ids: "setK/sceneM/NNNNNN+NNNNNN" (reference + source frames).
    """

    def __init__(
        self,
        root: PathLike,
        split: str = "train",
        category: str | None = None,
        frame_gap: int = 40,
        image_size: tuple[int, int] = (640, 480),
        depth_range: tuple[float, float] = (0.3, 1.5),
        num_source_views: int = 1,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"ClearPose root directory not found: {self.root}")
        if int(frame_gap) != frame_gap or frame_gap < 1:
            raise ValueError(f"frame_gap must be a positive integer, got {frame_gap!r}")
        if int(num_source_views) != num_source_views or num_source_views < 1:
            raise ValueError(f"num_source_views must be a positive integer, got {num_source_views!r}")
        self.split, self.category, self.frame_gap = split, category, int(frame_gap)
        self.num_source_views = int(num_source_views)
        self.image_size = io.validate_image_size(image_size)
        self.d_min, self.d_max = io.validate_depth_range(depth_range)

        scene_dirs: list[Path] = []
        absent: list[str] = []
        for set_id, scenes in split_scenes(split, category):
            set_dir = self.root / f"set{set_id}"
            if scenes is None:
                found = (
                    sorted(
                        (d for d in set_dir.glob("scene*") if d.is_dir()), key=lambda d: int(d.name[5:] or 0)
                    )
                    if set_dir.is_dir()
                    else []
                )
                if not found:
                    absent.append(f"set{set_id}/*")
                scene_dirs += found
                continue
            for s in scenes:
                d = set_dir / f"scene{s}"
                (scene_dirs.append(d) if d.is_dir() else absent.append(f"set{set_id}/scene{s}"))
        if absent:
            warnings.warn(
                f"ClearPose {split}{'/' + category if category else ''}: scenes not found under {self.root} "
                f"and skipped: {', '.join(absent)}",
                stacklevel=2,
            )
        self.meta: dict[Path, dict[str, dict[str, Any]]] = {}
        self._items: list[tuple[Path, str, list[str]]] = []
        for d in scene_dirs:
            frames = read_scene_metadata(d / "metadata.mat")
            self.meta[d] = frames
            names = set(os.listdir(d))
            ids = sorted(frames, key=int)
            for f in ids:
                srcs = [
                    f"{int(f) + k * self.frame_gap:0{len(f)}d}" for k in range(1, self.num_source_views + 1)
                ]
                if any(g not in frames for g in srcs):
                    continue
                need = [f + FRAME_SUFFIXES[k] for k in FRAME_SUFFIXES] + [
                    g + FRAME_SUFFIXES["rgb"] for g in srcs
                ]
                missing = [n for n in need if n not in names]
                if missing:
                    raise FileNotFoundError(
                        f"ClearPose frame files listed in {d / 'metadata.mat'} are missing: "
                        + ", ".join(str(d / n) for n in missing)
                    )
                self._items.append((d, f, srcs))

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"ClearPose index {index} out of range for {len(self)} samples")
        d, f, srcs = self._items[index]
        mf = self.meta[d][f]
        paths = {k: d / (f + sfx) for k, sfx in FRAME_SUFFIXES.items()}
        rgb8 = io.read_rgb(paths["rgb"])
        raw = io.read_depth16(paths["depth"])
        gt = io.read_depth16(paths["gt"])
        label = io.read_gray(paths["label"])
        h, w = io.check_same_size(
            {paths[k]: a.shape for k, a in zip(paths, (rgb8, raw, gt, label), strict=True)}
        )
        size = self.image_size

        def metres(a: np.ndarray) -> np.ndarray:
            return io.resize_nearest(a, size).astype(np.float32) / np.float32(mf["factor_depth"])

        depth_raw = io.clip_depth_range(metres(raw), self.d_min, self.d_max)
        depth_gt = metres(gt)
        mask = transparent_mask(io.resize_nearest(label, size)) & (depth_gt > 0)
        K_ref = io.scale_intrinsics(mf["K"], size[0] / w, size[1] / h)

        def rgb(a: np.ndarray) -> np.ndarray:
            return io.resize_area(a, size).astype(np.float32) * (1.0 / 255.0)

        rgb_src, K_src, T_src_ref = [], [], []
        for g in srcs:
            mg, src8 = self.meta[d][g], io.read_rgb(d / (g + FRAME_SUFFIXES["rgb"]))
            rgb_src.append(rgb(src8))
            K_src.append(io.scale_intrinsics(mg["K"], size[0] / src8.shape[1], size[1] / src8.shape[0]))
            T_src_ref.append(np.linalg.inv(mg["C"]) @ mf["C"])  # X_src = inv(C_src) @ C_ref @ X_ref

        return {
            "rgb_ref": rgb(rgb8),
            "rgb_src": np.stack(rgb_src),
            "depth_raw": depth_raw,
            "depth_gt": depth_gt,
            "mask": mask,
            "K_ref": K_ref.astype(np.float32),
            "K_src": np.stack(K_src).astype(np.float32),
            "T_src_ref": np.stack(T_src_ref).astype(np.float32),
            "sample_id": f"{d.parent.name}/{d.name}/{f}+" + "+".join(srcs),
        }

    def __repr__(self) -> str:
        cat = f", category={self.category!r}" if self.category else ""
        return f"ClearPose(root={str(self.root)!r}, split={self.split!r}{cat}, samples={len(self)})"
