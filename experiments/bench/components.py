"""Where the train step's time goes: each part of TDCNet, forward and forward+backward, JAX against its
PyTorch twin (experiments/torch_twin.py), same weights, same inputs.

    python -m experiments.bench components --json experiments/results/components_paper_amd.json
    python -m experiments.bench components --preset small --batch 1 --repeats 3

Parts, in the order the network runs them: `features` (the SPP feature net on the reference and source
images), `mask_head`, `single_view` (the DFNet-layout U-Net), `sweep` (plane sweep + variance cost
volume, no parameters), `cost` (the 3D cost regularizer), `fusion` (confidence fusion). Each part gets
the inputs the network would feed it (made by running the parts before it once), in train mode (batch
statistics). Forward+backward is the gradient of sum(output * fixed random cotangent) with respect to the
part's parameters and its floating-point inputs: JAX `jax.jit(jax.value_and_grad(...))`, PyTorch eager
`.backward()`. Medians of --repeats calls after one warm-up (JAX's warm-up includes the compile).
Both libraries use 2 threads; they run one after the other in this process, part by part, so a load
change shows in both. Ratios: JAX / PyTorch (below 1: JAX is faster).

Takes here: about 3 min for `paper` at batch 4 on the 2-core AMD machine (2026-12-17); --quick: `tiny`,
batch 1, 1 repeat. Needs PyTorch: pip install -e '.[bench]'.
"""

from __future__ import annotations

import argparse
from functools import partial

import numpy as np

from experiments.bench.common import TORCH_THREADS, median_seconds

NEEDS = ("torch",)
QUICK = {"preset": "tiny", "batch": 1, "repeats": 1}
PARTS = ("features", "mask_head", "single_view", "sweep", "cost", "fusion")


def median_time(fn, repeats: int) -> float:
    """Median seconds of `fn()`, its result blocked on (JAX), over `repeats` calls after a warm-up."""
    import jax

    return median_seconds(lambda: jax.block_until_ready(fn()), repeats)


def jax_parts(net, batch) -> dict:
    """{part: (fn(*inputs) -> output, inputs)} for the Flax network, inputs computed as in TDCNet."""
    import jax.numpy as jnp

    from tdc_jax import geometry
    from tdc_jax.model.cost_volume import build_cost_volume
    from tdc_jax.model.layers import avg_pool_factor
    from tdc_jax.model.network import FEATURE_SCALE

    cfg = net.config
    rgb_ref, rgb_src = jnp.asarray(batch["rgb_ref"]), jnp.asarray(batch["rgb_src"])
    b, h, w, _ = rgb_ref.shape
    v = rgb_src.shape[1]
    images = jnp.concatenate([rgb_ref[:, None], rgb_src], 1).reshape(b * (v + 1), h, w, 3)
    depth_raw, mask = jnp.asarray(batch["depth_raw"]), jnp.asarray(batch["mask"])
    depths = geometry.depth_hypotheses(cfg.depth_min, cfg.depth_max, cfg.num_planes)
    s = 1.0 / FEATURE_SCALE
    K_ref = geometry.scale_intrinsics(jnp.asarray(batch["K_ref"]), s, s)
    K_src = geometry.scale_intrinsics(jnp.asarray(batch["K_src"]), s, s)
    T = jnp.asarray(batch["T_src_ref"])

    feats = net.features(images)
    feats = feats.reshape(b, v + 1, *feats.shape[1:])
    prob_single = jnp.moveaxis(jax_softmax(net.single_view(rgb_ref, depth_raw, mask)), -1, 1)
    cost = build_cost_volume(feats[:, 0], feats[:, 1:], K_ref, K_src, T, depths)
    p_small = avg_pool_factor(prob_single, FEATURE_SCALE, axes=(2, 3)) if cfg.injection else None
    prob_multi_small = jax_softmax(net.cost(cost, p_small), axis=1)
    parts = {
        "features": ("features", lambda m, x: m(x), (images,)),
        "single_view": ("single_view", lambda m, r, d: m(r, d, mask), (rgb_ref, depth_raw)),
        "sweep": (
            None,
            lambda r, src: build_cost_volume(r, src, K_ref, K_src, T, depths),
            (feats[:, 0], feats[:, 1:]),
        ),  # fmt: skip
        "cost": ("cost", lambda m, c, p: m(c, p), (cost, p_small)),
    }
    if net.mask_head is not None:
        head = lambda m, f: m(f, depth_raw, FEATURE_SCALE, rgb_ref)  # noqa: E731
        parts["mask_head"] = ("mask_head", head, (feats[:, 0],))
    if net.fusion is not None:
        parts["fusion"] = (
            "fusion",
            lambda m, f, p: m(f, p, FEATURE_SCALE)[0],
            (feats[:, 0], prob_multi_small),
        )
    return parts


