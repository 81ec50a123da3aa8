"""Data: input-pipeline throughput and renderer speed.

    python -m experiments.bench data --json experiments/results/data_amd.json

1. Pipeline: samples/s of `make_dataset(TransCG(...), batch_size=4, augment=True)` at 320x240 on a
   TransCG-layout set of full-size 1280x720 PNGs (what reading the real dataset costs: decode 4 + 1 PNGs,
   resize, augment, batch), in-process threads and with 2 worker processes.
2. Renderer: seconds per perspective (both cameras: 2 path-traced RGB images + 4 cheap AOV passes) at
   320x240, 32 spp.
3. The demo-size render: 8 scenes x 4 perspectives at 160x120, 16 spp (what `tdc-jax train` renders on
   first use), end to end including PNG writing and the contact sheet.
The machine's load average is printed with each figure: on a shared machine it explains the spread.
--quick: 2 perspectives per scene, 2 batches, renders at 32x24 and 2 spp.

Takes here: about a minute on the 2-core AMD machine, 38 s of it the two renders (data_amd.json);
--quick (the tiny sizes above) took 51 s beside a training job on 2026-12-17.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

NEEDS = ()
QUICK = {"perspectives": 2, "batches": 2, "render_size": (32, 24), "spp": 2, "demo_size": (32, 24),
         "demo_spp": 2, "demo_scenes": 1}  # fmt: skip


def write_fullsize_transcg(root: Path, scenes: int = 2, perspectives: int = 8) -> Path:
    """A TransCG-layout set of 1280x720 PNGs with textured content (noise compresses like real images)."""
    rng = np.random.default_rng(0)
    (root / "camera_intrinsics").mkdir(parents=True, exist_ok=True)
    K = np.array([[927.17, 0, 651.32], [0, 927.37, 349.62], [0, 0, 1.0]])
    np.save(root / "camera_intrinsics" / "1-camIntrinsics-D435.npy", K)
    np.save(root / "camera_intrinsics" / "2-camIntrinsics-L515.npy", K)
    T = np.eye(4)
    T[0, 3] = -0.23
    np.save(root / "T_camera2_camera1.npy", T)
    ids = list(range(1, scenes + 1))
    (root / "metadata.json").write_text(
        json.dumps({"train": ids, "test": [], "perspective_num": perspectives})
    )
    base = cv2.resize(rng.integers(0, 255, (90, 160, 3), dtype=np.uint8), (1280, 720))
    for s in ids:
        sd = root / f"scene{s}"
        sd.mkdir(exist_ok=True)
        lst = list(range(perspectives))
        (sd / "metadata.json").write_text(
            json.dumps(
                {
                    "split": "train",
                    "type": "cluttered",
                    "D435_valid_perspective_list": lst,
                    "L515_valid_perspective_list": lst,
                }
            )
        )
        for p in lst:
            d = sd / str(p)
            d.mkdir(exist_ok=True)
            for c, scale in ((1, 1), (2, 4)):
                noise = rng.integers(0, 40, (720, 1280, 3), dtype=np.uint8)
                cv2.imwrite(str(d / f"rgb{c}.png"), cv2.add(base, noise))
                depth = (600 + rng.integers(0, 400, (720, 1280))) * scale
                cv2.imwrite(str(d / f"depth{c}.png"), depth.astype(np.uint16))
                cv2.imwrite(str(d / f"depth{c}-gt.png"), depth.astype(np.uint16))
                cv2.imwrite(
                    str(d / f"depth{c}-gt-mask.png"), (rng.random((720, 1280)) > 0.8).astype(np.uint8)
                )
    return root


def bench_pipeline(root: Path, num_workers: int, batches: int = 12) -> dict:
    from tdc_jax.data.pipeline import make_dataset
    from tdc_jax.data.transcg import TransCG

    src = TransCG(root, "train", image_size=(320, 240))
    t = time.perf_counter()
    _ = src[0]
    single = time.perf_counter() - t
    it = iter(make_dataset(src, batch_size=4, seed=0, augment=True, num_workers=num_workers))
    next(it)  # start-up (threads / worker processes) is not throughput
    t, c = time.perf_counter(), time.process_time()
    for _ in range(batches):
        b = next(it)
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    assert b["rgb_ref"].shape == (4, 240, 320, 3)
    it.close()
    return {
        "num_workers": num_workers,
        "samples_per_s": 4 * batches / dt,
        "cpu_ms_per_sample_main_process": cpu / (4 * batches) * 1e3,
        "single_sample_s": single,
        "load": os.getloadavg()[0],
    }


def bench_render(out: Path, size, spp: int, scenes: int, perspectives: int) -> dict:
    from tdc_jax.data.render import render_dataset

    t, c = time.perf_counter(), time.process_time()
    render_dataset(
        out, scenes, image_size=size, spp=spp, seed=0, perspectives_per_scene=perspectives, progress=False
    )
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    views = scenes * perspectives
    return {
        "size": list(size),
        "spp": spp,
        "scenes": scenes,
        "perspectives": perspectives,
        "total_s": dt,
        "s_per_perspective": dt / views,
        "cpu_s_per_perspective": cpu / views,
        "cpu_s_total": cpu,
        "load": os.getloadavg()[0],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", help="working directory (default: a temporary one)")
    parser.add_argument("--perspectives", type=int, default=8, help="per scene of the 2-scene PNG set")
    parser.add_argument("--batches", type=int, default=12, help="timed batches of 4")
    parser.add_argument("--skip-render", action="store_true")
    parser.add_argument("--render-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    parser.add_argument("--spp", type=int, default=32)
    parser.add_argument("--demo-size", type=int, nargs=2, default=(160, 120), metavar=("W", "H"))
    parser.add_argument("--demo-spp", type=int, default=16)
    parser.add_argument("--demo-scenes", type=int, default=8, help="of 4 perspectives each")


def run(args: argparse.Namespace) -> dict:
    work = Path(args.out or tempfile.mkdtemp(prefix="bench_data_"))
    results: dict = {}
    root = write_fullsize_transcg(work / "transcg_1280x720", perspectives=args.perspectives)
    for nw in (0, 2):
        r = bench_pipeline(root, nw, args.batches)
        results[f"pipeline_workers{nw}"] = r
        print(
            f"pipeline 320x240, batch 4, augment, workers={nw}: {r['samples_per_s']:.1f} samples/s "
            f"(one sample {r['single_sample_s'] * 1e3:.0f} ms; CPU {r['cpu_ms_per_sample_main_process']:.0f} "
            f"ms/sample in the main process; load {r['load']:.1f})",
            flush=True,
        )
    if not args.skip_render:
        (w, h), (dw, dh) = args.render_size, args.demo_size
        r = bench_render(work / f"render_{w}x{h}", (w, h), args.spp, 1, 3)
        results[f"render_{w}x{h}_{args.spp}spp"] = r
        print(
            f"render {w}x{h}, {args.spp} spp: {r['s_per_perspective']:.2f} s per perspective (2 cameras), "
            f"CPU {r['cpu_s_per_perspective']:.2f} s (load {r['load']:.1f})",
            flush=True,
        )
        r = bench_render(work / "render_demo", (dw, dh), args.demo_spp, args.demo_scenes, 4)
        results[f"render_demo_{args.demo_scenes}x4_{dw}x{dh}_{args.demo_spp}spp"] = r
        print(
            f"demo render {args.demo_scenes} scenes x 4 perspectives, {dw}x{dh}, {args.demo_spp} spp: "
            f"{r['total_s']:.1f} s total, {r['s_per_perspective']:.2f} s per perspective, CPU "
            f"{r['cpu_s_total']:.1f} s total (load {r['load']:.1f})",
            flush=True,
        )
    return results
