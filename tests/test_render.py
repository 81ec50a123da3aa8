"""The Mitsuba renderer at a tiny size: a TransCG-layout set the reader takes unchanged, glass that fools
the simulated sensor as a D435 is measured to, a rig whose stored calibration matches the images,
determinism, resuming, verification of every perspective, and Ctrl-C at any moment of a real render."""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tdc_jax.data import render, stats
from tdc_jax.data.check import check_dataset
from tdc_jax.data.synth import mitsuba_scene as mis
from tdc_jax.data.synth import objects
from tdc_jax.data.synth.sensor import MEASURED
from tdc_jax.data.transcg import DEPTH_SCALE, TransCG

SIZE = (64, 48)
# scalar_rgb: bit-reproducible. llvm_ad_rgb is not across runs (a rerun with Dr.Jit's kernel cache warm
# drew other samples for some views: measured 2026-12-17), so file-by-file checks pin the scalar variant.
KW = dict(image_size=SIZE, spp=4, seed=3, perspectives_per_scene=2, progress=False, variant="scalar_rgb")


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    return render.render_dataset(tmp_path_factory.mktemp("render") / "synth", 2, **KW)


def test_layout_read_by_transcg(rendered):
    meta = json.loads((rendered / "metadata.json").read_text())
    assert meta["train"] == [1] and meta["test"] == [2] and meta["perspective_num"] == 2
    for name in (
        "scene1/camera_intrinsics/1-camIntrinsics-D435.npy",  # each scene has its own rig
        "scene2/camera_intrinsics/2-camIntrinsics-L515.npy",
        "scene1/T_camera2_camera1.npy",
        "contact_sheet.png",
        "scene1/metadata.json",
        "scene2/1/depth2-gt-sn.png",
        "scene2/1/render.json",
    ):
        assert (rendered / name).is_file(), name
    assert check_dataset(rendered, "transcg", progress=False).ok
    train, test = TransCG(rendered, "train", image_size=SIZE), TransCG(rendered, "test", image_size=SIZE)
    assert len(train) == 2 and len(test) == 2
    s = train[0]
    assert s["rgb_ref"].shape == (48, 64, 3) and s["rgb_src"].shape == (1, 48, 64, 3)
    assert 0.05 < s["rgb_ref"].mean() < 0.95  # exposed, not black or white
    baseline = np.linalg.norm(s["T_src_ref"][0, :3, 3])
    assert 0.05 <= baseline <= 0.26


def test_glass_fools_the_sensor(rendered):
    ds = TransCG(rendered, "train", image_size=SIZE)
    diff, on_glass = 0, 0
    for i in range(len(ds)):
        s = ds[i]
        m = s["mask"]
        on_glass += m.sum()
        diff += (np.abs(s["depth_raw"] - s["depth_gt"]) > 0.005)[m].sum()
        # Off the objects the ground truth is the rendered depth (from version 6), which the raw depth
        # measures with the sensor's z^2 noise wherever it returns.
        off = ~m & (s["depth_raw"] > 0)
        assert (s["depth_gt"][off] > 0).all()
        assert np.median(np.abs(s["depth_raw"][off] - s["depth_gt"][off])) < 0.005
    assert on_glass > 0 and diff / on_glass > 0.5


def test_rig_calibration_matches_images(rendered):
    """Camera-1 ground truth moved by T and projected with K2 lands on camera 2's depth of the same points."""
    s = TransCG(rendered, "train", image_size=SIZE)[0]
    from tdc_jax.data.transcg import load_view

    v2 = load_view(
        rendered / "scene1" / "0",
        2,
        SIZE,
        0.0,
        10.0,
        np.load(rendered / "scene1" / "camera_intrinsics" / "2-camIntrinsics-L515.npy"),
    )
    h, w = s["depth_gt"].shape
    vv, uu = np.nonzero(s["depth_gt"] > 0)
    z = s["depth_gt"][vv, uu]
    X = (np.linalg.inv(s["K_ref"]) @ np.stack([uu, vv, np.ones_like(uu)]).astype(np.float64)) * z
    T = s["T_src_ref"][0].astype(np.float64)
    Xs = T[:3, :3] @ X + T[:3, 3:]
    p = s["K_src"][0] @ Xs
    u2, v2p = np.rint(p[0] / p[2]).astype(int), np.rint(p[1] / p[2]).astype(int)
    inside = (u2 >= 0) & (u2 < w) & (v2p >= 0) & (v2p < h)
    z2 = v2["depth_gt"][v2p[inside], u2[inside]]
    err = np.abs(z2 - Xs[2, inside])[z2 > 0]
    assert inside.mean() > 0.3 and err.size > 100
    assert np.median(err) < 0.01  # occlusions and pixel rounding aside, the geometry agrees


