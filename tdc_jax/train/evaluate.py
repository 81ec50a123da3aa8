"""Validation / test evaluation: jitted forward + TransCG metrics, and PNGs of the first few images.

`evaluate(model, batches)` scores the restored depth, both branch depths and the raw input depth with
`tdc_jax.metrics` (DESIGN.md §5: per image over mask & gt > 0, averaged over non-empty images). Used by
the train loop for validation and by `tdc-jax evaluate`.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import re
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from tdc_jax import visualize as vis
from tdc_jax.metrics import METRIC_KEYS, MetricAccumulator, per_image_metrics

# Predictions scored, in the order the result dict and the table list them; "raw" is the input depth.
PRED_KEYS: tuple[str, ...] = ("depth", "depth_single", "depth_multi")
RESULT_KEYS: tuple[str, ...] = (*PRED_KEYS, "raw")
# Keys evaluate itself reads from a batch (the model reads its own subset of the ARRAY_KEYS).
_REQUIRED_KEYS = ("rgb_ref", "depth_raw", "depth_gt", "mask")
# Colour scale of the error maps: a fixed 10 cm makes maps of different runs comparable.
ERROR_MAP_MAX_M = 0.1
IMAGE_KINDS: tuple[str, ...] = (
    "rgb",
    "raw",
    "gt",
    "depth",
    "depth_single",
    "depth_multi",
    "conf_multi",
    "error",
    "mask",
)


# The per-pixel maps the forward pass hands back to the host (not the (B, D, H, W) probability volumes).
MAP_KEYS: tuple[str, ...] = (*PRED_KEYS, "conf_multi", "conf_single")


@functools.partial(jax.jit, static_argnums=0)
def _forward_maps(
    graphdef: nnx.GraphDef, state: nnx.State, batch: dict[str, jax.Array]
) -> dict[str, jax.Array]:
    out = nnx.merge(graphdef, state)(batch)
    return {k: out[k] for k in MAP_KEYS}


def _eval_split(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State]:
    """GraphDef + state of `model` in eval mode, through a view: the caller's module is not modified."""
    view = nnx.view(model, deterministic=True, use_running_average=True, raise_if_not_found=False)
    return nnx.split(view)


