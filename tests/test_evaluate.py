"""evaluate(): metrics plumbing (with an oracle module whose errors are known), eval mode, images."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from tdc_jax.baselines import nearest_fill
from tdc_jax.metrics import depth_metrics
from tdc_jax.train.evaluate import (
    NothingScoredError,
    check_scored,
    evaluate,
    format_metrics_table,
    format_result,
)
from tdc_jax.visualize import PANEL_KINDS

H, W = 8, 12


@dataclasses.dataclass(frozen=True)
class OracleConfig:  # what evaluate reads of a ModelConfig (hashable: it is part of the static graph)
    depth_min: float = 0.3
    depth_max: float = 1.5
    mask_head: bool = False


class OracleNet(nnx.Module):
    """Test double with known errors: depth = gt, depth_single = gt + 0.1, depth_multi = 1.2 gt.

    It carries a BatchNorm so the test can see that evaluate runs it in eval mode (running stats).
    """

    def __init__(self, rngs: nnx.Rngs):
        self.bn = nnx.BatchNorm(1, rngs=rngs)
        self.config = OracleConfig()

    def __call__(self, batch, *, predicted_mask=False):
        gt = batch["depth_gt"]
        # BatchNorm in eval mode with fresh stats (mean 0, var 1) is ~identity; in train mode it would
        # normalise over the batch and change these values.
        z = self.bn(gt[..., None])[..., 0]
        conf = jnp.full_like(gt, 0.25)
        return {
            "depth": z,
            "depth_single": z + 0.1,
            "depth_multi": 1.2 * z,
            "conf_multi": conf,
            "conf_single": 1 - conf,
        }


def _batches(sizes, seed=0):
    rng = np.random.default_rng(seed)
    out, idx = [], 0
    for b in sizes:
        gt = rng.uniform(0.4, 1.2, (b, H, W)).astype(np.float32)
        mask = rng.random((b, H, W)) < 0.5
        if b > 1:
            mask[-1] = False  # one empty-mask image per multi-image batch
        out.append(
            {
                "rgb_ref": rng.random((b, H, W, 3), dtype=np.float32),
                "rgb_src": rng.random((b, 1, H, W, 3), dtype=np.float32),
                "depth_raw": np.where(rng.random((b, H, W)) < 0.3, 0.0, gt * 1.05).astype(np.float32),
                "depth_gt": gt,
                "mask": mask,
                "K_ref": np.tile(np.eye(3, dtype=np.float32), (b, 1, 1)),
                "sample_id": np.array([f"scene1/{idx + i}" for i in range(b)]),
            }
        )
        idx += b
    return out


def _concat(batches, key):
    return np.concatenate([b[key] for b in batches])


def test_evaluate_metrics_match_direct_computation(tmp_path):
    batches = _batches([3, 3, 2])  # short last batch exercises padding
    model = OracleNet(nnx.Rngs(0))
    result = evaluate(model, batches, image_dir=tmp_path / "img", max_images=4, progress=False)
    res = result["rows"]
    assert list(res) == ["depth", "depth_single", "depth_multi", "raw", "fill"]
    assert result["mask_iou"] is None  # no mask head
    gt, mask = _concat(batches, "depth_gt"), _concat(batches, "mask")
    assert res["depth"]["num_images"] == 5 and res["depth"]["num_empty"] == 3
    assert res["depth"]["rmse"] == pytest.approx(0.0, abs=1e-3)
    assert res["depth_single"]["mae"] == pytest.approx(0.1, rel=1e-2)
    assert res["depth_multi"]["rel"] == pytest.approx(0.2, rel=1e-2)
    raw_ref = depth_metrics(_concat(batches, "depth_raw"), gt, mask)
    for k, v in raw_ref.items():
        assert res["raw"][k] == pytest.approx(v, rel=1e-5), k
    fill_ref = depth_metrics(nearest_fill(_concat(batches, "depth_raw"), mask), gt, mask)
    for k, v in fill_ref.items():
        assert res["fill"][k] == pytest.approx(v, rel=1e-5), k
    # The generator puts every ground truth inside the plane range: nothing is out of reach.
    assert result["outside_planes"]["pixels"] == 0 and result["outside_planes"]["scored_pixels"] == mask.sum()

    # the caller's module stays in train mode; evaluate used a view
    assert model.bn.use_running_average is False

    files = sorted(p.name for p in (tmp_path / "img").iterdir())
    assert "contact_sheet.png" in files
    assert len(files) == 4 * len(PANEL_KINDS) + 1
    assert f"000_scene1_0_{PANEL_KINDS[0]}.png" in files and "003_scene1_3_error.png" in files


def test_evaluate_no_images_and_empty_input(tmp_path):
    res = evaluate(OracleNet(nnx.Rngs(0)), _batches([2]), progress=False)
    assert res["rows"]["depth"]["num_images"] == 1
    check_scored(res, "two images")  # one scored image: fine
    empty = evaluate(OracleNet(nnx.Rngs(0)), [], image_dir=tmp_path / "none", progress=False)
    assert empty["rows"]["depth"]["num_images"] == 0 and np.isnan(empty["rows"]["depth"]["rmse"])
    assert not (tmp_path / "none").exists()
    with pytest.raises(NothingScoredError, match="nothing was scored on the empty set"):
        check_scored(empty, "the empty set")


def test_outside_plane_range_is_counted_and_reported():
    (b,) = _batches([1])
    b["depth_gt"][0, 0, :] = 3.0  # beyond depth_max = 1.5
    b["mask"][0, 0, :] = True
    result = evaluate(OracleNet(nnx.Rngs(0)), [b], progress=False)
    assert result["outside_planes"]["pixels"] == W
    assert result["outside_planes"]["fraction"] == pytest.approx(W / b["mask"].sum())
    assert "outside the model's plane range" in format_result(result)


def test_evaluate_missing_key_is_clear():
    b = _batches([1])[0]
    del b["depth_gt"]
    with pytest.raises(ValueError, match="depth_gt"):
        evaluate(OracleNet(nnx.Rngs(0)), [b], progress=False)


def test_format_metrics_table():
    res = evaluate(OracleNet(nnx.Rngs(0)), _batches([2]), progress=False)
    table = format_metrics_table(res["rows"])
    lines = table.splitlines()
    assert "RMSE (m)" in lines[0] and len(lines) == 2 + 5
    assert lines[2].startswith("depth ") and lines[-1].startswith("fill")
