"""Atomic writers: round trips, no temp files left behind, errors that name the path."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from tdc_jax import files


def test_write_png_roundtrip_rgb_gray_uint16(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # pure red in RGB order
    p = files.write_png(tmp_path / "sub" / "rgb.png", rgb)
    back = cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, rgb)

    gray = np.arange(20, dtype=np.uint8).reshape(4, 5)
    files.write_png(tmp_path / "gray.png", gray)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "gray.png"), cv2.IMREAD_UNCHANGED), gray)

    mm = np.array([[0, 1000], [65535, 1234]], np.uint16)
    files.write_png(tmp_path / "d.png", mm)
    back16 = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert back16.dtype == np.uint16
    np.testing.assert_array_equal(back16, mm)
    # no temp files left behind
    assert sorted(os.listdir(tmp_path)) == ["d.png", "gray.png", "sub"]
    assert os.listdir(tmp_path / "sub") == ["rgb.png"]


def test_write_png_errors(tmp_path):
    with pytest.raises(ValueError, match="uint8 or uint16"):
        files.write_png(tmp_path / "x.png", np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"\.png"):
        files.write_png(tmp_path / "x.jpg", np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="shape"):
        files.write_png(tmp_path / "x.png", np.zeros((2, 2, 2), np.uint8))
    blocker = tmp_path / "file"
    blocker.write_text("not a dir")
    with pytest.raises(OSError, match="file"):
        files.write_png(blocker / "x.png", np.zeros((2, 2), np.uint8))


def test_json_is_strict_and_npy_round_trips(tmp_path):
    files.write_json(tmp_path / "m.json", {"rmse": float("nan"), "n": np.int64(3), "v": np.arange(2)})
    assert json.loads((tmp_path / "m.json").read_text()) == {"rmse": None, "n": 3, "v": [0, 1]}
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(np.load(files.write_npy(tmp_path / "a.npy", a)), a)


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    target = files.write_text(tmp_path / "x.txt", "old")

    class Boom(Exception):
        pass

    def explode(*args):
        raise Boom

    real = os.replace
    os.replace = explode
    try:
        with pytest.raises(Boom):
            files.write_text(target, "new")
    finally:
        os.replace = real
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["x.txt"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_written_files_get_the_permissions_a_plain_write_would(tmp_path, umask):
    # mkstemp makes its file owner-only; a rendered dataset or a run's metrics must stay readable by the
    # group and others exactly as the user's umask allows, as open() would leave them.
    old = os.umask(umask)
    try:
        assert files.new_file_mode() == 0o666 & ~umask
        written = [
            files.write_json(tmp_path / "m.json", {"a": 1}),
            files.write_png(tmp_path / "i.png", np.zeros((2, 2), np.uint8)),
            files.write_npy(tmp_path / "d.npy", np.zeros(3)),
        ]
        with open(tmp_path / "plain.txt", "w"):
            pass
    finally:
        os.umask(old)
    plain = os.stat(tmp_path / "plain.txt").st_mode & 0o777
    assert plain == 0o666 & ~umask
    for p in written:
        assert os.stat(p).st_mode & 0o777 == plain, p
