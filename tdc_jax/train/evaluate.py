"""Scoring a network on a test set: TransCG's metrics beside trivial baselines, and images of the first few.

`evaluate(model, batches)` runs the jitted forward of `tdc_jax.inference`, scores with `tdc_jax.metrics`
(per image over mask & gt > 0, averaged over the images with scored pixels) and returns one row per
prediction:

    depth, depth_single, depth_multi    the network's outputs (fed the ground-truth mask)
    raw                                 the sensor's depth
    fill                                the raw depth filled from the nearest valid pixel outside the mask
    <row>@pred_mask                     the same with the network's own predicted mask as input (networks
                                        with a mask head); always scored on the ground-truth mask

`evaluate_run` does what `tdc-jax evaluate` does: load a run, build its test source, score, write
metrics.json and images. The train loop validates with `evaluate`. Evaluation stands in `train/`, above
`tdc_jax.inference` (the forward) and below the command line: see docs/design.md, "Import direction".
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from tdc_jax import files, inference
from tdc_jax import visualize as vis
from tdc_jax.baselines import nearest_fill
from tdc_jax.composite import composite_depth
from tdc_jax.data.io import masked_gt_out_of_range
from tdc_jax.data.schema import SCORING_KEYS
from tdc_jax.metrics import REPORTED_KEYS, MetricAccumulator, per_image_metrics

BASELINE_KEYS: tuple[str, ...] = ("raw", "fill")
PRED_MASK = "@pred_mask"  # suffix of the rows whose network input was its own predicted mask


class NothingScoredError(ValueError):
    """An evaluation in which no image had a scored pixel (no transparent pixel with valid ground truth)."""


@jax.jit
def _score(preds: dict[str, jax.Array], depth_gt: jax.Array, mask: jax.Array) -> dict[str, Any]:
    """Per-image metrics (B,) of every prediction, all on the ground-truth mask."""
    return {name: per_image_metrics(p, depth_gt, mask) for name, p in preds.items()}


def _numeric(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The numeric arrays of a batch (what may enter jit); string ids stay on the host."""
    missing = [k for k in SCORING_KEYS if k not in batch]
    if missing:
        raise ValueError(f"evaluate: batch is missing keys {missing} (has {sorted(batch)})")
    return {k: a for k, v in batch.items() if (a := np.asarray(v)).dtype.kind in "biuf"}


def _pad_to(arrays: dict[str, np.ndarray], size: int) -> dict[str, np.ndarray]:
    """Repeat the last image so a short final batch reuses the compiled shape (padding is sliced off)."""
    n = next(iter(arrays.values())).shape[0]
    if n == size:
        return arrays
    idx = np.minimum(np.arange(size), n - 1)
    return {k: v[idx] for k, v in arrays.items()}


class _Images:
    """PNG panels of the first `limit` images, and a contact sheet (one row per image) at the end."""

    def __init__(self, directory: Path | None, limit: int, depth_range: tuple[float, float]):
        self.directory, self.limit, self.depth_range = directory, limit, depth_range
        self.rows: list[list[np.ndarray]] = []
        self.labels: list[list[str]] = []

    @property
    def wanted(self) -> int:
        return 0 if self.directory is None else max(0, self.limit - len(self.rows))

    def add(self, sample: Mapping[str, np.ndarray], maps: Mapping[str, np.ndarray], sample_id: str) -> None:
        maps = dict(maps)
        mask = np.asarray(sample["mask"], bool)
        maps["depth"] = composite_depth(maps["depth"], mask, sample["depth_raw"], mask)  # as predict delivers
        panels = vis.sample_panels(sample, maps, *self.depth_range)
        stem = f"{len(self.rows):03d}_{vis.safe_name(sample_id)}"
        for kind, img in panels.items():
            files.write_png(self.directory / f"{stem}_{kind}.png", img)
        self.rows.append([panels[k] for k in vis.PANEL_KINDS])
        self.labels.append([f"{sample_id[:24]} {k}" if j == 0 else k for j, k in enumerate(vis.PANEL_KINDS)])

    def finish(self) -> None:
        if self.rows:
            files.write_png(self.directory / "contact_sheet.png", vis.image_grid(self.rows, self.labels))


