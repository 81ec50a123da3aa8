"""Model hyper-parameters: one frozen dataclass with named presets.

The paper fixes only the number of planes (N = 45). Everything else is taken from the designs it builds
on: TransCG's DFNet for the single-view U-Net (64 channels, 4 dense levels at 1/2 .. 1/16, dense blocks
of 5 bottleneck layers with growth 12), PSMNet's SPP feature extractor (32 channels at 1/4), MVSNet's 3D
U-Net widths (8-16-32-64) for the cost-volume encoder/decoder, and TransCG's 0.3-1.5 m working range.
"""

from __future__ import annotations

import dataclasses
from typing import Any

_DTYPES = ("float32", "bfloat16")
_CONV3D_IMPLS = ("auto", "folded", "native")
_COST_REGULARIZERS = ("unet", "plain")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the network's structure and numerics (JSON-able via `to_dict`).

    Attributes:
      image_size: (W, H) of the input images, any positive size; the network pads a size that is not
        a multiple of `downsampling` = 2**max(sv_levels, 2) (the single-view U-Net's depth, and the 1/4
        cost volume) at the bottom and right, and crops its outputs back.
      num_planes: number D of fronto-parallel depth hypotheses.
      depth_min, depth_max: metres, range of the planes in the reference camera.
      num_source_views: V, the number of source images the data provides; the network itself accepts any
        V >= 1 (the variance cost is view-count agnostic), so this is bookkeeping for data and checkpoints.
      injection: fuse the single-view probability volume into the cost-volume encoder/decoder; False =
        the multi-view depth does not depend on the single-view branch at all.
      cost_regularizer: the 3D network after the cost volume: "unet" (the multi-scale encoder/decoder) or
        "plain" (the same number of 3D conv layers at one scale). None (default) = "unet" with injection,
        "plain" without, so `injection=False` alone is the paper's "w/o injection" ablation ("replacing
        the depth injection module with additional 3D convolutions"); `injection=False,
        cost_regularizer="unet"` keeps the encoder/decoder and drops only the probability volume.
        Injection needs the U-Net. The value in effect is `resolved_cost_regularizer`.
      refinement: confidence fusion of the two depths; False = "w/o refinement" (depth = depth_multi).
      dtype: compute dtype ("float32" or "bfloat16"); parameters and softmax/soft-argmin stay float32.
      remat: rematerialise the heavy blocks in the backward pass, to save activation memory (on the
        CPU it saved none: XLA's buffers were the same at every point of the README's scaling grid).
      sv_width: channels of the single-view U-Net (DFNet's hidden channels); sv_levels: its dense levels,
        at 1/2 .. 1/2**sv_levels (a stride-2 first conv, then sv_levels - 1 stride-2 stages);
        sv_dense_layers / sv_growth: bottleneck layers and growth rate of each dense block.
      feat_widths: widths of PSMNet's four residual stages (the first two end at 1/4 resolution);
        feat_blocks: residual blocks per stage; feat_channels: output channels of the extractor;
        spp_pools: average-pool window sizes (at 1/4 resolution) of the pyramid branches.
      cost_widths: channels of the cost-volume encoder/decoder, one per scale (first = full cost scale).
      fusion_width: channels of the confidence CNN.
      conv3d_impl: "auto" (depth-folded 2D convs on CPU, native 3D conv elsewhere), "folded" or "native".
      mask_head: predict transparent-mask logits from the reference view (not in the paper), so the
        network can run without a given mask; False = the paper's network exactly.
      mask_rgb: the mask head also sees the full-resolution RGB and raw-depth cues (`model.mask_head`);
        every preset sets it, the default False keeps checkpoints made before it loadable.
      upsampling: the 2x upsampling of the single-view decoder (DFNet's DUC) and the cost-volume
        decoder (`layers.SubPixelUp`): "icnr" (sub-pixel conv, ICNR initialisation: no grid at
        initialisation, part of it regrows in training), "resize" (bilinear resize + conv: no grid after
        training either; every preset sets it) or "subpixel" (sub-pixel conv, plain initialisation: the
        grid artefact). The default "icnr" keeps checkpoints saved before the field loadable.
      fill_input_holes: the single-view branch sees the raw depth with its holes (0 or outside the plane
        range) filled from the nearest valid pixel (`model.holes`; DFNet's fix of its near bias, TransCG
        issue 4), in the forward pass, so training and inference fill alike; the mask head still sees the
        holes (its strongest cue). The branch has no separate validity channel (holes were its -1 depth
        value), so with the switch on it no longer sees where they were, only the transparent mask. The
        weight shapes do not change. The default False keeps checkpoints saved before the field loadable.
      input_depth_prior: the single-view plane logits are offset by the log of a Gaussian over the planes
        centred on the branch's input depth (filled with `fill_input_holes`), one plane spacing wide,
        none at its holes (`single_view.depth_prior_logits`): the branch starts out giving its input
        depth back and learns corrections to it, instead of a depth from its own reading of the image.
        No new weights; the default False keeps checkpoints saved before the field loadable.
      mask_depth_cues: the mask head sees the raw depth's cues (valid fraction, normalised depth) beside
        the image; False: the image alone (its shared features and, with `mask_rgb`, the RGB), as
        ClearGrasp's mask network. In our renders only glass and the opaque objects we make lossy lose
        depth, so the cues teach "a hole means glass", which marks a real frame's black, glossy and
        far things (issue 34). Other first-layer shapes; the default True keeps checkpoints loadable.
    """

    image_size: tuple[int, int] = (320, 240)
    num_planes: int = 45
    depth_min: float = 0.3
    depth_max: float = 1.5
    num_source_views: int = 1
    injection: bool = True
    cost_regularizer: str | None = None
    refinement: bool = True
    dtype: str = "float32"
    remat: bool = False
    sv_width: int = 64
    sv_levels: int = 4
    sv_dense_layers: int = 5
    sv_growth: int = 12
    feat_widths: tuple[int, int, int, int] = (32, 64, 128, 128)
    feat_blocks: tuple[int, int, int, int] = (3, 16, 3, 3)
    feat_channels: int = 32
    spp_pools: tuple[int, ...] = (32, 16, 8, 4)
    cost_widths: tuple[int, ...] = (8, 16, 32, 64)
    fusion_width: int = 32
    conv3d_impl: str = "auto"
    mask_head: bool = True
    mask_rgb: bool = False
    upsampling: str = "icnr"
    fill_input_holes: bool = False
    input_depth_prior: bool = False
    mask_depth_cues: bool = True

    def __post_init__(self) -> None:
        # JSON round trips give lists: store tuples so the config stays hashable (it is a jit static).
        for name in ("image_size", "feat_widths", "feat_blocks", "spp_pools", "cost_widths"):
            values = getattr(self, name)
            try:
                ints = tuple(int(v) for v in values)
            except (TypeError, ValueError):
                ints = None
            if ints is None or any(isinstance(v, bool) or v != i for v, i in zip(values, ints, strict=True)):
                raise ValueError(f"ModelConfig.{name}={values!r}: expected a tuple of integers")
            object.__setattr__(self, name, ints)
        if self.sv_levels < 1:
            raise ValueError(f"ModelConfig.sv_levels={self.sv_levels}: need at least 1")
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"ModelConfig.image_size={self.image_size}: expected (W, H), both positive")
        if self.num_planes < 2:
            raise ValueError(f"ModelConfig.num_planes={self.num_planes}: need at least 2 planes")
        if not 0 < self.depth_min < self.depth_max:
            raise ValueError(
                f"ModelConfig depth range ({self.depth_min}, {self.depth_max}): "
                "need 0 < depth_min < depth_max"
            )
        if self.num_source_views < 1:
            raise ValueError(f"ModelConfig.num_source_views={self.num_source_views}: need at least 1")
        if self.dtype not in _DTYPES:
            raise ValueError(f"ModelConfig.dtype={self.dtype!r}: expected one of {_DTYPES}")
        if self.conv3d_impl not in _CONV3D_IMPLS:
            raise ValueError(f"ModelConfig.conv3d_impl={self.conv3d_impl!r}: expected one of {_CONV3D_IMPLS}")
        if self.upsampling not in ("icnr", "resize", "subpixel"):
            raise ValueError(
                f"ModelConfig.upsampling={self.upsampling!r}: expected 'icnr', 'resize' or 'subpixel'"
            )
        if len(self.feat_widths) != 4 or len(self.feat_blocks) != 4:
            raise ValueError("ModelConfig.feat_widths and feat_blocks need 4 entries (PSMNet's stages)")
        if len(self.cost_widths) < 2:
            raise ValueError(f"ModelConfig.cost_widths={self.cost_widths}: need at least 2 scales")
        if self.cost_regularizer not in (None, *_COST_REGULARIZERS):
            raise ValueError(
                f"ModelConfig.cost_regularizer={self.cost_regularizer!r}: expected None or one of "
                f"{_COST_REGULARIZERS}"
            )
        if self.injection and self.cost_regularizer == "plain":
            raise ValueError(
                'ModelConfig: injection=True needs cost_regularizer="unet" (or None): the probability '
                "volume is injected at every scale of the encoder"
            )

    @property
    def resolved_cost_regularizer(self) -> str:
        """The cost regulariser in effect: `cost_regularizer`, or "unet" / "plain" by `injection`."""
        if self.cost_regularizer is not None:
            return self.cost_regularizer
        return "unet" if self.injection else "plain"

    @property
    def downsampling(self) -> int:
        """The network's total downsampling: other image sizes are padded to a multiple of it."""
        return 2 ** max(self.sv_levels, 2)

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def width(self) -> int:
        return self.image_size[0]

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ModelConfig:
        """`paper` (the paper's sizes), `small` (same structure, CPU-friendly) or `tiny` (the smallest
        network with every module, for smoke runs and tests), with field overrides."""
        if name not in PRESETS:
            raise ValueError(f"unknown ModelConfig preset {name!r}; expected one of {sorted(PRESETS)}")
        fields = {**PRESETS[name], **overrides}
        unknown = set(fields) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"ModelConfig.preset({name!r}): unknown fields {sorted(unknown)}")
        return cls(**fields)

    def replace(self, **changes: Any) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"ModelConfig.from_dict: unknown fields {sorted(unknown)}")
        return cls(**d)


# Every preset upsamples by resize + conv: the one choice with no grid after training, within a spread of ICNR
# (docs/study.md, "The upsampling"); the field's default stays "icnr" so checkpoints saved without the
# field (the sub-pixel layout) still load.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(mask_rgb=True, upsampling="resize"),
    # Same modules, about 1/15 of the paper's FLOPs per pixel: for the built-in demo, notebooks and tests on
    # a CPU. At 64x48 by default; any size works (multiples of 8, e.g. 128x96, need no padding).
    "small": dict(
        mask_rgb=True,
        upsampling="resize",
        image_size=(64, 48),
        num_planes=16,
        sv_width=16,
        sv_levels=3,
        sv_dense_layers=3,
        sv_growth=8,
        feat_widths=(16, 16, 32, 32),
        feat_blocks=(1, 2, 1, 1),
        feat_channels=16,
        spp_pools=(8, 4, 2),
        cost_widths=(8, 16, 32),
        fusion_width=16,
    ),
    # The smallest network that still runs every module (skip, strided and bottom dense stages, dense
    # layers that concatenate, two cost-volume scales, fusion, mask head): each compile takes seconds.
    # 32x24 works because the total downsampling is 4 (sv_levels=2).
    "tiny": dict(
        mask_rgb=True,
        upsampling="resize",
        image_size=(32, 24),
        num_planes=8,
        sv_width=8,
        sv_levels=2,
        sv_dense_layers=2,
        sv_growth=4,
        feat_widths=(8, 8, 8, 8),
        feat_blocks=(1, 1, 1, 1),
        feat_channels=8,
        spp_pools=(4, 2),
        cost_widths=(4, 8),
        fusion_width=8,
    ),
}
