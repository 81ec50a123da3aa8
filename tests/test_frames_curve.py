"""The real-frame learning curve (experiments/frames_curve.py) on a run whose steps are already scored."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import frames_curve  # noqa: E402


def _frames_metrics(single_vs_fill: float) -> dict:
    row = {"rmse": 0.02 * single_vs_fill, "bias": -0.01}
    return {
        "rows": {"depth_single": row, "fill": {"rmse": 0.02, "bias": 0.0}},
        "mask_iou": 0.1,
        "rmse_vs_fill": {"depth_single": single_vs_fill, "depth": 1.2},
        "network_raw_ratio": {"depth_single": 1.02},
    }


def test_every_checkpoint_is_read_with_the_validation_of_its_step(tmp_path):
    run, frames = tmp_path / "run", tmp_path / "frames"
    frames.mkdir()
    for step, ratio in ((250, 3.0), (500, 2.0)):
        (run / "checkpoints" / str(step)).mkdir(parents=True)
        out = run / "frames_curve" / f"step{step}"
        out.mkdir(parents=True)
        (out / "metrics.json").write_text(json.dumps(_frames_metrics(ratio)))
    (run / "checkpoints" / "500.orbax-checkpoint-tmp-1").mkdir()  # an unfinished save: not a step
    val = {"step": 500, "val/fill/rmse": 0.2, "val/depth_single/rmse": 0.1, "val/depth/rmse": 0.05}
    (run / "metrics.jsonl").write_text(json.dumps({"step": 250, "loss": 1.0}) + "\n" + json.dumps(val) + "\n")
    result = frames_curve.main(
        ["--workdir", str(run), "--frames", str(frames), "--json", str(tmp_path / "c.json")]
    )
    assert list(result["steps"]) == [250, 500]
    assert (
        result["steps"][250]["frames single / fill"] == 3.0
        and "renders single / fill" not in result["steps"][250]
    )
    assert result["steps"][500]["renders single / fill"] == pytest.approx(0.5)
    assert result["steps"][500]["renders fused / fill"] == pytest.approx(0.25)
    table = (tmp_path / "c.md").read_text()
    assert "| 250 | 0.0600 |" in table and (tmp_path / "c.png").stat().st_size > 0


def test_a_directory_without_checkpoints_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit):
        frames_curve.main(
            ["--workdir", str(tmp_path), "--frames", str(tmp_path), "--json", str(tmp_path / "c.json")]
        )
    assert "no checkpoints/" in capsys.readouterr().err