class _Scoring:
    """The state of one `evaluate` call: the compiled forward, per-row accumulators, counts, images."""

    def __init__(self, model: nnx.Module, images: _Images):
        cfg = model.config
        self.depth_range = (float(cfg.depth_min), float(cfg.depth_max))
        self.mask_head = bool(getattr(cfg, "mask_head", False))
        rows = [*inference.PRED_KEYS, *BASELINE_KEYS]
        self.rows = rows + ([f"{r}{PRED_MASK}" for r in rows if r != "raw"] if self.mask_head else [])
        self.accs = {name: MetricAccumulator() for name in self.rows}
        self.counts = {"intersection": 0, "union": 0, "outside": 0, "scored": 0}
        self.images = images
        self.graphdef, self.state = inference.eval_split(model)
        self.compiled_batch = 0

    def dispatch(self, batch: Mapping[str, Any]) -> tuple:
        """Queue the forward passes and scores of one batch on the device; return what `consume` needs."""
        arrays = _numeric(batch)
        n = arrays["depth_gt"].shape[0]
        self.compiled_batch = max(self.compiled_batch, n)
        padded = _pad_to(arrays, self.compiled_batch)
        maps = inference.forward_split(self.graphdef, self.state, padded, False)
        preds = {k: maps[k] for k in inference.PRED_KEYS}
        preds["raw"] = padded["depth_raw"]
        preds["fill"] = nearest_fill(padded["depth_raw"], padded["mask"])
        masked = None
        if self.mask_head:
            masked = inference.forward_split(self.graphdef, self.state, padded, True)
            preds.update({f"{k}{PRED_MASK}": masked[k] for k in inference.PRED_KEYS})
        scores = _score(preds, padded["depth_gt"], padded["mask"])
        return batch, padded, n, maps, masked, scores

    def consume(
        self, batch: Mapping[str, Any], arrays: dict, n: int, maps: Any, masked: Any, scores: Any
    ) -> None:
        """Host side of one batch (`arrays` padded to the compiled batch, `n` real images): accumulate its
        metrics and counts, write its first images. The fill from the predicted mask is made here, once
        the next batch runs on the device, so dispatching never waits for the mask."""
        scores = jax.device_get(scores)
        if masked is not None:
            pred_mask = np.asarray(jax.device_get(masked["mask_input"]))  # the mask the network was fed
            fill = nearest_fill(arrays["depth_raw"], pred_mask)
            scores.update(
                jax.device_get(_score({f"fill{PRED_MASK}": fill}, arrays["depth_gt"], arrays["mask"]))
            )
        for name in self.rows:
            self.accs[name].update({k: np.asarray(v)[:n] for k, v in scores[name].items()})
        mask = arrays["mask"][:n].astype(bool)
        outside, scored = masked_gt_out_of_range(arrays["depth_gt"][:n], mask, *self.depth_range)
        self.counts["outside"] += outside
        self.counts["scored"] += scored
        if masked is not None:
            self.counts["intersection"] += int((pred_mask[:n] & mask).sum())
            self.counts["union"] += int((pred_mask[:n] | mask).sum())
        k = min(n, self.images.wanted)
        if k:
            host = {key: np.asarray(v)[:k] for key, v in jax.device_get(maps).items()}
            ids = batch.get("sample_id")
            for i in range(k):
                sid = str(np.asarray(ids)[i]) if ids is not None else f"image{len(self.images.rows)}"
                sample = {key: arrays[key][i] for key in SCORING_KEYS}
                self.images.add(sample, {key: v[i] for key, v in host.items()}, sid)

    def result(self) -> dict[str, Any]:
        c = self.counts
        return {
            "rows": {name: self.accs[name].result() for name in self.rows},
            "mask_iou": c["intersection"] / c["union"] if self.mask_head and c["union"] else None,
            "outside_planes": {
                "pixels": c["outside"],
                "scored_pixels": c["scored"],
                "fraction": c["outside"] / c["scored"] if c["scored"] else math.nan,
            },
        }


