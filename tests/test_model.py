"""TDCNet: shapes, dtypes and invariants for every ablation switch, the injection ablation's independence
of the single-view branch, the mask head (predicted-mask input, paper network without it, FLOP share),
gradients reach every parameter, a jitted donated train step overfits a fixed batch, configs round-trip.

Compiles are the cost here: each model configuration is compiled once per module (fixtures) and one
compiled value-and-grad serves both the output checks and the gradient checks.
"""

import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from tdc_jax.losses import LossWeights, depth_completion_loss
from tdc_jax.model import ModelConfig, TDCNet, example_batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments.grid import amplitude, flat_scene, spectral_peak  # noqa: E402

TINY = ModelConfig.preset("tiny")
(W, H), D = TINY.image_size, TINY.num_planes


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


# The switch combinations; bfloat16 and remat ride along on two of them (saving compiles). The gradient
# (3x a forward compile) is taken for "both off" here and for "both on" through the train step.
VARIANTS = {
    "injection+refinement": dict(injection=True, refinement=True),
    "injection-only": dict(injection=True, refinement=False),
    "unet-no-injection-refinement-bf16": dict(
        injection=False, cost_regularizer="unet", refinement=True, dtype="bfloat16"
    ),
    "plain-remat": dict(injection=False, refinement=False, remat=True),
}


def holier(batch: dict) -> dict:
    """The batch with other raw depth: every other row of the raw depth becomes a hole."""
    raw = batch["depth_raw"].copy()
    raw[:, ::2] = 0.0
    return {**batch, "depth_raw": raw}


@pytest.fixture(scope="module")
def trained():
    """30 steps of a jitted, donated train step on one fixed batch (injection + refinement on)."""
    cfg = TINY.replace(**VARIANTS["injection+refinement"])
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
    """Outputs, params and gradients of the both-switches-off variant (with remat), and its outputs on a
    batch with other raw depth (the same compiled program)."""
    cfg = TINY.replace(**VARIANTS["plain-remat"])
    graphdef, params, state = split(TDCNet(cfg, rngs=nnx.Rngs(0)))
    f = loss_and_grads_fn(graphdef)
    batch = example_batch(2, 1, (W, H), seed=5)
    (_, out), grads = f(params, state, batch)
    (_, out_holier), _ = f(params, state, holier(batch))
    return cfg, jax.device_get(out), params, grads, jax.device_get(out_holier)


@pytest.fixture(scope="module", params=list(VARIANTS), ids=list(VARIANTS))
def variant(request):
    """(config, outputs, outputs on `holier` raw depth or None) of one switch combination on a 2-sample
    batch (train mode)."""
    cfg = TINY.replace(**VARIANTS[request.param])
    # Reuse the compiles the gradient tests need anyway (looked up lazily, so -k selects cheaply).
    if request.param == "injection+refinement":
        return cfg, request.getfixturevalue("trained")["outputs"], None
    if request.param == "plain-remat":
        cfg, out, _, _, out_holier = request.getfixturevalue("plain")
        return cfg, out, out_holier
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    forward = nnx.jit(lambda m, b: m(b))
    batch = example_batch(2, 1, (W, H), seed=5)
    return cfg, jax.device_get(forward(net, batch)), jax.device_get(forward(net, holier(batch)))


def test_outputs_shapes_dtypes_and_invariants(variant):
    cfg, out, _ = variant
    b = 2
    for key in ("depth", "depth_single", "depth_multi", "conf_single", "conf_multi", "mask_logits"):
        assert out[key].shape == (b, H, W), key
    for key in ("prob_single", "prob_multi"):
        assert out[key].shape == (b, D, H, W), key
    # The given mask is what the single-view branch was fed.
    np.testing.assert_array_equal(out["mask_input"], example_batch(2, 1, (W, H), seed=5)["mask"])
    for key, val in out.items():
        if key == "mask_input":
            continue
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


