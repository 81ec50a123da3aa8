"""ClearPose reader on a fixture in the exact layout (640x480 PNGs, a real metadata.mat via scipy).

The pose direction is checked geometrically: a marked 3D point is drawn where each frame's camera sees it;
back-projecting it from the reference sample and moving it with T_src_ref must land on the mark in the
source image.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from tdc_jax.data import io
from tdc_jax.data.check import check_dataset
from tdc_jax.data.clearpose import ClearPose, split_scenes
from tdc_jax.data.synth.scene import look_at

W, H = 640, 480
K = np.array([[601.5, 0, 319.7], [0, 601.9, 241.3], [0, 0, 1.0]])
POINT = np.array([0.03, -0.02, 0.05, 1.0])  # the marked world point
EYES = {
    0: [0.55, -0.1, 0.5],
    1: [0.5, 0.0, 0.55],
    40: [0.2, 0.5, 0.45],
    41: [0.25, 0.45, 0.5],
    80: [-0.3, 0.4, 0.5],
}


def _frame(root: Path, frame: int) -> dict:
    """Write one frame's four PNGs; returns its metadata entry. Camera-to-world pose C (3x4)."""
    C = look_at(np.array(EYES[frame]), np.zeros(3))
    X = np.linalg.inv(C) @ POINT
    u, v = (K @ X[:3])[:2] / X[2]
    ui, vi = int(round(u)), int(round(v))
    stem = root / f"{frame:06d}"
    rgb = np.full((H, W, 3), 40, np.uint8)
    rgb[vi, ui] = (250, 10, 90)  # the mark, in RGB order
    cv2.imwrite(f"{stem}-color.png", rgb[..., ::-1])
    gt = np.full((H, W), 900, np.uint16)
    gt[vi, ui] = round(X[2] * 1000)
    label = np.zeros((H, W), np.uint8)
    label[vi - 5 : vi + 6, ui - 5 : ui + 6] = 3
    raw = np.where(label > 0, 0, gt).astype(np.uint16)
    cv2.imwrite(f"{stem}-depth.png", raw)
    cv2.imwrite(f"{stem}-depth_true.png", gt)
    cv2.imwrite(f"{stem}-label.png", label)
    obj_in_cam = np.linalg.inv(C) @ np.eye(4)  # an object at the world origin, as ClearPose's poses hold
    return {
        "cls_indexes": np.array([3]),
        "camera_intrinsics": K,
        "factor_depth": 1000,
        "rotation_translation_matrix": C[:3],
        "poses": obj_in_cam[:3, :, None],
        "center": [[u, v]],
        "bbox": [[ui - 5, vi - 5, 11, 11]],
    }


def write_clearpose(root: Path) -> Path:
    for set_id, scene in ((1, 1), (8, 4)):
        d = root / f"set{set_id}" / f"scene{scene}"
        d.mkdir(parents=True)
        meta = {f"{f:06d}": _frame(d, f) for f in EYES}
        scipy.io.savemat(d / "metadata.mat", meta)
    return root


@pytest.fixture(scope="module")
def cp_root(tmp_path_factory) -> Path:
    return write_clearpose(tmp_path_factory.mktemp("clearpose") / "ClearPose")


@pytest.fixture
def fresh_root(cp_root, tmp_path) -> Path:
    return Path(shutil.copytree(cp_root, tmp_path / "ClearPose"))


def _find_mark(rgb: np.ndarray) -> tuple[int, int]:
    v, u = np.unravel_index(np.argmax(rgb[..., 0] - rgb[..., 1]), rgb.shape[:2])
    return int(u), int(v)


def test_pairs_and_absent_scenes_warn(cp_root):
    with pytest.warns(UserWarning, match=r"set1/scene2.*set7/scene5"):
        ds = ClearPose(cp_root, "train")
    assert len(ds) == 3  # 0->40, 1->41, 40->80; 41 and 80 have no frame 40 later
    assert [ds[i]["sample_id"] for i in range(3)] == [
        "set1/scene1/000000+000040",
        "set1/scene1/000001+000041",
        "set1/scene1/000040+000080",
    ]


def test_values_units_mask(cp_root):
    with pytest.warns(UserWarning):
        s = ClearPose(cp_root, "train")[0]
    assert s["rgb_ref"].shape == (H, W, 3) and s["rgb_src"].shape == (1, H, W, 3)
    u, v = _find_mark(s["rgb_ref"])
    np.testing.assert_allclose(s["rgb_ref"][v, u], np.array([250, 10, 90]) / 255.0, atol=1e-6)  # RGB order
    assert s["depth_gt"][0, 0] == pytest.approx(0.9)  # mm / factor_depth
    assert s["mask"].sum() == 121 and s["mask"][v, u]  # the transparent object (id 3)
    assert s["depth_raw"][v, u] == 0 and s["depth_raw"][0, 0] == pytest.approx(0.9)
    np.testing.assert_allclose(s["K_ref"], K, rtol=1e-6)


