"""`tdc-jax check-data`: read every file of a dataset and report every problem, not just the first.

The readers stop at the first bad file (which is what training wants); before a long run one wants the
full list: missing files, unreadable or truncated PNGs, 8-bit depth, calibration of the wrong shape,
mismatched image sizes, metadata that disagrees with the folders.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tdc_jax.data import io

PathLike = str | os.PathLike


@dataclass
class Report:
    """Outcome of a scan: `problems` (one line each, naming the file) and counts of what was checked."""

    root: Path
    format: str
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # findings that are not errors
    files_checked: int = 0
    units_checked: int = 0  # perspectives (TransCG) or frames (ClearPose)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        unit = "perspectives" if self.format == "transcg" else "frames"
        state = "OK" if self.ok else f"{len(self.problems)} problem(s)"
        counts = f"{self.units_checked} {unit}, {self.files_checked} files"
        return f"{self.format} dataset {self.root}: {counts}: {state}"


def _attempt(report: Report, fn: Callable[..., Any], *args: Any) -> Any:
    """Run one reader; a dataset error becomes a report line instead of stopping the scan."""
    try:
        return fn(*args)
    except (OSError, ValueError) as e:
        report.problems.append(str(e))
        return None


def _read_view(report: Report, files: dict[str, Path], readers: dict[str, Callable]) -> None:
    shapes = {}
    for key, path in files.items():
        report.files_checked += 1
        arr = _attempt(report, readers[key], path)
        if arr is not None:
            shapes[path] = arr.shape
    if len(shapes) > 1:
        _attempt(report, io.check_same_size, shapes)


def _scan(
    report: Report, units: list, check_unit: Callable[[Any], Report], progress: bool, unit: str, threads: int
) -> None:
    """Run check_unit over units on a thread pool (PNG decoding releases the GIL), merging the per-unit
    reports in order so the problem list reads the same however many threads ran."""
    from concurrent.futures import ThreadPoolExecutor

    from tqdm.auto import tqdm

    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        results = pool.map(check_unit, units)
        for r in tqdm(
            results, total=len(units), desc="check-data", unit=unit, disable=not progress, dynamic_ncols=True
        ):
            report.problems += r.problems
            report.files_checked += r.files_checked
            report.units_checked += r.units_checked


def check_transcg(root: PathLike, progress: bool = True, threads: int | None = None) -> Report:
    """Scan a TransCG-layout dataset (real or rendered): metadata, calibration, every perspective's PNGs."""

    from tdc_jax.data import transcg

    root = Path(root)
    report = Report(root, "transcg")
    meta = _attempt(report, io.read_json, root / "metadata.json", "TransCG root metadata.json")
    Ks = {}
    for cam in transcg.CAMERAS:
        path = _attempt(report, transcg.find_intrinsics, root, cam)
        if path is not None:
            report.files_checked += 1
            Ks[cam] = _attempt(report, io.read_npy_matrix, path, "intrinsics")
    path = _attempt(report, transcg.find_extrinsic, root)
    T = None
    if path is not None:
        report.files_checked += 1
        T = _attempt(report, io.read_npy_matrix, path, "rigid")
    if meta is None:
        return report

    work: list[tuple[int, int]] = []
    for split in ("train", "test"):
        for sid in meta.get(split, []):
            scene_dir = root / f"scene{sid}"
            smeta = _attempt(report, io.read_json, scene_dir / "metadata.json", "TransCG scene metadata.json")
            if smeta is None:
                continue
            if smeta.get("split", split) != split:
                report.problems.append(
                    f"{scene_dir / 'metadata.json'}: split '{smeta.get('split')}' but the root "
                    f"metadata lists the scene under '{split}'"
                )
            persps = sorted(
                {int(p) for p in smeta.get("D435_valid_perspective_list", [])}
                | {int(p) for p in smeta.get("L515_valid_perspective_list", [])}
            )
            work += [(int(sid), p) for p in persps]

    readers = {"rgb": io.read_rgb, "depth": io.read_depth16, "gt": io.read_depth16, "mask": io.read_mask}

    def check_perspective(unit: tuple[int, int]) -> Report:
        r = Report(root, "transcg", units_checked=1)
        persp_dir = root / f"scene{unit[0]}" / str(unit[1])
        if not persp_dir.is_dir():
            r.problems.append(f"perspective folder not found: {persp_dir}")
            return r
        for cam in transcg.CAMERAS:
            _read_view(r, transcg.view_files(persp_dir, cam), readers)
        return r

    _scan(report, work, check_perspective, progress, "persp", threads or os.cpu_count() or 1)
    if T is not None and len(Ks) == 2 and all(K is not None for K in Ks.values()) and work:
        _check_extrinsic(report, root, work, Ks, T)
    return report