@pytest.mark.parametrize("variant", [n for n in VARIANTS if n != "injection+refinement"], indirect=True)
def test_multi_view_depth_depends_on_the_single_view_branch_only_with_injection(variant):
    cfg, out, out_holier = variant
    # Other raw depth always moves the single-view depth ...
    assert not np.array_equal(out["depth_single"], out_holier["depth_single"])
    if cfg.injection:
        assert not np.array_equal(out["depth_multi"], out_holier["depth_multi"])
    else:  # ... but reaches the multi-view depth only through the injected probability volume.
        np.testing.assert_array_equal(out["depth_multi"], out_holier["depth_multi"])


def _dead(flat_values) -> list[str]:
    return [
        "/".join(map(str, path))
        for path, g in flat_values.items()
        if not (np.isfinite(np.asarray(g, np.float32)).all() and np.any(np.asarray(g) != 0))
    ]


def test_every_parameter_gets_a_gradient_all_switches_off(plain):
    _, _, params, grads, _ = plain
    flat_p = {path: v[...] for path, v in nnx.to_flat_state(params)}
    flat_g = {path: v[...] for path, v in nnx.to_flat_state(grads)}
    assert flat_p.keys() == flat_g.keys()
    assert not _dead(flat_g), f"parameters without a (finite, non-zero) gradient: {_dead(flat_g)}"
    # The switches change the structure: no fusion weights, no encoders (the plain regulariser).
    names = {"/".join(map(str, path[:2])) for path in flat_p}
    assert not any(n.startswith("fusion") for n in names) and not any(n.startswith("cost/enc") for n in names)
    assert any(n.startswith("mask_head") for n in names)  # the mask head's loss term reaches it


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
    assert any(n.startswith("mask_head") for n in names)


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
    # 128x96 as well: traced only (shapes), no compile.
    big = ModelConfig.preset("small", image_size=(128, 96))
    shapes = nnx.eval_shape(lambda: TDCNet(big, rngs=nnx.Rngs(0))(example_batch(1, 1, (128, 96))))
    assert shapes["depth"].shape == shapes["mask_logits"].shape == (1, 96, 128)


def _param_count(net: TDCNet) -> int:
    return sum(int(np.prod(v[...].shape)) for _, v in nnx.to_flat_state(nnx.state(net, nnx.Param)))


def test_without_mask_head_the_network_is_the_papers():
    with_head = TDCNet(TINY, rngs=nnx.Rngs(0))
    without = TDCNet(TINY.replace(mask_head=False), rngs=nnx.Rngs(0))
    assert without.mask_head is None
    assert _param_count(without) == _param_count(with_head) - _param_count(with_head.mask_head) > 0
    # The head is built last: every other parameter starts from the same values.
    shared = {p: v[...] for p, v in nnx.to_flat_state(nnx.state(without, nnx.Param))}
    for path, v in nnx.to_flat_state(nnx.state(with_head, nnx.Param)):
        if path[0] != "mask_head":
            np.testing.assert_array_equal(v[...], shared[path])
    # ... and needs the mask.
    batch = example_batch(1, 1, (W, H))
    with pytest.raises(ValueError, match="no mask head"):
        without(batch, predicted_mask=True)
    del batch["mask"]
    with pytest.raises(ValueError, match='no "mask"'):
        without(batch)


def test_predicted_mask_is_fed_without_a_given_one():
    net = TDCNet(TINY, rngs=nnx.Rngs(0))
    net.eval()
    batch = example_batch(1, 1, (W, H), seed=2)
    given = jax.device_get(nnx.jit(lambda m, b: m(b, predicted_mask=True))(net, batch))
    np.testing.assert_array_equal(given["mask_input"], given["mask_logits"] > 0)  # sigmoid(l) > 0.5
    assert given["mask_input"].dtype == bool
    del batch["mask"]
    absent = jax.device_get(nnx.jit(lambda m, b: m(b))(net, batch))
    for key in ("mask_input", "mask_logits", "depth_single", "depth"):
        np.testing.assert_array_equal(absent[key], given[key], err_msg=key)