def _check_directions(s: dict) -> None:
    """The reference mark, back-projected and moved by T_src_ref, lands on every source view's mark."""
    u, v = _find_mark(s["rgb_ref"])
    z = s["depth_gt"][v, u]
    X = z * np.linalg.inv(s["K_ref"]) @ np.array([u, v, 1.0])
    for k in range(len(s["rgb_src"])):
        errs = []
        for T in (s["T_src_ref"][k], np.linalg.inv(s["T_src_ref"][k])):  # ours, and the opposite convention
            Xs = T[:3, :3] @ X + T[:3, 3]
            proj = (s["K_src"][k] @ Xs)[:2] / Xs[2]
            errs.append(np.linalg.norm(proj - np.array(_find_mark(s["rgb_src"][k]))))
        assert errs[0] < 1.5, errs  # rounding of the two marks and of the depth (1 mm)
        assert errs[1] > 20, errs  # the test can tell the directions apart


def test_pose_direction_geometric(cp_root):
    with pytest.warns(UserWarning):
        ds = ClearPose(cp_root, "train")
    for i in range(len(ds)):
        _check_directions(ds[i])


def test_several_source_views(cp_root):
    with pytest.warns(UserWarning):
        ds = ClearPose(cp_root, "train", num_source_views=2)
    assert len(ds) == 1  # only frame 0 has both 40 and 80
    s = ds[0]
    assert s["sample_id"] == "set1/scene1/000000+000040+000080"
    assert (
        s["rgb_src"].shape == (2, H, W, 3)
        and s["K_src"].shape == (2, 3, 3)
        and s["T_src_ref"].shape == (2, 4, 4)
    )
    _check_directions(s)


def test_pose_convention_matches_object_poses(cp_root):
    """ClearPose's object poses (in each camera) agree across frames only as camera-to-world C."""
    m = scipy.io.loadmat(cp_root / "set1" / "scene1" / "metadata.mat", simplify_cells=True)
    Ca, Cb = (np.vstack([m[f]["rotation_translation_matrix"], [0, 0, 0, 1]]) for f in ("000000", "000040"))
    Pa, Pb = (np.vstack([m[f]["poses"], [0, 0, 0, 1]]) for f in ("000000", "000040"))
    np.testing.assert_allclose(Ca @ Pa, Cb @ Pb, atol=1e-9)


def test_resize_scales_intrinsics(cp_root):
    with pytest.warns(UserWarning, match="set9/scene7"):
        s = ClearPose(cp_root, "test", category="translucent_cover", image_size=(320, 240))[0]
    assert s["depth_gt"].shape == (240, 320)
    np.testing.assert_allclose(s["K_ref"], io.scale_intrinsics(K, 0.5, 0.5), rtol=1e-6)


def test_splits_and_categories(cp_root):
    assert (8, [4]) in split_scenes("test", "translucent_cover")
    assert len(split_scenes("test")) == sum(
        len(split_scenes("test", c))
        for c in (
            "new_background",
            "heavy_occlusion",
            "translucent_cover",
            "opaque_distractor",
            "filled_liquid",
            "non_planar",
        )
    )
    assert split_scenes("set1_train") == [(1, [1, 2, 3, 4])]
    with pytest.warns(UserWarning):
        assert len(ClearPose(cp_root, "test", category="translucent_cover")) == 3
    with pytest.warns(UserWarning):
        assert len(ClearPose(cp_root, "set1_train", frame_gap=1)) == 2  # 0->1, 40->41
    with pytest.raises(ValueError, match="category must be one of"):
        ClearPose(cp_root, "test", category="glass")
    with pytest.raises(ValueError, match="split must be one of"):
        ClearPose(cp_root, "val")


# ------------------------------------------------------------------------------------- bad inputs
def test_missing_frame_file(fresh_root):
    (fresh_root / "set1" / "scene1" / "000001-depth_true.png").unlink()
    with pytest.raises(FileNotFoundError, match="000001-depth_true.png"), pytest.warns(UserWarning):
        ClearPose(fresh_root, "train")


def test_bad_intrinsics_in_metadata(fresh_root):
    d = fresh_root / "set1" / "scene1"
    m = scipy.io.loadmat(d / "metadata.mat", simplify_cells=True)
    m = {k: v for k, v in m.items() if not k.startswith("__")}
    m["000040"]["camera_intrinsics"] = np.eye(4)
    scipy.io.savemat(d / "metadata.mat", m)
    with (
        pytest.raises(io.DatasetError, match="frame 000040 camera_intrinsics.*3x3"),
        pytest.warns(UserWarning),
    ):
        ClearPose(fresh_root, "train")


def test_unreadable_metadata(fresh_root):
    (fresh_root / "set1" / "scene1" / "metadata.mat").write_bytes(b"\x00" * 64)
    with (
        pytest.raises(io.DatasetError, match="metadata.mat: not a readable MATLAB file"),
        pytest.warns(UserWarning),
    ):
        ClearPose(fresh_root, "train")


