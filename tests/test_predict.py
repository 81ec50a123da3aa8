"""predict without a network: the camera files, the checks on them, compositing, the point cloud, frame
folders and the command line's refusals before any model work.

The network run itself (library and `tdc-jax predict`) is tested in test_evaluate_e2e.py with a tiny
checkpointed run; the pose estimation in test_pose.py.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from predict_inputs import predict_cli_args, two_view_scene, write_scene

from tdc_jax import camera, composite, pointcloud
from tdc_jax import predict as pred
from tdc_jax.cli import main
from tdc_jax.data.io import DatasetError

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 58.0, 23.5], [0.0, 0.0, 1.0]])
RANGE = (0.3, 1.5)


@pytest.fixture(scope="module")
def scene():
    return two_view_scene(96, 128)


@pytest.fixture
def scene_dir(tmp_path, scene):
    return write_scene(tmp_path / "in", scene)


def test_read_intrinsics_formats(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps(K.tolist()))
    (tmp_path / "k2.json").write_text(json.dumps({"fx": 60, "fy": 58, "cx": 31.5, "cy": 23.5}))
    (tmp_path / "k3.json").write_text(json.dumps({"K": K.tolist()}))
    realsense = {"width": 64, "height": 48, "ppx": 31.5, "ppy": 23.5, "fx": 60, "fy": 58,
                 "model": "Brown Conrady", "coeffs": [0, 0, 0, 0, 0]}  # fmt: skip
    (tmp_path / "rs.json").write_text(json.dumps(realsense))
    (tmp_path / "rs2.json").write_text(json.dumps({"intrinsics": realsense}))
    np.savetxt(tmp_path / "k.txt", K)
    np.save(tmp_path / "k.npy", K)
    for name in ("k.json", "k2.json", "k3.json", "rs.json", "rs2.json", "k.txt", "k.npy"):
        np.testing.assert_allclose(camera.read_intrinsics(tmp_path / name), K, err_msg=name)

    with pytest.raises(FileNotFoundError, match="missing.npy"):
        camera.read_intrinsics(tmp_path / "missing.npy")
    np.save(tmp_path / "bad.npy", np.eye(4))
    with pytest.raises(DatasetError, match="bad.npy.*3x3"):
        camera.read_intrinsics(tmp_path / "bad.npy")
    np.save(tmp_path / "strings.npy", np.array([["a", "b", "c"]] * 3))
    with pytest.raises(DatasetError, match="strings.npy.*numbers"):
        camera.read_intrinsics(tmp_path / "strings.npy")
    (tmp_path / "odd.json").write_text(json.dumps({"focal": 1}))
    with pytest.raises(DatasetError, match="odd.json.*fx, fy, ppx, ppy"):
        camera.read_intrinsics(tmp_path / "odd.json")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(DatasetError, match="broken.json.*invalid JSON"):
        camera.read_intrinsics(tmp_path / "broken.json")
    (tmp_path / "words.txt").write_text("fx fy\n")
    with pytest.raises(DatasetError, match="words.txt: could not read the intrinsics matrix"):
        camera.read_intrinsics(tmp_path / "words.txt")
    (tmp_path / "k.yaml").write_text("fx: 1")
    with pytest.raises(DatasetError, match="unsupported"):
        camera.read_intrinsics(tmp_path / "k.yaml")


def test_read_pose_3x4_and_invalid(tmp_path, scene):
    T = scene["T_src_ref"]
    np.save(tmp_path / "t34.npy", T[:3])
    np.testing.assert_allclose(camera.read_pose(tmp_path / "t34.npy"), T)
    bad = T.copy()
    bad[:3, :3] *= 2.0  # not a rotation
    np.save(tmp_path / "scaled.npy", bad)
    with pytest.raises(DatasetError, match="scaled.npy.*rotation"):
        camera.read_pose(tmp_path / "scaled.npy")


def test_read_depth_png_npy_and_errors(tmp_path):
    mm = np.array([[0, 500], [1000, 1250]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    np.testing.assert_allclose(camera.read_depth(tmp_path / "d.png", 1000.0), mm / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(camera.read_depth(tmp_path / "d.png", 4000.0), mm / 4000.0, rtol=1e-6)
    np.save(tmp_path / "m.npy", np.array([[0.5, np.nan], [-1.0, 1.0]], np.float32))
    np.testing.assert_array_equal(camera.read_depth(tmp_path / "m.npy", 1000.0), [[0.5, 0.0], [0.0, 1.0]])
    np.save(tmp_path / "s.npy", np.array([["a", "b"]]))
    with pytest.raises(DatasetError, match="s.npy.*numeric"):
        camera.read_depth(tmp_path / "s.npy", 1000.0)
    cv2.imwrite(str(tmp_path / "d8.png"), mm.astype(np.uint8))
    with pytest.raises(DatasetError, match="d8.png.*16-bit"):
        camera.read_depth(tmp_path / "d8.png", 1000.0)
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="--depth-scale must be a finite number > 0"):
            camera.read_depth(tmp_path / "d.png", bad)


def test_depth_out_of_plane_range_is_refused_with_the_scale_that_fits():
    rng = np.random.default_rng(0)
    units = rng.integers(2400, 3600, (H, W))  # L515 units (4000 per metre): 0.6-0.9 m
    usable = r"d\.png: no raw depth pixel is usable.*between 2\.4\d and 3\.5\d m.*at 1000 units per metre"
    with pytest.raises(DatasetError, match=usable + ".*4000 units per metre would put 100% in range"):
        camera.check_depth_range(units / 1000.0, *RANGE, 1000.0, "d.png")
    assert camera.check_depth_range(units / 4000.0, *RANGE, 4000.0, "d.png") == []
    with pytest.raises(DatasetError, match="d.png: the raw depth is all zero"):
        camera.check_depth_range(np.zeros((H, W)), *RANGE, 1000.0, "d.png")
    # 15% in range: usable, with a warning that names the file and the share.
    depth = np.full((20, 20), 3.0)
    depth.flat[:60] = 1.0
    (line,) = camera.check_depth_range(depth, *RANGE, 1000.0, "d.png")
    assert line.startswith("d.png:") and "15% of it lies in the model's plane range" in line


def test_implausible_intrinsics_and_pose_warn():
    assert camera.check_intrinsics_fit(K, (H, W), "K.npy") == []
    (line,) = camera.check_intrinsics_fit(K * [[4, 1, 4], [1, 4, 4], [1, 1, 1]], (H, W), "K.npy")
    assert "K.npy" in line and "outside the 64x48 image" in line and "another resolution" in line
    T = np.eye(4)
    T[:3, 3] = [50.0, 0.0, 0.0]  # 5 cm in millimetres
    assert "millimetres" in camera.check_pose_plausible(T, "T.npy")[0]
    T[:3, 3] = [0.05, 0.0, 0.0]
    assert camera.check_pose_plausible(T, "T.npy") == []


def _parse_ply(data: bytes) -> tuple[list[str], np.ndarray]:
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    props = [line.split() for line in header if line.startswith("property")]
    types = {"float": "<f4", "uchar": "u1"}
    dtype = np.dtype([(name, types[t]) for _, t, name in props])
    body = data[end:]
    assert len(body) == n * dtype.itemsize
    return header, np.frombuffer(body, dtype)


def test_point_cloud_ply_round_trip(tmp_path, scene):
    depth, rgb = scene["depth_ref_raw"], scene["rgb_ref"]
    points, colors = pointcloud.depth_to_points(depth, scene["K"], rgb)
    path = pointcloud.write_ply(tmp_path / "p.ply", points, colors)
    header, v = _parse_ply(path.read_bytes())
    assert header[1] == "format binary_little_endian 1.0"
    assert len(v) == (depth > 0).sum() and len(v) < depth.size  # the disk has no depth: no points there
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    uvw = xyz @ scene["K"].T  # projecting the points back gives their pixels, row-major, with their depth
    v_idx, u_idx = np.nonzero(depth > 0)
    np.testing.assert_allclose(uvw[:, 0] / uvw[:, 2], u_idx, atol=1e-3)
    np.testing.assert_allclose(uvw[:, 1] / uvw[:, 2], v_idx, atol=1e-3)
    np.testing.assert_allclose(v["z"], depth[depth > 0])
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), rgb[depth > 0])

    sub, _ = pointcloud.depth_to_points(depth, scene["K"], rgb, stride=4)
    assert len(sub) == (depth[::4, ::4] > 0).sum()
    with pytest.raises(ValueError, match="--ply-stride"):
        pointcloud.depth_to_points(depth, scene["K"], rgb, stride=0)


def test_composite_keeps_raw_outside_and_no_background_bleeds_in():
    h, w = 6, 8
    net_mask = np.zeros((h, w), bool)
    net_mask[2:4, 3:6] = True
    network = np.where(net_mask, 0.5, 1.2).astype(np.float32)  # object at 0.5 m, background 1.2 m
    mask = composite.upsample_mask(net_mask.astype(np.float32), (4 * h, 4 * w))
    raw = np.full((4 * h, 4 * w), 1.234, np.float32)
    raw[:3] = 0.0  # holes outside the mask
    out = composite.composite_depth(network, net_mask, raw, mask)
    outside = ~mask & (raw > 0)
    np.testing.assert_array_equal(out[outside], raw[outside])
    np.testing.assert_allclose(out[mask], 0.5, atol=1e-6)  # plain bilinear would blend in 1.2 at the rim
    plain = composite.upsample_bilinear(network, raw.shape)
    assert plain[mask].max() > 0.6
    np.testing.assert_allclose(out[:3], plain[:3])  # holes take the network's map
    np.testing.assert_array_equal(
        composite.composite_depth(network, net_mask, raw, mask, keep_raw=False), plain
    )


def test_check_inputs_refusals(scene):
    rgb, raw, Kc = scene["rgb_ref"], scene["depth_ref_raw"], scene["K"]
    base = dict(depth_range=RANGE, names={"depth": "d.png", "mask": "m.png", "source[0]": "s.png"})
    x = pred.check_inputs(rgb, raw, Kc, source_rgb=[scene["rgb_src"]], T_src_ref=[scene["T_src_ref"]], **base)
    assert x.notes == [] and len(x.Ks) == 1 and x.Ts is not None
    with pytest.raises(DatasetError, match="d.png: size 64x48 differs from 128x96"):
        pred.check_inputs(rgb, raw[:48, :64], Kc, **base)
    with pytest.raises(DatasetError, match="m.png: size"):
        pred.check_inputs(rgb, raw, Kc, mask=scene["mask"][:, :-1], **base)
    with pytest.raises(DatasetError, match="d.png: the raw depth is all zero"):
        pred.check_inputs(rgb, np.zeros_like(raw), Kc, **base)
    small = cv2.resize(scene["rgb_src"], (64, 48), interpolation=cv2.INTER_AREA)
    with pytest.raises(DatasetError, match="s.png: is 64x48, the reference 128x96.*--source-intrinsics"):
        pred.check_inputs(rgb, raw, Kc, source_rgb=[small], T_src_ref=[scene["T_src_ref"]], **base)
    K_small = Kc.copy()
    K_small[:2] /= 2
    x = pred.check_inputs(rgb, raw, Kc, source_rgb=[small], source_K=[K_small], T_src_ref=[np.eye(4)], **base)
    assert x.Ks[0][0, 0] == Kc[0, 0] / 2
    with pytest.raises(ValueError, match="--source-depth"):
        pred.check_inputs(rgb, raw, Kc, source_rgb=[scene["rgb_src"]], **base)
    T_mm = scene["T_src_ref"].copy()
    T_mm[:3, 3] *= 1000
    x = pred.check_inputs(rgb, raw, Kc, source_rgb=[scene["rgb_src"]], T_src_ref=[T_mm], **base)
    assert len(x.notes) == 1 and "millimetres" in x.notes[0]


def test_frame_pairs(tmp_path):
    for i in (0, 1, 2, 3, 5):
        (tmp_path / f"{i:06d}-color.png").write_bytes(b"")
        (tmp_path / f"{i:06d}-depth.png").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("ignored")
    pairs = pred.frame_pairs(tmp_path, 2)
    got = [(c.name[:6], s.name[:6]) for c, _, s, _ in pairs]
    assert got == [("000000", "000002"), ("000001", "000003"), ("000002", "000000"), ("000003", "000005"),
                   ("000005", "000003")]  # fmt: skip
    assert pairs[0][3].name == "000002-depth.png"
    with pytest.raises(ValueError, match="frame 000001 has no frame 3 indices before or after"):
        pred.frame_pairs(tmp_path, 3)
    with pytest.raises(ValueError, match="--gap must be >= 1"):
        pred.frame_pairs(tmp_path, 0)
    (tmp_path / "000005-depth.png").unlink()
    with pytest.raises(FileNotFoundError, match="000005-depth.png"):
        pred.frame_pairs(tmp_path, 2)


def test_cli_refuses_before_any_model_work(tmp_path, scene_dir, capsys):
    d = scene_dir
    args = predict_cli_args(tmp_path / "no_run", d, tmp_path / "out")
    bad = [a if a != str(d / "mask.png") else str(d / "absent_mask.png") for a in args]
    assert main(bad) == 2
    assert "absent_mask.png" in capsys.readouterr().err

    # Inputs valid, but the run directory is not one: named, and checked before any model work.
    assert main(args) == 2
    assert "no_run is not a training run directory" in capsys.readouterr().err

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("earlier results")
    assert main(predict_cli_args(tmp_path / "no_run", d, tmp_path / "full")) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "full" / "keep.txt").read_text() == "earlier results"

    # An --out holding an input is refused even with --overwrite: the inputs are never overwritten.
    before = (d / "depth.png").read_bytes()
    assert main([*predict_cli_args(tmp_path / "no_run", d, d), "--overwrite"]) == 2
    assert f"--out {d} holds the input" in capsys.readouterr().err
    assert (d / "depth.png").read_bytes() == before

    no_run = str(tmp_path / "no_run")
    assert (
        main(["predict", "--workdir", no_run, "--intrinsics", str(d / "K.json"), "--out", str(d / "o")]) == 2
    )
    assert "give --rgb and --depth (or --frames DIR)" in capsys.readouterr().err
    assert main([*args, "--frames", str(d)]) == 2
    assert "--frames replaces" in capsys.readouterr().err
    assert main([*args, "--ply-stride", "0"]) == 2
    assert "--ply-stride must be >= 1, got 0" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------------
# Red-team pass of 2026-12-15: messages that misled or named no file, a JSON true read as 1


def test_float_depth_in_millimetres_gets_a_hint_that_works(tmp_path, scene_dir):
    """A float .npy is read as metres whatever --depth-scale says: the refusal must say so and give the
    divisor, not a --depth-scale that would change nothing."""
    mm = cv2.imread(str(scene_dir / "depth.png"), cv2.IMREAD_UNCHANGED)
    np.save(tmp_path / "d_mm.npy", mm.astype(np.float32))
    for scale in (1000.0, 1.0):
        kw = pred.read_inputs(
            scene_dir / "rgb.png", tmp_path / "d_mm.npy", scene_dir / "K.json", depth_scale=scale
        )
        with pytest.raises(
            DatasetError,
            match=r"d_mm\.npy: no raw depth pixel is usable.*read as metres \(floating-point depth; "
            r"--depth-scale applies to integer depth only\).*divided by 1000 it would put 100% in range",
        ):
            pred.check_inputs(**kw, depth_range=RANGE)
    # The same numbers as integers are millimetres at the default scale, and usable.
    np.save(tmp_path / "d_int.npy", mm.astype(np.int32))
    kw = pred.read_inputs(scene_dir / "rgb.png", tmp_path / "d_int.npy", scene_dir / "K.json")
    x = pred.check_inputs(**kw, depth_range=RANGE)
    np.testing.assert_allclose(x.raw, np.where(mm > 0, mm / 1000.0, 0.0), rtol=1e-6)


def test_malformed_matrix_files_are_one_error_naming_the_file(tmp_path):
    cases = {
        "bool.json": ("[[true, 0, 32], [0, 60, 24], [0, 0, 1]]", "intrinsics must hold numbers"),
        "deep.json": ('{"K": ' * 5000 + "1" + "}" * 5000, "invalid JSON"),
        "empty.txt": ("", "the intrinsics file is empty"),
        "garbage.npy": ("garbage\n", r"not a \.npy file \(no NUMPY header"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(DatasetError, match=f"{name}: {message}"):
            camera.read_intrinsics(tmp_path / name)
    with pytest.raises(FileNotFoundError, match=f"intrinsics file not found: {tmp_path} is a directory"):
        camera.read_intrinsics(tmp_path)
    with pytest.raises(DatasetError, match=r"garbage\.npy: not a \.npy file"):
        camera.read_depth(tmp_path / "garbage.npy", 1000.0)
    # A RealSense dump may hold booleans in other fields: only the matrix is checked.
    dump = {"fx": 60.0, "fy": 58.0, "ppx": 31.5, "ppy": 23.5, "width": 64, "height": 48, "flip": True}
    (tmp_path / "rs.json").write_text(json.dumps(dump))
    np.testing.assert_allclose(camera.read_intrinsics(tmp_path / "rs.json"), K)


# ----------------------------------------------------------------------------------------------------------
# Issue 25 (what cameras write) and the red-team pass of issue 27 (at 4a76fdd), without a network


def test_colour_images_in_any_format_opencv_reads(tmp_path, scene):
    """Issue 25.1: a JPEG colour image was refused ("not a PNG file")."""
    from tdc_jax.data import io

    bgr = scene["rgb_ref"][..., ::-1]
    cv2.imwrite(str(tmp_path / "c.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 98])
    cv2.imwrite(str(tmp_path / "c.bmp"), bgr)
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    jpeg = io.read_color(tmp_path / "c.jpg")
    assert jpeg.shape == scene["rgb_ref"].shape and jpeg.dtype == np.uint8
    np.testing.assert_array_equal(jpeg, cv2.imread(str(tmp_path / "c.jpg"))[..., ::-1])  # RGB order
    np.testing.assert_array_equal(io.read_color(tmp_path / "c.bmp"), scene["rgb_ref"])
    np.testing.assert_array_equal(io.read_color(tmp_path / "c.png"), scene["rgb_ref"])
    data = (tmp_path / "c.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(DatasetError, match=r"cut\.jpg: truncated JPEG"):
        io.read_color(tmp_path / "cut.jpg")
    (tmp_path / "notes.jpg").write_text("not an image")
    with pytest.raises(DatasetError, match=r"notes\.jpg: not an image OpenCV can read"):
        io.read_color(tmp_path / "notes.jpg")
    cv2.imwrite(str(tmp_path / "grey.jpg"), bgr[..., 0])
    with pytest.raises(DatasetError, match=r"grey\.jpg: colour image must have 3 channels"):
        io.read_color(tmp_path / "grey.jpg")
    # The command line reads a JPEG reference and a JPEG source.
    d = write_scene(tmp_path / "in", scene)
    kw = pred.read_inputs(tmp_path / "c.jpg", d / "depth.png", d / "K.json", sources=[tmp_path / "c.jpg"],
                          poses=[d / "T.npy"])  # fmt: skip
    assert kw["rgb"].shape == kw["source_rgb"][0].shape == scene["rgb_ref"].shape


def test_work_size_keeps_the_cameras_aspect_and_scales_the_intrinsics_per_axis(scene):
    """Issue 25.3: 1280x720 ran at 320x240, stretched."""
    assert pred.fit_work_size((1280, 720), (320, 240)) == (320, 180)
    assert pred.fit_work_size((640, 480), (320, 240)) == (320, 240)
    assert pred.fit_work_size((720, 1280), (320, 240)) == (135, 240)  # portrait: no more pixels
    assert pred.fit_work_size((128, 96), (32, 24)) == (32, 24)
    # A 16:9 frame and its 4:3 centre crop at the same scale: the same intrinsics up to the crop's shift.
    s = two_view_scene(72, 128)
    x0, K_crop = 16, s["K"].copy()
    K_crop[0, 2] -= x0
    view = [(s["rgb_src"], s["K"], s["T_src_ref"])]
    full = pred.model_sample(s["rgb_ref"], s["depth_ref_raw"], None, s["K"], view, (64, 36), RANGE)
    crop = [(s["rgb_src"][:, x0:-x0], K_crop, s["T_src_ref"])]
    part = pred.model_sample(s["rgb_ref"][:, x0:-x0], s["depth_ref_raw"][:, x0:-x0], None, K_crop, crop,
                             (48, 36), RANGE)  # fmt: skip
    shift = np.zeros((3, 3))
    shift[0, 2] = x0 / 2  # the crop's offset at the working scale
    np.testing.assert_allclose(full["K_ref"], part["K_ref"] + shift, atol=1e-5)
    assert full["K_ref"][0, 0] == full["K_ref"][1, 1] == pytest.approx(s["K"][0, 0] / 2)  # not stretched
    np.testing.assert_array_equal(full["rgb_ref"][:, x0 // 2 : -x0 // 2], part["rgb_ref"])
    np.testing.assert_array_equal(full["depth_raw"][:, x0 // 2 : -x0 // 2], part["depth_raw"])


def test_intrinsics_are_validated_entry_by_entry(scene):
    """Issue 27.3: K[1][0] != 0 was accepted (points.ply ignored it); fx = 1e300 overflowed."""
    rgb, raw = scene["rgb_ref"], scene["depth_ref_raw"]
    for entry, value, message in (
        ((1, 0), 5.0, r"K\.json: not a pinhole intrinsics matrix: K\[1\]\[0\] = 5, not 0"),
        ((2, 1), 0.1, r"K\[2\]\[1\] = 0\.1, not 0"),
        ((0, 0), np.nan, r"K\.json: camera intrinsics must be finite, got K\[0\]\[0\] = nan"),
        ((1, 1), -60.0, r"fy = K\[1\]\[1\] = -60, not > 0"),
        ((0, 0), 1e300, r"K\.json: fx = 1e\+300 px is no focal length for a 128x96 image.*6\.4 to "
         r"6400 px here"),
        ((1, 1), 2.0, r"fy = 2 px is no focal length for a 128x96 image: a field of view of 175 degrees"),
    ):  # fmt: skip
        K_bad = scene["K"].copy()
        K_bad[entry] = value
        with np.errstate(all="raise"), pytest.raises(DatasetError, match=message):
            pred.check_inputs(rgb, raw, K_bad, depth_range=RANGE, names={"K": "K.json"})
    K_skew = scene["K"].copy()
    K_skew[0, 1] = 0.5  # skew, in its place: accepted
    assert pred.check_inputs(rgb, raw, K_skew, depth_range=RANGE).notes == []


def test_mask_values_bool_or_0_1_or_0_255_else_refused(scene):
    """Issue 27.10: mask=0.3 everywhere was cast to bool: every pixel transparent."""
    rgb, raw, Kc, m = scene["rgb_ref"], scene["depth_ref_raw"], scene["K"], scene["mask"]
    for ok in (m, m.astype(np.uint8), m.astype(np.uint8) * 255, m.astype(np.int64)):
        np.testing.assert_array_equal(pred.check_inputs(rgb, raw, Kc, mask=ok, depth_range=RANGE).mask, m)
    for bad, found in (
        (np.full(m.shape, 0.3), "float64 values 0.3"),
        (m.astype(np.float32), "float32 values 0, 1"),
        (m.astype(np.uint8) * 2 + (np.arange(m.shape[1]) % 2).astype(np.uint8), "uint8 values 0, 1, 2, 3"),
        (
            np.arange(m.size).reshape(m.shape) % 20,
            r"int64 values 0, 1, 2, 3, 4, 5, 6, 7 \.\.\. \(20 distinct\)",
        ),
    ):
        with pytest.raises(
            DatasetError, match=rf"m\.png: a mask must be bool, or integers 0/1 or 0/255.*{found}"
        ):
            pred.check_inputs(rgb, raw, Kc, mask=bad, depth_range=RANGE, names={"mask": "m.png"})


def test_the_hint_names_a_sensors_scale_first_when_it_fits():
    """Issue 27.12: L515 depth (4000 units per metre) was told "5000 units per metre would put 99% in
    range", which gives depth 20% short."""
    true_m = np.linspace(0.4, 1.6, 1200).reshape(30, 40)  # at 5000 units per metre all of it fits
    with pytest.raises(DatasetError, match=r"4000 units per metre would put 92% in range \(RealSense L515's "
                       r"scale; 5000 would put 100%\)"):  # fmt: skip
        camera.check_depth_range(true_m * 4000 / 1000, *RANGE, 1000.0, "d.png")
    # No sensor scale close: the best common one.
    units = np.linspace(0.35, 1.4, 1200).reshape(30, 40) * 10000  # 0.1 mm units, read at 1000 per metre
    with pytest.raises(DatasetError, match=r"10000 units per metre would put 100% in range \(set --depth"):
        camera.check_depth_range(units / 1000, *RANGE, 1000.0, "d.png")