def test_mask_head_is_a_small_part_of_the_forward_flops():
    """Measured on `small` at 128x96: the head adds 0.7% with its 1/4-resolution path alone, 5.4% with the
    full-resolution RGB path (`mask_rgb`; on `tiny`, whose other modules are tiny, 32%)."""
    from tdc_jax.model.flops import forward_gflop

    small = ModelConfig.preset("small", image_size=(128, 96))
    without = forward_gflop(small.replace(mask_head=False), compiled=False)
    coarse = forward_gflop(small.replace(mask_rgb=False), compiled=False)
    with_rgb = forward_gflop(small, compiled=False)
    assert 0 < coarse / without - 1 <= 0.01 and 0 < with_rgb / without - 1 <= 0.06, (
        coarse,
        with_rgb,
        without,
    )


def test_config_presets_validation_and_json_round_trip():
    paper = ModelConfig.preset("paper")
    assert (paper.num_planes, paper.depth_min, paper.depth_max, paper.image_size) == (
        45,
        0.3,
        1.5,
        (320, 240),
    )
    assert paper.feat_channels == 32 and paper.injection and paper.refinement and paper.mask_head
    # DFNet's widths: 64 channels, 4 dense levels, 5 layers of growth 12.
    assert (paper.sv_width, paper.sv_levels, paper.sv_dense_layers, paper.sv_growth) == (64, 4, 5, 12)
    assert all(ModelConfig.preset(n).mask_head for n in ("paper", "small", "tiny"))
    small = ModelConfig.preset("small", injection=False)
    assert not small.injection and small.image_size == (64, 48)
    back = ModelConfig.from_dict(json.loads(json.dumps(small.to_dict())))
    assert back == small and hash(back) == hash(small)
    # The cost regulariser follows injection unless set; injection=False alone is the paper's ablation.
    assert paper.resolved_cost_regularizer == "unet"
    assert paper.replace(injection=False).resolved_cost_regularizer == "plain"
    assert paper.replace(injection=False, cost_regularizer="unet").resolved_cost_regularizer == "unet"
    with pytest.raises(ValueError, match="injection=True needs"):
        ModelConfig.preset("small", cost_regularizer="plain")
    with pytest.raises(ValueError, match="cost_regularizer"):
        ModelConfig.preset("small", injection=False, cost_regularizer="resnet")
    with pytest.raises(ValueError, match="unknown ModelConfig preset"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.preset("small", planes=3)
    with pytest.raises(ValueError, match="image_size"):
        ModelConfig.preset("paper", image_size=(320, -240))
    assert ModelConfig.preset("paper", image_size=(160, 120)).image_size == (160, 120)  # padded inside
    with pytest.raises(ValueError, match="dtype"):
        ModelConfig.preset("small", dtype="float16")
    with pytest.raises(ValueError, match="depth range"):
        ModelConfig.preset("small", depth_min=2.0)


def test_a_size_off_the_downsampling_grid_is_padded_bottom_right_and_cropped_back():
    # 30x22 is not a multiple of tiny's downsampling (4): the network pads to 32x24 at the bottom and
    # right, where the intrinsics stay valid, and crops every output back.
    w, h = W - 2, H - 2
    net = TDCNet(TINY.replace(image_size=(w, h)), rngs=nnx.Rngs(0))
    net.eval()
    forward = nnx.jit(lambda m, b: m(b))
    batch = example_batch(1, 1, (w, h), seed=3)
    out = jax.device_get(forward(net, batch))
    for key in ("depth", "depth_single", "depth_multi", "conf_multi", "mask_logits", "mask_input"):
        assert out[key].shape == (1, h, w), key
    np.testing.assert_allclose(out["prob_multi"].sum(axis=1), 1.0, atol=1e-5)
    assert all(np.isfinite(v).all() for v in out.values())

    def pad(x, hw_axis, mode):
        widths = [(0, 0)] * x.ndim
        widths[hw_axis], widths[hw_axis + 1] = (0, H - h), (0, W - w)
        return np.pad(x, widths, mode=mode)

    padded = {
        **batch,
        "rgb_ref": pad(batch["rgb_ref"], 1, "edge"),
        "rgb_src": pad(batch["rgb_src"], 2, "edge"),
        "depth_raw": pad(batch["depth_raw"], 1, "constant"),
        "mask": pad(batch["mask"], 1, "constant"),
    }
    by_hand = jax.device_get(forward(net, padded))
    for key, val in out.items():
        np.testing.assert_allclose(val, by_hand[key][..., :h, :w], atol=1e-5, err_msg=key)
    # The padding changes what the border pixels see, so the outputs are not those of a crop of the
    # 32x24 input: the test above pins where the padding goes, not that it is invisible.


def test_missing_batch_keys_are_named():
    net = TDCNet(TINY, rngs=nnx.Rngs(0))
    batch = example_batch(1, 1, (W, H))
    del batch["K_src"]
    with pytest.raises(ValueError, match="K_src"):
        net(batch)


def test_the_fused_depth_alone_is_the_fused_depth_among_all_outputs():
    # XLA's CPU YNN fusions computed the paper network's `depth` 0.5 m off when it was the only output
    # (tdc_jax/_xla_flags.py turns them off); with them on, this failed on the AMD machine.
    cfg = ModelConfig.preset("paper")
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    net.eval()
    graphdef, state = nnx.split(net)
    batch = example_batch(1, 1, cfg.image_size, seed=1)
    everything = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b))(state, batch)
    depth_alone = jax.jit(lambda s, b: nnx.merge(graphdef, s)(b)["depth"])(state, batch)
    np.testing.assert_allclose(np.asarray(depth_alone), np.asarray(everything["depth"]), atol=1e-4)


