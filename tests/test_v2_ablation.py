"""The bias study's arithmetic (experiments/v2_ablation.py) on runs whose figures are known."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments.v2_ablation import FIGURES, figures, markdown, summarise  # noqa: E402


def fake_run(bias: float) -> dict:
    row = {"rmse": 0.05, "bias": bias}
    return {
        "val": {"rows": {"depth": row, "depth_single": row, "fill": row}, "mask_iou": 0.5},
        "frames": {
            "rows": {"depth_single": row, "fill": row},
            "mask_iou": 0.1,
            "rmse_vs_fill": {"depth_single": 2.0, "depth": 1.0},
            "network_raw_ratio": {"depth_single": 1.01},
        },
    }


def test_figures_mean_and_spread_over_seeds():
    per_seed = [figures(fake_run(-0.05)), figures(fake_run(-0.03))]
    assert set(per_seed[0]) == set(FIGURES) and per_seed[0]["frames single bias"] == -0.05
    stats = summarise(per_seed)
    assert stats["frames single bias"]["mean"] == pytest.approx(-0.04)
    assert stats["frames single bias"]["std"] == pytest.approx(0.02**0.5 * 0.1)  # ddof=1 of two values
    assert summarise(per_seed[:1])["renders mask IoU"] == {"mean": 0.5, "std": None}
    table = markdown({"steps": 600, "variants": {"v2": {"runs": {0: {}, 1: {}}, "stats": stats}}})
    assert "| frames single bias | -0.0400 ± 0.0141 |" in table and "seeds {'v2': [0, 1]}" in table
