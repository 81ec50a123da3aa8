"""`tdc-jax evaluate --frames`: camera frames with ground truth, completed as predict completes them and
scored with TransCG's metrics beside the raw depth and the fill baseline.

The network is a freshly initialised `tiny` TDCNet served as `--pretrained` (test_predict_network's
stand-in): its numbers mean nothing; that each row scores what it says, on the pixels it says, is tested.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import test_predict_network
from predict_inputs import two_view_scene

from tdc_jax import predict as pred
from tdc_jax.baselines import nearest_fill
from tdc_jax.cli import main
from tdc_jax.metrics import depth_metrics

model, pretrained = test_predict_network.model, test_predict_network.pretrained  # the same fixtures


@pytest.fixture(scope="module")
def scene():
    return two_view_scene(96, 128)


def _png16(path, depth_m, scale=1000.0):
    cv2.imwrite(str(path), np.round(np.asarray(depth_m, np.float64) * scale).astype(np.uint16))


def write_frames(root, s):
    """Frame "a": one view with mask.png; frame "b": two views (pose given), no mask.png (the mask is then
    where the raw depth misses the ground truth: the scene's disk); frame "c": no gt.png."""
    K = s["K"]
    for name in ("a", "b", "c"):
        d = root / name
        d.mkdir(parents=True)
        cv2.imwrite(str(d / "rgb.png"), s["rgb_ref"][..., ::-1])
        _png16(d / "depth.png", s["depth_ref_raw"])
        _png16(d / "gt.png", s["depth_ref_true"])
        (d / "intrinsics.json").write_text(
            json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]})
        )
    cv2.imwrite(str(root / "a" / "mask.png"), s["mask"].astype(np.uint8) * 255)
    cv2.imwrite(str(root / "b" / "source_rgb.jpg"), s["rgb_src"][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 98])
    np.save(root / "b" / "T_src_ref.npy", s["T_src_ref"])
    (root / "c" / "gt.png").unlink()
    return root