def _all_verified(root: Path) -> bool:
    config = json.loads((root / "render_config.json").read_text())
    settings = {k: config[k] for k in sorted(config)}
    persps = sorted(root.glob("scene*/[0-9]"))
    return bool(persps) and all(render.perspective_problem(p, settings) is None for p in persps)


def test_renders_are_bit_reproducible(rendered, tmp_path):
    # Once not (2026-12-17 to 12-22): Mitsuba's loader ordered the shapes, and so the emitters that light
    # sampling picks from, differently from one load to the next.
    assert _digests(render.render_dataset(tmp_path / "again", 2, **KW)) == _digests(rendered)
    assert _digests(render.render_dataset(tmp_path / "workers", 2, **KW, workers=2)) == _digests(rendered)


def test_scene_loads_keep_one_shape_order():
    from tdc_jax.data.synth.scene import sample_perspective, sample_scene

    mis.mitsuba("scalar_rgb", threads=1)
    rng = np.random.default_rng([0, 7])
    scene = sample_scene(rng)
    sensors = [mis.sensor(sample_perspective(rng, scene), np.diag([50.0, 50.0, 1.0]), (32, 24), 2)]
    orders = {tuple(sh.id() for sh in mis.build_scene(scene, sensors, True)[0].shapes()) for _ in range(8)}
    assert len(orders) == 1, orders


def test_seed_0_views_on_the_fresh_machine_variant_are_never_blank(tmp_path):
    # A fresh machine renders with scalar_rgb, where rough glass on smooth-shaded lathes once returned NaN
    # samples (zero-area faces gave NaN vertex normals) and 42 of 96 colour images came out black.
    root = render.render_dataset(tmp_path / "s", 24, **{**KW, "seed": 0, "image_size": (48, 36)})
    views = sorted(root.glob("scene*/*/rgb*.png"))
    assert len(views) >= 48
    blank = [str(v) for v in views if render.blank_image_problem(cv2.imread(str(v))) is not None]
    assert not blank
    assert check_dataset(root, "transcg", progress=False).ok


def test_lathe_of_a_profile_with_repeated_points_has_no_degenerate_face():
    profile = np.array([[0, 0], [0.03, 0], [0.03, 0.05], [0.03, 0.05], [0.02, 0.1], [0, 0.1]], float)
    V, F = objects.lathe(profile, 12)
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    assert np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1).min() > 1e-8
    mis.mitsuba("scalar_rgb", threads=1)
    mesh = mis._mesh("m", profile, 12, np.eye(4), {"type": "diffuse"}, smooth=True)
    assert np.isfinite(np.array(mis._mi.traverse(mesh)["vertex_normals"])).all()


