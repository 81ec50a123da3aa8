"""One source builder for training, validation and evaluation: a two-view ClearPose run sees two views in
every split, and trains and evaluates end to end on them (the bug this builder fixed: training read one
source view while evaluation read two)."""

from __future__ import annotations

import numpy as np
import pytest
from test_data_clearpose import write_clearpose

from tdc_jax.data import sources
from tdc_jax.train.config import load_config


@pytest.fixture(scope="module")
def two_view_config(tmp_path_factory):
    root = write_clearpose(tmp_path_factory.mktemp("clearpose") / "ClearPose")
    # The fixture's frames 0, 40, 80: with a gap of 40 only frame 0 has two source views.
    overrides = [
        "data.dataset=clearpose",
        f"data.root={root}",
        "model.num_source_views=2",
        "batch_size=1",
        "steps=1",
        "eval_batch_size=1",
        "eval_images=0",
    ]
    return load_config("smoke", overrides)


def test_every_split_is_read_with_the_models_source_views(two_view_config):
    c = two_view_config
    with pytest.warns(UserWarning):  # the paper's scenes the fixture lacks are named
        built = {
            "train": sources.build(c.data, c.model, c.data.train_split),
            "validation": sources.build(c.data, c.model, c.data.val_split),
            "evaluate": sources.build(c.data, c.model, "test", category="translucent_cover"),
        }
    for use, source in built.items():
        assert len(source) >= 1, use
        assert source[0]["rgb_src"].shape[0] == 2 and source[0]["T_src_ref"].shape == (2, 4, 4), use


def test_a_two_view_run_trains_and_evaluates_on_two_views(two_view_config, tmp_path):
    from tdc_jax.train.evaluate import evaluate_run
    from tdc_jax.train.loop import train

    with pytest.warns(UserWarning):
        summary = train(two_view_config, tmp_path / "run", progress=False)
        report = evaluate_run(tmp_path / "run", tmp_path / "eval", category="translucent_cover", max_images=0)
    assert summary["step"] == 1 and summary["val"]["rows"]["depth"]["num_images"] == 1
    assert report["num_samples"] == 1 and np.isfinite(report["rows"]["depth"]["rmse"])
    assert report["rows"]["depth"]["num_images"] == 1


def test_evaluate_every_category_scores_each_and_their_mean(two_view_config, tmp_path):
    """`--category all` on a partial download: the categories on disk, each scored, their mean, and the
    missing ones named (the fixture holds only translucent_cover's set8 scene4)."""
    from tdc_jax.metrics import METRIC_KEYS
    from tdc_jax.train.evaluate import evaluate_run
    from tdc_jax.train.loop import train

    with pytest.warns(UserWarning):
        train(two_view_config.replace(eval_batches=0), tmp_path / "run", progress=False)
    with pytest.warns(UserWarning, match="left out of the mean"):
        report = evaluate_run(tmp_path / "run", tmp_path / "eval", category="all", max_images=0)
    assert list(report["categories"]) == ["translucent_cover"]
    assert len(report["categories_missing"]) == 5 and "heavy_occlusion" in report["categories_missing"]
    one = report["categories"]["translucent_cover"]["rows"]
    for row, metrics in report["mean"].items():
        for k in METRIC_KEYS:
            assert metrics[k] == pytest.approx(one[row][k]), (row, k)
