"""`tdc-jax evaluate` and `tdc-jax predict` end to end on a tiny checkpointed run (smoke config).

The run directory holds one checkpoint of a freshly initialised smoke network (no training: the numbers
mean nothing, the plumbing is what is tested). The synthetic test set is rendered into a temporary user
cache, exactly where `tdc-jax train` would put it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import grain
import numpy as np
import pytest
from predict_inputs import predict_cli_args, relative_pose, two_view_scene, write_frame_folder, write_scene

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
    # Nothing to score is an error, not a table of NaN (issue 12 #10).
    for bad in ("0", "-1"):
        assert (
            main(["evaluate", "--workdir", str(run_dir), "--max-batches", bad, "--out", str(tmp_path / "m")])
            == 2
        )
        assert "--max-batches must be >= 1" in capsys.readouterr().err
    args = [
        "evaluate",
        "--workdir",
        str(run_dir),
        "--category",
        "heavy_occlusion",
        "--out",
        str(tmp_path / "k"),
    ]
    assert main(args) == 2
    assert "selects ClearPose scenes" in capsys.readouterr().err


def _write_user_frame(d, depth_scale=1000.0):
    """The two-view plane scene at 128x96 (the model runs at 32x24: predict must resize and come back)."""
    return write_scene(d, two_view_scene(96, 128), depth_scale)


def _png(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _ply_vertex_count(path):
    data = path.read_bytes()
    header = data[: data.index(b"end_header\n")].decode("ascii")
    assert "format binary_little_endian 1.0" in header
    n = int(header.split("element vertex ")[1].split()[0])
    assert len(data) - len(header) - len("end_header\n") == n * 15  # 3 float32 + 3 uchar
    return n


def _raw_kept_outside_mask(out_png, in_png, mask):
    outside = ~mask & (in_png > 0)
    assert outside.sum() > 0.5 * mask.size
    assert np.abs(out_png[outside].astype(int) - in_png[outside]).max() <= 1


def test_predict_cli_with_given_mask_and_pose(run_dir, tmp_path, capsys):
    from tdc_jax import predict as pred
    from tdc_jax.train.checkpoint import load_run

    d = _write_user_frame(tmp_path / "frame")
    out = tmp_path / "pred"
    assert main(predict_cli_args(run_dir, d, out)) == 0, capsys.readouterr().err
    assert "completed depth 128x96 (multi-view, given mask, given pose)" in capsys.readouterr().out
    png, raw_in = _png(out / "depth.png"), _png(d / "depth.png")
    assert png.dtype == np.uint16 and png.shape == raw_in.shape == (96, 128)
    mask = _png(d / "mask.png") > 0
    _raw_kept_outside_mask(png, raw_in, mask)
    depth = np.load(out / "depth.npy")
    assert depth.shape == (96, 128) and depth.dtype == np.float32
    np.testing.assert_array_equal(png, pred.depth_to_png16(depth, 1000.0))
    assert (depth[mask] >= 0.3 - 1e-4).all() and (depth[mask] <= 1.5 + 1e-4).all()  # the network's planes
    assert _ply_vertex_count(out / "points.ply") == (depth > 0).sum()
    info = json.loads((out / "prediction.json").read_text())
    assert (info["views"], info["mask_source"], info["pose_source"]) == ("multi", "given", "given")
    np.testing.assert_allclose(info["T_src_ref"], [np.load(d / "T.npy")])
    assert info["depth_units_per_metre"] == 1000.0 and info["image_size"] == [128, 96]
    assert info["pose_estimates"] == [None] and not (out / "mask_pred.png").exists()

    # A pose in millimetres runs, with a warning that says so.
    T_mm = np.load(d / "T.npy")
    T_mm[:3, 3] *= 1000.0
    np.save(d / "T_mm.npy", T_mm)
    args = [a if a != str(d / "T.npy") else str(d / "T_mm.npy") for a in predict_cli_args(run_dir, d, out)]
    assert main([*args, "--overwrite"]) == 0
    assert f"warning: {d / 'T_mm.npy'}: the pose translates the camera by" in capsys.readouterr().err

    # The library on the same arrays gives the same depth.
    model, _, _ = load_run(run_dir)
    kw = pred.read_inputs(d / "rgb.png", d / "depth.png", d / "K.json", mask=d / "mask.png",
                          sources=[d / "src.png"], poses=[d / "T.npy"])  # fmt: skip
    np.testing.assert_allclose(pred.complete(model, **kw).depth, depth, atol=1e-6)


def test_predict_cli_estimates_the_pose_and_predicts_the_mask(run_dir, tmp_path, capsys):
    # L515-style depth, 4000 units per metre: the output PNG comes in the same units.
    d = _write_user_frame(tmp_path / "frame", depth_scale=4000.0)
    out = tmp_path / "pred"
    args = ["predict", "--workdir", str(run_dir), "--rgb", str(d / "rgb.png"), "--depth",
            str(d / "depth.png"), "--intrinsics", str(d / "K.json"), "--source", str(d / "src.png"),
            "--source-depth", str(d / "src_depth.png"), "--depth-scale", "4000", "--ply-stride", "2",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    assert "predicted mask, estimated pose, PnP inliers [" in capsys.readouterr().out
    info = json.loads((out / "prediction.json").read_text())
    assert (info["views"], info["mask_source"], info["pose_source"]) == ("multi", "predicted", "estimated")
    T, T_true = np.array(info["T_src_ref"][0]), np.load(d / "T.npy")
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3] @ T_true[:3, :3].T) - 1) / 2, -1, 1)))
    assert angle < 0.5 and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.005
    assert info["pose_estimates"][0]["inliers"] >= 30 and info["depth_units_per_metre"] == 4000.0
    mask_pred = _png(out / "mask_pred.png") > 0
    assert mask_pred.shape == (96, 128)
    png, raw_in = _png(out / "depth.png"), _png(d / "depth.png")
    if (~mask_pred).any():
        outside = ~mask_pred & (raw_in > 0)
        assert np.abs(png[outside].astype(int) - raw_in[outside]).max() <= 1
    depth = np.load(out / "depth.npy")
    assert np.abs(depth * 4000.0 - png).max() <= 0.5 + 1e-3
    assert _ply_vertex_count(out / "points.ply") == (depth[::2, ::2] > 0).sum()


def test_predict_library_single_view_and_no_keep_raw(run_dir, tmp_path):
    from tdc_jax import composite
    from tdc_jax import predict as pred
    from tdc_jax.train.checkpoint import load_run

    s = two_view_scene(96, 128)
    model, _, _ = load_run(run_dir)
    single = pred.complete(model, s["rgb_ref"], s["depth_ref_raw"], s["K"], mask=s["mask"])
    info = single.info
    assert (info["views"], info["delivered"], info["pose_source"]) == ("single", "depth_single", None)
    assert info["T_src_ref"] == []
    assert single.depth.shape == (96, 128) and set(single.maps) == {"depth_single", "mask_prob"}
    outside = ~s["mask"] & (s["depth_ref_raw"] > 0)
    np.testing.assert_array_equal(single.depth[outside], s["depth_ref_raw"][outside])
    full = pred.complete(model, s["rgb_ref"], s["depth_ref_raw"], s["K"], mask=s["mask"], keep_raw=False)
    np.testing.assert_allclose(full.depth, single.maps["depth_single"], atol=1e-6)
    assert not np.allclose(full.depth[outside], s["depth_ref_raw"][outside], atol=1e-3)

    # No mask, no source: the predicted mask, written by write_outputs, and said so.
    bare = pred.complete(model, s["rgb_ref"], s["depth_ref_raw"], s["K"], warn=False)
    assert (bare.info["views"], bare.info["mask_source"]) == ("single", "predicted")
    np.testing.assert_array_equal(bare.mask, composite.upsample_mask(bare.maps["mask_prob"], (96, 128)))
    names = {p.name for p in pred.write_outputs(tmp_path / "bare", bare)}
    assert {"depth.png", "depth.npy", "points.ply", "mask_pred.png", "prediction.json"} <= names
    assert "depth_multi.npy" not in names  # a self-warped cost volume is not a result
    meta = json.loads((tmp_path / "bare" / "prediction.json").read_text())
    assert (meta["views"], meta["mask_source"]) == ("single", "predicted")

    # The paper's network has no mask head: without a mask it is refused before it runs.
    import dataclasses

    from flax import nnx

    from tdc_jax.model import TDCNet

    paper = TDCNet(dataclasses.replace(model.config, mask_head=False), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="no mask head.*--mask"):
        pred.complete(paper, s["rgb_ref"], s["depth_ref_raw"], s["K"])


def test_predict_refuses_depth_in_other_units_before_loading(run_dir, tmp_path, capsys):
    d = _write_user_frame(tmp_path / "frame", depth_scale=4000.0)
    out = tmp_path / "pred"
    assert main(predict_cli_args(run_dir, d, out)) == 2  # the default --depth-scale 1000
    err = capsys.readouterr().err
    assert f"{d / 'depth.png'}: no raw depth pixel is usable" in err
    assert "4000 units per metre would put 100% in range" in err and not out.exists()
    small = d / "small.png"
    cv2.imwrite(str(small), cv2.resize(_png(d / "src.png"), (64, 48)))
    args = [a if a != str(d / "src.png") else str(small) for a in predict_cli_args(run_dir, d, out)]
    assert main([*args, "--depth-scale", "4000"]) == 2
    assert "small.png: is 64x48, the reference 128x96" in capsys.readouterr().err


def test_predict_frames_folder(run_dir, tmp_path, capsys):
    d = write_frame_folder(tmp_path / "frames", 3)
    out = tmp_path / "pred"
    args = ["predict", "--workdir", str(run_dir), "--frames", str(d), "--gap", "1", "--intrinsics",
            str(d / "intrinsics.json"), "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    assert "completed 3 of 3 frames" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["000000", "000001", "000002"]
    step = relative_pose()
    for k, partner, T_true in (("000000", 1, step), ("000001", 2, step), ("000002", 1, np.linalg.inv(step))):
        info = json.loads((out / k / "prediction.json").read_text())
        assert (info["views"], info["pose_source"]) == ("multi", "estimated"), k
        assert info["inputs"]["sources"] == [str(d / f"{partner:06d}-color.png")]
        assert info["pose_estimates"][0]["inliers"] >= 30
        np.testing.assert_allclose(info["T_src_ref"][0], T_true, atol=0.01)
        assert _png(out / k / "depth.png").shape == (96, 128)


def test_a_corrupt_checkpoint_is_one_line_for_evaluate_and_predict(run_dir, tmp_path, capsys):
    """Red-team pass of 2026-12-15: both printed CorruptCheckpointError's traceback."""
    import shutil

    run = Path(shutil.copytree(run_dir, tmp_path / "run"))
    (run / "checkpoints" / str(STEP) / "config" / "metadata").write_text("")  # an emptied config item
    frame = write_scene(tmp_path / "frame", two_view_scene(48, 64))
    commands = {
        "evaluate": ["evaluate", "--workdir", str(run), "--out", str(tmp_path / "e"), "--no-progress"],
        "predict": [*predict_cli_args(run, frame, tmp_path / "p"), "--no-progress"],
    }
    for args in commands.values():
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: corrupt checkpoint {run / 'checkpoints' / str(STEP) / 'config'}")
        assert "Traceback" not in err and len(err.splitlines()) == 1
    # Flipped bytes in the state: the checksum names the checkpoint; nothing is written.
    shutil.rmtree(run)
    shutil.copytree(run_dir, run)
    big = max((run / "checkpoints" / str(STEP) / "state").rglob("*"), key=lambda p: p.stat().st_size)
    data = bytearray(big.read_bytes())
    data[len(data) // 2] ^= 0xFF
    big.write_bytes(bytes(data))
    assert main(commands["evaluate"]) == 2
    err = capsys.readouterr().err
    assert f"corrupt checkpoint {run / 'checkpoints'}" in err and "--step" in err and "Traceback" not in err
    assert not (tmp_path / "e" / "metrics.json").exists()


def test_evaluate_refuses_a_negative_max_images(run_dir, tmp_path, capsys):
    """It printed "wrote .../images" for a folder it never wrote."""
    out = tmp_path / "e"
    assert main(["evaluate", "--workdir", str(run_dir), "--max-images", "-1", "--out", str(out)]) == 2
    assert capsys.readouterr().err == "error: --max-images must be >= 0, got -1\n"
    assert not out.exists()
