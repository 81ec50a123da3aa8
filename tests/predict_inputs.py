"""Shared by the predict tests: the `tdc-jax predict` command line for a frame folder."""

from __future__ import annotations

from pathlib import Path


def predict_cli_args(workdir: Path, frame_dir: Path, out: Path, intrinsics: str = "K.npy") -> list[str]:
    """`predict` arguments for rgb, depth, mask, src PNGs, `intrinsics` and T.npy in `frame_dir`."""
    d = frame_dir
    return [
        "predict",
        "--workdir",
        str(workdir),
        "--rgb",
        str(d / "rgb.png"),
        "--depth",
        str(d / "depth.png"),
        "--mask",
        str(d / "mask.png"),
        "--source",
        str(d / "src.png"),
        "--intrinsics",
        str(d / intrinsics),
        "--pose",
        str(d / "T.npy"),
        "--out",
        str(out),
    ]