def test_check_data_clearpose(fresh_root):
    assert check_dataset(fresh_root, "clearpose", progress=False).ok
    cv2.imwrite(str(fresh_root / "set8" / "scene4" / "000040-depth.png"), np.zeros((H, W), np.uint8))
    (fresh_root / "set1" / "scene1" / "000041-label.png").unlink()
    report = check_dataset(fresh_root, "clearpose", progress=False)
    assert len(report.problems) == 2 and report.units_checked == 10
    assert any("000040-depth.png" in p and "16-bit" in p for p in report.problems)


def test_pose_convention_residuals(cp_root):
    from tdc_jax.data.clearpose import pose_convention_residuals, read_scene_metadata

    r = pose_convention_residuals(read_scene_metadata(cp_root / "set1" / "scene1" / "metadata.mat"))
    assert r["pairs"] >= 2 and r["camera_to_world"] < 1e-9 and r["world_to_camera"] > 0.05


def test_check_data_flags_world_to_camera_poses(fresh_root):
    d = fresh_root / "set8" / "scene4"
    m = {k: v for k, v in scipy.io.loadmat(d / "metadata.mat", simplify_cells=True).items() if k[0] != "_"}
    for entry in m.values():
        C = np.vstack([entry["rotation_translation_matrix"], [0, 0, 0, 1]])
        entry["rotation_translation_matrix"] = np.linalg.inv(C)[:3]  # as a world-to-camera writer would
    scipy.io.savemat(d / "metadata.mat", m)
    report = check_dataset(fresh_root, "clearpose", progress=False)
    assert len(report.problems) == 1 and "set8/scene4/metadata.mat" in report.problems[0]
    assert "looks world-to-camera" in report.problems[0]


def _rewrite(path: Path, edit) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    edit(img)
    cv2.imwrite(str(path), img)


def test_mask_holds_transparent_objects_only(fresh_root):
    """Ids above 63 are ClearPose's opaque YCB/HOPE objects: neither network input mask nor scored."""
    from tdc_jax.data.clearpose import CLEARPOSE_MAX_TRANSPARENT_ID

    assert CLEARPOSE_MAX_TRANSPARENT_ID == 63

    def add_objects(label):
        label[10:20, 10:20] = 64  # opaque
        label[30:40, 10:20] = 200  # opaque
        label[50:60, 10:20] = 63  # the last transparent id

    _rewrite(fresh_root / "set1" / "scene1" / "000000-label.png", add_objects)
    with pytest.warns(UserWarning):
        s = ClearPose(fresh_root, "train")[0]
    assert s["mask"].sum() == 121 + 100
    assert not s["mask"][10:20, 10:20].any() and not s["mask"][30:40, 10:20].any()
    assert s["mask"][50:60, 10:20].all()
    report = check_dataset(fresh_root, "clearpose", progress=False)
    assert report.ok and report.masked_pixels == 10 * 121 + 100  # 10 frames, one holds the id-63 patch


def test_ground_truth_outside_the_plane_range_is_kept(fresh_root):
    def far(depth):
        depth[0:10, 0:10] = 2000  # 2 m: beyond d_max = 1.5 m

    def label_far(label):
        label[0:10, 0:10] = 5

    d = fresh_root / "set1" / "scene1"
    for name in ("000000-depth_true.png", "000000-depth.png"):
        _rewrite(d / name, far)
    _rewrite(d / "000000-label.png", label_far)
    with pytest.warns(UserWarning):
        s = ClearPose(fresh_root, "train")[0]
    assert s["depth_gt"][0:10, 0:10] == pytest.approx(2.0)  # scored ground truth, not clipped
    assert s["mask"][0:10, 0:10].all()
    assert (s["depth_raw"][0:10, 0:10] == 0).all()  # the raw input is clipped to the plane range
    report = check_dataset(fresh_root, "clearpose", progress=False)
    assert (report.masked_out_of_range, report.masked_pixels) == (100, 10 * 121 + 100)
    assert any(n.startswith("100 of 1310 masked ground-truth pixels (7.63%)") for n in report.notes)


def test_check_data_clearpose_splits_and_empty_data(fresh_root):
    report = check_dataset(fresh_root, "clearpose", progress=False)
    assert "the paper's train split: 5 frames in 1 scenes on disk" in report.notes
    assert "the paper's test split: 5 frames in 1 scenes on disk" in report.notes
    shutil.rmtree(fresh_root / "set8")
    notes = check_dataset(fresh_root, "clearpose", progress=False).notes
    assert any(
        n.startswith("the paper's test split: 0 frames in 0 scenes") and "no sample" in n for n in notes
    )
    for f in (fresh_root / "set1" / "scene1").glob("*-label.png"):
        _rewrite(f, lambda label: label.__setitem__(label > 0, 70))  # only opaque objects left
    report = check_dataset(fresh_root, "clearpose", progress=False)
    assert len(report.problems) == 1 and "no transparent pixel in any of the 5 frames" in report.problems[0]
    for f in (fresh_root / "set1" / "scene1").glob("*-depth.png"):
        _rewrite(f, lambda depth: depth.fill(0))
    problems = check_dataset(fresh_root, "clearpose", progress=False).problems
    assert len(problems) == 2 and "raw depth is 0 in every one of the 5 frames" in problems[1]
