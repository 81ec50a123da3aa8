"""`tdc-jax evaluate` and `tdc-jax predict` end to end on a tiny checkpointed run (smoke config).

The run directory holds one checkpoint of a freshly initialised smoke network (no training: the numbers
mean nothing, the plumbing is what is tested). The synthetic test set is rendered into a temporary user
cache, exactly where `tdc-jax train` would put it.
"""

from __future__ import annotations

import json
import os

import cv2
import grain
import numpy as np
import pytest
from predict_inputs import predict_cli_args

from tdc_jax.cli import main
from tdc_jax.metrics import depth_metrics
from tdc_jax.visualize import PANEL_KINDS

STEP = 3


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from tdc_jax.train.checkpoint import Checkpointer
    from tdc_jax.train.config import load_config
    from tdc_jax.train.state import make_init_fn, make_optimizer

    old = os.environ.get("TDC_JAX_CACHE_DIR")
    os.environ["TDC_JAX_CACHE_DIR"] = str(tmp_path_factory.mktemp("user_cache"))
    workdir = tmp_path_factory.mktemp("run")
    config = load_config("smoke")
    tx, _ = make_optimizer(config, config.steps)
    # Eager init: the same TrainState as training's jitted init, without compiling that (large) program.
    state = make_init_fn(config, tx)()
    ckpt = Checkpointer(workdir / "checkpoints", async_save=False)
    ckpt.save(STEP, state, iter(grain.MapDataset.range(4).to_iter_dataset()), config)
    ckpt.wait()
    ckpt.close()
    yield workdir
    if old is None:
        del os.environ["TDC_JAX_CACHE_DIR"]
    else:
        os.environ["TDC_JAX_CACHE_DIR"] = old


def test_evaluate_cli_on_the_runs_own_test_split(run_dir, tmp_path, capsys):
    from tdc_jax.data import sources
    from tdc_jax.train.config import load_config

    # Batch 1: the same compiled forward as predict below (one compile for the whole file).
    args = ["evaluate", "--workdir", str(run_dir), "--no-progress", "--max-images", "2", "--batch-size", "1"]
    assert main(args) == 0
    stdout = capsys.readouterr().out
    assert "RMSE (m)" in stdout and "depth_single" in stdout and "raw" in stdout
    out = run_dir / "eval" / f"synthetic-test-step{STEP}"
    report = json.loads((out / "metrics.json").read_text())
    assert report["step"] == STEP and report["dataset"] == "synthetic" and report["split"] == "test"
    config = load_config("smoke")
    rows = {"depth", "depth_single", "depth_multi", "raw", "fill"}
    if getattr(config.model, "mask_head", False):  # the same rows again, fed the predicted mask
        rows |= {f"{r}@pred_mask" for r in rows - {"raw"}}
        assert 0 <= report["mask_iou"] <= 1
    assert set(report["rows"]) == rows
    n = report["num_samples"]
    assert n >= 1
    for m in report["rows"].values():
        assert m["num_images"] + m["num_empty"] == n
    d = report["rows"]["depth"]
    if d["num_images"]:
        assert 0 < d["rmse"] < 1.5 and 0 <= d["delta_1.25"] <= 100

    # "raw" is the test split's own raw depth scored with the same metric: recompute it from the reader.
    source = sources.build(config.data, config.model, "test")
    samples = [source[i] for i in range(len(source))]
    ref = depth_metrics(*(np.stack([s[k] for s in samples]) for k in ("depth_raw", "depth_gt", "mask")))
    for k, v in ref.items():
        got = report["rows"]["raw"][k]
        assert (got is None and np.isnan(v)) or got == pytest.approx(v, rel=1e-5), k

    images = sorted(p.name for p in (out / "images").iterdir())
    assert len(images) == min(2, n) * len(PANEL_KINDS) + 1 and "contact_sheet.png" in images

    # An existing result is not overwritten without --overwrite.
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0

    # The same files named explicitly as a TransCG-layout --data root give the same scores.
    explicit = tmp_path / "explicit"
    root = str(sources.synthetic_root(config.data, config.model))
    args = ["evaluate", "--workdir", str(run_dir), "--data", root, "--no-progress", "--batch-size", "1"]
    assert main([*args, "--max-images", "0", "--out", str(explicit)]) == 0
    again = json.loads((explicit / "metrics.json").read_text())
    assert again["dataset"] == "transcg" and again["rows"] == report["rows"]


