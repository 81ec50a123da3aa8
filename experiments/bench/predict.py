"""`tdc-jax predict` end to end on camera frames, as a user runs it: processes, files in and out.

Takes here: about a minute on the 2-core CPU (the shipped network, 1280x720, 6 frames); --quick
seconds.

On frames of a textured plane with a glass-like disk (16-bit depth PNGs in millimetres; the mask
predicted, the pose estimated by SIFT + PnP against the next frame), at --camera-size:
- process_cold_s, process_warm_s: the wall time of a whole `tdc-jax predict` process on one frame pair
  (process start, imports, checkpoint load, compile or compile-cache hit, the network passes, every
  output written), with an empty user cache, then again on the same camera shape;
- per_frame_s: seconds per frame after the first within one `--frames DIR --gap 1` call, I/O included
  (the median gap between the frames' prediction.json times: each frame's last file); first_frame_s:
  from that process's start to the first frame's prediction.json.
Goals (issue 25, 1280x720 on the 2-core CPU): per frame <= 1.5 s, a warm process <= 6 s. The network is
the shipped one (`--pretrained`, default), --config's freshly initialised (the weights do not change
the time), or the run in --workdir.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

QUICK = {"config": "smoke", "camera_size": "128x72", "frames": 2}
NEEDS: tuple[str, ...] = ()
PLANE_M = 0.8  # a fronto-parallel plane; frame k's camera is k * SHIFT_M to the right of frame 0's
SHIFT_M = 0.02


def intrinsics(w: int, h: int) -> np.ndarray:
    """A D435-like camera (fx = 0.715 w) at w x h."""
    f = 0.715 * w
    return np.array([[f, 0.0, (w - 1) / 2 + 4.0], [0.0, f, (h - 1) / 2 - 3.0], [0.0, 0.0, 1.0]])


def write_frames(d: Path, n: int, w: int, h: int) -> Path:
    """n ClearPose-named frames (NNNNNN-color.png, NNNNNN-depth.png) and intrinsics.json (a RealSense dump):
    the plane's image moves f * SHIFT_M / PLANE_M px left per frame; a disk has no raw depth."""
    d.mkdir(parents=True, exist_ok=True)
    K = intrinsics(w, h)
    shift_px = K[0, 0] * SHIFT_M / PLANE_M
    tex_w = w + int(np.ceil(shift_px * n)) + 8
    noise = np.random.default_rng(0).normal(size=(h, tex_w, 3)).astype(np.float32)
    blobs = [cv2.GaussianBlur(noise, (0, 0), sigma * w / 1280) for sigma in (3.0, 10.0)]
    tex = np.clip(128 + 40 * (blobs[0] / blobs[0].std() + 1.5 * blobs[1] / blobs[1].std()), 0, 255)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    disk = (xx - 0.55 * w) ** 2 + (yy - 0.5 * h) ** 2 < (0.12 * w) ** 2
    for k in range(n):
        rgb = cv2.remap(tex, xx + np.float32(k * shift_px), yy, cv2.INTER_LINEAR)
        rgb[disk] = 0.6 * rgb[disk] + [40, 60, 70]
        cv2.imwrite(str(d / f"{k:06d}-color.png"), np.round(rgb).astype(np.uint8)[..., ::-1])
        cv2.imwrite(str(d / f"{k:06d}-depth.png"), np.where(disk, 0, round(PLANE_M * 1000)).astype(np.uint16))
    dump = {"width": w, "height": h, "fx": K[0, 0], "fy": K[1, 1], "ppx": K[0, 2], "ppy": K[1, 2]}
    (d / "intrinsics.json").write_text(json.dumps(dump))
    return d


def make_run(workdir: Path, config_name: str) -> Path:
    """A run directory holding one checkpoint of the config's freshly initialised network."""
    import grain

    from tdc_jax.train.checkpoint import Checkpointer
    from tdc_jax.train.config import load_config
    from tdc_jax.train.state import make_init_fn, make_optimizer

    config = load_config(config_name)
    tx, _ = make_optimizer(config, config.steps)
    ckpt = Checkpointer(workdir / "checkpoints", async_save=False)
    ckpt.save(1, make_init_fn(config, tx)(), iter(grain.MapDataset.range(1).to_iter_dataset()), config)
    ckpt.wait()
    ckpt.close()
    return workdir


def predict(args: list[str], env: dict, cwd: Path) -> float:
    """Wall seconds of one `tdc-jax predict` process run in `cwd` (it must succeed)."""
    cmd = [sys.executable, "-m", "tdc_jax", "predict", *args, "--no-progress", "--overwrite"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return seconds


def add_arguments(parser) -> None:
    parser.add_argument("--pretrained", default="tabletop", help="shipped network (default: tabletop)")
    parser.add_argument("--config", help="instead: a freshly initialised network of this config")
    parser.add_argument("--workdir", help="instead: a trained run directory")
    parser.add_argument("--camera-size", default="1280x720", help="the frames' WxH (default: 1280x720)")
    parser.add_argument("--frames", type=int, default=6, help="frames in the --frames call (default: 6)")


def run(args) -> dict:
    w, h = (int(v) for v in args.camera_size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
        env["TDC_JAX_CACHE_DIR"] = str(tmp / "cache")  # an empty user cache: the first process is cold
        if args.workdir or args.config:
            run_dir = Path(args.workdir) if args.workdir else make_run(tmp / "run", args.config)
            network = ["--workdir", str(run_dir)]
        else:
            network = ["--pretrained", args.pretrained]
        d = write_frames(tmp / "frames", args.frames, w, h)
        common = [*network, "--intrinsics", str(d / "intrinsics.json")]
        one = [*common, "--rgb", str(d / "000000-color.png"), "--depth", str(d / "000000-depth.png"),
               "--source", str(d / "000001-color.png"), "--source-depth", str(d / "000001-depth.png"),
               "--out", str(tmp / "one")]  # fmt: skip
        cold = predict(one, env, tmp)
        warm = predict(one, env, tmp)
        start = time.time()
        total = predict([*common, "--frames", str(d), "--gap", "1", "--out", str(tmp / "many")], env, tmp)
        done = [(tmp / "many" / f"{k:06d}" / "prediction.json").stat().st_mtime for k in range(args.frames)]
        info = json.loads((tmp / "one" / "prediction.json").read_text())
    gaps = np.diff(done)
    return {
        "camera_size": [w, h],
        "network": args.workdir or args.config or f"pretrained {args.pretrained}",
        "work_size": info.get("work_size", info["model_image_size"]),
        "views": info["views"],
        "process_cold_s": round(cold, 2),
        "process_warm_s": round(warm, 2),
        "frames": args.frames,
        "frames_process_s": round(total, 2),
        "first_frame_s": round(done[0] - start, 2),
        "per_frame_s": round(float(np.median(gaps)), 3),
        "per_frame_each_s": [round(float(t), 3) for t in gaps],
    }