def test_frames_are_scored_row_by_row_and_a_bad_frame_is_skipped(pretrained, model, scene, tmp_path, capsys):
    s = scene
    frames, out = write_frames(tmp_path / "frames", s), tmp_path / "eval"
    args = ["evaluate", "--pretrained", "--frames", str(frames), "--out", str(out), "--no-progress"]
    assert main(args) == 1  # frame c failed; a and b were scored
    printed, err = capsys.readouterr()
    assert f"error: frame c: raw depth file not found: {frames / 'c' / 'gt.png'}" in err
    assert "pretrained tiny-test on 2 frames of" in printed and "failed frames (not scored): c" in printed
    report = json.loads((out / "metrics.json").read_text())
    assert report["frames_failed"] == {"c": f"raw depth file not found: {frames / 'c' / 'gt.png'}"}
    assert set(report["frames"]) == {"a", "b"} and report["pretrained"] == "tiny-test"
    rows = report["rows"]
    assert list(rows) == list(pred.FRAME_ROWS)
    assert rows["depth"]["num_images"] == rows["depth@pred_mask"]["num_images"] == 1  # frame b only
    assert all(rows[r]["num_images"] == 2 for r in ("depth_single", "raw", "fill", "fill@pred_mask"))

    # Each row scores what it says on the scene's disk (given in a, derived in b), against the library.
    kw, gt = pred.read_frame_folder(frames / "b")
    np.testing.assert_array_equal(kw["mask"], s["mask"])  # the raw depth is missing exactly in the disk
    np.testing.assert_array_equal(gt, np.round(s["depth_ref_true"] * 1000) / 1000)
    raw = kw["depth"] / 1000.0
    single = {k: v for k, v in kw.items() if k not in ("source_rgb", "T_src_ref")}
    expect = {
        "depth": pred.complete(model, **kw, warn=False).depth,
        "depth_single": pred.complete(model, **single, warn=False).depth,
        "depth_single@pred_mask": pred.complete(model, **{**single, "mask": None}, warn=False).depth,
        "raw": raw,
        "fill": nearest_fill(raw, s["mask"]),
    }
    frame = report["frames"]["b"]
    for row, depth in expect.items():
        assert frame["rows"][row]["rmse"] == pytest.approx(
            depth_metrics(depth, gt, s["mask"])["rmse"], rel=1e-5
        )
    assert frame["rows"]["raw"]["delta_1.25"] == 0.0  # no raw depth in the disk
    assert frame["runs"]["depth"]["views"] == "multi" and frame["runs"]["depth_single"]["views"] == "single"
    assert frame["runs"]["depth_single@pred_mask"]["mask_source"] == "predicted"
    # The ratio off the mask is the network's own depth over the raw depth there.
    own = pred.complete(model, **single, keep_raw=False, warn=False).depth
    off = (raw > 0) & ~s["mask"]
    assert frame["network_raw_ratio"]["depth_single"] == pytest.approx(
        np.median(own[off] / raw[off]), rel=1e-5
    )
    assert report["raw_kept"] == {r: True for r in ("depth_single", "depth_single@pred_mask", "depth",
                                                    "depth@pred_mask")}  # fmt: skip
    fill_b = frame["rows"]["fill"]["rmse"]
    assert report["rmse_vs_fill"]["depth"] == pytest.approx(frame["rows"]["depth"]["rmse"] / fill_b, rel=1e-6)
    assert 0.0 <= report["mask_iou"] <= 1.0
    sheet = cv2.imread(str(out / "images" / "b" / "sheet.png"))
    assert sheet is not None and sheet.shape[1] > 5 * 128  # rgb, raw, gt, mask, mask_pred in its first row
    assert (out / "images" / "a" / "error_depth_single.png").is_file()

    # An earlier evaluation is not overwritten without --overwrite.
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_frames_refusals(pretrained, scene, tmp_path, capsys):
    frames = write_frames(tmp_path / "frames", scene)
    shutil.rmtree(frames / "c")
    base = ["evaluate", "--pretrained", "--frames", str(frames), "--no-progress"]
    for extra, message in (
        ([], "--frames needs --out"),
        (
            ["--out", str(tmp_path / "o"), "--data", str(tmp_path)],
            "--data apply to a dataset (--data), not to",
        ),
        (["--out", str(frames / "eval")], "is inside --frames"),
        (["--out", str(tmp_path / "o"), "--depth-scale", "0"], "--depth-scale must be a finite number > 0"),
        (["--out", str(tmp_path / "o"), "--work-size", "100000x100000"], "over the limit of 16777216 pixels"),
    ):
        assert main(base + extra) == 2, extra
        assert message in capsys.readouterr().err, extra
    (frames / "b" / "T_src_ref.npy").unlink()  # a source without its pose and no source depth to estimate it
    assert main([*base, "--out", str(tmp_path / "o")]) == 1
    assert f"error: frame b: {frames / 'b' / 'source_rgb.jpg'}: a source view needs T_src_ref.npy" in (
        capsys.readouterr().err
    )
    # A folder that is itself a frame is scored as one.
    assert main([*base[:3], str(frames / "a"), "--out", str(tmp_path / "one"), "--no-progress"]) == 0
    assert json.loads((tmp_path / "one" / "metrics.json").read_text())["num_frames"] == 1


def test_a_source_whose_pose_cannot_be_estimated_leaves_its_rows_single_view(
    pretrained, model, scene, tmp_path
):
    s = scene
    frames = write_frames(tmp_path / "frames", s)
    d = frames / "b"
    (d / "T_src_ref.npy").unlink()  # the pose to be estimated, from a source that shares nothing
    noise = np.random.default_rng(0).integers(0, 255, s["rgb_src"].shape, dtype=np.uint8)
    cv2.imwrite(str(d / "source_rgb.jpg"), noise)
    _png16(d / "source_depth.png", s["depth_ref_raw"])
    kw, gt = pred.read_frame_folder(d)
    record, depths, _ = pred.score_frame(model, kw, gt)
    assert record["runs"]["depth"]["views"] == record["runs"]["depth@pred_mask"]["views"] == "single"
    np.testing.assert_array_equal(depths["depth"], depths["depth_single"])