def evaluate(
    model: nnx.Module,
    batches: Iterable[Mapping[str, Any]],
    *,
    image_dir: str | Path | None = None,
    max_images: int = 8,
    progress: bool = True,
    total_batches: int | None = None,
) -> dict[str, Any]:
    """Score `model` on `batches` and optionally write PNGs of the first `max_images` images.

    model: a TDCNet; it runs in eval mode through a view, the caller's module is not modified.
    batches: dicts of numpy arrays with a leading batch axis (tdc_jax.data.schema) and optionally
        "sample_id" (B,) str, used in the image file names.
    image_dir: where to write `NNN_<sample_id>_<kind>.png` (kinds: visualize.PANEL_KINDS; the depth panel
        keeps the raw depth outside the mask, as `predict` delivers it) and `contact_sheet.png`.
    total_batches: length of `batches` for the progress bar when it has no len() (e.g. a grain iterator).
    Returns {"rows": {row: metrics.MetricAccumulator.result()} (see the module docstring),
    "mask_iou": IoU of the predicted mask (prob > 0.5) with the ground-truth mask over all images (None
    without a mask head), "outside_planes": {"pixels", "scored_pixels", "fraction"} of the scored
    ground truth that lies outside the model's plane range (no prediction can reach it)}.
    """
    cfg = model.config
    images = _Images(
        Path(image_dir) if image_dir is not None else None, max_images, (cfg.depth_min, cfg.depth_max)
    )
    scoring = _Scoring(model, images)
    if total_batches is None and hasattr(batches, "__len__"):
        total_batches = len(batches)  # type: ignore[arg-type]
    bar = tqdm(total=total_batches, desc="evaluate", unit="batch", disable=not progress, dynamic_ncols=True)
    # Batch i is fetched only after batch i+1 is dispatched, so the device never waits for the host's
    # metric bookkeeping, PNG writing or data loading.
    pending: tuple | None = None
    try:
        for batch in itertools.chain(batches, [None]):  # None: flush the last pending batch
            queued = scoring.dispatch(batch) if batch is not None else None
            if pending is not None:
                scoring.consume(*pending)
                bar.update(1)
                rmse = scoring.accs["depth"].result()["rmse"]
                if not math.isnan(rmse):
                    bar.set_postfix(rmse=f"{rmse:.4f}", images=scoring.accs["depth"].num_images)
            pending = queued
    finally:
        bar.close()
    images.finish()
    return scoring.result()


def check_scored(result: Mapping[str, Any], what: str) -> None:
    """Raise NothingScoredError when `evaluate` scored no image (a table of NaN would look like a result)."""
    depth = result["rows"]["depth"]
    if depth["num_images"] == 0:
        raise NothingScoredError(
            f"nothing was scored on {what}: {depth['num_empty']} images, none with a transparent pixel that "
            "has valid ground truth"
        )


