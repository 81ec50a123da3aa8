"""Atomic file writes: every output tdc-jax writes (PNG, JSON, .npy, text) goes through here.

Each writer puts the bytes into a temporary file beside the destination, fsyncs it and renames it over the
destination, so a reader (or a crash) never sees half a file and an existing file is replaced only by a
complete new one. Parent directories are created. Errors name the path.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np


def cannot_write(path: str | os.PathLike, error: OSError) -> OSError:
    """The OSError to raise (from `error`) when writing `path` failed: the bare one often names no file."""
    return OSError(f"could not write {path}: {error.strerror or error}")


def new_file_mode() -> int:
    """The permissions `open(path, "w")` gives a new file: 0o666 less the process umask. The umask is read
    from /proc where it can be (os.umask can only read it by setting it, which races with other threads)."""
    try:
        with open("/proc/self/status") as f:
            umask = next((int(line.split()[1], 8) for line in f if line.startswith("Umask:")), None)
    except OSError:
        umask = None
    if umask is None:
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically (temp file, fsync, rename); the temp file is removed on failure.
    The file gets the permissions a plain write would give it (mkstemp's are owner-only)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise cannot_write(path, e) from e
    try:
        os.chmod(tmp, new_file_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise cannot_write(path, e) from e
        raise
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode())


def json_safe(x: Any) -> Any:
    """NaN / inf (e.g. the metrics of a set whose masks are all empty) -> null, so JSON files stay strict;
    numpy scalars and arrays become plain numbers and lists."""
    if isinstance(x, Mapping):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Strict JSON (NaN/inf become null), indented, newline-terminated."""
    return write_text(path, json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def write_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return write_bytes(path, buf.getvalue())


def write_png(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Write a PNG atomically and return its path.

    img: uint8 gray (H, W) or RGB (H, W, 3), or uint16 (H, W) / (H, W, 3) (e.g. depth in millimetres).
    Colour images are given in RGB order (converted to cv2's BGR here).
    Raises ValueError for an unsupported array and OSError naming the path when the write fails.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"write_png writes PNG files; {path} does not end in .png")
    a = np.asarray(img)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG image for {path} must be uint8 or uint16, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2BGR)
    elif a.ndim != 2:
        raise ValueError(f"PNG image for {path} must be (H, W) or (H, W, 3), got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"PNG image for {path} is empty (shape {a.shape})")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise OSError(f"cv2 could not encode the PNG for {path} (shape {a.shape}, dtype {a.dtype})")
    return write_bytes(path, buf.tobytes())


__all__ = ["cannot_write", "json_safe", "write_bytes", "write_json", "write_npy", "write_png", "write_text"]
