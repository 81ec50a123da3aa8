"""predict with a network: the camera's aspect ratio, sources the plane sweep cannot use, a likely inverted
pose, depth.png clipping, `--frames` falling back to single view, and `--pretrained`.

The network is a freshly initialised `tiny` TDCNet (no training, no checkpoint: the numbers mean nothing,
what predict does with them is tested); `--pretrained` is served by a stand-in for tdc_jax.pretrained.
"""

from __future__ import annotations

import json
import sys
import types

import cv2
import numpy as np
import pytest
from predict_inputs import two_view_scene, write_frame_folder

import tdc_jax
from tdc_jax import predict as pred
from tdc_jax.cli import main


@pytest.fixture(scope="module")
def model():
    from flax import nnx

    from tdc_jax.model import ModelConfig, TDCNet

    return TDCNet(ModelConfig.preset("tiny"), rngs=nnx.Rngs(0))


@pytest.fixture(scope="module")
def scene():
    return two_view_scene(96, 128)  # the tiny network's 32x24 at a quarter


@pytest.fixture
def pretrained(monkeypatch, model):
    """tdc_jax.pretrained as its interface says (load, load_network, names, DEFAULT_NAME), serving `model`
    and the smoke config (whose network is the tiny preset)."""
    from tdc_jax.inference import Network
    from tdc_jax.train.config import load_config

    module = types.ModuleType("tdc_jax.pretrained")
    module.DEFAULT_NAME = "tiny-test"
    module.names = lambda: ["tiny-test"]

    def load(name=None):
        if name not in (None, "tiny-test"):
            raise ValueError(f"unknown pretrained network {name!r}; available: {module.names()}")
        return model, load_config("smoke")

    def load_network(name=None):
        model, config = load(name)
        return Network.of(model), config

    module.load = load
    module.load_network = load_network
    monkeypatch.setitem(sys.modules, "tdc_jax.pretrained", module)
    monkeypatch.setattr(tdc_jax, "pretrained", module, raising=False)
    return module


