"""experiments/real_frame.py: a real frame's picture from the default network, a named one or a run
(--workdir), through the CLI's own network arguments."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import test_predict_network
from predict_inputs import two_view_scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import real_frame  # noqa: E402

model, pretrained = test_predict_network.model, test_predict_network.pretrained  # the same fixtures


def _frame(d: Path) -> Path:
    s = two_view_scene(96, 128)
    d.mkdir()
    cv2.imwrite(str(d / "rgb.png"), s["rgb_ref"][..., ::-1])
    cv2.imwrite(str(d / "raw_depth_mm.png"), np.round(s["depth_ref_raw"] * 1000).astype(np.uint16))
    K = s["K"]
    (d / "intrinsics.json").write_text(
        json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]})
    )
    return d


def test_the_default_network_draws_the_frame(pretrained, tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert real_frame.main([str(_frame(tmp_path / "f")), "--out", str(out)]) == 0
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape[0] > 2 * 96 and picture.shape[1] > 3 * 128  # 2 x 3 panels
    assert f"wrote {out}" in capsys.readouterr().out


def test_a_run_without_checkpoints_and_two_sources_are_refused(pretrained, tmp_path):
    frame = str(_frame(tmp_path / "f"))
    with pytest.raises(FileNotFoundError, match="nothing"):
        real_frame.main([frame, "--out", str(tmp_path / "a.png"), "--workdir", str(tmp_path / "nothing")])
    with pytest.raises(SystemExit) as exit_:
        real_frame.main([frame, "--out", str(tmp_path / "b.png"), "--workdir", "x", "--pretrained"])
    assert exit_.value.code == 2
    assert not (tmp_path / "a.png").exists() and not (tmp_path / "b.png").exists()
