"""Images for people: colour maps of depth / confidence / error, per-sample panels, contact sheets.

numpy + cv2 only (matplotlib is imported lazily by `plot_loss_curve`), so the numpy-only data code
(grain workers, the renderer's contact sheet) can import this module without pulling in JAX.

Conventions: every colour image is uint8 RGB (H, W, 3); cv2's BGR order is handled inside
`tdc_jax.files.write_png` only.
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from tdc_jax import files

# Perceptually ordered maps: turbo spreads depth detail evenly, viridis reads well for [0, 1] scores,
# plasma makes large errors bright; none of the three is black at 0, so black always means "no value".
_DEPTH_CMAP = cv2.COLORMAP_TURBO
_CONF_CMAP = cv2.COLORMAP_VIRIDIS
_ERROR_CMAP = cv2.COLORMAP_PLASMA


def _apply_cmap(unit: np.ndarray, cmap: int, invalid: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] (H, W) to uint8 RGB (H, W, 3) with `invalid` pixels black."""
    idx = np.round(np.clip(np.nan_to_num(unit, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    bgr = cv2.applyColorMap(idx, cmap)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[invalid] = 0
    return rgb


def _as_map(x: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float32)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) array, got shape {arr.shape}")
    return arr


def colorize_depth(depth: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """Depth (H, W) in metres -> uint8 RGB (H, W, 3); near = blue, far = red, clipped to [d_min, d_max].

    Invalid pixels (depth <= 0 or not finite, the datasets' "no measurement") are black, so holes in
    raw depth stay visible as holes.
    """
    if not d_max > d_min:
        raise ValueError(f"colorize_depth needs d_max > d_min, got d_min={d_min}, d_max={d_max}")
    d = _as_map(depth, "depth")
    invalid = ~np.isfinite(d) | (d <= 0)
    return _apply_cmap((d - d_min) / (d_max - d_min), _DEPTH_CMAP, invalid)


def colorize_confidence(conf: np.ndarray) -> np.ndarray:
    """Confidence (H, W) in [0, 1] -> uint8 RGB (H, W, 3) (viridis); non-finite pixels are black."""
    c = _as_map(conf, "conf")
    return _apply_cmap(c, _CONF_CMAP, ~np.isfinite(c))


def colorize_error(abs_err: np.ndarray, max_err: float, mask: np.ndarray | None = None) -> np.ndarray:
    """Absolute error (H, W) -> uint8 RGB (H, W, 3) (plasma: 0 dark blue, >= max_err bright yellow).

    Pixels outside `mask` (H, W) bool, if given, and non-finite errors are black, so the map shows the
    error only where it was scored.
    """
    if not max_err > 0:
        raise ValueError(f"colorize_error needs max_err > 0, got {max_err}")
    e = _as_map(abs_err, "abs_err")
    invalid = ~np.isfinite(e)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != e.shape:
            raise ValueError(f"mask shape {m.shape} does not match abs_err shape {e.shape}")
        invalid |= ~m
    return _apply_cmap(np.abs(e) / max_err, _ERROR_CMAP, invalid)


def to_uint8_rgb(img: np.ndarray) -> np.ndarray:
    """Any displayable image -> uint8 RGB (H, W, 3).

    Accepts uint8 / bool / float in [0, 1] (e.g. the samples' `rgb_ref`), gray (H, W) or (H, W, 1),
    RGB (H, W, 3). Floats are clipped to [0, 1]; bool masks become black/white.
    """
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"expected an (H, W), (H, W, 1) or (H, W, 3) image, got shape {a.shape}")
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"expected a uint8, bool or float image, got dtype {a.dtype}")
        a = np.round(np.clip(np.nan_to_num(a, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    return np.ascontiguousarray(a)


def safe_name(text: str) -> str:
    """`text` as a short file-name part (letters, digits, . _ -), e.g. a sample id "scene3/12"."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")[:80] or "sample"


# Colour scale of the error maps: a fixed 10 cm makes maps of different runs comparable.
ERROR_MAP_MAX_M = 0.1
# The panels of one evaluated sample, in contact-sheet column order.
PANEL_KINDS: tuple[str, ...] = (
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


def sample_panels(
    sample: Mapping[str, np.ndarray], preds: Mapping[str, np.ndarray], d_min: float, d_max: float
) -> dict[str, np.ndarray]:
    """uint8 RGB images of one evaluated sample, keyed by PANEL_KINDS.

    sample: rgb_ref (H,W,3) in [0,1], depth_raw, depth_gt (H,W) metres, mask (H,W) bool;
    preds: depth, depth_single, depth_multi, conf_multi (H,W). The error map is |depth - gt| over
    mask & gt > 0 (the scored pixels), black elsewhere, full colour at ERROR_MAP_MAX_M.
    """
    gt = np.asarray(sample["depth_gt"], np.float32)
    mask = np.asarray(sample["mask"], bool)
    return {
        "rgb": to_uint8_rgb(np.asarray(sample["rgb_ref"], np.float32)),
        "raw": colorize_depth(sample["depth_raw"], d_min, d_max),
        "gt": colorize_depth(gt, d_min, d_max),
        "depth": colorize_depth(preds["depth"], d_min, d_max),
        "depth_single": colorize_depth(preds["depth_single"], d_min, d_max),
        "depth_multi": colorize_depth(preds["depth_multi"], d_min, d_max),
        "conf_multi": colorize_confidence(preds["conf_multi"]),
        "error": error_panel(preds["depth"], gt, mask),
        "mask": to_uint8_rgb(mask),
    }


def error_panel(depth: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """|depth - gt| (H, W) over the scored pixels mask & gt > 0, black elsewhere, full colour at
    ERROR_MAP_MAX_M."""
    gt = np.asarray(gt, np.float32)
    err = np.abs(np.asarray(depth, np.float32) - gt)
    return colorize_error(err, ERROR_MAP_MAX_M, mask=np.asarray(mask, bool) & (gt > 0))


def frame_panels(
    rgb: np.ndarray,
    raw: np.ndarray,
    gt: np.ndarray,
    masks: Mapping[str, np.ndarray],
    depths: Mapping[str, np.ndarray],
    scored: np.ndarray,
    d_min: float,
    d_max: float,
) -> tuple[dict[str, np.ndarray], list[list[str]]]:
    """uint8 RGB panels of one scored camera frame, and their layout for `image_grid` (rows of keys).

    rgb uint8 (H, W, 3); raw, gt (H, W) metres; masks: named (H, W) bool masks; depths: named depth maps
    (metres), each also as its error map "error <name>" over `scored` & gt > 0 (`error_panel`). Rows: the
    inputs and masks, the depths, their errors.
    """
    panels = {
        "rgb": to_uint8_rgb(rgb),
        "raw": colorize_depth(raw, d_min, d_max),
        "gt": colorize_depth(gt, d_min, d_max),
    }
    panels.update({name: to_uint8_rgb(np.asarray(m, bool)) for name, m in masks.items()})
    panels.update({name: colorize_depth(d, d_min, d_max) for name, d in depths.items()})
    panels.update({f"error {name}": error_panel(d, gt, scored) for name, d in depths.items()})
    rows = [["rgb", "raw", "gt", *masks], [*depths], [f"error {name}" for name in depths]]
    return panels, rows


def _draw_label(width: int, text: str, height: int) -> np.ndarray:
    """A black (height, width, 3) strip with `text` in white, shrunk to fit the width."""
    strip = np.zeros((height, width, 3), np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = 0.4
    (tw, _), _ = cv2.getTextSize(text, font, scale, 1)
    if tw > width - 4 and tw > 0:
        scale = max(0.25, scale * (width - 4) / tw)
    cv2.putText(strip, text, (2, height - 4), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def image_grid(
    rows: Sequence[Sequence[np.ndarray]],
    labels: Sequence[Sequence[str]] | Sequence[str] | None = None,
    pad: int = 2,
) -> np.ndarray:
    """Tile images into one uint8 RGB contact sheet.

    rows: a list of rows, each a list of images (anything `to_uint8_rgb` accepts; rows may be ragged and
        images of different sizes: every cell is max-H x max-W, images sit top-left on black).
    labels: per-cell captions with the same nesting as `rows`, or one list of column captions repeated on
        every row; drawn in a strip above each cell.
    pad: pixels of black between cells.
    Returns (H_total, W_total, 3) uint8.
    """
    if not rows or not any(len(r) for r in rows):
        raise ValueError("image_grid needs at least one image")
    cells = [[to_uint8_rgb(im) for im in row] for row in rows]
    ch = max(im.shape[0] for row in cells for im in row)
    cw = max(im.shape[1] for row in cells for im in row)
    ncols = max(len(row) for row in cells)

    if labels is not None and len(labels) > 0 and isinstance(labels[0], str):
        cell_labels = [list(labels)] * len(cells)  # column captions, repeated per row
    else:
        cell_labels = [list(r) for r in labels] if labels is not None else None
    if cell_labels is not None and len(cell_labels) != len(cells):
        raise ValueError(f"labels has {len(cell_labels)} rows but there are {len(cells)} image rows")
    label_h = 14 if cell_labels is not None else 0

    tile_h, tile_w = ch + label_h, cw
    out = np.zeros((len(cells) * (tile_h + pad) - pad, ncols * (tile_w + pad) - pad, 3), np.uint8)
    for r, row in enumerate(cells):
        for c, im in enumerate(row):
            y, x = r * (tile_h + pad), c * (tile_w + pad)
            if cell_labels is not None and c < len(cell_labels[r]):
                out[y : y + label_h, x : x + tile_w] = _draw_label(tile_w, str(cell_labels[r][c]), label_h)
            out[y + label_h : y + label_h + im.shape[0], x : x + im.shape[1]] = im
    return out


def plot_loss_curve(
    steps: Sequence[int],
    series: Mapping[str, Sequence[float]],
    path: str | os.PathLike,
    title: str = "",
    marker: str | None = None,
) -> Path:
    """Plot each named series against `steps` into a PNG at `path` (atomically); returns the path.

    A log y-axis is used when every finite value is positive (losses span decades). Non-finite values are
    left as gaps (`marker`, a matplotlib marker such as "o", shows the points between gaps). Uses
    matplotlib's Agg canvas directly (no pyplot global state, no display needed).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    steps_arr = np.asarray(steps, dtype=np.float64)
    if steps_arr.ndim != 1 or steps_arr.size == 0:
        raise ValueError(f"steps must be a non-empty 1-D sequence, got shape {steps_arr.shape}")
    if not series:
        raise ValueError("series must name at least one curve")
    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    all_positive = True
    for name, values in series.items():
        v = np.asarray(values, dtype=np.float64)
        if v.shape != steps_arr.shape:
            raise ValueError(f"series {name!r} has {v.size} values but there are {steps_arr.size} steps")
        finite = v[np.isfinite(v)]
        all_positive &= bool(finite.size == 0 or finite.min() > 0)
        ax.plot(steps_arr, v, label=name, linewidth=1.2, marker=marker, markersize=4)
    if all_positive:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("value")
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return files.write_bytes(path, buf.getvalue())


__all__ = [
    "ERROR_MAP_MAX_M",
    "PANEL_KINDS",
    "colorize_confidence",
    "colorize_depth",
    "colorize_error",
    "error_panel",
    "frame_panels",
    "image_grid",
    "plot_loss_curve",
    "safe_name",
    "sample_panels",
    "to_uint8_rgb",
]