def test_a_16_9_frame_gives_the_depth_of_its_4_3_crop(model):
    """Issue 25.3: the network runs at the camera's aspect ratio, never stretched to the trained 4:3.

    A 256x144 frame at 128x72 and its 192x144 centre crop at 96x72 (the same scale, 1/2) see the same
    pixels around the transparent disk in the middle; the crop's edges, 17 working pixels away from the
    disk, reach into it only through the network's zero-padded convolutions, by at most 0.06-0.28 mm in
    this network at init seeds 0-2 (measured; ICNR upsampling: 0.24-1.02 mm), hence 1 mm. The same frame
    stretched into 4:3 (96x72) moves the depth in the disk by 3.3-16 mm (median; 6.3 mm at seed 0): 3
    tolerances tell the two apart."""
    h, w, x0 = 144, 256, 32
    s = two_view_scene(h, w)
    yy, xx = np.mgrid[:h, :w]
    mask = (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < 30**2
    raw = np.where(mask, 0.0, s["depth_ref_true"]).astype(np.float32)
    K_crop = s["K"].copy()
    K_crop[0, 2] -= x0

    def crop(a):
        return a[:, x0:-x0]

    full = pred.complete(model, s["rgb_ref"], raw, s["K"], mask=mask, work_size=(128, 72), warn=False)
    part = pred.complete(model, crop(s["rgb_ref"]), crop(raw), K_crop, mask=crop(mask), warn=False,
                         work_size=(96, 72))  # fmt: skip
    stretched = pred.complete(model, s["rgb_ref"], raw, s["K"], mask=mask, work_size=(96, 72), warn=False)
    inside = crop(mask)
    assert full.info["work_size"] == [128, 72] and full.info["image_size"] == [256, 144]
    assert np.abs(crop(full.depth) - part.depth)[inside].max() < 0.001
    assert np.median(np.abs(crop(stretched.depth) - part.depth)[inside]) > 3 * 0.001


def test_a_source_without_baseline_falls_back_to_single_view(model, scene):
    """Issue 27.4: the reference given again as its source (an identity pose, estimated or given) ran the
    plane sweep on a flat cost volume and delivered its fused depth, exit 0."""
    s = scene
    args = (model, s["rgb_ref"], s["depth_ref_raw"], s["K"])
    single = pred.complete(*args, mask=s["mask"], warn=False)
    names = {"source[0]": "ref.png", "pose[0]": "I.npy"}
    for how in ({"source_depth": [s["depth_ref_raw"]]}, {"T_src_ref": [np.eye(4)]}):
        with pytest.warns(
            UserWarning,
            match=r"(I\.npy: the pose of ref\.png|ref\.png: the estimated pose) moves the camera by 0\.0 mm.*"
            r"at most 0\.00 px apart.*this source is left out",
        ):
            same = pred.complete(*args, mask=s["mask"], source_rgb=[s["rgb_ref"]], names=names, **how)
        info = same.info
        assert (info["views"], info["delivered"], info["pose_source"]) == ("single", "depth_single", None)
        assert info["sources_left_out"] == ["ref.png"] and info["T_src_ref"] == []
        assert any("no source view left; the single-view depth is delivered" in w for w in info["warnings"])
        np.testing.assert_array_equal(same.depth, single.depth)
    # The bar: fx / 4 * |t| * (1/0.3 - 1/1.5) cost-volume pixels. At this 32x24 working size (fx 30.4 px)
    # the scene's 6 cm pass it (the next test uses them) and 2 cm do not; at 320 px wide (fx 229) the bar
    # is 6.5 mm.
    T = np.eye(4)
    T[0, 3] = 0.02
    assert pred.sweep_parallax_px(np.diag([30.4, 30.4, 1.0]), T, (0.3, 1.5)) == pytest.approx(
        0.4053, abs=1e-4
    )
    assert pred.sweep_parallax_px(np.diag([30.4, 30.4, 1.0]), s["T_src_ref"], (0.3, 1.5)) > 1.0
    T[0, 3] = 0.0065
    assert pred.sweep_parallax_px(np.diag([229.0, 229.0, 1.0]), T, (0.3, 1.5)) == pytest.approx(
        0.99, abs=0.01
    )


def test_an_inverted_pose_gets_a_warning(model, scene):
    """Issue 27.7: --pose given as T_ref_src (the inverse) was accepted silently."""
    s = scene
    args = (model, s["rgb_ref"], s["depth_ref_raw"], s["K"])
    kw = dict(mask=s["mask"], source_rgb=[s["rgb_src"]], names={"pose[0]": "T.npy", "source[0]": "src.png"})
    right = pred.complete(*args, T_src_ref=[s["T_src_ref"]], warn=False, **kw)
    assert right.info["warnings"] == []
    with pytest.warns(UserWarning, match=r"T\.npy: its inverse explains src\.png [\d.]+ times better.*likely "
                      r"inverted.*X_src = T @ X_ref"):  # fmt: skip
        wrong = pred.complete(*args, T_src_ref=[np.linalg.inv(s["T_src_ref"])], **kw)
    assert wrong.info["views"] == "multi"  # a warning, not a refusal: the user may know better


def test_depth_png_clipping_is_counted(model, scene, tmp_path):
    """Issue 27.6: depth over 65535 units was clipped in depth.png without a word (depth.npy kept 100 m)."""
    s = scene
    raw = s["depth_ref_raw"].copy()
    raw[:2, :10] = 100.0  # 20 pixels at 100 m, outside the mask: kept as raw
    result = pred.complete(model, s["rgb_ref"], raw, s["K"], mask=s["mask"], warn=False)
    assert result.info["depth_png_clipped"] == 20
    (line,) = [w for w in result.info["warnings"] if w.startswith("depth.png")]
    assert "20 pixels (0.16%) are deeper than 65535 units (65.535 m at 1000 units per metre)" in line
    assert "up to 100 m" in line
    pred.write_outputs(tmp_path, result)
    assert (cv2.imread(str(tmp_path / "depth.png"), cv2.IMREAD_UNCHANGED)[:2, :10] == 65535).all()
    assert (np.load(tmp_path / "depth.npy")[:2, :10] == 100.0).all()
    assert json.loads((tmp_path / "prediction.json").read_text())["depth_png_clipped"] == 20


FRAMES = ("000000", "000001", "000002")


def test_frames_fall_back_to_single_view_and_pretrained_serves_the_network(pretrained, tmp_path, capsys):
    """Issue 25.2 and 25.5: a frame whose pose cannot be estimated is predicted from its single view, with
    a warning in prediction.json and the log (it failed that frame); --pretrained replaces --workdir."""
    d = write_frame_folder(tmp_path / "frames", 3)
    cv2.imwrite(str(d / "000002-color.png"), np.full((96, 128, 3), 128, np.uint8))  # featureless
    args = ["predict", "--pretrained", "--frames", str(d), "--gap", "1", "--intrinsics",
            str(d / "intrinsics.json"), "--no-progress"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "pred")]) == 0, capsys.readouterr().err
    out, err = capsys.readouterr()
    assert "completed 3 of 3 frames with pretrained tiny-test" in out
    assert f"warning: {d / '000002-color.png'}: too few features" in err
    infos = {k: json.loads((tmp_path / "pred" / k / "prediction.json").read_text()) for k in FRAMES}
    assert infos["000000"]["views"] == "multi" and infos["000000"]["sources_left_out"] == []
    for k, source in (("000001", "000002"), ("000002", "000001")):
        info = infos[k]
        assert (info["views"], info["pose_source"]) == ("single", None), k
        assert info["sources_left_out"] == [str(d / f"{source}-color.png")]
        assert any("too few features" in w and "this source is left out" in w for w in info["warnings"]), k
    assert infos["000000"]["pretrained"] == "tiny-test" and "workdir" not in infos["000000"]

    # Without --gap: every frame single view.
    assert main([*args[:4], *args[6:], "--out", str(tmp_path / "single")]) == 0, capsys.readouterr().err
    for k in FRAMES:
        assert json.loads((tmp_path / "single" / k / "prediction.json").read_text())["views"] == "single"
    capsys.readouterr()

    # A name the module does not have, --step with --pretrained, --gap without --frames: one line each.
    frame = [
        "--rgb", str(d / "000000-color.png"), "--depth", str(d / "000000-depth.png"), "--intrinsics",
        str(d / "intrinsics.json"), "--out", str(tmp_path / "x"),
    ]  # fmt: skip
    for extra, message in (
        (["--pretrained", "nope"], "error: unknown pretrained network 'nope'; available: ['tiny-test']"),
        (["--pretrained", "--step", "3"], "error: --step applies to --workdir, not to --pretrained"),
        (["--pretrained", "--gap", "2"], "error: --gap applies to --frames"),
    ):
        assert main(["predict", *extra, *frame]) == 2
        assert capsys.readouterr().err.strip() == message
    with pytest.raises(SystemExit):  # argparse: one of --workdir and --pretrained, not both
        main(["predict", "--pretrained", "--workdir", str(tmp_path), *frame])
    assert "not allowed with argument" in capsys.readouterr().err