def test_ynn_fusions_are_turned_off_unless_asked_or_already_named(monkeypatch):
    from tdc_jax import _xla_flags

    flag = f"{_xla_flags.YNN_FLAG}="
    assert flag in os.environ["XLA_FLAGS"].split()  # by `import tdc_jax`, before any backend started
    monkeypatch.setitem(sys.modules, "jax._src.xla_bridge", None)  # as if no backend had started yet
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert _xla_flags.turn_off_ynn_fusions()
    assert os.environ["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {flag}"
    monkeypatch.setenv("XLA_FLAGS", f"{_xla_flags.YNN_FLAG}=reduce")  # the user's own choice stays
    assert not _xla_flags.turn_off_ynn_fusions() and os.environ["XLA_FLAGS"].endswith("=reduce")
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("TDC_JAX_XLA_YNN_FUSIONS", "1")
    assert not _xla_flags.turn_off_ynn_fusions() and os.environ["XLA_FLAGS"] == ""
    monkeypatch.delenv("TDC_JAX_XLA_YNN_FUSIONS")
    monkeypatch.undo()  # the real bridge, whose CPU backend this test process has started: too late
    monkeypatch.setenv("XLA_FLAGS", "")
    jax.devices()
    with pytest.warns(UserWarning, match="imported after JAX started its backends"):
        assert not _xla_flags.turn_off_ynn_fusions()


def test_grid_measures_find_a_planted_grid():
    """A 2 mm checkerboard along x and a 1 mm cosine of period 8 along y over 1 mm of noise: the amplitudes
    come back at their periods, and the peaks stand out there and nowhere else."""
    y, x = np.mgrid[:48, :64]
    noise = np.random.default_rng(0).normal(0, 0.001, x.shape)
    m = 0.8 + noise + 0.002 * np.cos(np.pi * x) + 0.001 * np.cos(2 * np.pi * y / 8)
    assert amplitude(m, 2) == pytest.approx(0.002, rel=0.05)
    assert amplitude(m, 8) == pytest.approx(0.001, rel=0.05)
    assert amplitude(m, 4) < 2e-4
    assert spectral_peak(m, 2) > 100 and spectral_peak(m, 8) > 10 and spectral_peak(m, 4) < 4


@pytest.mark.parametrize("upsampling", ["icnr", "resize", "subpixel"])
def test_untrained_maps_have_no_grid_at_the_upsampling_periods(upsampling):
    """The sub-pixel upsamplings' periods at full resolution: 2 and 4 px (the single-view DUC levels) and
    8 px (the cost volume's 1/8 -> 1/4 step, then x4). Measured at seeds 0-2 (`tiny` at 64x48): plain
    sub-pixel init peaks at 18-280x there; ICNR and resize-then-conv stay under 2.6x (`small` at 128x96:
    the same, 11-400x against <= 2.4x). The test checks both sides."""
    from tdc_jax.inference import forward_maps

    cfg = ModelConfig.preset("tiny", image_size=(64, 48), upsampling=upsampling)
    maps = forward_maps(TDCNet(cfg, rngs=nnx.Rngs(0)), flat_scene(64, 48))
    peaks = {
        (k, p): spectral_peak(np.asarray(maps[k][0]), p)
        for k in ("depth_single", "depth_multi")
        for p in (2, 4, 8)
    }
    if upsampling == "subpixel":
        assert max(peaks.values()) > 10, peaks  # the artefact the other two remove
    else:
        assert max(peaks.values()) < 4, peaks


def test_fill_holes_gives_each_hole_a_nearest_valid_depth():
    """Against scipy's distance transform (`baselines.nearest_fill`): valid pixels kept, every hole (0 or
    outside the plane range) filled, from a valid pixel at most 1 px farther than the nearest (ties and
    jump flooding's rare misses pick another one); no valid pixel leaves the image all 0."""
    from scipy import ndimage

    from tdc_jax.model.holes import fill_holes

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.5, (2, 60, 80)).astype(np.float32)  # distinct values: a depth names its pixel
    depth[
        ndimage.binary_dilation(rng.random(depth.shape) < 0.003, iterations=6)
        | (rng.random(depth.shape) < 0.3)
    ] = 0
    depth[0, :, :15] = 0.0  # a sensor's invalid band
    depth[0, 5, 40] = 3.0  # out of the plane range: a hole too
    depth[1] = 0.0  # nothing valid at all
    filled = np.asarray(jax.jit(lambda d: fill_holes(d, 0.25, 2.0))(depth))
    valid = (depth >= 0.25) & (depth <= 2.0)
    np.testing.assert_array_equal(filled[valid], depth[valid])
    assert not filled[1].any()
    dist, _ = ndimage.distance_transform_edt(~valid[0], return_indices=True)
    ys, xs = np.nonzero(~valid[0])
    ty, tx = np.nonzero(valid[0])
    source = {float(d): (y, x) for d, y, x in zip(depth[0][valid[0]], ty, tx, strict=True)}
    picked = np.array([source[float(filled[0, y, x])] for y, x in zip(ys, xs, strict=True)])
    taken = np.hypot(picked[:, 0] - ys, picked[:, 1] - xs)
    assert np.all(taken <= dist[ys, xs] + 1.0) and np.mean(taken > dist[ys, xs] + 1e-4) < 0.001
    assert filled[0, 5, 40] != 3.0 and filled[0, :, :15].all()


