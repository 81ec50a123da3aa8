"""A PyTorch twin of `tdc_jax.model.TDCNet`, for benchmarking only (torch is in the `bench` extra).

    twin = from_flax(flax_net)          # same structure, parameters and BatchNorm running statistics
    outputs = twin(torch_batch(batch))  # batch: the network's input dict (channels-last numpy arrays)

The twin is what a PyTorch user would write for the same network: NCHW / NCDHW layouts, native
`conv3d` (PyTorch has no slow CPU conv3d to fold around), `grid_sample` for the plane sweep, and
torch.autocast for bfloat16 (float32 parameters, bfloat16 convolutions; softmax, soft-argmin and the
variance cost stay float32, as on the JAX side). It reproduces every numerical choice of the Flax
network, so `check_twin` can require equal outputs before any speed is reported:
- XLA "SAME" padding, which is asymmetric for stride-2 convs on even sizes (computed per input size),
  and the symmetric padding of the strided convs that use it;
- the sub-pixel (DUC) channel order of `layers.pixel_shuffle`, which differs from torch's pixel_shuffle;
- repeated 2x bilinear upsampling (not one 4x step), SAME average pooling without the padded cells;
- the plane sweep of `geometry.plane_sweep`: pixel centres at integer coordinates, points behind the
  source camera sampled far outside the image, zeros outside.
Flax's BatchNorm momentum 0.9 is torch's momentum 0.1. Only the given-mask path is ported (the
benchmark batches carry a mask); the mask head still runs, as its logits enter the loss.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from flax import nnx
from torch import nn

from experiments.bench.common import calibrated_model
from tdc_jax.geometry import _MIN_Z, _OUTSIDE_UV  # the sweep's behind-camera rule, exactly as there
from tdc_jax.losses import LossWeights
from tdc_jax.model.config import ModelConfig
from tdc_jax.model.features import RGB_MEAN, RGB_STD
from tdc_jax.model.layers import same_padding
from tdc_jax.model.mask_head import DEPTH_CUES, FULL_RES_WIDTH
from tdc_jax.model.network import FEATURE_SCALE
from tdc_jax.model.single_view import BOTTLENECK

# Flax leaf name -> torch parameter / buffer name (the module path is the same on both sides).
_LEAF_NAMES = {
    "kernel": "weight",
    "bias": "bias",
    "scale": "weight",
    "mean": "running_mean",
    "var": "running_var",
}


class Conv(nn.Module):
    """Twin of `layers.Conv2D` / `layers.Conv3D`: weight (O, I, k, k[, k]).

    padding: "same" (XLA SAME from the input size: (0, 1) for a stride-2 3x3 on an even size) or
    "symmetric" (dilation * (k - 1) / 2 on both sides, torch's own padding).
    """

    def __init__(self, cin, cout, k, stride=1, *, ndim=2, dilation=1, padding="same", bias=False):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(cout, cin, *([k] * ndim)))
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None
        self.k, self.stride, self.dilation, self.padding, self.ndim = k, stride, dilation, padding, ndim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv = F.conv2d if self.ndim == 2 else F.conv3d
        reach = self.dilation * (self.k - 1)
        if self.padding == "symmetric":
            pads = [(reach // 2, reach // 2)] * self.ndim
        else:
            pads = [same_padding(n, reach + 1, self.stride)[1] for n in x.shape[2:]]
        if all(lo == hi for lo, hi in pads):  # torch's own padding: no extra copy of the input
            return conv(x, self.weight, self.bias, self.stride, [lo for lo, _ in pads], self.dilation)
        x = F.pad(x, [p for pair in reversed(pads) for p in pair])  # F.pad lists the last axis first
        return conv(x, self.weight, self.bias, self.stride, 0, self.dilation)


class ConvBN(nn.Module):
    """Twin of `layers.ConvBN`: conv (no bias) -> BatchNorm -> optional ReLU."""

    def __init__(self, cin, cout, k=3, stride=1, *, ndim=2, dilation=1, padding="same", relu=True):
        super().__init__()
        self.conv = Conv(cin, cout, k, stride, ndim=ndim, dilation=dilation, padding=padding)
        self.bn = (nn.BatchNorm2d if ndim == 2 else nn.BatchNorm3d)(cout, eps=1e-5, momentum=0.1)
        self.relu = relu

    def forward(self, x):
        y = self.bn(self.conv(x))
        return F.relu(y) if self.relu else y


class Seq(nn.Module):
    """Twin of `nnx.Sequential` (its layers sit under `.layers`, so the parameter paths match)."""

    def __init__(self, *layers):
        super().__init__()
        self.layers = nn.ModuleList(layers)

    def forward(self, x):
        for layer in self.layers:
            x = layer(x)
        return x


def pixel_shuffle(x: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """`layers.pixel_shuffle` in channels-first layout: (B, f**k * C, n1..nk) -> (B, C, f*n1 .. f*nk).

    The Flax channel index is (i1, .., ik, c) with c fastest; torch's pixel_shuffle puts c slowest.
    """
    k = x.ndim - 2
    b, c, *sp = x.shape
    cout = c // factor**k
    y = x.reshape(b, *([factor] * k), cout, *sp)
    perm = [0, k + 1]
    for i in range(k):
        perm += [k + 2 + i, 1 + i]
    return y.permute(*perm).reshape(b, cout, *[n * factor for n in sp])


class SubPixelUp(nn.Module):
    """Twin of `layers.SubPixelUp`: conv to 2**k x channels and shuffle ("icnr", "subpixel": the same layers,
    initialised otherwise), or a half-pixel (bi/tri)linear 2x resize and a conv ("resize"); crop, BN, ReLU."""

    def __init__(self, cin, cout, *, ndim=2, mode="icnr"):
        super().__init__()
        self.resize = mode == "resize"
        self.conv = Conv(cin, cout * (1 if self.resize else 2**ndim), 3, ndim=ndim)
        self.bn = (nn.BatchNorm2d if ndim == 2 else nn.BatchNorm3d)(cout, eps=1e-5, momentum=0.1)

    def forward(self, x, out_shape):
        if self.resize:
            linear = "bilinear" if x.ndim == 4 else "trilinear"
            y = self.conv(F.interpolate(x, scale_factor=2, mode=linear, align_corners=False))
        else:
            y = pixel_shuffle(self.conv(x), 2)
        y = y[(slice(None), slice(None), *[slice(0, n) for n in out_shape])]
        return F.relu(self.bn(y))


def upsample_bilinear(x: torch.Tensor, factor: int) -> torch.Tensor:
    """`layers.upsample_bilinear` over the last two axes: repeated half-pixel 2x steps, edges clamped."""
    while factor > 1:
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        factor //= 2
    return x


def avg_pool_same(x: torch.Tensor, p: int) -> torch.Tensor:
    """`nnx.avg_pool(window p, stride p, padding="SAME", count_include_pad=False)` on (B, C, H, W)."""
    pads = [same_padding(n, p, p)[1] for n in x.shape[2:]]
    if all(lo == hi == 0 for lo, hi in pads):
        return F.avg_pool2d(x, p, p)
    flat = [v for pair in reversed(pads) for v in pair]
    ones = torch.ones((1, 1, *x.shape[2:]), dtype=x.dtype)
    return F.avg_pool2d(F.pad(x, flat), p, p) / F.avg_pool2d(F.pad(ones, flat), p, p)


def normalize_depth(depth: torch.Tensor, d_min: float, d_max: float) -> torch.Tensor:
    """`single_view.normalize_depth` as (B, 1, H, W): plane range -> [0, 1], holes -> -1."""
    return torch.where(depth > 0, (depth - d_min) / (d_max - d_min), -1.0)[:, None]


class DenseBlock(nn.Module):
    def __init__(self, cin, layers, growth):
        super().__init__()
        self.layers = nn.ModuleList(
            Seq(ConvBN(cin + i * growth, BOTTLENECK * growth, 1), ConvBN(BOTTLENECK * growth, growth, 3))
            for i in range(layers)
        )

    def forward(self, x):
        seen = [x]
        for layer in self.layers:
            y = layer(torch.cat(seen, 1) if len(seen) > 1 else x)
            seen.append(y)
        return y


class DenseStage(nn.Module):
    def __init__(self, cin, width, layers, growth, out, upsampling="icnr"):
        super().__init__()
        self.conv_in = ConvBN(cin, width, 3)
        self.dense = DenseBlock(width + 1, layers, growth)
        self.upsamples = out == "up"
        if self.upsamples:
            self.conv_out = SubPixelUp(growth, width, mode=upsampling)
        else:
            self.conv_out = ConvBN(growth, width, 3, 2 if out == "down" else 1, padding="symmetric")

    def forward(self, x, depth):
        y = self.conv_in(x)
        y = self.dense(torch.cat([y, depth.to(y.dtype)], 1))
        if self.upsamples:
            return self.conv_out(y, (2 * y.shape[2], 2 * y.shape[3]))
        return self.conv_out(y)


class SingleViewUNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, n, k, levels = cfg.sv_width, cfg.sv_dense_layers, cfg.sv_growth, cfg.sv_levels
        self.cfg = cfg
        self.first = ConvBN(5, c, 3, 2, padding="symmetric")
        self.skips = nn.ModuleList(DenseStage(c, c, n, k, "same") for _ in range(levels - 1))
        self.downs = nn.ModuleList(DenseStage(c, c, n, k, "down") for _ in range(levels - 1))
        self.bottom = DenseStage(c, c, n, k, "same")
        self.ups = nn.ModuleList(
            DenseStage(c if i == 0 else 2 * c, c, n, k, "up", cfg.upsampling) for i in range(levels)
        )
        self.head = ConvBN(c, c, 3)
        self.logits = Conv(c, cfg.num_planes, 3, bias=True)

    def forward(self, rgb, depth_raw, mask):
        cfg, levels = self.cfg, self.cfg.sv_levels
        depth_n = normalize_depth(depth_raw, cfg.depth_min, cfg.depth_max)
        x = self.first(torch.cat([rgb, depth_n, mask[:, None].float()], 1))
        pyramid = [depth_n[:, :, :: 2**lv, :: 2**lv] for lv in range(levels + 1)]
        skips = []
        for lv in range(1, levels):
            skips.append(self.skips[lv - 1](x, pyramid[lv]))
            x = self.downs[lv - 1](x, pyramid[lv])
        x = self.bottom(x, pyramid[levels])
        for i, lv in enumerate(range(levels, 0, -1)):
            if i > 0:
                x = torch.cat([x, skips[lv - 1]], 1)
            x = self.ups[i](x, pyramid[lv])
        return self.logits(self.head(x)).float()  # (B, D, H, W)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride, dilation):
        super().__init__()
        self.conv1 = ConvBN(cin, cout, 3, stride, dilation=dilation, padding="symmetric")
        self.conv2 = ConvBN(cout, cout, 3, 1, dilation=dilation, relu=False)
        self.proj = ConvBN(cin, cout, 1, stride, relu=False) if (cin != cout or stride != 1) else None

    def forward(self, x):
        return self.conv2(self.conv1(x)) + (x if self.proj is None else self.proj(x))


class SPPFeatures(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w0, w1, w2, w3 = cfg.feat_widths
        n0, n1, n2, n3 = cfg.feat_blocks
        self.pools = cfg.spp_pools
        self.register_buffer(
            "rgb_mean", torch.tensor(np.asarray(RGB_MEAN)).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("rgb_std", torch.tensor(np.asarray(RGB_STD)).view(1, 3, 1, 1), persistent=False)
        self.first = Seq(ConvBN(3, w0, 3, 2), ConvBN(w0, w0, 3), ConvBN(w0, w0, 3))

        def stage(cin, cout, n, stride, dilation):
            return nn.ModuleList(
                BasicBlock(cin if i == 0 else cout, cout, stride if i == 0 else 1, dilation) for i in range(n)
            )

        self.layer1 = stage(w0, w0, n0, 1, 1)
        self.layer2 = stage(w0, w1, n1, 2, 1)
        self.layer3 = stage(w1, w2, n2, 1, 1)
        self.layer4 = stage(w2, w3, n3, 1, 2)
        self.branches = nn.ModuleList(ConvBN(w3, cfg.feat_channels, 1) for _ in self.pools)
        self.fuse = ConvBN(w1 + w3 + cfg.feat_channels * len(self.pools), w3, 3)
        self.out = Conv(w3, cfg.feat_channels, 1)

    def forward(self, rgb):
        x = self.first((rgb - self.rgb_mean) / self.rgb_std)
        for block in (*self.layer1, *self.layer2):
            x = block(x)
        raw = x
        for block in (*self.layer3, *self.layer4):
            x = block(x)
        h, w = x.shape[2:]
        pyramid = []
        for pool, conv in zip(self.pools, self.branches, strict=True):
            p = min(pool, h, w)
            y = conv(avg_pool_same(x, p))
            pyramid.append(F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False).to(x.dtype))
        return self.out(self.fuse(torch.cat([raw, x, *pyramid], 1)))


def plane_sweep(src, K_ref, K_src, T_src_ref, depths, out_hw):
    """`geometry.plane_sweep` batched over N, through `grid_sample`.

    src (N, C, hs, ws), K_ref/K_src (N, 3, 3), T_src_ref (N, 4, 4), depths (D,) -> (N, C, D, h, w).
    """
    h, w = out_hw
    hs, ws = src.shape[2:]
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    fx, fy, cx, cy, skew = (K_ref[:, i, j, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2), (0, 1)))
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    rays = torch.stack([x, y, torch.ones_like(x)], -1)  # (N, h, w, 3)
    rotated = torch.einsum("nhwj,nij->nhwi", rays, T_src_ref[:, :3, :3])
    points = depths[None, :, None, None, None] * rotated[:, None] + T_src_ref[:, None, None, None, :3, 3]
    z = points[..., 2]
    in_front = z > _MIN_Z
    p = torch.einsum("ndhwj,nij->ndhwi", points, K_src)
    uv = p[..., :2] / torch.where(in_front, z, 1.0)[..., None]
    uv = torch.where(in_front[..., None], uv, _OUTSIDE_UV)
    # The same clip as geometry's sampler (far points sample zeros either way); then align_corners=True
    # maps pixel centre 0 to -1 and centre ws - 1 to +1, the integer-centre convention.
    gu = 2.0 * uv[..., 0].clamp(-2.0, ws + 1.0) / (ws - 1) - 1.0
    gv = 2.0 * uv[..., 1].clamp(-2.0, hs + 1.0) / (hs - 1) - 1.0
    grid = torch.stack([gu, gv], -1).reshape(src.shape[0], -1, w, 2)
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(src.shape[0], src.shape[1], len(depths), h, w)


class CostRegularizer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        widths, c0 = cfg.cost_widths, cfg.cost_widths[0]
        self.injection = cfg.injection

        def cbr(cin, cout, stride=1):
            return ConvBN(cin, cout, 3, stride, ndim=3)

        self.pre = Seq(cbr(cfg.feat_channels, c0), cbr(c0, c0))
        if cfg.resolved_cost_regularizer == "unet":
            extra = 1 if cfg.injection else 0
            self.enc = nn.ModuleList(
                Seq(cbr(widths[i] + extra, widths[i + 1], 2), cbr(widths[i + 1], widths[i + 1]))
                for i in range(len(widths) - 1)
            )
            self.dec = nn.ModuleList(
                SubPixelUp(widths[i + 1], widths[i], ndim=3, mode=cfg.upsampling)
                for i in reversed(range(len(widths) - 1))
            )
            self.plain = None
        else:
            self.enc = self.dec = None
            self.plain = Seq(*[cbr(c0, c0) for _ in range(3 * (len(widths) - 1))])
        self.prob = Conv(c0, 1, 3, ndim=3)

    def forward(self, cost, prob_single):
        """cost (B, C, D, h, w), prob_single (B, D, h, w) -> logits (B, D, h, w) float32."""
        x = self.pre(cost)
        if self.plain is not None:
            return self.prob(self.plain(x))[:, 0].float()
        p = prob_single[:, None].to(x.dtype) if self.injection else None
        skips = [x]
        for i, enc in enumerate(self.enc):
            if self.injection:
                p = p if i == 0 else F.max_pool3d(p, 2, 2, ceil_mode=True)  # SAME: odd sizes round up
                x = torch.cat([x, p.to(x.dtype)], 1)
            x = enc(x)
            skips.append(x)
        for dec, skip in zip(self.dec, reversed(skips[:-1]), strict=True):
            x = dec(x, skip.shape[2:]) + skip
        return self.prob(x)[:, 0].float()


class ConfidenceFusion(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.fusion_width
        self.net = Seq(ConvBN(cfg.feat_channels + cfg.num_planes, c, 3), ConvBN(c, c, 3))
        self.logits = Conv(c, 2, 3, bias=True)

    def forward(self, ref_feat, prob_multi):
        x = torch.cat([ref_feat, prob_multi.to(ref_feat.dtype)], 1)
        conf = torch.softmax(upsample_bilinear(self.logits(self.net(x)).float(), FEATURE_SCALE), 1)
        return conf[:, 0], conf[:, 1]


class MaskHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.feat_channels
        self.cfg = cfg
        self.net = Seq(ConvBN(c + DEPTH_CUES, c, 3), ConvBN(c, c, 3))
        if not cfg.mask_rgb:
            self.logits = Conv(c, 1, 1, bias=True)
            return
        w = FULL_RES_WIDTH
        self.coarse = ConvBN(c, w, 1)
        self.fine = Seq(ConvBN(3 + DEPTH_CUES, w, 3), ConvBN(w, w, 3))
        self.joint = ConvBN(2 * w, w, 3)
        self.logits = Conv(w, 1, 1, bias=True)

    def forward(self, ref_feat, depth_raw, rgb):
        s = FEATURE_SCALE
        valid_full = (depth_raw > 0).float()[:, None]
        depth_full = normalize_depth(depth_raw, self.cfg.depth_min, self.cfg.depth_max)
        valid, depth = F.avg_pool2d(valid_full, s), F.avg_pool2d(depth_full, s)
        x = torch.cat([ref_feat, valid.to(ref_feat.dtype), depth.to(ref_feat.dtype)], 1)
        if not self.cfg.mask_rgb:
            return upsample_bilinear(self.logits(self.net(x)).float(), s)[:, 0]
        coarse = upsample_bilinear(self.coarse(self.net(x)), s)
        fine = self.fine(torch.cat([rgb, valid_full, depth_full], 1).to(ref_feat.dtype))
        y = self.joint(torch.cat([coarse.to(ref_feat.dtype), fine], 1))
        return self.logits(y).float()[:, 0]


def variance_cost(ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
    """`geometry.variance_cost`: ref (B, C, h, w), warped (B, V, C, D, h, w) -> (B, C, D, h, w)."""
    n = warped.shape[1] + 1
    mean = (ref[:, :, None] + warped.sum(1)) / n
    return (ref.square()[:, :, None] + warped.square().sum(1)) / n - mean.square()


class TorchTDCNet(nn.Module):
    """`TDCNet` in PyTorch; `forward(batch)` takes the tensors of `torch_batch` and returns the float32
    outputs of `TDCNet.__call__` in its layouts (depth maps (B, H, W), probabilities (B, D, H, W))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        for field, default in (
            ("fill_input_holes", False),
            ("input_depth_prior", False),
            ("mask_depth_cues", True),
        ):
            if getattr(cfg, field) != default:
                why = "the twin compares another network"
                raise ValueError(f"TorchTDCNet: {field}={getattr(cfg, field)} is not ported ({why})")
        self.cfg = cfg
        self.single_view = SingleViewUNet(cfg)
        self.features = SPPFeatures(cfg)
        self.cost = CostRegularizer(cfg)
        self.fusion = ConfidenceFusion(cfg) if cfg.refinement else None
        self.mask_head = MaskHead(cfg) if cfg.mask_head else None
        self.register_buffer(
            "depths", torch.linspace(cfg.depth_min, cfg.depth_max, cfg.num_planes), persistent=False
        )

    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if "mask" not in batch:
            raise ValueError(
                "TorchTDCNet: the batch needs a 'mask' (the twin ports the given-mask path only)"
            )
        rgb_ref = batch["rgb_ref"].permute(0, 3, 1, 2)
        rgb_src = batch["rgb_src"].permute(0, 1, 4, 2, 3)  # (B, V, 3, H, W)
        b, v = rgb_src.shape[:2]
        depths = self.depths.to(torch.float32)
        feats = self.features(torch.cat([rgb_ref[:, None], rgb_src], 1).flatten(0, 1))
        feats = feats.reshape(b, v + 1, *feats.shape[1:])
        outputs = {}
        if self.mask_head is not None:
            outputs["mask_logits"] = self.mask_head(feats[:, 0], batch["depth_raw"], rgb_ref)
        logits_s = self.single_view(rgb_ref, batch["depth_raw"], batch["mask"])
        prob_single = torch.softmax(logits_s, 1)
        depth_single = (prob_single * depths[:, None, None]).sum(1)

        s = 1.0 / FEATURE_SCALE
        scale = torch.tensor([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
        hw = feats.shape[3:]
        with torch.autocast(
            "cpu", enabled=False
        ):  # float32 cameras, sweep and variance, as build_cost_volume
            K_ref = scale @ batch["K_ref"]
            K_src = scale @ batch["K_src"]
            ref = feats[:, 0].float()
            warped = plane_sweep(
                feats[:, 1:].float().flatten(0, 1),
                K_ref[:, None].expand(b, v, 3, 3).flatten(0, 1),
                K_src.flatten(0, 1),
                batch["T_src_ref"].flatten(0, 1),
                depths,
                hw,
            )
            cost = variance_cost(ref, warped.reshape(b, v, *warped.shape[1:]))
        p_small = F.avg_pool2d(prob_single, FEATURE_SCALE) if self.cfg.injection else None
        prob_multi_small = torch.softmax(self.cost(cost, p_small), 1)
        prob_multi = upsample_bilinear(prob_multi_small, FEATURE_SCALE)
        depth_multi = (prob_multi * depths[:, None, None]).sum(1)
        if self.fusion is not None:
            conf_multi, conf_single = self.fusion(feats[:, 0], prob_multi_small)
            depth = conf_multi * depth_multi + conf_single * depth_single
        else:
            conf_multi, conf_single = torch.ones_like(depth_multi), torch.zeros_like(depth_multi)
            depth = depth_multi
        return {
            **outputs,
            "depth": depth,
            "depth_single": depth_single,
            "depth_multi": depth_multi,
            "conf_single": conf_single,
            "conf_multi": conf_multi,
            "prob_single": prob_single,
            "prob_multi": prob_multi,
        }


def torch_batch(batch: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The network's numpy input dict as torch tensors (same layouts; float32, bool mask)."""
    out = {}
    for key, value in batch.items():
        t = torch.from_numpy(np.ascontiguousarray(value))
        out[key] = t if t.dtype == torch.bool else t.float()
    return out


def from_flax(model: nnx.Module) -> TorchTDCNet:
    """A twin of the Flax `TDCNet` `model` with its parameters and BatchNorm running statistics.

    Walks `nnx.state(model)`: every Param / BatchStat must land on a torch tensor of the same path and
    (transposed) shape, and every torch parameter / running statistic must be filled.
    """
    twin = TorchTDCNet(model.config)
    targets = {**dict(twin.named_parameters()), **dict(twin.named_buffers())}
    filled = set()
    for path, var in nnx.to_flat_state(nnx.state(model)):
        if not isinstance(var, nnx.Param | nnx.BatchStat):
            raise ValueError(f"from_flax: {'.'.join(map(str, path))} is a {type(var).__name__}, not ported")
        leaf = str(path[-1])
        name = ".".join([*map(str, path[:-1]), _LEAF_NAMES.get(leaf, leaf)])
        if name not in targets:
            raise ValueError(f"from_flax: Flax {'.'.join(map(str, path))} has no twin {name!r}")
        value = np.asarray(var.get_value(), np.float32)
        if leaf == "kernel":  # (k.., I, O) -> (O, I, k..)
            value = value.transpose(value.ndim - 1, value.ndim - 2, *range(value.ndim - 2))
        target = targets[name]
        if tuple(target.shape) != value.shape:
            raise ValueError(f"from_flax: {name}: Flax shape {value.shape}, twin {tuple(target.shape)}")
        with torch.no_grad():
            target.copy_(torch.tensor(value))
        filled.add(name)
    unfilled = sorted(n for n in targets if n not in filled and not n.endswith("num_batches_tracked"))
    unfilled = [n for n in unfilled if n not in ("depths", "features.rgb_mean", "features.rgb_std")]
    if unfilled:
        raise ValueError(f"from_flax: twin tensors without a Flax value: {unfilled[:5]} ...")
    return twin


def _depth_to_normals(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """`geometry.depth_to_normals` batched: depth (B, H, W), K (B, 3, 3) -> (B, H, W, 3)."""
    h, w = depth.shape[1:]
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    fx, fy, cx, cy, skew = (K[:, i, j, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2), (0, 1)))
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    points = torch.stack([x, y, torch.ones_like(x)], -1) * depth[..., None]
    du = F.pad(points[:, :, 2:] - points[:, :, :-2], (0, 0, 1, 1))
    dv = F.pad(points[:, 2:] - points[:, :-2], (0, 0, 0, 0, 1, 1))
    normal = torch.linalg.cross(dv, du)
    valid = depth > 0
    inner = (
        valid[:, 1:-1, 1:-1]
        & valid[:, 1:-1, 2:]
        & valid[:, 1:-1, :-2]
        & valid[:, 2:, 1:-1]
        & valid[:, :-2, 1:-1]
    )
    neighbours_valid = F.pad(inner, (1, 1, 1, 1))
    norm_sq = normal.square().sum(-1)
    ok = neighbours_valid & (norm_sq > 1e-20)
    inv_norm = torch.where(ok, torch.rsqrt(torch.where(ok, norm_sq, 1.0)), 0.0)
    return normal * inv_norm[..., None]


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.float()
    return (values * m).sum() / m.sum().clamp(min=1.0)


_WEIGHTS = LossWeights()


def depth_completion_loss(outputs, batch, weights: LossWeights = _WEIGHTS) -> torch.Tensor:
    """`tdc_jax.losses.depth_completion_loss` (total only): the paper's four terms + the mask term."""
    gt = batch["depth_gt"]
    m = batch["mask"] & (gt > 0)
    l1 = {
        k: _masked_mean((outputs[k].float() - gt).abs(), m) for k in ("depth", "depth_multi", "depth_single")
    }
    n_pred = _depth_to_normals(outputs["depth_single"].float(), batch["K_ref"])
    n_gt = _depth_to_normals(gt, batch["K_ref"])
    m_n = m & (n_gt.abs().sum(-1) > 0)
    normal = _masked_mean((n_pred - n_gt).abs().sum(-1), m_n)
    total = (
        weights.restored * l1["depth"]
        + weights.multi * l1["depth_multi"]
        + weights.single * l1["depth_single"]
        + weights.normal * normal
    )
    if "mask_logits" in outputs:
        logits, t, valid = outputs["mask_logits"].float(), batch["mask"].float(), gt > 0
        v = valid.float()
        bce = _masked_mean(F.softplus(logits) - t * logits, valid)
        p = torch.sigmoid(logits)
        dice = 1.0 - (2.0 * (p * t * v).sum() + 1.0) / (((p + t) * v).sum() + 1.0)
        total = total + weights.mask * (bce + dice)
    return total


def output_diffs(model: nnx.Module, batch: Mapping[str, np.ndarray]) -> dict[str, float]:
    """{"<output>_max_abs_diff": ...} between the eval-mode Flax `model` and its twin on `batch`, and
    "depth_noise_floor_m": the twin's depth with oneDNN convolutions against torch's native ones, the
    float32 rounding noise of the network itself (a faithful port cannot be expected to beat it)."""
    want = nnx.jit(lambda net, b: net(b))(model, batch)
    twin = from_flax(model).eval()
    tb = torch_batch(batch)
    with torch.inference_mode():
        got = twin(tb)
        with torch.backends.mkldnn.flags(enabled=False):
            native = twin(tb)["depth"]
    diffs = {
        f"{k}_max_abs_diff": float(np.max(np.abs(np.asarray(want[k], np.float32) - got[k].numpy())))
        for k in got
    }
    diffs["depth_noise_floor_m"] = float((got["depth"] - native).abs().max())
    return diffs


def check_twin(cfg: ModelConfig, seed: int = 0) -> dict[str, float]:
    """Max abs differences (eval mode, float32) between a calibrated Flax TDCNet of `cfg` and its twin,
    on batch `seed + 1` (batch 1, one source view); depths in metres."""
    from tdc_jax.model import example_batch

    if cfg.dtype != "float32":
        raise ValueError(f"check_twin: the equality check is in float32, got ModelConfig.dtype={cfg.dtype!r}")
    return output_diffs(calibrated_model(cfg, seed), example_batch(1, 1, cfg.image_size, seed=seed + 1))
