"""The PyTorch twin of TDCNet (experiments/torch_twin.py) computes what the Flax network computes.

Skipped without torch (it is only in the `bench` extra).
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # experiments/ is not installed
import jax  # noqa: E402
from flax import nnx  # noqa: E402

from experiments import torch_twin  # noqa: E402
from experiments.bench.common import calibrate_batch_stats  # noqa: E402
from tdc_jax.losses import depth_completion_loss  # noqa: E402
from tdc_jax.model import ModelConfig, TDCNet, example_batch  # noqa: E402
from tdc_jax.model import layers as flax_layers  # noqa: E402

# Metres: float32 rounding through two U-Nets and a softmax over the planes. Measured 2026-12-18 with the
# full-resolution mask path and ICNR: small's depth_single 1.004e-4 (the rest under 8.1e-5); the paper
# network's 1.4e-4 (README). A wrong port (a swapped channel order, a missing layer) is off by centimetres.
DEPTH_TOL_M = 2e-4


@pytest.mark.parametrize("preset, upsampling", [("tiny", "resize"), ("small", "resize"), ("tiny", "icnr")])
def test_twin_outputs_equal_flax_in_float32(preset, upsampling):
    diffs = torch_twin.check_twin(ModelConfig.preset(preset, upsampling=upsampling))
    assert diffs["depth_max_abs_diff"] <= DEPTH_TOL_M, diffs
    assert diffs["depth_multi_max_abs_diff"] <= DEPTH_TOL_M, diffs
    assert diffs["depth_single_max_abs_diff"] <= DEPTH_TOL_M, diffs
    assert diffs["mask_logits_max_abs_diff"] <= 1e-3, diffs


def test_twin_train_mode_loss_equals_flax_loss():
    # Train mode (batch statistics) on both sides, batch 2: the loss the benchmark's train steps minimise.
    cfg = ModelConfig.preset("tiny")
    model = TDCNet(cfg, rngs=nnx.Rngs(3))
    twin = torch_twin.from_flax(model).train()
    batch = example_batch(2, 1, cfg.image_size, seed=4)
    model.train()
    want, _ = depth_completion_loss(model(batch), batch)
    got = torch_twin.depth_completion_loss(twin(torch_twin.torch_batch(batch)), torch_twin.torch_batch(batch))
    assert abs(float(want) - got.item()) <= 1e-5 * abs(float(want))


def test_loaded_batch_statistics_change_the_twin():
    # The running statistics are carried: a twin with default statistics gives other depths.
    cfg = ModelConfig.preset("tiny")
    model = TDCNet(cfg, rngs=nnx.Rngs(0))
    calibrate_batch_stats(model, example_batch(2, 1, cfg.image_size, seed=0))
    batch = torch_twin.torch_batch(example_batch(1, 1, cfg.image_size, seed=1))
    twin = torch_twin.from_flax(model).eval()
    fresh = torch_twin.from_flax(model).eval()
    for m in fresh.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.reset_running_stats()
    with torch.inference_mode():
        assert float((twin(batch)["depth"] - fresh(batch)["depth"]).abs().max()) > 1e-3


@pytest.mark.parametrize("shape", [(1, 3, 5, 4 * 3), (2, 3, 4, 2, 8 * 2)])
def test_pixel_shuffle_matches_flax_channel_order(shape):
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)  # channels last, as Flax
    want = np.asarray(flax_layers.pixel_shuffle(jax.numpy.asarray(x), 2))
    got = torch_twin.pixel_shuffle(torch.from_numpy(np.moveaxis(x, -1, 1).copy()), 2).numpy()
    np.testing.assert_array_equal(np.moveaxis(got, 1, -1), want)


def test_from_flax_refuses_a_twin_of_another_shape():
    model = TDCNet(ModelConfig.preset("tiny"), rngs=nnx.Rngs(0))
    other = ModelConfig.preset("tiny", sv_width=12)
    with pytest.raises(ValueError, match="Flax shape"):
        model.config = other  # the twin is built from the config, the values from the state
        torch_twin.from_flax(model)


def test_twin_refuses_what_it_does_not_port():
    for field, value in (("fill_input_holes", True), ("input_depth_prior", True), ("mask_depth_cues", False)):
        with pytest.raises(ValueError, match=f"{field}={value} is not ported"):
            torch_twin.TorchTDCNet(ModelConfig.preset("tiny", **{field: value}))
