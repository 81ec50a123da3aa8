"""`inference.Network`: the forward pass through a program exported into the user cache gives the jitted
forward's maps; a later process (here: the in-process memo cleared) loads its compiled executable instead
of tracing or compiling, with no module built, and other weights of the same shapes run through the same
files; a damaged file, or an executable that does not run, is made again; anything the program depends
on changes its key."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from tdc_jax import inference
from tdc_jax.configs.smoke import get_config
from tdc_jax.inference import Network, forward_maps, set_weights, weights_of
from tdc_jax.model import TDCNet, example_batch

KEYS = ("depth", "depth_single", "depth_multi", "conf_multi", "mask_prob", "mask_input")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(inference, "_PROGRAMS", {})  # a fresh process's memo
    return tmp_path / "programs"


def _model(seed: int) -> TDCNet:
    model = TDCNet(get_config().model, rngs=nnx.Rngs(seed))
    model.eval()
    return model


def _assert_same(a, b) -> None:
    for k in KEYS:
        np.testing.assert_allclose(np.asarray(a[k], np.float32), np.asarray(b[k], np.float32), atol=1e-5)


def test_network_gives_the_jitted_forwards_maps_and_reuses_its_program_from_disk(cache, monkeypatch):
    model = _model(0)
    batch = {k: np.asarray(v) for k, v in example_batch(1, 1, model.config.image_size).items()}
    _assert_same(Network.of(model)(batch), forward_maps(model, batch))
    assert len(list(cache.glob("*.jax"))) == 1 and len(list(cache.glob("*.xla"))) == 1

    other = _model(1)  # other weights, the same shapes: a later process with no module built
    monkeypatch.setattr(inference, "_PROGRAMS", {})
    network = Network(other.config, weights_of(other))
    want = forward_maps(other, batch)

    def no_compile(*args, **kwargs):
        raise AssertionError("compiled although the executable was on disk")

    with monkeypatch.context() as m:
        m.setattr(Network, "_compile", no_compile)
        got = network(batch)
    assert network.model is None, "the module was built although the program was on disk"
    _assert_same(got, want)
    assert len(list(cache.glob("*.jax"))) == 1
    assert not np.allclose(np.asarray(got["depth"]), np.asarray(forward_maps(model, batch)["depth"]))


def test_a_damaged_program_is_traced_again_and_replaced(cache, monkeypatch):
    model = _model(0)
    batch = {k: np.asarray(v) for k, v in example_batch(1, 1, model.config.image_size).items()}
    Network.of(model)(batch)
    (path,) = cache.glob("*.jax")
    path.write_bytes(path.read_bytes()[:100])
    path.with_suffix(".xla").unlink()  # else the executable serves, and the program is not read
    monkeypatch.setattr(inference, "_PROGRAMS", {})
    _assert_same(Network(model.config, weights_of(model))(batch), forward_maps(model, batch))
    jax.export.deserialize(bytearray(path.read_bytes()))  # whole again


def test_a_damaged_or_unrunnable_executable_is_compiled_again_and_replaced(cache, monkeypatch):
    model = _model(0)
    batch = {k: np.asarray(v) for k, v in example_batch(1, 1, model.config.image_size).items()}
    want = forward_maps(model, batch)
    network = Network.of(model)
    network(batch)
    (path,) = cache.glob("*.xla")
    key = path.stem
    path.write_bytes(path.read_bytes()[:1000])
    monkeypatch.setattr(inference, "_PROGRAMS", {})
    assert inference._load_executable(key) is None
    _assert_same(network(batch), want)
    assert inference._load_executable(key) is not None  # whole again

    def unrunnable(*args):  # as an executable made for another machine's processor would fail
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function fusion not found")

    monkeypatch.setattr(inference, "_PROGRAMS", {})
    with monkeypatch.context() as m:
        m.setattr(inference, "_load_executable", lambda key: unrunnable)
        _assert_same(network(batch), want)


def test_the_program_key_follows_everything_the_program_depends_on(monkeypatch):
    model = _model(0)
    network = Network.of(model)
    batch = {k: np.asarray(v) for k, v in example_batch(1, 1, model.config.image_size).items()}
    key = network.program_key(batch, "maps")
    assert network.program_key(dict(batch), "maps") == key
    assert network.program_key(batch, "predicted_mask") != key
    assert network.program_key({**batch, "rgb_src": np.concatenate([batch["rgb_src"]] * 2, 1)}, "maps") != key
    other = dataclasses.replace(model.config, num_planes=model.config.num_planes + 1)
    assert Network(other, network.weights).program_key(batch, "maps") != key
    weights = {**network.weights, "extra": np.zeros(3, np.float32)}
    assert Network(model.config, weights).program_key(batch, "maps") != key
    monkeypatch.setattr(inference, "_host_digest", lambda: "another processor")
    assert network.program_key(batch, "maps") != key


def test_set_weights_refuses_weights_that_do_not_fit_before_changing_anything():
    model, weights = _model(0), weights_of(_model(1))
    before = weights_of(model)
    key = next(iter(weights))
    with pytest.raises(ValueError, match="missing"):
        set_weights(model, {k: v for k, v in weights.items() if k != key})
    with pytest.raises(ValueError, match=f"{key} has shape"):
        set_weights(model, {**weights, key: np.zeros((1, 2, 3), np.float32)})
    for k, v in weights_of(model).items():
        np.testing.assert_array_equal(v, before[k])
    set_weights(model, weights)
    for k, v in weights_of(model).items():
        np.testing.assert_array_equal(v, weights[k])


def test_the_mask_head_alone_gives_the_full_passes_mask(cache):
    model = _model(0)
    batch = {k: np.asarray(v) for k, v in example_batch(1, 1, model.config.image_size).items()}
    want = forward_maps(model, batch)["mask_prob"]
    np.testing.assert_allclose(np.asarray(Network.of(model).mask_prob(batch)), np.asarray(want), atol=1e-5)