def _check_extrinsic(report: Report, root: Path, work: list[tuple[int, int]], Ks: dict, T) -> None:
    """Does T_camera2_camera1 (and its direction) agree with what the two depth cameras measured?"""
    import numpy as np

    from tdc_jax.data.transcg import extrinsic_disagreement

    picks = work[:: max(1, len(work) // 5)][:5]
    fwd, inv = [], []
    for sid, p in picks:
        d = root / f"scene{sid}" / str(p)
        try:
            fwd.append(extrinsic_disagreement(d, Ks, T))
            inv.append(extrinsic_disagreement(d, Ks, np.linalg.inv(T)))
        except (OSError, ValueError):
            continue  # its files are already reported
    if not fwd or np.all(np.isnan(fwd)):
        return
    f, i = float(np.nanmedian(fwd)), float(np.nanmedian(inv))
    line = (
        f"extrinsic check on {len(fwd)} perspectives: camera-1 raw depth moved by T_camera2_camera1 meets "
        f"camera-2 raw depth to {f * 1e3:.1f} mm (median); with the inverse T: {i * 1e3:.1f} mm"
    )
    report.notes.append(line)
    if i < 0.02 and i < 0.5 * f:
        report.problems.append(
            f"{root}: T_camera2_camera1 looks inverted (X_cam1 = T @ X_cam2): {line}; pass the inverse"
        )


def check_clearpose(root: PathLike, progress: bool = True, threads: int | None = None) -> Report:
    """Scan every setK/sceneM of a ClearPose root: metadata.mat and each frame's four PNGs."""
    from tdc_jax.data.clearpose import FRAME_SUFFIXES, pose_convention_residuals, read_scene_metadata

    root = Path(root)
    report = Report(root, "clearpose")
    if not root.is_dir():
        report.problems.append(f"ClearPose root directory not found: {root}")
        return report
    scene_dirs = sorted(d for d in root.glob("set*/scene*") if d.is_dir())
    if not scene_dirs:
        report.problems.append(f"{root}: no setK/sceneM folders")
    work: list[tuple[Path, str]] = []
    for d in scene_dirs:
        report.files_checked += 1
        frames = _attempt(report, read_scene_metadata, d / "metadata.mat")
        if frames is None:
            continue
        work += [(d, f) for f in sorted(frames, key=int)]
        # The reader takes rotation_translation_matrix as camera-to-world; objects that stay still in the
        # world across frames under the opposite reading mean it is wrong for this scene.
        r = pose_convention_residuals(frames)
        if r["pairs"] and r["world_to_camera"] < 0.5 * r["camera_to_world"]:
            report.problems.append(
                f"{d / 'metadata.mat'}: rotation_translation_matrix looks world-to-camera, not "
                f"camera-to-world "
                f"(objects move {r['camera_to_world']:.3f} m between frames read as camera-to-world, "
                f"{r['world_to_camera']:.3f} m read as world-to-camera): relative poses would be inverted"
            )
    readers = {"rgb": io.read_rgb, "depth": io.read_depth16, "gt": io.read_depth16, "label": io.read_gray}

    def check_frame(unit: tuple[Path, str]) -> Report:
        r = Report(root, "clearpose", units_checked=1)
        d, f = unit
        _read_view(r, {k: d / (f + sfx) for k, sfx in FRAME_SUFFIXES.items()}, readers)
        return r

    _scan(report, work, check_frame, progress, "frame", threads or os.cpu_count() or 1)
    return report


def check_dataset(root: PathLike, format: str, progress: bool = True, threads: int | None = None) -> Report:
    """Scan a dataset of `format` "transcg" or "clearpose" with `threads` readers (default: one per CPU)."""
    if format == "transcg":
        return check_transcg(root, progress, threads)
    if format == "clearpose":
        return check_clearpose(root, progress, threads)
    raise ValueError(f"format must be 'transcg' or 'clearpose', got {format!r}")
