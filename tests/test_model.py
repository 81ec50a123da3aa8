"""TDCNet: shapes, dtypes and invariants for every ablation switch, gradients reach every parameter,
a jitted donated train step overfits a fixed batch, configs round-trip.

Compiles are the cost here: each model configuration is compiled once per module (fixtures) and one
compiled value-and-grad serves both the output checks and the gradient checks.
"""

import json

import jax
import numpy as np
import optax
import pytest
from flax import nnx

from tdc_jax.losses import LossWeights, depth_completion_loss
from tdc_jax.model import ModelConfig, TDCNet, example_batch

W, H, D = 32, 24, 8
# The small preset's structure, shrunk further so each compile takes seconds.
TINY = dict(
    image_size=(W, H),
    num_planes=D,
    sv_width=8,
    sv_levels=2,
    sv_dense_layers=2,
    sv_growth=4,
    feat_widths=(8, 8, 16, 16),
    feat_blocks=(1, 1, 1, 1),
    feat_channels=8,
    spp_pools=(4, 2),
    cost_widths=(4, 8, 8),
    fusion_width=8,
)


def split(net: TDCNet):
    """The model as (graphdef, params, state): params = nnx.Param, state = everything else (BatchNorm)."""
    return nnx.split(net, nnx.Param, ...)


def loss_and_grads_fn(graphdef):
    """Jitted (params, state, batch) -> ((loss, outputs), grads), the model in whatever mode it was split."""

    @jax.jit
    def f(params, state, batch):
        def loss_fn(p):
            model = nnx.merge(graphdef, p, state, copy=True)
            out = model(batch)
            return depth_completion_loss(out, batch, LossWeights())[0], out

        return jax.value_and_grad(loss_fn, has_aux=True)(params)

    return f


# All four switch combinations; bfloat16 and remat ride along on two of them (saving compiles). The
# gradient (3x a forward compile) is taken for "both off" here and for "both on" through the train step.
VARIANTS = {
    "injection+refinement": dict(injection=True, refinement=True),
    "injection-only": dict(injection=True, refinement=False),
    "refinement-only-bf16": dict(injection=False, refinement=True, dtype="bfloat16"),
    "plain-remat": dict(injection=False, refinement=False, remat=True),
}


