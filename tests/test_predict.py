"""predict without a network: the camera files, the checks on them, compositing, the point cloud, frame
folders and the command line's refusals before any model work.

The network run itself (library and `tdc-jax predict`) is tested in test_evaluate_e2e.py with a tiny
checkpointed run; the pose estimation in test_pose.py.
"""

from __future__ import annotations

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