def jax_softmax(x, axis=-1):
    import jax

    return jax.nn.softmax(x, axis=axis)


def jax_timings(net, parts: dict, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp
    from flax import nnx

    out = {}
    for name in PARTS:
        if name not in parts:
            continue
        attr, fn, inputs = parts[name]
        if attr is None:
            graphdef, params, rest = None, {}, {}
        else:
            graphdef, params, rest = nnx.split(getattr(net, attr), nnx.Param, ...)

        def apply(params, rest, xs, fn=fn, graphdef=graphdef):
            # The module is rebuilt from arguments inside the trace: its BatchNorm may update statistics.
            return fn(*xs) if graphdef is None else fn(nnx.merge(graphdef, params, rest, copy=True), *xs)

        xs = tuple(inputs)
        y = jax.jit(apply)(params, rest, xs)
        cot = jax.random.normal(jax.random.key(1), y.shape, jnp.float32)

        # The cotangent is an argument: captured by the closure, it would be a constant of the program,
        # which XLA spent 39 s constant-folding in SPP's gradient and then ran 1.3x slower.
        def loss(params, xs, rest, cot, apply=apply):
            return jnp.sum(apply(params, rest, xs).astype(jnp.float32) * cot)

        fwd = jax.jit(apply)
        grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
        out[name] = {
            "forward_s": median_time(partial(fwd, params, rest, xs), repeats),
            "forward_backward_s": median_time(partial(grad, params, xs, rest, cot), repeats),
            "cotangent": cot,
            "input_shapes": [list(x.shape) for x in xs if x is not None],
        }
    return out


def torch_timings(twin, batch, cotangents: dict, repeats: int) -> dict:
    import torch
    import torch.nn.functional as F

    from experiments import torch_twin as tt

    b = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
    b = {k: x if x.dtype == torch.bool else x.float() for k, x in b.items()}
    cfg = twin.cfg
    rgb_ref = b["rgb_ref"].permute(0, 3, 1, 2)
    rgb_src = b["rgb_src"].permute(0, 1, 4, 2, 3)
    bs, v = rgb_src.shape[:2]
    depths = twin.depths.float()
    s = 1.0 / tt.FEATURE_SCALE
    scale = torch.tensor([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
    K_ref, K_src = scale @ b["K_ref"], scale @ b["K_src"]

    def sweep(ref, src):
        hw = ref.shape[2:]
        warped = tt.plane_sweep(
            src.flatten(0, 1),
            K_ref[:, None].expand(bs, v, 3, 3).flatten(0, 1),
            K_src.flatten(0, 1),
            b["T_src_ref"].flatten(0, 1),
            depths,
            hw,
        )
        return tt.variance_cost(ref, warped.reshape(bs, v, *warped.shape[1:]))

    with torch.no_grad():
        images = torch.cat([rgb_ref[:, None], rgb_src], 1).flatten(0, 1)
        feats = twin.features(images)
        feats = feats.reshape(bs, v + 1, *feats.shape[1:])
        prob_single = torch.softmax(twin.single_view(rgb_ref, b["depth_raw"], b["mask"]), 1)
        cost = sweep(feats[:, 0], feats[:, 1:])
        p_small = F.avg_pool2d(prob_single, tt.FEATURE_SCALE) if cfg.injection else None
        prob_multi_small = torch.softmax(twin.cost(cost, p_small), 1)
    parts = {
        "features": (lambda x: twin.features(x), (images,)),
        "single_view": (lambda r, d: twin.single_view(r, d, b["mask"]), (rgb_ref, b["depth_raw"])),
        "sweep": (sweep, (feats[:, 0], feats[:, 1:])),
        "cost": (lambda c, p: twin.cost(c, p), (cost, p_small)),
        "mask_head": (lambda f: twin.mask_head(f, b["depth_raw"], rgb_ref), (feats[:, 0],)),
        "fusion": (lambda f, p: twin.fusion(f, p)[0], (feats[:, 0], prob_multi_small)),
    }
    twin.train()
    out = {}
    for name, cot in cotangents.items():
        fn, inputs = parts[name]
        xs = [None if x is None else x.detach().clone().contiguous() for x in inputs]
        cot_t = torch.from_numpy(np.array(cot))
        if name in ("features", "single_view"):  # JAX NHWC -> torch NCHW
            cot_t = cot_t.permute(0, 3, 1, 2)
        if name == "sweep":  # JAX (B, D, h, w, C) -> torch (B, C, D, h, w)
            cot_t = cot_t.permute(0, 4, 1, 2, 3)
        cot_t = cot_t.contiguous()

        def forward(fn=fn, xs=xs):
            with torch.no_grad():
                fn(*xs)

        def forward_backward(fn=fn, xs=xs, cot_t=cot_t):
            leaves = [x.requires_grad_(True) for x in xs if x is not None and x.is_floating_point()]
            (fn(*xs).float() * cot_t).sum().backward()
            for x in leaves:
                x.grad = None
            twin.zero_grad(set_to_none=True)

        out[name] = {
            "forward_s": median_time(forward, repeats),
            "forward_backward_s": median_time(forward_backward, repeats),
        }
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper", choices=["paper", "small", "tiny"])
    parser.add_argument("--batch", type=int, default=4, help="batch size (default 4, the train step's)")
    parser.add_argument("--repeats", type=int, default=3)


def run(args: argparse.Namespace) -> dict:
    import jax
    import torch
    from flax import nnx

    from experiments import torch_twin
    from tdc_jax.model import ModelConfig, TDCNet, example_batch

    torch.set_num_threads(TORCH_THREADS)
    jax.config.update("jax_enable_compilation_cache", False)
    cfg = ModelConfig.preset(args.preset)
    net = TDCNet(cfg, rngs=nnx.Rngs(0))
    twin = torch_twin.from_flax(net)
    net.train()
    batch = example_batch(args.batch, 1, cfg.image_size, seed=2)
    jax_res = jax_timings(net, jax_parts(net, batch), args.repeats)
    cotangents = {name: r.pop("cotangent") for name, r in jax_res.items()}
    torch_res = torch_timings(twin, batch, cotangents, args.repeats)
    rows = {}
    for name in jax_res:
        j, t = jax_res[name], torch_res[name]
        rows[name] = {
            "jax": j,
            "torch": t,
            "forward_ratio": j["forward_s"] / t["forward_s"],
            "forward_backward_ratio": j["forward_backward_s"] / t["forward_backward_s"],
        }
    totals = {
        side: {k: sum(r[side][k] for r in rows.values()) for k in ("forward_s", "forward_backward_s")}
        for side in ("jax", "torch")
    }
    result = {
        "preset": args.preset,
        "image_size": list(cfg.image_size),
        "num_planes": cfg.num_planes,
        "batch": args.batch,
        "repeats": args.repeats,
        "parts": rows,
        "sum_of_parts": totals,
    }
    print(
        f"{args.preset} {cfg.image_size[0]}x{cfg.image_size[1]}, {cfg.num_planes} planes, batch "
        f"{args.batch}; seconds, ratio = JAX / torch"
    )
    heads = ("JAX fwd", "torch", "ratio", "JAX f+b", "torch", "ratio")
    print(f"{'part':12s} " + " ".join(f"{h:>{6 if i % 3 == 2 else 9}s}" for i, h in enumerate(heads)))
    for name, r in [*rows.items(), ("sum", {**totals, "forward_ratio": None})]:
        j, t = r["jax"], r["torch"]
        cells = [j["forward_s"], t["forward_s"], j["forward_s"] / t["forward_s"]]
        cells += [j["forward_backward_s"], t["forward_backward_s"]]
        cells.append(j["forward_backward_s"] / t["forward_backward_s"])
        print(
            f"{name:12s} "
            + " ".join(f"{c:{6 if i % 3 == 2 else 9}.{2 if i % 3 == 2 else 3}f}" for i, c in enumerate(cells))
        )
    return result