def forward_maps(model: nnx.Module, batch: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
    """Jitted eval-mode forward pass: batch (leading B, numeric arrays only) -> MAP_KEYS maps (B, H, W).

    One compiled program per (network structure, batch shapes), shared by `evaluate` and
    `tdc_jax.predict`: the jit cache is keyed on the static GraphDef, so reloading a checkpoint of the
    same network reuses it.
    """
    graphdef, state = _eval_split(model)
    return _forward_maps(graphdef, state, dict(batch))


@jax.jit
def _batch_metrics(maps: dict[str, jax.Array], depth_raw: jax.Array, depth_gt: jax.Array, mask: jax.Array):
    """Per-image metrics (B,) of every prediction and of the raw input depth."""
    preds = {k: maps[k] for k in PRED_KEYS}
    preds["raw"] = depth_raw
    return {name: per_image_metrics(p, depth_gt, mask) for name, p in preds.items()}


def _numeric(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The numeric arrays of a batch (what may enter jit); string ids stay on the host."""
    missing = [k for k in _REQUIRED_KEYS if k not in batch]
    if missing:
        raise ValueError(f"evaluate: batch is missing keys {missing} (has {sorted(batch)})")
    out = {}
    for k, v in batch.items():
        a = np.asarray(v)
        if a.dtype.kind in "biuf":
            out[k] = a
    return out


def _pad_to(arrays: dict[str, np.ndarray], size: int) -> dict[str, np.ndarray]:
    """Repeat the last image so a short final batch reuses the compiled shape (padding is sliced off)."""
    n = next(iter(arrays.values())).shape[0]
    if n == size:
        return arrays
    idx = np.minimum(np.arange(size), n - 1)
    return {k: v[idx] for k, v in arrays.items()}


def _safe_name(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s).strip("_")[:80] or "sample"


def _depth_range(model: Any, gt: np.ndarray) -> tuple[float, float]:
    """Colour range of the depth maps: the model's plane range, else the ground truth's valid range."""
    cfg = getattr(model, "config", None)
    if cfg is not None and hasattr(cfg, "depth_min") and hasattr(cfg, "depth_max"):
        return float(cfg.depth_min), float(cfg.depth_max)
    valid = gt[gt > 0]
    if valid.size == 0:
        return 0.3, 1.5
    lo, hi = float(valid.min()), float(valid.max())
    return lo, max(hi, lo + 1e-3)


def render_sample_images(
    sample: Mapping[str, np.ndarray], preds: Mapping[str, np.ndarray], d_min: float, d_max: float
) -> dict[str, np.ndarray]:
    """uint8 RGB images of one sample, keyed by IMAGE_KINDS.

    sample: rgb_ref (H,W,3) in [0,1], depth_raw, depth_gt (H,W) metres, mask (H,W) bool;
    preds: depth, depth_single, depth_multi, conf_multi (H,W). The error map is |depth - gt| over
    mask & gt > 0 (the scored pixels), black elsewhere, full colour at ERROR_MAP_MAX_M.
    """
    gt = np.asarray(sample["depth_gt"], np.float32)
    mask = np.asarray(sample["mask"], bool)
    scored = mask & (gt > 0)
    err = np.abs(np.asarray(preds["depth"], np.float32) - gt)
    return {
        "rgb": vis.to_uint8_rgb(np.asarray(sample["rgb_ref"], np.float32)),
        "raw": vis.colorize_depth(sample["depth_raw"], d_min, d_max),
        "gt": vis.colorize_depth(gt, d_min, d_max),
        "depth": vis.colorize_depth(preds["depth"], d_min, d_max),
        "depth_single": vis.colorize_depth(preds["depth_single"], d_min, d_max),
        "depth_multi": vis.colorize_depth(preds["depth_multi"], d_min, d_max),
        "conf_multi": vis.colorize_confidence(preds["conf_multi"]),
        "error": vis.colorize_error(err, ERROR_MAP_MAX_M, mask=scored),
        "mask": vis.to_uint8_rgb(mask),
    }


def evaluate(
    model: nnx.Module,
    batches: Iterable[Mapping[str, Any]],
    *,
    image_dir: str | Path | None = None,
    max_images: int = 8,
    progress: bool = True,
    total_batches: int | None = None,
) -> dict[str, dict[str, float | int]]:
    """Score `model` on `batches` and optionally write PNGs of the first `max_images` images.

    model: a TDCNet (any nnx.Module whose call on a batch returns MAP_KEYS: depth, depth_single,
        depth_multi, conf_multi, conf_single of shape (B, H, W)); it runs in eval mode through a view,
        the caller's module is not modified.
    batches: dicts of numpy arrays with a leading batch axis (tdc_jax.data.pipeline.ARRAY_KEYS) and
        optionally "sample_id" (B,) str, used in the image file names.
    image_dir: where to write `NNN_<sample_id>_<kind>.png` (kinds: IMAGE_KINDS) and `contact_sheet.png`
        (one row per image); None writes nothing.
    total_batches: length of `batches` for the progress bar when it has no len() (e.g. a grain iterator).
    Returns {"depth", "depth_single", "depth_multi", "raw"} -> metrics.depth_metrics-style dicts
    (METRIC_KEYS means over non-empty images, num_images, num_empty).
    """
    graphdef, state = _eval_split(model)
    accs = {k: MetricAccumulator() for k in RESULT_KEYS}
    image_dir = Path(image_dir) if image_dir is not None else None
    sheet_rows: list[list[np.ndarray]] = []
    sheet_labels: list[list[str]] = []
    written = 0
    compiled_batch: int | None = None

    total = total_batches
    if total is None and hasattr(batches, "__len__"):
        total = len(batches)  # type: ignore[arg-type]
    bar = tqdm(total=total, desc="evaluate", unit="batch", disable=not progress, dynamic_ncols=True)

    def consume(
        batch: Mapping[str, Any], arrays: dict[str, np.ndarray], n: int, maps: Any, metrics: Any
    ) -> None:
        """Host side of one batch: accumulate its metrics, write its first images."""
        nonlocal written
        metrics = jax.device_get(metrics)
        for name in RESULT_KEYS:
            accs[name].update({k: np.asarray(v)[:n] for k, v in metrics[name].items()})
        if image_dir is not None and written < max_images:
            k = min(n, max_images - written)
            maps_np = {key: np.asarray(v)[:k] for key, v in jax.device_get(maps).items()}
            ids = batch.get("sample_id")
            d_min, d_max = _depth_range(model, arrays["depth_gt"])
            for i in range(k):
                sid = str(np.asarray(ids)[i]) if ids is not None else f"image{written}"
                sample = {key: arrays[key][i] for key in _REQUIRED_KEYS}
                imgs = render_sample_images(sample, {key: v[i] for key, v in maps_np.items()}, d_min, d_max)
                stem = f"{written:03d}_{_safe_name(sid)}"
                for kind, img in imgs.items():
                    vis.write_png_atomic(image_dir / f"{stem}_{kind}.png", img)
                sheet_rows.append([imgs[kind] for kind in IMAGE_KINDS])
                sheet_labels.append(
                    [f"{sid[:24]} {kind}" if j == 0 else kind for j, kind in enumerate(IMAGE_KINDS)]
                )
                written += 1
        bar.update(1)
        rmse = accs["depth"].result()["rmse"]
        if not math.isnan(rmse):
            bar.set_postfix(rmse=f"{rmse:.4f}", images=accs["depth"].num_images)

    # Batch i is fetched only after batch i+1 is dispatched, so the device never waits for the host's
    # metric bookkeeping, PNG writing or data loading.
    pending: tuple | None = None
    try:
        for batch in batches:
            arrays = _numeric(batch)
            n = arrays["depth_gt"].shape[0]
            if compiled_batch is None or n > compiled_batch:
                compiled_batch = n
            padded = _pad_to(arrays, compiled_batch)
            maps = _forward_maps(graphdef, state, padded)
            metrics = _batch_metrics(maps, padded["depth_raw"], padded["depth_gt"], padded["mask"])
            if pending is not None:
                consume(*pending)
            pending = (batch, arrays, n, maps, metrics)
        if pending is not None:
            consume(*pending)
    finally:
        bar.close()

    if image_dir is not None and sheet_rows:
        vis.write_png_atomic(image_dir / "contact_sheet.png", vis.image_grid(sheet_rows, sheet_labels))
    return {name: accs[name].result() for name in RESULT_KEYS}


def format_metrics_table(results: Mapping[str, Mapping[str, float | int]]) -> str:
    """A plain-text table of `evaluate`'s result: one row per prediction, TransCG's column order."""
    header = ["", "RMSE (m)", "REL", "MAE (m)", "d<1.05 %", "d<1.10 %", "d<1.25 %", "images", "empty"]
    rows = [header]
    for name, m in results.items():
        cells = [name] + [
            f"{float(m[k]):.4f}" if k in ("rmse", "rel", "mae") else f"{float(m[k]):.2f}" for k in METRIC_KEYS
        ]
        rows.append(cells + [str(m["num_images"]), str(m["num_empty"])])
    widths = [max(len(r[c]) for r in rows) for c in range(len(header))]
    lines = [
        "  ".join(
            cell.rjust(w) if c else cell.ljust(w) for c, (cell, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# Evaluating a training run (what `tdc-jax evaluate` does)

EVAL_DATASETS = ("synthetic", "transcg", "clearpose")


def make_eval_source(
    config: Any,
    dataset: str | None = None,
    root: str | Path | None = None,
    split: str = "test",
    category: str | None = None,
    extrinsic_path: str | Path | None = None,
) -> tuple[Any, dict[str, Any]]:
    """The test set to score a run on, at the run's image size and depth range, and a description of it.

    config: the run's TrainConfig. dataset None = the run's own dataset (`config.data`): its root, or for
    the built-in synthetic set the cached render (rendered now if missing, exactly as training does).
    split: "train"/"test" (TransCG layout) or a ClearPose split; category: ClearPose test category.
    """
    d, m = config.data, config.model
    dataset = dataset or d.dataset
    if dataset not in EVAL_DATASETS:
        raise ValueError(f"dataset must be one of {EVAL_DATASETS}, got {dataset!r}")
    same_data = dataset == d.dataset and root is None
    if root is None:
        if dataset == "synthetic":
            from tdc_jax.train.inputs import synthetic_root

            root = synthetic_root(config)
        elif same_data and d.root:
            root = d.root
        else:
            raise ValueError(f"dataset {dataset!r} needs a root directory (--data ROOT)")
    if category is not None and dataset != "clearpose":
        raise ValueError(f"--category selects a ClearPose test category; dataset is {dataset!r}")
    depth_range = (m.depth_min, m.depth_max)
    if dataset == "clearpose":
        from tdc_jax.data.clearpose import ClearPose

        source = ClearPose(
            root,
            split=split,
            category=category,
            frame_gap=d.frame_gap,
            image_size=m.image_size,
            depth_range=depth_range,
            num_source_views=m.num_source_views,
        )
    else:
        from tdc_jax.data.transcg import TransCG

        extrinsic = (
            extrinsic_path if extrinsic_path is not None else (d.extrinsic_path if same_data else None)
        )
        source = TransCG(
            root, split=split, image_size=m.image_size, depth_range=depth_range, extrinsic_path=extrinsic
        )
    info = {
        "dataset": dataset,
        "root": str(root),
        "split": split,
        "category": category,
        "num_samples": len(source),
    }
    return source, info


def eval_batches(source: Any, batch_size: int, max_batches: int | None = None) -> Iterator[dict[str, Any]]:
    """One ordered, unaugmented pass over `source` (the last batch may be short), at most `max_batches`."""
    from tdc_jax.data.pipeline import make_dataset

    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    dataset = make_dataset(
        source,
        batch_size=batch_size,
        seed=0,
        shuffle=False,
        augment=False,
        num_epochs=1,
        drop_remainder=False,
        shard_by_process=False,
        num_workers=0,
    )
    return itertools.islice(iter(dataset), max_batches)


def resolve_step(workdir: str | Path, step: int | None = None) -> tuple[int, Any]:
    """(checkpoint step, its TrainConfig) of run `workdir` (latest step for None), without loading arrays;
    FileNotFoundError naming what is missing."""
    from tdc_jax.train.checkpoint import CHECKPOINT_DIR, Checkpointer

    ckpt_dir = Path(workdir) / CHECKPOINT_DIR
    if not ckpt_dir.is_dir():
        raise FileNotFoundError(f"{workdir} is not a training run directory: {ckpt_dir} does not exist")
    checkpointer = Checkpointer(ckpt_dir, create=False, async_save=False)
    try:
        step = checkpointer.resolve_step(step)
        return step, checkpointer.read_config(step)
    finally:
        checkpointer.close()


def json_safe(x: Any) -> Any:
    """NaN / inf (e.g. the metrics of a set whose masks are all empty) -> null, so JSON files stay strict."""
    if isinstance(x, Mapping):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def evaluate_run(
    workdir: str | Path,
    out_dir: str | Path,
    *,
    step: int | None = None,
    dataset: str | None = None,
    root: str | Path | None = None,
    split: str = "test",
    category: str | None = None,
    extrinsic_path: str | Path | None = None,
    batch_size: int | None = None,
    max_batches: int | None = None,
    max_images: int = 8,
    progress: bool = True,
) -> dict[str, Any]:
    """Load run `workdir` (checkpoint `step`, default latest), score it on a test set (`make_eval_source`)
    and write out_dir/metrics.json (atomically) and out_dir/images/. Returns what metrics.json holds:
    workdir, step, config name, the data description, batch_size and "metrics" (`evaluate`'s result)."""
    from tdc_jax.train.checkpoint import load_for_inference

    step, config = resolve_step(workdir, step)
    # The data is checked before the (slower) model load, so a wrong --data fails at once.
    source, data_info = make_eval_source(config, dataset, root, split, category, extrinsic_path)
    model, _ = load_for_inference(workdir, step)
    batch_size = batch_size or config.eval_batch_size
    out_dir = Path(out_dir)
    num_batches = -(-len(source) // batch_size)
    results = evaluate(
        model,
        eval_batches(source, batch_size, max_batches),
        total_batches=min(num_batches, max_batches) if max_batches else num_batches,
        image_dir=out_dir / "images" if max_images else None,
        max_images=max_images,
        progress=progress,
    )
    report = {
        "workdir": str(Path(workdir).absolute()),
        "step": step,
        "config": config.name,
        **data_info,
        "batch_size": batch_size,
        "max_batches": max_batches,
        "metrics": results,
    }
    vis.write_bytes_atomic(
        out_dir / "metrics.json", (json.dumps(json_safe(report), indent=2) + "\n").encode()
    )
    return report


__all__ = [
    "IMAGE_KINDS",
    "MAP_KEYS",
    "PRED_KEYS",
    "RESULT_KEYS",
    "eval_batches",
    "evaluate",
    "evaluate_run",
    "forward_maps",
    "format_metrics_table",
    "json_safe",
    "make_eval_source",
    "render_sample_images",
    "resolve_step",
]