@pytest.fixture(scope="module")
def trained():
    """30 steps of a jitted, donated train step on one fixed batch (injection + refinement on)."""
    cfg = ModelConfig(**TINY)
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    graphdef, params, state = split(net)
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)

    def train_step(params, state, opt_state, batch, rng):
        del rng  # no dropout in the net; kept for the (params, state, opt_state, batch, rng) signature

        def loss_fn(p):
            model = nnx.merge(graphdef, p, state, copy=True)
            out = model(batch)
            loss, _ = depth_completion_loss(out, batch, LossWeights())
            return loss, (out, nnx.state(model, nnx.Not(nnx.Param)))  # + updated BatchNorm statistics

        (loss, (out, new_state)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_state, opt_state, {"loss": loss, "outputs": out}

    step = jax.jit(train_step, donate_argnums=(0, 1, 2))
    batch = jax.device_put(example_batch(2, 1, (W, H), seed=5))
    rng = jax.random.key(0)
    initial = jax.device_get(params)  # host copy: the step donates (consumes) its inputs
    losses, first_outputs, after_first = [], None, None
    for i in range(30):
        params, state, opt_state, metrics = step(params, state, opt_state, batch, jax.random.fold_in(rng, i))
        losses.append(float(metrics["loss"]))
        if i == 0:
            first_outputs, after_first = jax.device_get(metrics["outputs"]), jax.device_get(params)
    return dict(
        cfg=cfg, losses=losses, outputs=first_outputs, initial=initial, after_first=after_first, state=state
    )


@pytest.fixture(scope="module")
def plain():
    """Outputs, params and gradients of the both-switches-off variant (with remat)."""
    cfg = ModelConfig(**TINY, **VARIANTS["plain-remat"])
    graphdef, params, state = split(TDCNet(cfg, rngs=nnx.Rngs(0)))
    (_, out), grads = loss_and_grads_fn(graphdef)(params, state, example_batch(2, 1, (W, H), seed=5))
    return cfg, jax.device_get(out), params, grads


@pytest.fixture(scope="module", params=list(VARIANTS), ids=list(VARIANTS))
def variant(request):
    """(config, outputs) of one switch combination on a 2-sample batch (train mode)."""
    cfg = ModelConfig(**TINY, **VARIANTS[request.param])
    # Reuse the compiles the gradient tests need anyway (looked up lazily, so -k selects cheaply).
    if request.param == "injection+refinement":
        return cfg, request.getfixturevalue("trained")["outputs"]
    if request.param == "plain-remat":
        return request.getfixturevalue("plain")[:2]
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    return cfg, jax.device_get(nnx.jit(lambda m, b: m(b))(net, example_batch(2, 1, (W, H), seed=5)))


def test_outputs_shapes_dtypes_and_invariants(variant):
    cfg, out = variant
    b = 2
    for key in ("depth", "depth_single", "depth_multi", "conf_single", "conf_multi"):
        assert out[key].shape == (b, H, W), key
    for key in ("prob_single", "prob_multi"):
        assert out[key].shape == (b, D, H, W), key
    for key, val in out.items():
        assert val.dtype == np.float32, key  # float32 outputs also under bfloat16 compute
        assert np.isfinite(val).all(), key
    for key in ("prob_single", "prob_multi"):
        np.testing.assert_allclose(out[key].sum(axis=1), 1.0, atol=1e-5)
        assert (out[key] >= 0).all()
    np.testing.assert_allclose(out["conf_single"] + out["conf_multi"], 1.0, atol=1e-5)
    lo = np.minimum(out["depth_single"], out["depth_multi"]) - 1e-5
    hi = np.maximum(out["depth_single"], out["depth_multi"]) + 1e-5
    assert ((out["depth"] >= lo) & (out["depth"] <= hi)).all()
    for key in ("depth", "depth_single", "depth_multi"):
        assert (out[key] >= cfg.depth_min - 1e-5).all() and (out[key] <= cfg.depth_max + 1e-5).all()
    if not cfg.refinement:
        np.testing.assert_array_equal(out["depth"], out["depth_multi"])
        assert (out["conf_multi"] == 1).all()
    else:
        assert not np.allclose(out["depth"], out["depth_multi"])  # the fusion really mixes the two


def _dead(flat_values) -> list[str]:
    return [
        "/".join(map(str, path))
        for path, g in flat_values.items()
        if not (np.isfinite(np.asarray(g, np.float32)).all() and np.any(np.asarray(g) != 0))
    ]


def test_every_parameter_gets_a_gradient_all_switches_off(plain):
    _, _, params, grads = plain
    flat_p = {path: v[...] for path, v in nnx.to_flat_state(params)}
    flat_g = {path: v[...] for path, v in nnx.to_flat_state(grads)}
    assert flat_p.keys() == flat_g.keys()
    assert not _dead(flat_g), f"parameters without a (finite, non-zero) gradient: {_dead(flat_g)}"
    # The switches change the structure: no fusion weights, no injection encoders.
    names = {"/".join(map(str, path[:2])) for path in flat_p}
    assert not any(n.startswith("fusion") for n in names) and not any(n.startswith("cost/enc") for n in names)


def test_every_parameter_gets_a_gradient_all_switches_on(trained):
    # Adam's first update is -lr * g / (|g| + eps): a parameter moves iff its gradient is non-zero.
    before = {path: np.asarray(v[...]) for path, v in nnx.to_flat_state(trained["initial"])}
    after = {path: np.asarray(v[...]) for path, v in nnx.to_flat_state(trained["after_first"])}
    assert before.keys() == after.keys()
    moved = {p: after[p] - before[p] for p in before}
    assert not _dead(moved), f"parameters without a gradient: {_dead(moved)}"
    assert all(v.dtype == np.float32 for v in after.values())
    names = {"/".join(map(str, path[:2])) for path in after}
    assert any(n.startswith("fusion") for n in names) and any(n.startswith("cost/enc") for n in names)


def test_jitted_donated_train_step_overfits_a_fixed_batch(trained):
    losses = trained["losses"]
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0], losses
    # BatchNorm running statistics were updated through the pure step.
    means = [np.asarray(v[...]) for path, v in nnx.to_flat_state(trained["state"]) if path[-1] == "mean"]
    assert means and any(np.any(m != 0) for m in means)


def test_small_preset_two_views_eval_mode():
    """The small preset runs at 64x48 with V = 2 source views, in eval mode (BatchNorm running averages)."""
    cfg = ModelConfig.preset("small", num_source_views=2)
    assert cfg.image_size == (64, 48)
    net = TDCNet(cfg, rngs=nnx.Rngs(1))
    net.eval()
    batch = example_batch(1, 2, (64, 48), seed=3)
    out = jax.device_get(nnx.jit(lambda m, b: m(b))(net, batch))
    assert out["depth"].shape == (1, 48, 64)
    assert out["prob_multi"].shape == (1, cfg.num_planes, 48, 64)
    assert all(np.isfinite(v).all() for v in out.values())
    np.testing.assert_allclose(out["prob_multi"].sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(out["conf_single"] + out["conf_multi"], 1.0, atol=1e-5)


def test_config_presets_validation_and_json_round_trip():
    paper = ModelConfig.preset("paper")
    assert (paper.num_planes, paper.depth_min, paper.depth_max, paper.image_size) == (
        45,
        0.3,
        1.5,
        (320, 240),
    )
    assert paper.feat_channels == 32 and paper.injection and paper.refinement
    small = ModelConfig.preset("small", injection=False)
    assert not small.injection and small.image_size == (64, 48)
    back = ModelConfig.from_dict(json.loads(json.dumps(small.to_dict())))
    assert back == small and hash(back) == hash(small)
    with pytest.raises(ValueError, match="unknown ModelConfig preset"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.preset("small", planes=3)
    with pytest.raises(ValueError, match="image_size"):
        ModelConfig.preset("paper", image_size=(321, 240))
    with pytest.raises(ValueError, match="dtype"):
        ModelConfig.preset("small", dtype="float16")
    with pytest.raises(ValueError, match="depth range"):
        ModelConfig.preset("small", depth_min=2.0)


def test_missing_batch_keys_are_named():
    net = TDCNet(ModelConfig(**TINY), rngs=nnx.Rngs(0))
    batch = example_batch(1, 1, (W, H))
    del batch["K_src"]
    with pytest.raises(ValueError, match="K_src"):
        net(batch)