def test_filled_input_holes_reach_the_single_view_branch_and_not_the_mask_head():
    """With fill_input_holes the single-view depth is what it is on the raw depth filled beforehand (the
    given mask fed), while the mask head still sees the holes; the weight shapes are today's, and a
    config saved before the field loads with it off."""
    from tdc_jax.model.holes import fill_holes

    cfg = TINY.replace(fill_input_holes=True)
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    net.eval()
    forward = nnx.jit(lambda m, b: m(b))
    batch = example_batch(2, 1, (W, H), seed=5)
    prefilled = {
        **batch,
        "depth_raw": np.asarray(fill_holes(batch["depth_raw"], cfg.depth_min, cfg.depth_max)),
    }
    assert (prefilled["depth_raw"] > 0).all() and not (batch["depth_raw"] > 0).all()
    out, out_prefilled = (jax.device_get(forward(net, b)) for b in (batch, prefilled))
    np.testing.assert_allclose(out["depth_single"], out_prefilled["depth_single"], atol=1e-6)
    assert np.abs(out["mask_logits"] - out_prefilled["mask_logits"]).max() > 1e-3
    plain = TDCNet(TINY, rngs=nnx.Rngs(0))
    plain.eval()
    assert np.abs(jax.device_get(forward(plain, batch))["depth_single"] - out["depth_single"]).max() > 1e-3
    shapes = jax.tree.map(np.shape, nnx.state(net, nnx.Param))
    assert shapes == jax.tree.map(np.shape, nnx.state(plain, nnx.Param))  # init_from old weights works
    old = {k: v for k, v in cfg.to_dict().items() if k != "fill_input_holes"}
    assert ModelConfig.from_dict(old) == TINY


