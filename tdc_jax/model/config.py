"""Model hyper-parameters: one frozen dataclass with named presets.

The paper fixes the number of planes (45), the depth range and the feature resolution (1/4, 32 channels);
the widths it leaves open are taken from the designs it builds on: TransCG's DFNet for the single-view
U-Net (64 channels, dense blocks of 5 layers with growth 12), PSMNet's SPP feature extractor, and MVSNet's
3D U-Net (8-16-32-64 channels) for the cost-volume encoder/decoder (DESIGN.md §2).
"""

from __future__ import annotations

import dataclasses
from typing import Any

_DTYPES = ("float32", "bfloat16")
_CONV3D_IMPLS = ("auto", "folded", "native")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the network's structure and numerics (JSON-able via `to_dict`).

    Attributes:
      image_size: (W, H) of the input images; both must be multiples of 2**max(sv_levels, 2).
      num_planes: number D of fronto-parallel depth hypotheses.
      depth_min, depth_max: metres, range of the planes in the reference camera.
      num_source_views: V, the number of source images the data provides; the network itself accepts any
        V >= 1 (the variance cost is view-count agnostic), so this is bookkeeping for data and checkpoints.
      injection: fuse the single-view probability volume into the cost-volume encoder/decoder;
        False = the paper's "w/o injection" baseline (plain 3D convolutions of comparable depth).
      refinement: confidence fusion of the two depths; False = "w/o refinement" (depth = depth_multi).
      dtype: compute dtype ("float32" or "bfloat16"); parameters and softmax/soft-argmin stay float32.
      remat: rematerialise the heavy blocks in the backward pass (saves activation memory).
      sv_width: channels of the single-view U-Net; sv_levels: its number of 2x downsamplings;
        sv_dense_layers / sv_growth: layers and growth rate of each dense block.
      feat_widths: widths of PSMNet's four residual stages (the first two end at 1/4 resolution);
        feat_blocks: residual blocks per stage; feat_channels: output channels of the extractor;
        spp_pools: average-pool window sizes (at 1/4 resolution) of the pyramid branches.
      cost_widths: channels of the cost-volume encoder/decoder, one per scale (first = full cost scale).
      fusion_width: channels of the confidence CNN.
      conv3d_impl: "auto" (depth-folded 2D convs on CPU, native 3D conv elsewhere), "folded" or "native".
    """

    image_size: tuple[int, int] = (320, 240)
    num_planes: int = 45
    depth_min: float = 0.3
    depth_max: float = 1.5
    num_source_views: int = 1
    injection: bool = True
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

    def __post_init__(self) -> None:
        # JSON round trips give lists: store tuples so the config stays hashable (it is a jit static).
        for name in ("image_size", "feat_widths", "feat_blocks", "spp_pools", "cost_widths"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        w, h = self.image_size
        step = 2 ** max(self.sv_levels, 2)
        if len(self.image_size) != 2 or w <= 0 or h <= 0 or w % step or h % step:
            raise ValueError(
                f"ModelConfig.image_size={self.image_size}: (W, H) must be positive multiples of {step} "
                f"(2**max(sv_levels={self.sv_levels}, 2))"
            )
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
        if len(self.feat_widths) != 4 or len(self.feat_blocks) != 4:
            raise ValueError("ModelConfig.feat_widths and feat_blocks need 4 entries (PSMNet's stages)")
        if len(self.cost_widths) < 2:
            raise ValueError(f"ModelConfig.cost_widths={self.cost_widths}: need at least 2 scales")
        if self.sv_levels < 1:
            raise ValueError(f"ModelConfig.sv_levels={self.sv_levels}: need at least 1")

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def width(self) -> int:
        return self.image_size[0]

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ModelConfig:
        """`paper` (the paper's sizes) or `small` (same structure, CPU-friendly), with field overrides."""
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


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Same modules, about 1/20 of the paper's FLOPs: for the built-in demo, notebooks and tests on a CPU.
    "small": dict(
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
}