def test_source_depth_in_other_units_is_named_as_such(scene):
    """Issue 27.13: "only 10 PnP inliers of 198 matches ... use frames closer together"."""
    src_units = np.round(scene["depth_src"] * 4000).astype(np.uint16)  # L515 units, read at 1000 per metre
    base = dict(depth_range=RANGE, source_rgb=[scene["rgb_src"]], source_depth=[src_units])
    args = (scene["rgb_ref"], scene["depth_ref_raw"], scene["K"])
    with pytest.raises(DatasetError, match=r"src_depth\.png: no raw depth pixel is usable.*4000 units per "
                       r"metre would put 100% in range.*set --source-depth-scale"):  # fmt: skip
        pred.check_inputs(*args, **base, names={"source_depth[0]": "src_depth.png"})
    x = pred.check_inputs(*args, **base, source_depth_scale=4000.0)
    np.testing.assert_allclose(x.src_depths[0], scene["depth_src"], atol=2e-4)


def test_negative_and_bfloat16_depth(scene):
    """Issue 27.14: all-negative depth was called "all zero"; bfloat16 depth "non-numeric"."""
    import ml_dtypes

    rgb, raw, Kc = scene["rgb_ref"], scene["depth_ref_raw"], scene["K"]
    negative = -np.ones_like(raw)
    negative[0, :5] = np.nan
    with pytest.raises(DatasetError, match=r"d\.npy: the raw depth has no measurement: of its 12288 pixels "
                       r"12283 are negative, 5 NaN or infinite"):  # fmt: skip
        pred.check_inputs(rgb, negative, Kc, depth_range=RANGE, names={"depth": "d.npy"})
    x = pred.check_inputs(rgb, raw.astype(ml_dtypes.bfloat16), Kc, depth_range=RANGE)
    np.testing.assert_allclose(x.raw, raw, rtol=1e-2)  # bfloat16 metres: 8 bits of mantissa
    with pytest.raises(DatasetError, match="depth must be a numeric"):
        pred.check_inputs(rgb, raw > 0, Kc, depth_range=RANGE)