def test_a_bad_first_frame_is_skipped_like_any_other_and_work_size_warnings_are_recorded(
    pretrained, tmp_path, capsys
):
    """Issue 35: in --frames a bad first frame refused the whole run while a bad later frame was skipped
    and reported; an odd --work-size ran without a word."""
    d = write_frame_folder(tmp_path / "frames", 3)
    for k in ("000000", "000002"):
        (d / f"{k}-color.png").write_bytes((d / f"{k}-color.png").read_bytes()[:100])  # cut short
    args = ["predict", "--pretrained", "--frames", str(d), "--intrinsics", str(d / "intrinsics.json"),
            "--no-progress", "--work-size", "96x32", "--out", str(tmp_path / "pred")]  # fmt: skip
    assert main(args) == 1
    out, err = capsys.readouterr()
    assert "completed 1 of 3 frames" in out and "failed: 000000, 000002" in out
    for k in ("000000", "000002"):
        assert f"error: frame {k}: {d / f'{k}-color.png'}" in err
        assert not (tmp_path / "pred" / k).exists()
    info = json.loads((tmp_path / "pred" / "000001" / "prediction.json").read_text())
    (line,) = info["warnings"]
    assert line.startswith("--work-size 96x32 has another aspect ratio than the 128x96 camera image")
    assert info["work_size"] == [96, 32] and f"warning: {line}" in err
