"""predict: reading and validating the user's files, resizing to the model, writing outputs (no network).

The network run itself (library and `tdc-jax predict`) is tested in test_evaluate_e2e.py with a tiny
checkpointed run.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from predict_inputs import predict_cli_args

from tdc_jax import predict as pred
from tdc_jax.cli import main
from tdc_jax.data.io import DatasetError

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 58.0, 23.5], [0.0, 0.0, 1.0]])


def _pose(tx: float = 0.1) -> np.ndarray:
    c, s = np.cos(0.2), np.sin(0.2)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[0, 3] = tx
    return T


@pytest.fixture
def frame_files(tmp_path):
    """A 64x48 reference RGB-D frame, mask, one source image, intrinsics and pose, as a user has them."""
    rng = np.random.default_rng(0)
    d = tmp_path / "in"
    d.mkdir()
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(d / "rgb.png"), rgb[..., ::-1])
    depth_mm = rng.integers(400, 1400, (H, W)).astype(np.uint16)
    depth_mm[:4] = 0  # holes
    depth_mm[4:8] = 3000  # beyond the model's 1.5 m: must become invalid
    cv2.imwrite(str(d / "depth.png"), depth_mm)
    mask = np.zeros((H, W), np.uint8)
    mask[20:30, 20:40] = 255
    cv2.imwrite(str(d / "mask.png"), mask)
    cv2.imwrite(str(d / "src.png"), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    np.save(d / "K.npy", K)
    np.save(d / "T.npy", _pose())
    return {"dir": d, "rgb": rgb, "depth_mm": depth_mm, "mask": mask > 0}


def _frames(f, **kw):
    d = f["dir"]
    args = dict(
        rgb=d / "rgb.png",
        depth=d / "depth.png",
        mask=d / "mask.png",
        sources=[d / "src.png"],
        intrinsics=d / "K.npy",
        poses=[d / "T.npy"],
    )
    args.update(kw)
    return pred.load_frames(**args)


def test_read_intrinsics_formats(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps(K.tolist()))
    (tmp_path / "k2.json").write_text(json.dumps({"fx": 60, "fy": 58, "cx": 31.5, "cy": 23.5}))
    (tmp_path / "k3.json").write_text(json.dumps({"K": K.tolist()}))
    np.savetxt(tmp_path / "k.txt", K)
    for name in ("k.json", "k2.json", "k3.json", "k.txt"):
        np.testing.assert_allclose(pred.read_intrinsics(tmp_path / name), K, err_msg=name)

    with pytest.raises(FileNotFoundError, match="missing.npy"):
        pred.read_intrinsics(tmp_path / "missing.npy")
    np.save(tmp_path / "bad.npy", np.eye(4))
    with pytest.raises(DatasetError, match="bad.npy.*3x3"):
        pred.read_intrinsics(tmp_path / "bad.npy")
    (tmp_path / "odd.json").write_text(json.dumps({"focal": 1}))
    with pytest.raises(DatasetError, match="odd.json.*fx, fy, cx, cy"):
        pred.read_intrinsics(tmp_path / "odd.json")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(DatasetError, match="broken.json.*invalid JSON"):
        pred.read_intrinsics(tmp_path / "broken.json")
    (tmp_path / "k.yaml").write_text("fx: 1")
    with pytest.raises(DatasetError, match="unsupported"):
        pred.read_intrinsics(tmp_path / "k.yaml")


def test_read_pose_3x4_and_invalid(tmp_path):
    T = _pose()
    np.save(tmp_path / "t34.npy", T[:3])
    np.testing.assert_allclose(pred.read_pose(tmp_path / "t34.npy"), T)
    bad = T.copy()
    bad[:3, :3] *= 2.0  # not a rotation
    np.save(tmp_path / "scaled.npy", bad)
    with pytest.raises(DatasetError, match="scaled.npy.*rotation"):
        pred.read_pose(tmp_path / "scaled.npy")


def test_read_depth_png_npy_and_errors(tmp_path):
    mm = np.array([[0, 500], [1000, 1250]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    np.testing.assert_allclose(pred.read_depth(tmp_path / "d.png", 1000.0), mm / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(pred.read_depth(tmp_path / "d.png", 4000.0), mm / 4000.0, rtol=1e-6)
    np.save(tmp_path / "m.npy", np.array([[0.5, np.nan], [-1.0, 1.0]], np.float32))
    np.testing.assert_array_equal(pred.read_depth(tmp_path / "m.npy", 1000.0), [[0.5, 0.0], [0.0, 1.0]])
    cv2.imwrite(str(tmp_path / "d8.png"), mm.astype(np.uint8))
    with pytest.raises(DatasetError, match="d8.png.*16-bit"):
        pred.read_depth(tmp_path / "d8.png", 1000.0)
    with pytest.raises(ValueError, match="depth-scale"):
        pred.read_depth(tmp_path / "d.png", 0.0)


def test_load_frames_validation(frame_files):
    f = frame_files
    d = f["dir"]
    frames = _frames(f)
    assert (
        frames.rgb_ref.shape == (H, W, 3)
        and frames.K_src.shape == (1, 3, 3)
        and frames.T_src_ref.shape == (1, 4, 4)
    )
    np.testing.assert_array_equal(frames.rgb_ref, f["rgb"])  # RGB order, not BGR
    np.testing.assert_array_equal(frames.mask, f["mask"])

    cv2.imwrite(str(d / "small_depth.png"), f["depth_mm"][:24, :32])
    with pytest.raises(DatasetError, match="small_depth.png.*differs"):
        _frames(f, depth=d / "small_depth.png")
    with pytest.raises(ValueError, match="--pose was given 2 times"):
        _frames(f, poses=[d / "T.npy", d / "T.npy"])
    with pytest.raises(ValueError, match="--source-intrinsics was given 2 times"):
        _frames(f, sources=[d / "src.png"] * 3, poses=[d / "T.npy"] * 3, source_intrinsics=[d / "K.npy"] * 2)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        _frames(f, sources=[d / "nope.png"])
    (d / "trunc.png").write_bytes((d / "rgb.png").read_bytes()[:100])
    with pytest.raises(DatasetError, match="trunc.png.*truncated"):
        _frames(f, rgb=d / "trunc.png")
    with pytest.raises(ValueError, match="at least one --source"):
        _frames(f, sources=[], poses=[])


def test_prepare_sample_resizes_and_scales_intrinsics(frame_files):
    frames = _frames(frame_files)
    s = pred.prepare_sample(frames, (32, 24), (0.3, 1.5))
    assert s["rgb_ref"].shape == (24, 32, 3) and s["rgb_src"].shape == (1, 24, 32, 3)
    assert s["depth_raw"].shape == s["mask"].shape == (24, 32) and s["mask"].dtype == bool
    assert all(v.dtype in (np.float32, np.bool_) for v in s.values())
    assert 0.0 <= s["rgb_ref"].min() and s["rgb_ref"].max() <= 1.0
    # pixel-centre convention: fx' = fx/2, cx' = (cx + 0.5)/2 - 0.5
    np.testing.assert_allclose(s["K_ref"], [[30.0, 0, 15.5], [0, 29.0, 11.5], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(s["K_src"][0], s["K_ref"])
    np.testing.assert_allclose(s["T_src_ref"][0], _pose(), atol=1e-6)
    # rows 0-3 were holes, 4-7 beyond 1.5 m -> both invalid (0) after nearest resizing (rows 0-3 at half size)
    assert (s["depth_raw"][:4] == 0).all()
    valid = s["depth_raw"][4:]
    assert ((valid == 0) | ((valid >= 0.3) & (valid <= 1.5))).all() and (valid > 0).mean() > 0.9
    # nearest at pixel centres: output (i, j) samples input (2i+1, 2j+1)
    np.testing.assert_array_equal(s["mask"], frame_files["mask"][1::2, 1::2])


def test_write_prediction_files(tmp_path, frame_files):
    s = pred.prepare_sample(_frames(frame_files), (32, 24), (0.3, 1.5))
    rng = np.random.default_rng(1)
    outputs = {
        k: rng.uniform(0.3, 1.5, (24, 32)).astype(np.float32)
        for k in ("depth", "depth_single", "depth_multi")
    }
    outputs["conf_multi"] = rng.random((24, 32), dtype=np.float32)
    outputs["conf_single"] = 1 - outputs["conf_multi"]
    paths = pred.write_prediction(tmp_path / "out", s, outputs, (0.3, 1.5), {"step": 3})
    names = {p.name for p in paths}
    assert {"depth.png", "depth.npy", "depth_color.png", "confidence_color.png", "prediction.json"} <= names
    png = cv2.imread(str(tmp_path / "out" / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (24, 32)
    np.testing.assert_array_equal(png, np.round(outputs["depth"].astype(np.float64) * 1000).astype(np.uint16))
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "depth_multi.npy"), outputs["depth_multi"])
    meta = json.loads((tmp_path / "out" / "prediction.json").read_text())
    assert meta["image_size"] == [32, 24] and meta["step"] == 3
    np.testing.assert_allclose(meta["K"], s["K_ref"], rtol=1e-6)


def test_depth_to_png16_rounds_and_clips():
    d = np.array([[0.0, 0.0004, 0.0006, 1.2345], [70.0, np.nan, -1.0, 65.535]])
    np.testing.assert_array_equal(pred.depth_to_png16(d), [[0, 0, 1, 1234], [65535, 0, 0, 65535]])


def _cli_args(f, out, workdir):
    return predict_cli_args(workdir, f["dir"], out)


def test_cli_predict_reports_bad_inputs(tmp_path, frame_files, capsys):
    f = frame_files
    args = _cli_args(f, tmp_path / "out", tmp_path / "no_run")
    bad = [a if a != str(f["dir"] / "mask.png") else str(f["dir"] / "absent_mask.png") for a in args]
    assert main(bad) == 2
    assert "absent_mask.png" in capsys.readouterr().err

    # Inputs valid, but the run directory is not one: named, and checked before any model work.
    assert main(args) == 2
    assert "no_run is not a training run directory" in capsys.readouterr().err

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("earlier results")
    assert main(_cli_args(f, tmp_path / "full", tmp_path / "no_run")) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "full" / "keep.txt").read_text() == "earlier results"