def test_frames_without_gap_are_single_view(tmp_path):
    for i in (0, 1, 4):
        (tmp_path / f"{i:06d}-color.png").write_bytes(b"")
        (tmp_path / f"{i:06d}-depth.png").write_bytes(b"")
    pairs = pred.frame_pairs(tmp_path, None)
    assert [(c.name[:6], s) for c, _, s, _ in pairs] == [("000000", None), ("000001", None), ("000004", None)]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="0 NNNNNN-color.png frames, need at least one"):
        pred.frame_pairs(tmp_path / "empty", None)


def test_overwrite_removes_an_earlier_runs_files(tmp_path):
    """Issue 27.5: a single-view run into a multi-view output kept depth_multi.npy, conf_multi.npy, their
    PNGs and mask_pred.png beside a prediction.json saying views: single."""
    h, w = 6, 8
    depth = np.full((h, w), 0.8, np.float32)
    info = {"depth_range": [0.3, 1.5], "depth_units_per_metre": 1000.0, "views": "multi",
            "mask_source": "predicted"}  # fmt: skip
    maps = {k: depth for k in ("depth_single", "depth_multi", "conf_multi", "mask_prob")}
    rgb = np.zeros((h, w, 3), np.uint8)
    points, colors = pointcloud.depth_to_points(depth, K, rgb)
    multi = pred.Completion(depth, np.zeros((h, w), bool), rgb, depth, K, maps, points, colors, info)
    first = {p.name for p in pred.write_outputs(tmp_path, multi)}
    assert {"depth_multi.npy", "conf_multi.npy", "confidence_color.png", "mask_pred.png"} <= first
    assert first <= set(pred.OUTPUT_FILES)  # the list of what predict writes is complete
    (tmp_path / "notes.txt").write_text("the user's")
    single = dataclasses.replace(
        multi, maps={"depth_single": depth}, info={**info, "views": "single", "mask_source": "given"}
    )
    second = {p.name for p in pred.write_outputs(tmp_path, single)}
    assert {p.name for p in tmp_path.iterdir()} == second | {"notes.txt"}
    assert "depth_multi.npy" not in second and "mask_pred.png" not in second