def format_metrics_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """A plain-text table: one row per prediction (or category), TransCG's column order."""
    header = [
        "",
        "RMSE (m)",
        "REL",
        "MAE (m)",
        "d<1.05 %",
        "d<1.10 %",
        "d<1.25 %",
        "bias (m)",
        "images",
        "empty",
    ]
    table = [header]
    for name, m in rows.items():
        cells = [name] + [
            f"{float(m[k]):.2f}"
            if k.startswith("delta")
            else f"{float(m[k]):+.4f}"
            if k == "bias"
            else f"{float(m[k]):.4f}"
            for k in REPORTED_KEYS
        ]
        table.append(cells + [str(m.get("num_images", "")), str(m.get("num_empty", ""))])
    widths = [max(len(r[c]) for r in table) for c in range(len(header))]
    lines = [
        "  ".join(
            cell.rjust(w) if c else cell.ljust(w) for c, (cell, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in table
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def format_result(result: Mapping[str, Any]) -> str:
    """`evaluate`'s result for people: the metrics table, the mask IoU and the out-of-range share."""
    lines = [format_metrics_table(result["rows"])]
    if result.get("mask_iou") is not None:
        lines.append(
            f"predicted-mask IoU: {result['mask_iou']:.3f} ('{PRED_MASK}' rows: fed the predicted mask)"
        )
    out = result["outside_planes"]
    if out["pixels"]:
        lines.append(
            f"warning: {100 * out['fraction']:.1f}% of the scored ground-truth pixels lie outside the model's"
            " plane range; no prediction can reach them"
        )
    return "\n".join(lines)


def mean_over(results: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per row, the unweighted mean of each metric over several results (the paper's six-category mean)."""
    rows = results[0]["rows"]
    return {
        name: {k: float(np.mean([r["rows"][name][k] for r in results])) for k in REPORTED_KEYS}
        for name in rows
    }


# ----------------------------------------------------------------------------------------------------------
# Evaluating a training run (what `tdc-jax evaluate` does)


def _run_step_and_config(
    workdir: str | Path | None, network: Any, step: int | None
) -> tuple[int | None, Any]:
    """The checkpoint step and TrainConfig of the run to score (`network`'s config when one is given)."""
    from tdc_jax.train.checkpoint import Checkpointer

    if (network is None) == (workdir is None):
        raise ValueError("evaluate_run: give a run directory or a network, not both or neither")
    if network is not None:
        return step, network[1]
    checkpointer = Checkpointer.of_run(workdir)
    try:
        return checkpointer.step_and_config(step)
    finally:
        checkpointer.close()


def _test_sources(config: Any, split: str, category: str | None, **where: Any) -> tuple[dict, list[str]]:
    """The test source of each category to score (ClearPose's test categories for "all"), and the
    categories of "all" that have no sample on disk (left out; with a warning)."""
    from tdc_jax.data import sources
    from tdc_jax.data.clearpose import TEST_CATEGORIES

    categories = sorted(TEST_CATEGORIES) if category == "all" else [category]
    built = {c: sources.build(config.data, config.model, split, category=c, **where) for c in categories}
    missing = [c for c, source in built.items() if len(source) == 0]
    if category != "all":
        return built, missing
    # A partial download: score what is there, and say which categories are not.
    if len(missing) == len(built):
        raise NothingScoredError(f"none of the ClearPose test categories {categories} has a sample on disk")
    if missing:
        warnings.warn(
            f"ClearPose test categories without samples on disk, left out of the mean: {missing}",
            stacklevel=3,  # the caller of evaluate_run
        )
    return {c: s for c, s in built.items() if len(s)}, missing


def _score_sources(
    model: nnx.Module,
    built: Mapping[str | None, Any],
    out_dir: Path,
    *,
    all_categories: bool,
    split: str,
    batch_size: int,
    max_batches: int | None,
    max_images: int,
    progress: bool,
) -> dict[str | None, dict[str, Any]]:
    """`evaluate`'s result of each source with its sample count; images under out_dir/images/
    (/<category>/ when scoring all categories)."""
    from tdc_jax.train.inputs import eval_batches

    per_category = {}
    for c, source in built.items():
        num_batches = -(-len(source) // batch_size)
        image_dir = out_dir / "images" / (c if all_categories else "")
        result = evaluate(
            model,
            eval_batches(source, batch_size, max_batches),
            total_batches=min(num_batches, max_batches) if max_batches else num_batches,
            image_dir=image_dir if max_images else None,
            max_images=max_images,
            progress=progress,
        )
        check_scored(result, f"{c or split} ({len(source)} samples)")
        per_category[c] = {"num_samples": len(source), **result}
    return per_category


def _category_results(
    per_category: Mapping[str | None, dict[str, Any]], category: str | None, missing: list[str]
) -> dict[str, Any]:
    """The report's results: one category's as they are, or for "all" each category's and their mean."""
    if category != "all":
        return per_category[category]
    return {
        "categories": per_category,
        "categories_missing": missing,
        "mean": mean_over(list(per_category.values())),
        "num_samples": sum(r["num_samples"] for r in per_category.values()),
    }


def evaluate_run(
    workdir: str | Path | None,
    out_dir: str | Path,
    *,
    step: int | None = None,
    network: tuple[Any, Any, dict[str, Any]] | None = None,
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
    """Load run `workdir` (checkpoint `step`, default latest), or take `network` = (model, TrainConfig,
    what the report says of it, e.g. {"pretrained": name}) with workdir None, score it on a test set and
    write out_dir/metrics.json and out_dir/images/. category "all" scores each ClearPose test category
    (images under out_dir/images/<category>/) and their mean (the paper's Tables 3 and 4 average the
    six); categories with no sample on disk are named in a warning and in "categories_missing", and left
    out of the mean. Returns what metrics.json holds.
    Raises NothingScoredError when no image had a scored pixel."""
    from tdc_jax.train.checkpoint import load_run

    step, config = _run_step_and_config(workdir, network, step)
    # The data is checked before the (slower) model load, so a wrong --data fails at once.
    built, missing = _test_sources(
        config, split, category, dataset=dataset, root=root, extrinsic_path=extrinsic_path, progress=progress
    )
    model = network[0] if network is not None else load_run(workdir, step)[0]
    batch_size = batch_size or config.eval_batch_size
    out_dir = Path(out_dir)
    per_category = _score_sources(
        model,
        built,
        out_dir,
        all_categories=category == "all",
        split=split,
        batch_size=batch_size,
        max_batches=max_batches,
        max_images=max_images,
        progress=progress,
    )
    source = network[2] if network is not None else {"workdir": str(Path(workdir).absolute()), "step": step}
    report: dict[str, Any] = {
        **source,
        "config": config.name,
        "dataset": dataset or config.data.dataset,
        "root": str(root or getattr(next(iter(built.values())), "root", "")),
        "split": split,
        "category": category,
        "batch_size": batch_size,
        "max_batches": max_batches,
        **_category_results(per_category, category, missing),
    }
    files.write_json(out_dir / "metrics.json", report)
    return report


__all__ = [
    "BASELINE_KEYS",
    "PRED_MASK",
    "NothingScoredError",
    "check_scored",
    "evaluate",
    "evaluate_run",
    "format_metrics_table",
    "format_result",
    "mean_over",
]
