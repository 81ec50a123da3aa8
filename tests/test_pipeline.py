"""The grain pipeline: batching, seeded shuffling, resumable iterator state, augmentation that keeps the
geometry consistent, and picklability (grain workers receive the pipeline by pickling)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from tdc_jax.data.pipeline import (
    Augment,
    flip_sample,
    hue_rotation,
    invalid_border,
    make_dataset,
    scale_depth,
)
from tdc_jax.data.schema import ARRAY_KEYS

H, W = 6, 8


class ToySource:
    """A random-access source of sample dicts with the real keys and a recognisable id per index."""

    def __init__(self, n: int = 10):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng(i)
        K = np.array([[10.0, 0, 3.2], [0, 10.0, 2.4], [0, 0, 1]], np.float32)
        T = np.eye(4, dtype=np.float32)
        T[:3, 3] = [0.1, 0.0, 0.02]
        return {
            "rgb_ref": rng.random((H, W, 3), dtype=np.float32),
            "rgb_src": rng.random((1, H, W, 3), dtype=np.float32),
            "depth_raw": np.full((H, W), 0.5 + i / 100, np.float32),
            "depth_gt": rng.uniform(0.4, 1.0, (H, W)).astype(np.float32),
            "mask": rng.random((H, W)) > 0.5,
            "K_ref": K,
            "K_src": K[None],
            "T_src_ref": T[None],
            "sample_id": f"s{i}",
        }


def _project(sample, u, v, z):
    """The source pixel (u', v') of reference pixel (u, v) at depth z."""
    X = z * np.linalg.inv(sample["K_ref"]) @ np.array([u, v, 1.0])
    T = sample["T_src_ref"][0]
    p = sample["K_src"][0] @ (T[:3, :3] @ X + T[:3, 3])
    return p[:2] / p[2]


def _take(it, n):
    return [next(it) for _ in range(n)]


def _same(a, b) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_batches_have_the_contract_keys():
    b = next(iter(make_dataset(ToySource(), batch_size=4, seed=0)))
    assert set(ARRAY_KEYS) | {"sample_id"} == set(b)
    assert b["rgb_ref"].shape == (4, H, W, 3) and b["rgb_src"].shape == (4, 1, H, W, 3)
    assert (
        b["K_src"].shape == (4, 1, 3, 3) and b["T_src_ref"].shape == (4, 1, 4, 4) and b["mask"].dtype == bool
    )
    assert b["sample_id"].shape == (4,) and b["sample_id"].dtype.kind == "U"


def test_restored_state_yields_the_same_batches():
    ds = make_dataset(ToySource(10), batch_size=3, seed=7, augment=True, flip_prob=0.5)
    it = iter(ds)
    _take(it, 2)
    state = it.get_state()
    assert json.loads(json.dumps(state)) == state  # grain's checkpoint handler stores it as JSON
    expected = _take(it, 6)  # crosses epoch boundaries (10 samples, batches of 3)
    it2 = iter(make_dataset(ToySource(10), batch_size=3, seed=7, augment=True, flip_prob=0.5))
    it2.set_state(state)
    got = _take(it2, 6)
    assert all(_same(a, b) for a, b in zip(expected, got, strict=True))


def test_seeded_shuffle_reshuffles_each_epoch():
    def ids(seed):
        it = iter(make_dataset(ToySource(10), batch_size=5, seed=seed))
        return np.concatenate([b["sample_id"] for b in _take(it, 4)])

    a = ids(0)
    assert np.array_equal(a, ids(0)) and not np.array_equal(a, ids(1))
    e1, e2 = a[:10], a[10:]
    assert sorted(e1) == sorted(e2) == sorted(f"s{i}" for i in range(10)) and not np.array_equal(e1, e2)


def test_evaluation_order_and_remainder():
    batches = list(
        make_dataset(ToySource(7), batch_size=3, seed=0, shuffle=False, num_epochs=1, drop_remainder=False)
    )
    assert [len(b["sample_id"]) for b in batches] == [3, 3, 1]
    assert list(np.concatenate([b["sample_id"] for b in batches])) == [f"s{i}" for i in range(7)]


def test_augment_photometric_changes_rgb_only():
    s = ToySource()[0]
    out = Augment().random_map(s, np.random.default_rng(0))
    assert not np.array_equal(out["rgb_ref"], s["rgb_ref"]) and out["rgb_ref"].dtype == np.float32
    assert out["rgb_ref"].min() >= 0 and out["rgb_ref"].max() <= 1
    for k in ("depth_raw", "depth_gt", "mask", "K_ref", "K_src", "T_src_ref"):
        assert np.array_equal(out[k], s[k])
    flipped = Augment(photometric=False, flip_prob=1.0).random_map(s, np.random.default_rng(0))
    assert np.array_equal(flipped["rgb_ref"], s["rgb_ref"][:, ::-1])  # flip alone: colours untouched


def test_invalid_border_zeroes_bands_of_raw_depth_only():
    """A left band 2-12% of the width (at least one column) and at most 3% bands on other sides; never
    more, and ground truth, mask and RGB untouched."""
    depth = np.full((100, 200), 1.5, np.float32)
    lefts = set()
    for seed in range(200):
        out = invalid_border(depth, np.random.default_rng(seed))
        valid = out > 0
        cols, rows = np.flatnonzero(valid.any(0)), np.flatnonzero(valid.any(1))
        left, right = cols[0], 200 - 1 - cols[-1]
        top, bottom = rows[0], 100 - 1 - rows[-1]
        assert 4 <= left <= 24 and right <= 6 and top <= 3 and bottom <= 3
        assert np.all(out[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] == 1.5)  # a clean rectangle inside
        lefts.add(int(left))
    assert len(lefts) > 10  # the width varies
    assert np.all(depth == 1.5)  # the input is not changed in place
    s = ToySource()[1]
    out = Augment(photometric=False, border_prob=1.0).random_map(s, np.random.default_rng(0))
    assert np.all(out["depth_raw"][:, 0] == 0) and not np.array_equal(out["depth_raw"], s["depth_raw"])
    for k in ("rgb_ref", "depth_gt", "mask", "K_ref"):
        assert np.array_equal(out[k], s[k])
    with pytest.raises(ValueError, match="border_prob"):
        Augment(border_prob=1.5)


def test_invalid_border_puts_its_wide_band_on_the_right_when_asked():
    """border_right_prob: the wide band on the right side in that share of the draws (a Kinect's), the same
    bands mirrored; at 0 the draws are those of the left-only border, number for number."""
    depth = np.full((100, 200), 1.5, np.float32)
    sides = []
    for seed in range(200):
        out = invalid_border(depth, np.random.default_rng(seed), right_prob=0.5)
        cols = np.flatnonzero((out > 0).any(0))
        left, right = cols[0], 200 - 1 - cols[-1]
        assert (4 <= left <= 24 and right <= 6) or (4 <= right <= 24 and left <= 6)
        sides.append(right > left)
        mirrored = invalid_border(depth, np.random.default_rng(seed), right_prob=1.0)
        assert 4 <= 200 - 1 - np.flatnonzero((mirrored > 0).any(0))[-1] <= 24
        assert np.array_equal(
            invalid_border(depth, np.random.default_rng(seed), 0.0),
            invalid_border(depth, np.random.default_rng(seed)),
        )
    assert 0.35 < np.mean(sides) < 0.65
    with pytest.raises(ValueError, match="border_right_prob"):
        Augment(border_prob=0.5, border_right_prob=-0.1)


def test_flip_keeps_correspondences():
    """A reference pixel with known depth maps to the mirrored source pixel after the flip."""
    s = ToySource()[3]
    f = flip_sample(s)

    u, v, z = 2.0, 1.0, 0.7
    us, vs = _project(s, u, v, z)
    uf, vf = _project(f, W - 1 - u, v, z)
    np.testing.assert_allclose([uf, vf], [W - 1 - us, vs], atol=1e-5)
    np.testing.assert_array_equal(f["depth_gt"], s["depth_gt"][:, ::-1])
    np.testing.assert_array_equal(f["rgb_src"][0], s["rgb_src"][0][:, ::-1])


def test_pipeline_pickles():
    ds = make_dataset(ToySource(), batch_size=2, seed=0, augment=True)
    assert _same(next(iter(pickle.loads(pickle.dumps(ds)))), next(iter(ds)))


def test_bad_arguments():
    with pytest.raises(ValueError, match="batch_size"):
        make_dataset(ToySource(), batch_size=0, seed=0)
    with pytest.raises(ValueError, match="no samples"):
        make_dataset(ToySource(0), batch_size=1, seed=0)


def test_process_shards_are_disjoint_and_equal(monkeypatch):
    from tdc_jax.data import pipeline

    shards = []
    for index in range(3):
        monkeypatch.setattr(pipeline, "process_shard", lambda _, i=index: (i, 3))
        ds = make_dataset(ToySource(10), batch_size=1, seed=0, num_epochs=1, drop_remainder=False)
        shards.append({str(b["sample_id"][0]) for b in ds})
    assert [len(s) for s in shards] == [3, 3, 3]  # equal: every process runs the same number of steps
    assert set.union(*shards) == {f"s{i}" for i in range(9)} and sum(map(len, shards)) == 9


# Every augmentation of the v2 recipe (configs/pretrained.py), for the determinism and pickling checks.
V2_AUGMENT = dict(
    augment=True,
    flip_prob=0.5,
    border_prob=0.5,
    rgb_augment=True,
    depth_dropout_prob=0.5,
    depth_scale_range=(0.8, 1.25),
    depth_range=(0.25, 2.0),
)


def test_v2_augmentations_resume_exactly_and_pickle():
    """Drawn from the per-sample seed: a restored iterator and a pickled pipeline give the same batches."""
    it = iter(make_dataset(ToySource(10), batch_size=3, seed=7, **V2_AUGMENT))
    _take(it, 2)
    state = it.get_state()
    expected = _take(it, 4)
    it2 = iter(make_dataset(ToySource(10), batch_size=3, seed=7, **V2_AUGMENT))
    it2.set_state(state)
    assert all(_same(a, b) for a, b in zip(expected, _take(it2, 4), strict=True))
    ds = make_dataset(ToySource(), batch_size=2, seed=0, **V2_AUGMENT)
    assert _same(next(iter(pickle.loads(pickle.dumps(ds)))), next(iter(ds)))


def test_rgb_augment_recolours_every_view_alike_and_drops_cells_of_the_reference():
    """Hue rotation and greying keep each pixel's mean over R, G, B and are the same in every view (a source
    equal to the reference stays equal to it but in the reference's dropped cells); values stay in [0, 1];
    the same seed gives the same sample; depth and geometry are untouched; off by default."""
    s = ToySource()[0]
    rgb = (0.5 + 0.15 * (s["rgb_ref"] - 0.5)).astype(np.float32)  # pale: no channel is clipped
    s = {**s, "rgb_ref": rgb, "rgb_src": rgb[None].copy()}
    aug = Augment(photometric=False, rgb_augment=True)
    recoloured = dropped = 0
    for seed in range(40):
        out = aug.random_map(s, np.random.default_rng(seed))
        assert _same(out, aug.random_map(s, np.random.default_rng(seed)))
        for k in ("rgb_ref", "rgb_src"):
            assert out[k].dtype == np.float32 and out[k].min() >= 0 and out[k].max() <= 1
        for k in ("depth_raw", "depth_gt", "mask", "K_ref", "K_src", "T_src_ref"):
            assert np.array_equal(out[k], s[k])
        src = out["rgb_src"][0]
        np.testing.assert_allclose(src.mean(-1), rgb.mean(-1), atol=1e-5)
        kept = np.all(out["rgb_ref"] == src, axis=-1)
        assert kept.mean() > 0.5
        recoloured += not np.array_equal(src, rgb)
        dropped += not kept.all()
    assert 5 <= recoloured <= 30 and 2 <= dropped <= 20  # probabilities 1 - 0.7 x 0.8 and 0.2 x (cells)
    rotation = hue_rotation(2.0)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotation @ np.ones(3), np.ones(3), atol=1e-12)
    assert not Augment(photometric=False).changes_samples  # the defaults leave samples alone
    from tdc_jax.train.config import DataConfig

    c = DataConfig()
    assert (c.rgb_augment, c.depth_dropout_prob, c.depth_scale_range) == (False, 0.0, None)


def test_depth_dropout_zeroes_blocks_of_raw_depth_only():
    s = ToySource()[1]
    out = Augment(photometric=False, depth_dropout_prob=1.0).random_map(
        {**s, "depth_raw": np.ones((48, 64), np.float32)}, np.random.default_rng(3)
    )
    holes = out["depth_raw"] == 0
    assert 0 < holes.mean() < 0.3 and set(np.unique(out["depth_raw"])) == {0.0, 1.0}
    # Blocks: a hole's right or left neighbour is a hole too (cells are at least 48 / 16 = 3 px wide).
    assert np.all((np.roll(holes, 1, 1) | np.roll(holes, -1, 1))[holes])
    for k in ("rgb_ref", "depth_gt", "mask", "T_src_ref"):
        assert np.array_equal(out[k], s[k])


def test_depth_scale_keeps_the_plane_sweep_geometry():
    """Scaled about the camera, a reference pixel at the scaled depth projects to the same source pixel;
    raw and ground-truth depth are scaled, raw depth that leaves the plane range is zeroed, the factor stays
    in the range."""
    s = ToySource()[3]
    scaled = scale_depth(s, 1.2, (0.25, 0.6))

    np.testing.assert_allclose(_project(scaled, 2.0, 1.0, 1.2 * 0.7), _project(s, 2.0, 1.0, 0.7), atol=1e-5)
    assert not np.allclose(_project(s, 2.0, 1.0, 1.2 * 0.7), _project(s, 2.0, 1.0, 0.7), atol=1e-3)
    np.testing.assert_allclose(scaled["depth_gt"], 1.2 * s["depth_gt"], rtol=1e-6)
    assert scaled["depth_raw"].dtype == np.float32 and not scaled["depth_raw"].any()  # 1.2 x 0.53 > 0.6
    np.testing.assert_allclose(scale_depth(s, 1.1, (0.25, 2.0))["depth_raw"], 1.1 * s["depth_raw"], rtol=1e-6)
    aug = Augment(photometric=False, depth_scale_range=(0.8, 1.25), depth_range=(0.1, 5.0))
    ratios = [aug.random_map(s, np.random.default_rng(i))["depth_gt"] / s["depth_gt"] for i in range(20)]
    assert all(np.ptp(r) < 1e-5 and 0.8 <= r.mean() <= 1.25 for r in ratios)
    assert np.ptp([r.mean() for r in ratios]) > 0.2
    with pytest.raises(ValueError, match="needs depth_range"):
        Augment(depth_scale_range=(0.8, 1.25))