def test_work_size_over_the_limit_is_refused_and_odd_ones_warn(tmp_path, scene_dir, capsys):
    """Issue 35: --work-size 100000x100000 ended in cv2.error "Failed to allocate"; a 3:1 stretch, a size
    larger than the camera's and 1x1 ran without a word."""
    args = predict_cli_args(tmp_path / "no_run", scene_dir, tmp_path / "out")
    assert main([*args, "--work-size", "100000x100000"]) == 2  # before the run directory is looked at
    assert capsys.readouterr().err.strip() == (
        "error: --work-size 100000x100000 is over the limit of 16777216 pixels (4096x4096)"
    )
    camera_wh, trained = (128, 96), (32, 24)
    assert pred.check_work_size(None, camera_wh, trained) == ((32, 24), [])
    assert pred.check_work_size((64, 48), camera_wh, trained) == ((64, 48), [])
    assert pred.check_work_size((43, 32), camera_wh, trained)[1] == []  # 42.7 rounds to 43: no stretch
    (stretched,) = pred.check_work_size((96, 32), camera_wh, trained)[1]
    assert "96x32 has another aspect ratio than the 128x96 camera image (3 against 1.33)" in stretched
    assert "stretched 2.25x horizontally" in stretched
    (larger,) = pred.check_work_size((256, 192), camera_wh, trained)[1]
    assert "256x192 is larger than the 128x96 camera image" in larger
    (tiny,) = pred.check_work_size((1, 1), camera_wh, trained)[1]
    assert "1x1 is under a quarter of the network's trained size 32x24 on a side" in tiny
