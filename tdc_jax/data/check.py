"""`tdc-jax check-data`: read every file of a dataset and report every problem, not just the first.

The readers stop at the first bad file (which is what training wants); before a long run one wants the
full list: missing files, unreadable or truncated PNGs, 8-bit depth, calibration of the wrong shape,
mismatched image sizes, malformed metadata or metadata that disagrees with the folders, an empty split,
no transparent pixel anywhere, raw depth that is 0 everywhere or nowhere inside the model's plane range
(other units: `train` refuses such a set by the same test, `raw_depth_in_range_problem`; the problem
names the depth's range and the scale that would fit). A note says how much of the masked ground truth
lies outside the plane range.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tdc_jax.data import io

PathLike = str | os.PathLike

# The model's default plane range (ModelConfig.depth_min, depth_max), for the out-of-range note; a constant
# here because importing the model would pull JAX into a numpy-only scan.
DEFAULT_DEPTH_RANGE = (0.3, 1.5)
# Quantiles of each view's valid raw depth kept for the units hint.
RAW_SAMPLE_PER_VIEW = 64
# Unit mix-ups the hint tries (PNG values per metre over what the reader assumes): powers of ten (m, cm, mm,
# 0.1 mm) and the factor 4 between TransCG's cameras (mm and 1/4 mm). One is named as the fix when it puts
# at least UNITS_FIT_SHARE of the raw depth in range.
UNIT_FACTORS = (1e-3, 1e-2, 0.1, 0.25, 4.0, 10.0, 100.0, 1e3)
UNITS_FIT_SHARE = 0.8


@dataclass
class Report:
    """Outcome of a scan: `problems` (one line each, naming the file) and counts of what was checked.

    The pixel counts cover the reference view of each sample (TransCG's camera 1, each ClearPose frame) at
    the files' own resolution: what the readers turn into the network's mask and ground truth.
    """

    root: Path
    format: str
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # findings that are not errors
    files_checked: int = 0
    units_checked: int = 0  # perspectives (TransCG) or frames (ClearPose)
    views_read: int = 0  # reference views whose files all read
    masked_pixels: int = 0  # transparent mask & (gt > 0)
    masked_out_of_range: int = 0  # of those, ground truth outside the plane range
    raw_valid_pixels: int = 0  # raw depth > 0
    raw_in_range_pixels: int = 0  # raw depth inside the plane range (what the readers keep)
    zero_raw_files: list[str] = field(default_factory=list)  # raw depth PNGs that are 0 everywhere
    raw_sample: list = field(default_factory=list)  # per view, quantiles of its valid raw depth (metres)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        unit = "perspectives" if self.format == "transcg" else "frames"
        state = "OK" if self.ok else f"{len(self.problems)} problem(s)"
        counts = f"{self.units_checked} {unit}, {self.files_checked} files"
        return f"{self.format} dataset {self.root}: {counts}: {state}"

    def merge(self, other: Report) -> None:
        """Add a per-unit report (problems and counts; notes stay the caller's)."""
        self.problems += other.problems
        self.zero_raw_files += other.zero_raw_files
        self.raw_sample += other.raw_sample
        for name in _COUNTS:
            setattr(self, name, getattr(self, name) + getattr(other, name))


_COUNTS = (
    "files_checked",
    "units_checked",
    "views_read",
    "masked_pixels",
    "masked_out_of_range",
    "raw_valid_pixels",
    "raw_in_range_pixels",
)


def raw_depth_in_range_problem(
    in_range: int, views: int, what: str, depth_range: tuple[float, float]
) -> str | None:
    """The one test by which `train` (on samples spread over the training set) and `check-data` (on every
    view) refuse data for its raw depth: None when some of the `views` views (`what` they are) has raw depth
    inside the plane range (`in_range` pixels), else the line that says none has."""
    if in_range:
        return None
    d_min, d_max = depth_range
    return (
        f"none of the {views} {what} has raw depth inside the plane range [{d_min:g}, {d_max:g}] m: the "
        "network would see no depth"
    )


def _attempt(report: Report, fn: Callable[..., Any], *args: Any) -> Any:
    """Run one reader; a dataset error becomes a report line instead of stopping the scan."""
    try:
        return fn(*args)
    except (OSError, ValueError) as e:
        report.problems.append(str(e))
        return None


def _read_view(report: Report, files: dict[str, Path], readers: dict[str, Callable]) -> dict[str, Any] | None:
    """Read every file of one view; returns {key: array} when all read and share one size, else None."""
    arrays, shapes = {}, {}
    for key, path in files.items():
        report.files_checked += 1
        arr = _attempt(report, readers[key], path)
        if arr is not None:
            arrays[key], shapes[path] = arr, arr.shape
    if len(shapes) > 1 and _attempt(report, io.check_same_size, shapes) is None:
        return None
    if "rgb" in arrays:
        from tdc_jax.data.render import blank_image_problem

        if (problem := blank_image_problem(arrays["rgb"])) is not None:
            report.problems.append(f"{files['rgb']}: blank colour image: {problem}")
    return arrays if len(arrays) == len(files) else None


def _count_pixels(
    report: Report, raw_path: Path, raw_m, depth_gt, mask, depth_range: tuple[float, float]
) -> None:
    """Add one reference view's mask, ground-truth and raw-depth counts (raw_m and depth_gt in metres)."""
    out, masked = io.masked_gt_out_of_range(depth_gt, mask, *depth_range)
    valid = raw_m[raw_m > 0]
    report.views_read += 1
    report.masked_pixels += masked
    report.masked_out_of_range += out
    report.raw_valid_pixels += valid.size
    report.raw_in_range_pixels += int((io.clip_depth_range(valid, *depth_range) > 0).sum())
    if valid.size:  # its quantiles: a strided pick would alias with the image's columns
        report.raw_sample.append(np.quantile(valid, np.linspace(0.0, 1.0, RAW_SAMPLE_PER_VIEW)))
    if valid.size == 0:
        report.zero_raw_files.append(str(raw_path))


def _units_hint(report: Report, depth_range: tuple[float, float], units: str, scale: float) -> str:
    """What the raw depth of a set with none of it in the plane range looks like, read at `units` (`scale`
    units per metre), and the scale that would fit (a common factor that puts most of it in range, else the
    range of scales that puts its median there)."""
    d_min, d_max = depth_range
    metres = np.concatenate(report.raw_sample).astype(np.float64)
    lo, med, hi = np.percentile(metres, [1, 50, 99])
    share = {k: float(((metres / k >= d_min) & (metres / k <= d_max)).mean()) for k in UNIT_FACTORS}
    best = max(share, key=share.get)
    if share[best] >= UNITS_FIT_SHARE:
        fit = (
            f"at {best * scale:g} units per metre ({best:g}x that) {share[best]:.0%} of it would be in range"
        )
    else:
        fit = (
            f"a scale between {med * scale / d_max:.4g} and {med * scale / d_min:.4g} units per metre "
            f"({med / d_max:.3g}x to {med / d_min:.3g}x that) would put its median in range"
        )
    return (
        f"read at {units} the raw depth lies between {lo:.3g} and {hi:.3g} m (1st to 99th percentile; median "
        f"{med:.3g} m): the PNGs are likely in other units, and {fit}; if these distances are right, the "
        "plane range does not fit the scenes (--depth-range here; model.depth_min, depth_max in training)"
    )


def _dataset_findings(report: Report, depth_range: tuple[float, float], units: str, scale: float) -> None:
    """Problems and notes about the data as a whole, once every unit is scanned (raw depth read at `units`,
    `scale` units per metre)."""
    if report.views_read == 0:
        return  # nothing could be read: the file problems already say why
    unit = "perspective" if report.format == "transcg" else "frame"
    if report.masked_pixels == 0:
        report.problems.append(
            f"{report.root}: no transparent pixel in any of the {report.views_read} {unit}s read (every mask "
            "is empty or has no valid ground truth): training would see loss 0 and evaluation score nothing"
        )
    if report.raw_valid_pixels == 0:
        report.problems.append(
            f"{report.root}: raw depth is 0 in every one of the {report.views_read} {unit}s read: "
            "the network would get no depth input"
        )
    else:
        report.problems += [f"{path}: raw depth is 0 everywhere" for path in report.zero_raw_files]
        what = f"{unit}s read"
        problem = raw_depth_in_range_problem(report.raw_in_range_pixels, report.views_read, what, depth_range)
        if problem is not None:
            report.problems.append(
                f"{report.root}: {problem}; {_units_hint(report, depth_range, units, scale)}"
            )
    if report.masked_pixels:
        d_min, d_max = depth_range
        share = 100.0 * report.masked_out_of_range / report.masked_pixels
        report.notes.append(
            f"{report.masked_out_of_range} of {report.masked_pixels} masked ground-truth pixels "
            f"({share:.2f}%) lie outside the plane range {d_min:g}-{d_max:g} m: they are scored, but no "
            "plane reaches them"
            + (
                "; if that share is large, the plane range does not fit the scenes or the depth is in other "
                "units"
                if report.masked_out_of_range
                else ""
            )
        )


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
            report.merge(r)


def check_transcg(
    root: PathLike,
    progress: bool = True,
    threads: int | None = None,
    depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
) -> Report:
    """Scan a TransCG-layout dataset (real or rendered): metadata, calibration, every perspective's PNGs."""

    from tdc_jax.data import transcg

    root = Path(root)
    depth_range = io.validate_depth_range(depth_range)
    report = Report(root, "transcg")
    if not root.is_dir():
        report.problems.append(f"TransCG root directory not found: {root}")
        return report
    meta_path = root / "metadata.json"
    # A render writes the root metadata.json once every scene is done: without it, it was stopped.
    if not meta_path.exists() and (root / "render_config.json").is_file():
        report.problems.append(
            f"{root}: an interrupted tdc-jax render (render_config.json but no metadata.json, which the "
            f"render writes when every scene is done); rerun the same `tdc-jax render --out {root}` "
            "command to resume it"
        )
        return report
    meta = _attempt(report, io.read_json, meta_path, "TransCG root metadata.json")
    if meta is None:
        return report
    # Our renders record their settings and each perspective's checksums: verify them too.
    render_settings = None
    if (root / "render_config.json").is_file():
        config = _attempt(report, io.read_json, root / "render_config.json", "render config")
        render_settings = None if config is None else {k: config[k] for k in sorted(config)}
    calibration: dict[int, tuple] = {}  # scene id -> ({camera: K}, T_camera2_camera1)

    work: list[tuple[int, int]] = []
    for split in ("train", "test"):
        scene_ids = _attempt(report, transcg.split_scene_ids, meta, meta_path, split)
        if scene_ids is None:
            continue
        if not scene_ids:
            report.problems.append(f"{meta_path}: the '{split}' list of scene ids is empty")
            continue
        samples = 0
        for sid in scene_ids:
            scene_dir = root / f"scene{sid}"
            smeta = _attempt(report, transcg.read_scene_metadata, scene_dir / "metadata.json")
            if smeta is None:
                continue
            if smeta["split"] not in (None, split):
                report.problems.append(
                    f"{scene_dir / 'metadata.json'}: split '{smeta['split']}' but the root "
                    f"metadata lists the scene under '{split}'"
                )
            calib = _attempt(report, transcg.scene_calibration, root, scene_dir)
            if calib is not None:
                calibration[sid] = calib
                report.files_checked += 3
            samples += len(transcg.sample_perspectives(smeta))
            work += [(sid, p) for p in sorted(set().union(*smeta["perspectives"].values()))]
        if samples == 0:
            report.problems.append(
                f"{meta_path}: the '{split}' split has no sample: none of its scenes lists a perspective "
                "valid for both cameras"
            )

    readers = {"rgb": io.read_rgb, "depth": io.read_depth16, "gt": io.read_depth16, "mask": io.read_mask}

    def check_perspective(unit: tuple[int, int]) -> Report:
        r = Report(root, "transcg", units_checked=1)
        persp_dir = root / f"scene{unit[0]}" / str(unit[1])
        if not persp_dir.is_dir():
            r.problems.append(f"perspective folder not found: {persp_dir}")
            return r
        if render_settings is not None:
            from tdc_jax.data.render import RECORD_NAME, perspective_problem

            problem = perspective_problem(persp_dir, render_settings)
            if problem is not None:
                r.problems.append(f"{persp_dir / RECORD_NAME}: {problem}; rerun the render to finish it")
        for cam in transcg.CAMERAS:
            files = transcg.view_files(persp_dir, cam)
            view = _read_view(r, files, readers)
            if view is not None and cam == 1:  # the reference view: what becomes mask and ground truth
                raw, depth_gt = (view[k] / transcg.DEPTH_SCALE[cam] for k in ("depth", "gt"))
                _count_pixels(r, files["depth"], raw, depth_gt, view["mask"], depth_range)
        return r

    _scan(report, work, check_perspective, progress, "persp", threads or os.cpu_count() or 1)
    scale = transcg.DEPTH_SCALE[1]
    _dataset_findings(report, depth_range, f"TransCG's {scale:g} units per metre (camera 1)", scale)
    work = [(sid, p) for sid, p in work if sid in calibration]
    if work:
        _check_extrinsic(report, root, work, calibration)
    return report


def _check_extrinsic(report: Report, root: Path, work: list[tuple[int, int]], calibration: dict) -> None:
    """Does T_camera2_camera1 (and its direction) agree with what the two depth cameras measured?"""
    import numpy as np

    from tdc_jax.data.transcg import extrinsic_disagreement

    picks = work[:: max(1, len(work) // 5)][:5]
    fwd, inv = [], []
    for sid, p in picks:
        d = root / f"scene{sid}" / str(p)
        Ks, T = calibration[sid]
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


def check_clearpose(
    root: PathLike,
    progress: bool = True,
    threads: int | None = None,
    depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
) -> Report:
    """Scan every setK/sceneM of a ClearPose root: metadata.mat and each frame's four PNGs."""
    from tdc_jax.data.clearpose import (
        FRAME_SUFFIXES,
        pose_convention_residuals,
        read_scene_metadata,
        split_scenes,
        transparent_mask,
    )

    root = Path(root)
    depth_range = io.validate_depth_range(depth_range)
    report = Report(root, "clearpose")
    if not root.is_dir():
        report.problems.append(f"ClearPose root directory not found: {root}")
        return report
    scene_dirs = sorted(d for d in root.glob("set*/scene*") if d.is_dir())
    if not scene_dirs:
        report.problems.append(f"{root}: no setK/sceneM folders")
    work: list[tuple[Path, str, float]] = []
    frames_of: dict[Path, int] = {}
    for d in scene_dirs:
        report.files_checked += 1
        frames = _attempt(report, read_scene_metadata, d / "metadata.mat")
        if frames is None:
            continue
        frames_of[d] = len(frames)
        work += [(d, f, frames[f]["factor_depth"]) for f in sorted(frames, key=int)]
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
    # A partial download is normal (e.g. only the test sets), so a split with no scene is a note.
    for split in ("train", "test"):
        dirs = [
            d
            for set_id, scenes in split_scenes(split)
            for d in frames_of
            if d.parent.name == f"set{set_id}" and (scenes is None or d.name in {f"scene{s}" for s in scenes})
        ]
        frames = sum(frames_of[d] for d in dirs)
        report.notes.append(
            f"the paper's {split} split: {frames} frames in {len(dirs)} scenes on disk"
            + ("" if dirs else f" (training or evaluating on split='{split}' would find no sample)")
        )
    readers = {"rgb": io.read_rgb, "depth": io.read_depth16, "gt": io.read_depth16, "label": io.read_gray}

    def check_frame(unit: tuple[Path, str, float]) -> Report:
        r = Report(root, "clearpose", units_checked=1)
        d, f, factor_depth = unit
        files = {k: d / (f + sfx) for k, sfx in FRAME_SUFFIXES.items()}
        view = _read_view(r, files, readers)
        if view is not None:
            mask = transparent_mask(view["label"])
            raw, gt = (view[k] / factor_depth for k in ("depth", "gt"))
            _count_pixels(r, files["depth"], raw, gt, mask, depth_range)
        return r

    _scan(report, work, check_frame, progress, "frame", threads or os.cpu_count() or 1)
    scale = float(np.median([factor for _, _, factor in work])) if work else 1000.0
    _dataset_findings(report, depth_range, f"the metadata's factor_depth ({scale:g} units per metre)", scale)
    return report


def check_dataset(
    root: PathLike,
    format: str,
    progress: bool = True,
    threads: int | None = None,
    depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
) -> Report:
    """Scan a dataset of `format` "transcg" or "clearpose" with `threads` readers (default: one per CPU).

    `depth_range` (d_min, d_max) metres is the model's plane range: the report notes how much of the masked
    ground truth lies outside it.
    """
    if format == "transcg":
        return check_transcg(root, progress, threads, depth_range)
    if format == "clearpose":
        return check_clearpose(root, progress, threads, depth_range)
    raise ValueError(f"format must be 'transcg' or 'clearpose', got {format!r}")