def test_invalid_samples_never_blank_an_image_and_a_flat_image_is_named():
    yy, xx = np.mgrid[0:24, 0:32]
    scene = np.stack([xx / 32, yy / 24, ((xx // 8 + yy // 8) % 2) * 0.5], -1).astype(np.float32)
    rng = np.random.default_rng(0)
    half_a, half_b = (scene + rng.normal(0, 0.03, scene.shape).astype(np.float32) for _ in range(2))
    half_a[3, 4] = np.nan
    half_a[10, 10, 1] = np.inf
    clean = render.clamp_fireflies(half_a)
    assert np.isfinite(clean).all() and np.isfinite(render.exposure(half_a))
    rgb8 = render.develop(clean, render.clamp_fireflies(half_b))
    assert render.blank_image_problem(rgb8) is None and rgb8.std() > 10
    flat = np.full((24, 32, 3), 7, np.uint8)
    assert "one flat colour" in render.blank_image_problem(flat)


def test_mitsuba_warnings_are_counted_and_summarised_in_one_line():
    mi = mis.mitsuba("scalar_rgb", threads=1)
    mis.take_warnings()
    for v in (1.5, -2.0, float("nan")):
        mi.Log(mi.LogLevel.Warn, f"Invalid sample value: [{v}, 0.0]")
    counts = mis.take_warnings()
    assert sum(counts.values()) == 3 and len(counts) == 1, counts
    line = render.warning_summary(counts)
    assert line.startswith("render: Mitsuba logged 3 warnings") and "\n" not in line
    assert mis.take_warnings() == {} and render.warning_summary({}) is None


def test_resumable_and_verified(rendered, tmp_path):
    again = render.render_dataset(tmp_path / "again", 2, **KW)
    assert _all_verified(again) and check_dataset(again, "transcg", progress=False).ok
    # A view's image damaged after it was recorded: check-data names it by its record.
    damaged = again / "scene1" / "0" / "rgb1.png"
    damaged.write_bytes(damaged.read_bytes()[:-100] + bytes(100))
    problems = check_dataset(again, "transcg", progress=False).problems
    assert any("rgb1.png does not match its checksum" in p for p in problems), problems
    # An interrupted render: one view's last file, one perspective's record and the metadata written at
    # the end are missing.
    (again / "scene2" / "1" / "depth2-gt-sn.png").unlink()
    (again / "scene1" / "1" / "render.json").unlink()
    (again / "metadata.json").unlink()
    (again / "scene2" / "metadata.json").unlink()
    keep = again / "scene2" / "0" / "rgb1.png"
    mtime = keep.stat().st_mtime_ns
    render.render_dataset(again, 2, **KW)
    assert _all_verified(again) and check_dataset(again, "transcg", progress=False).ok
    assert keep.stat().st_mtime_ns == mtime  # finished, verified views are not rendered again
    stamps = {p: p.stat().st_mtime_ns for p in again.rglob("*")}
    render.render_dataset(again, 2, **KW)  # a finished set: checked, nothing rewritten
    assert {p: p.stat().st_mtime_ns for p in again.rglob("*")} == stamps


def test_ctrl_c_keeps_only_complete_perspectives_and_resume_completes_the_set(rendered, tmp_path):
    """A real render (the CLI, two render processes) interrupted at several moments: exit 130 with one
    line, every perspective kept verifies against its record, and resuming gives the whole set, every
    perspective verified (file-by-file equality with an uninterrupted render: the xfail test above)."""
    cmd = [sys.executable, "-m", "tdc_jax", "render", "--size", "64x48", "--spp", "4", "--seed", "3"]
    cmd += [
        "--scenes",
        "2",
        "--perspectives",
        "2",
        "--no-progress",
        "--workers",
        "2",
        "--variant",
        "scalar_rgb",
    ]
    settings = None
    for delay in (0.0, 0.5, 1.0, 2.0, 4.0, 6.0, 9.0, 13.0):  # a fast machine renders the set in under 2 s
        out = tmp_path / f"cut{delay}"
        # SIGINT at its default in the child: a shell's background job would start it ignored.
        restore = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
        proc = subprocess.Popen(
            [*cmd, "--out", str(out)], stderr=subprocess.PIPE, text=True, preexec_fn=restore
        )
        # Counted from render_config.json, the render's first file: before it, a SIGINT can reach the
        # interpreter's start-up, which it kills (return code -2: at 0.5 s on a loaded machine), or the
        # imports, before the command's handler.
        deadline = time.monotonic() + 120
        while not (out / "render_config.json").is_file() and proc.poll() is None:
            assert time.monotonic() < deadline, "the render wrote no render_config.json in 120 s"
            time.sleep(0.01)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=120)[1]
        if proc.returncode == 0:  # finished before the signal: nothing to check at this moment
            continue
        assert proc.returncode == 130, err
        assert "Traceback" not in err and "tdc-jax render stopped" in err
        config = json.loads((out / "render_config.json").read_text())
        settings = {k: config[k] for k in sorted(config)}
        for persp in out.glob("scene*/[0-9]"):
            if (persp / "render.json").is_file():
                assert render.perspective_problem(persp, settings) is None
        assert subprocess.run([*cmd, "--out", str(out)], capture_output=True).returncode == 0
        assert _all_verified(out) and sorted(_digests(out)) == sorted(_digests(rendered))  # every file
    assert settings is not None, "every render finished before its interrupt: nothing was tested"


def test_a_ctrl_c_while_the_workers_start_stops_every_worker(tmp_path, monkeypatch):
    """SIGINT arriving while the pool starts (CI hit it twice: a worker's start-up pipe cut, an EOFError
    traceback) is held until the pool exists, then stops the render with every worker terminated. The
    signal is caught by another thread, as a `kill` of the process can be: blocking it in the main thread
    alone does not hold it (Python runs the handler in the main thread whichever thread caught it)."""
    import multiprocessing
    import threading

    ctx = multiprocessing.get_context("spawn")
    real_pool, pools = ctx.Pool, []
    other_thread_waits = threading.Event()
    other = threading.Thread(target=other_thread_waits.wait, daemon=True)
    other.start()  # before the render, so SIGINT is not blocked in it

    def ctrl_c_then_pool(*args, **kwargs):
        signal.pthread_kill(other.ident, signal.SIGINT)
        time.sleep(0.2)  # the main thread would run the handler here, mid-start, without the hold
        pool = real_pool(*args, **kwargs)
        pools.append(pool)  # kept alive here: a pool collected as garbage would terminate its workers
        return pool

    monkeypatch.setattr(ctx, "Pool", ctrl_c_then_pool)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # a pytest-xdist worker ignores it
    try:
        with pytest.raises(KeyboardInterrupt):
            render.render_dataset(tmp_path / "cut", 2, **{**KW, "perspectives_per_scene": 1}, workers=2)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the render's hold undone
    finally:
        other_thread_waits.set()
        signal.signal(signal.SIGINT, before)
    assert len(pools) == 1 and multiprocessing.active_children() == []


def test_sizes_over_the_limit_are_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="over the limit"):
        render.render_dataset(tmp_path / "huge", 1, image_size=(100000, 100000), spp=1)
    assert not (tmp_path / "huge").exists()
    render.render_dataset(tmp_path / "huge", 1, image_size=(32, 24), spp=1, progress=False)  # then a sane one


def test_default_sensor_statistics_fall_inside_the_measured_d435_ranges(tmp_path):
    """The simulated sensor against the statistics of real D435 frames of glass bottles (synth.sensor):
    the mean over the views of every statistic inside its measured range, at the 320-pixel width the
    pretrained network's set is rendered at (the ring's width and the dropouts scale with the image)."""
    root = render.render_dataset(
        tmp_path / "stats", 20, image_size=(320, 240), spp=2, seed=1, perspectives_per_scene=2, progress=False
    )  # 80 views (ring 16.0%; 15.4% over seed 0's 3,000): with 20, one cluttered close-up moved the ring's
    # mean by 2 points; with 40 it sat at 19.8% (20.0% with a first draft of version 7), at the range's edge
    rows = []
    for persp in sorted(root.glob("scene*/[0-9]")):
        for c in (1, 2):
            raw = render.io.read_depth16(persp / f"depth{c}.png") / DEPTH_SCALE[c]
            gt = render.io.read_depth16(persp / f"depth{c}-gt.png") / DEPTH_SCALE[c]
            rows.append(stats.view_stats(raw, gt, render.io.read_mask(persp / f"depth{c}-gt-mask.png")))
    summary = stats.summarize(rows)
    for key, (lo, hi) in MEASURED.items():
        assert lo <= summary[key]["mean"] <= hi, (key, summary[key], stats.format_table(summary))


def test_resume_with_other_settings_refused(rendered):
    with pytest.raises(ValueError, match="other settings.*spp"):
        render.render_dataset(rendered, 2, **{**KW, "spp": 8})
    # More scenes move the split: the message names how many scenes differ, not every scene's split.
    with pytest.raises(
        ValueError, match=r"'num_scenes': \(2, 40\).*'splits': '39 scenes differ \(2, 3, 4, 5, 6, ...\)'"
    ):
        render.render_dataset(rendered, 40, **KW)


def test_lathe_is_closed_and_outward():
    V, F = objects.lathe(np.array([[0, 0], [0.05, 0], [0.05, 0.1], [0, 0.1]], float), segments=16)
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    volume = np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6
    assert volume == pytest.approx(np.pi * 0.05**2 * 0.1, rel=0.05)  # positive: outward normals
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # watertight: every edge shared by two faces


def test_cli_render_then_check(tmp_path, capsys):
    from tdc_jax.cli import main

    out = tmp_path / "cli"
    args = [
        "render",
        "--out",
        str(out),
        "--scenes",
        "2",
        "--perspectives",
        "1",
        "--size",
        "32x24",
        "--spp",
        "2",
        "--test-fraction",
        "0.5",
    ]
    assert main(args + ["--no-progress"]) == 0
    assert "rendered 2 scenes x 1 perspectives" in capsys.readouterr().out
    assert main(["check-data", str(out), "--no-progress"]) == 0
    assert "2 perspectives" in (report := capsys.readouterr().out) and "files: OK" in report
    with pytest.raises(SystemExit):
        main(["render", "--out", str(out), "--size", "32by24"])
    assert main(["render", "--out", str(tmp_path / "v5"), "--generator-version", "5", "--no-progress"]) == 2
    assert "render version 5: this code renders versions (6, 7, 8)" in capsys.readouterr().err
    assert not (tmp_path / "v5").exists()


def test_check_data_verifies_the_extrinsic(rendered, tmp_path):
    import shutil

    report = check_dataset(rendered, "transcg", progress=False)
    assert report.ok and any("extrinsic check" in note for note in report.notes)
    copy = Path(shutil.copytree(rendered, tmp_path / "inverted"))
    for T in copy.glob("scene*/T_camera2_camera1.npy"):
        np.save(T, np.linalg.inv(np.load(T)))
    report = check_dataset(copy, "transcg", progress=False)
    assert len(report.problems) == 1 and "looks inverted" in report.problems[0]


def test_never_writes_into_a_directory_it_did_not_create(tmp_path):
    # A real dataset (or any folder) without render_config.json keeps its files untouched.
    data = tmp_path / "transcg"
    (data / "camera_intrinsics").mkdir(parents=True)
    (data / "metadata.json").write_text('{"train": [1], "test": [2]}')
    with pytest.raises(FileExistsError, match="not a synthetic set made by tdc-jax render"):
        render.render_dataset(data, 1, image_size=(32, 24), spp=1)
    assert (data / "metadata.json").read_text() == '{"train": [1], "test": [2]}'
    assert list((data / "camera_intrinsics").iterdir()) == []
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(FileExistsError, match="is not a directory"):
        render.render_dataset(afile, 1, image_size=(32, 24), spp=1)


def test_cli_refuses_a_negative_seed_and_reports_ctrl_c_in_one_line(tmp_path, capsys, monkeypatch):
    from tdc_jax.cli import main

    assert (
        main(["render", "--out", str(tmp_path / "s"), "--seed", "-1", "--scenes", "1", "--no-progress"]) == 2
    )
    assert capsys.readouterr().err == "error: seed must be an integer >= 0, got -1\n"
    assert not (tmp_path / "s").exists()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(render, "render_dataset", interrupted)
    assert main(["render", "--out", str(tmp_path / "s"), "--scenes", "1", "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "tdc-jax render stopped; rerun the same command to resume" in err


def test_check_data_names_a_blank_colour_image(rendered, tmp_path):
    import shutil

    from tdc_jax.files import write_png

    copy = tmp_path / "copy"
    shutil.copytree(rendered, copy)
    write_png(copy / "scene1" / "0" / "rgb1.png", np.zeros((SIZE[1], SIZE[0], 3), np.uint8))
    problems = check_dataset(copy, "transcg", progress=False).problems
    named = "scene1/0/rgb1.png: blank colour image: it is one flat colour"
    assert any(named in p for p in problems), problems


def test_cameras_stand_in_front_of_the_wall_and_the_wall_behind_every_object():
    # Version 6 put 77 of seed 0's 3,000 views behind the wall (they saw only its back; 6 from so near
    # that the sensor measured nothing) and let 7 of its 137 walls cut a crowded object.
    from tdc_jax.data.synth.scene import rot_z, sample_perspective, sample_scene

    def defects(sid: int, version: int) -> tuple[int, int, list]:
        rng = np.random.default_rng([0, sid])
        scene = sample_scene(rng, wall_behind_objects=version >= 7)
        rig = render.scene_rig({"seed": 0, "image_size": (320, 240), "aspects": ["4:3"]}, sid)
        T12 = np.linalg.inv(rig["T21"])
        poses = [sample_perspective(rng, scene, T12, 0.05 if version >= 7 else None) for _ in range(5)]
        eyes = [(C @ T)[:3, 3] for C in poses for T in (np.eye(4), T12)]  # both cameras
        blocked = 0
        if (s := scene["shelf"]) is not None:  # an eye in the shelf block, or within 5 cm of it
            local = [rot_z(s["yaw"]).T @ (e - [s["x"], s["y"], s["size"][2] / 2]) for e in eyes]
            blocked += sum(bool(np.all(np.abs(v) <= np.array(s["size"]) / 2 + 0.05)) for v in local)
        if (w := scene["wall"]) is None:
            return blocked, 0, poses
        normal = rot_z(w["yaw"])[:, 1]
        blocked += sum(float(e @ normal) > w["distance"] - 0.05 for e in eyes)
        placed = [o for o in scene["objects"] if o.get("part_of") is None]
        reach = max(o["x"] * normal[0] + o["y"] * normal[1] + objects.footprint(o) for o in placed)
        return blocked, int(reach > w["distance"]), poses

    v6 = [defects(s, 6) for s in range(1, 101)]
    v7 = [defects(s, 7) for s in range(1, 101)]
    assert sum(d[0] for d in v6) >= 20 and sum(d[1] for d in v6) >= 2  # what version 6 drew, for contrast
    assert sum(d[0] for d in v7) == 0 and sum(d[1] for d in v7) == 0
    clean = [i for i, d in enumerate(v6) if d[:2] == (0, 0)]  # a scene with nothing to fix keeps its poses
    assert len(clean) >= 80
    assert all(np.array_equal(a, b) for i in clean for a, b in zip(v6[i][2], v7[i][2], strict=True))


def test_version_7_renders_a_scene_without_those_defects_as_version_6_did(tmp_path):
    kw = {**KW, "seed": 0, "image_size": (32, 24), "spp": 2}  # seed 0's scenes 1-2: nothing to fix
    v6, v7 = (_digests(render.render_dataset(tmp_path / str(v), 2, **kw, version=v)) for v in (6, 7))
    images = [k for k in v6 if k.endswith((".png", ".npy"))]
    assert len(images) == 2 * (2 * 10 + 3) + 1 and all(v6[k] == v7[k] for k in images)  # + contact sheet


def test_version_8_lights_the_glass_that_version_7_left_dark(tmp_path):
    """Render version 8's colour pass (16 bounces, no Russian roulette, a median in place of the firefly
    clamp) on the same scenes as version 7, whose geometry and sensor it keeps: the ground truth is the
    same file for file, and the glass, relative to the rest of the view, is brighter (version 7 took its
    light away: 0.45 of the rest's brightness on scene 80 of seed 0 against 0.89 at 64 samples)."""
    kw = {**KW, "seed": 0, "image_size": (96, 72), "spp": 8, "perspectives_per_scene": 1}
    roots = {
        v: render.render_dataset(tmp_path / str(v), 4, **kw, version=v, contact_sheet=False) for v in (7, 8)
    }
    ratios = {7: [], 8: []}
    for persp in sorted(roots[7].glob("scene*/0")):
        twin = roots[8] / persp.relative_to(roots[7])
        for c in (1, 2):
            gt = [(d / f"depth{c}-gt.png").read_bytes() for d in (persp, twin)]
            assert gt[0] == gt[1]
            mask = cv2.imread(str(persp / f"depth{c}-gt-mask.png"), cv2.IMREAD_UNCHANGED) > 0
            if mask.mean() < 0.03:
                continue
            for v, d in ((7, persp), (8, twin)):
                grey = cv2.imread(str(d / f"rgb{c}.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
                ratios[v].append(grey[mask].mean() / grey[~mask].mean())
    assert len(ratios[7]) >= 3, ratios
    assert np.mean(ratios[8]) > np.mean(ratios[7]) + 0.05, ratios  # measured: 0.86 against 0.74
    assert render.render_dataset(tmp_path / "8", 4, **kw, contact_sheet=False)  # its defaults resume it
    assert json.loads((roots[8] / "render_config.json").read_text())["max_depth"] == 16