def test_the_input_depth_prior_makes_the_single_view_depth_its_input_where_the_network_adds_nothing():
    """With input_depth_prior and the logits layer zeroed, the single-view depth is the filled input depth
    (a Gaussian log-prior one plane spacing wide, whose soft-argmin is its centre): within 1 mm where the
    depth is 3 spacings inside the plane range (the Gaussian's tail is cut at the range's ends). Without
    the prior the same zeroed network gives every pixel the planes' mean. No new weights."""
    from tdc_jax.model.holes import fill_holes
    from tdc_jax.model.single_view import depth_prior_logits

    # 32 planes (3.9 cm apart, as the presets' 45 over 0.25-2 m): most of the batch is 3 spacings inside.
    cfg = TINY.replace(fill_input_holes=True, input_depth_prior=True, num_planes=32)
    batch = example_batch(2, 1, (W, H), seed=5)
    forward = nnx.jit(lambda m, b: m(b))
    depths = {}
    for prior in (True, False):
        net = TDCNet(cfg.replace(input_depth_prior=prior), rngs=nnx.Rngs(0))
        net.eval()
        net.single_view.logits.kernel[...] = jnp.zeros_like(net.single_view.logits.kernel[...])
        net.single_view.logits.bias[...] = jnp.zeros_like(net.single_view.logits.bias[...])
        depths[prior] = np.asarray(forward(net, batch)["depth_single"])
    filled = np.asarray(fill_holes(batch["depth_raw"], cfg.depth_min, cfg.depth_max))
    spacing = (cfg.depth_max - cfg.depth_min) / (cfg.num_planes - 1)
    inside = (filled > cfg.depth_min + 3 * spacing) & (filled < cfg.depth_max - 3 * spacing)
    assert inside.mean() > 0.5
    np.testing.assert_allclose(depths[True][inside], filled[inside], atol=1e-3)
    np.testing.assert_allclose(depths[False], (cfg.depth_min + cfg.depth_max) / 2, atol=1e-5)
    # At a hole (no fill) the prior is flat; the weight shapes are the plain network's.
    hole = depth_prior_logits(jnp.zeros((1, 1, 1)), cfg.depth_min, cfg.depth_max, cfg.num_planes)
    assert np.all(np.asarray(hole) == 0)
    plain = TDCNet(cfg.replace(input_depth_prior=False), rngs=nnx.Rngs(0))
    shapes = jax.tree.map(np.shape, nnx.state(TDCNet(cfg, rngs=nnx.Rngs(0)), nnx.Param))
    assert shapes == jax.tree.map(np.shape, nnx.state(plain, nnx.Param))
    old = {k: v for k, v in cfg.to_dict().items() if k != "input_depth_prior"}
    assert ModelConfig.from_dict(old) == cfg.replace(input_depth_prior=False)


def test_without_depth_cues_the_mask_head_reads_the_image_alone():
    """mask_depth_cues=False: the mask logits do not change when the raw depth does (its holes included),
    while the default head's do; TINY is a mask_rgb preset, so both resolutions' paths are checked."""
    batch = example_batch(2, 1, (W, H), seed=3)
    other = dict(batch, depth_raw=jnp.where(jnp.arange(W) % 3 == 0, 0.0, batch["depth_raw"] * 1.3))
    assert TINY.mask_rgb
    for cues in (True, False):
        net = TDCNet(TINY.replace(mask_depth_cues=cues), rngs=nnx.Rngs(0))
        net.eval()
        a, b = (np.asarray(nnx.jit(lambda m, x: m.predict_mask(x))(net, x)) for x in (batch, other))
        assert np.isfinite(a).all()
        assert np.array_equal(a, b) != cues
    old = {k: v for k, v in TINY.to_dict().items() if k != "mask_depth_cues"}
    assert ModelConfig.from_dict(old) == TINY
