"""experiments/glass_look.py: render version 8's colour pass is closer than version 7's to a converged
render inside the glass (one scene of seed 0, its first view at 320x240: about 10 s)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import glass_look  # noqa: E402


def test_version_8_glass_is_nearer_the_converged_render_than_version_7s(tmp_path):
    out = tmp_path / "look.png"
    means = glass_look.main(["4", "--out", str(out)])  # scene 4: a bowl on a table, 10% of the view
    (rms_glass_7, _, mean_7, _), (rms_glass_8, _, mean_8, _) = means["version 7"], means["version 8"]
    assert rms_glass_8 < 0.8 * rms_glass_7, means
    assert mean_7 < mean_8 < 0, means  # both darker than converged, version 7 much more
    picture = cv2.imread(str(out))
    assert picture.shape[1] == 3 * 320  # reference, version 7, version 8