def test_evaluate_cli_errors(run_dir, tmp_path, capsys):
    assert main(["evaluate", "--workdir", str(run_dir), "--step", "99", "--out", str(tmp_path / "e")]) == 2
    assert f"available: [{STEP}]" in capsys.readouterr().err
    assert main(["evaluate", "--workdir", str(tmp_path / "nothing")]) == 2
    assert "is not a training run directory" in capsys.readouterr().err
    args = ["evaluate", "--workdir", str(run_dir), "--dataset", "clearpose", "--out", str(tmp_path / "c")]
    assert main(args) == 2
    assert "needs a root directory" in capsys.readouterr().err


def _write_user_frame(d, h=48, w=64):
    """A 64x48 RGB-D frame with a source view (the model runs at 32x24: predict must resize)."""
    rng = np.random.default_rng(0)
    d.mkdir()
    for name in ("rgb.png", "src.png"):
        cv2.imwrite(str(d / name), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    depth = rng.integers(500, 1200, (h, w)).astype(np.uint16)
    depth[10:20, 10:30] = 0
    cv2.imwrite(str(d / "depth.png"), depth)
    mask = np.zeros((h, w), np.uint8)
    mask[8:24, 8:36] = 1  # TransCG-style 0/1 mask
    cv2.imwrite(str(d / "mask.png"), mask)
    (d / "K.json").write_text(json.dumps({"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}))
    T = np.eye(4)
    T[0, 3] = -0.05
    np.save(d / "T.npy", T)


def test_predict_cli_and_library_agree(run_dir, tmp_path, capsys):
    from tdc_jax import predict as pred
    from tdc_jax.inference import load_run

    d = tmp_path / "frame"
    _write_user_frame(d)
    out = tmp_path / "pred"
    args = predict_cli_args(run_dir, d, out, intrinsics="K.json")
    assert main(args) == 0, capsys.readouterr().err
    assert "restored depth 32x24" in capsys.readouterr().out
    depth = np.load(out / "depth.npy")
    assert depth.shape == (24, 32) and np.isfinite(depth).all()
    assert (depth >= 0.3 - 1e-4).all() and (depth <= 1.5 + 1e-4).all()  # soft-argmin over the planes
    png = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(png, pred.depth_to_png16(depth))
    for name in (
        "depth_color.png",
        "depth_single_color.png",
        "depth_multi_color.png",
        "confidence_color.png",
    ):
        assert cv2.imread(str(out / name)).shape == (24, 32, 3), name

    # The library path gives the same maps, and they satisfy the network's fusion identity.
    model, config, _ = load_run(run_dir)
    frames = pred.load_frames(
        d / "rgb.png", d / "depth.png", d / "mask.png", [d / "src.png"], d / "K.json", [d / "T.npy"]
    )
    sample = pred.prepare_sample(
        frames, config.model.image_size, (config.model.depth_min, config.model.depth_max)
    )
    o = pred.predict(model, sample)
    np.testing.assert_allclose(o["depth"], depth, atol=1e-6)
    np.testing.assert_allclose(o["conf_multi"] + o["conf_single"], 1.0, atol=1e-5)
    fused = o["conf_multi"] * o["depth_multi"] + o["conf_single"] * o["depth_single"]
    np.testing.assert_allclose(o["depth"], fused, atol=1e-5)
    with pytest.raises(ValueError, match="expects image_size"):
        pred.predict(model, pred.prepare_sample(frames, (64, 48), (0.3, 1.5)))
