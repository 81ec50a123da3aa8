"""TDCNet: single-view completion + plane-sweep stereo with depth injection + confidence fusion.

rgb_ref, rgb_src -> SPPFeatures (shared weights, 1/4 res) -> plane sweep -> variance cost volume
F0 (reference features), depth_raw -> MaskHead -> mask_logits          (mask_head=True only)
rgb_ref, depth_raw, mask -> SingleViewUNet -> softmax -> prob_single -> soft-argmin -> depth_single
  (mask: the given one; the predicted one, sigmoid(mask_logits) > 0.5, when none is given;
  depth_raw's holes filled from the nearest valid pixel first with `fill_input_holes`)
cost volume (+ prob_single avg-pooled to 1/4) -> CostRegularizer (injection) -> softmax -> prob_multi
prob_multi -> bilinear upsampling -> soft-argmin -> depth_multi
ConfidenceFusion(F0, prob_multi) -> conf_multi, conf_single (sum to 1)
depth = conf_multi * depth_multi + conf_single * depth_single      (refinement=False: depth = depth_multi)
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from tdc_jax import geometry
from tdc_jax.data.schema import MODEL_INPUT_KEYS
from tdc_jax.model.config import ModelConfig
from tdc_jax.model.cost_volume import CostRegularizer, build_cost_volume
from tdc_jax.model.features import SPPFeatures
from tdc_jax.model.fusion import ConfidenceFusion
from tdc_jax.model.layers import avg_pool_factor, upsample_bilinear
from tdc_jax.model.mask_head import MaskHead
from tdc_jax.model.single_view import SingleViewUNet

FEATURE_SCALE = 4  # the SPP features (and the cost volume) are at 1/4 of the input resolution


class TDCNet(nnx.Module):
    """The paper's network. `net(batch)` -> dict of outputs (see `__call__`).

    Has BatchNorm: `net.train()` (batch statistics, running averages updated) / `net.eval()` (running
    averages). For a pure step split it as `graphdef, params, state = nnx.split(net, nnx.Param, ...)`.
    """

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.single_view = SingleViewUNet(config, rngs=rngs)
        self.features = SPPFeatures(config, rngs=rngs)
        self.cost = CostRegularizer(config, rngs=rngs)
        self.fusion = ConfidenceFusion(config, rngs=rngs) if config.refinement else None
        # Built last, so the other modules draw the same initial parameters with or without it.
        self.mask_head = MaskHead(config, rngs=rngs) if config.mask_head else None

    def __call__(
        self, batch: Mapping[str, jax.Array], *, predicted_mask: bool = False
    ) -> dict[str, jax.Array]:
        """Runs the network on a batch.

        Args:
          batch: rgb_ref (B,H,W,3) in [0,1], rgb_src (B,V,H,W,3), depth_raw (B,H,W) metres (0 = hole),
            mask (B,H,W) bool (optional with a mask head), K_ref (B,3,3), K_src (B,V,3,3),
            T_src_ref (B,V,4,4). Other keys are ignored.
          predicted_mask: feed the single-view branch the mask head's prediction even if the batch has a
            mask (what a camera user gets; training feeds the given mask, as the paper does).
        Returns:
          float32 dict: depth, depth_single, depth_multi, conf_single, conf_multi (B,H,W);
          prob_single, prob_multi (B,D,H,W) (each sums to 1 over D); mask_logits (B,H,W) with a mask head;
          and mask_input (B,H,W) bool, the mask the single-view branch was fed: batch["mask"], or
          sigmoid(mask_logits) > 0.5 when predicted_mask is set or the batch has no mask.
        """
        missing = [k for k in MODEL_INPUT_KEYS if k not in batch]  # + "mask" unless predicted
        if missing:
            raise ValueError(f"TDCNet: batch lacks keys {missing} (has {sorted(batch)})")
        use_prediction = predicted_mask or "mask" not in batch
        if use_prediction and self.mask_head is None:
            why = "predicted_mask=True" if predicted_mask else 'the batch has no "mask"'
            raise ValueError(
                f"TDCNet: {why}, but this network has no mask head (ModelConfig.mask_head=False): "
                'give the transparent mask as batch["mask"]'
            )
        rgb_ref = jnp.asarray(batch["rgb_ref"], jnp.float32)
        rgb_src = jnp.asarray(batch["rgb_src"], jnp.float32)
        b, h, w, _ = rgb_ref.shape
        if rgb_src.ndim != 5 or rgb_src.shape[0] != b or rgb_src.shape[2:] != rgb_ref.shape[1:]:
            raise ValueError(
                f"TDCNet: rgb_src must be (B, V, H, W, 3) = ({b}, V, {h}, {w}, 3), got {rgb_src.shape}"
            )
        depth_raw = jnp.asarray(batch["depth_raw"], jnp.float32)
        given_mask = None if use_prediction else jnp.asarray(batch["mask"]).astype(bool)
        pad = self._padding(h, w)
        rgb_ref, rgb_src = pad(rgb_ref, 1, "edge"), pad(rgb_src, 2, "edge")
        depth_raw = pad(depth_raw, 1)
        given_mask = None if given_mask is None else pad(given_mask, 1)
        cameras = tuple(jnp.asarray(batch[k], jnp.float32) for k in ("K_ref", "K_src", "T_src_ref"))
        outputs = self._forward(rgb_ref, rgb_src, depth_raw, given_mask, *cameras)
        return {k: x[..., :h, :w] for k, x in outputs.items()}

    def predict_mask(self, batch: Mapping[str, jax.Array]) -> jax.Array:
        """mask_logits (B,H,W) alone, as `__call__` computes them: the reference's features and the mask
        head, no depth branch (what predict's pose estimation needs before the stereo pass).
        batch: rgb_ref (B,H,W,3) in [0,1], depth_raw (B,H,W) metres; other keys are ignored."""
        if self.mask_head is None:
            raise ValueError("TDCNet.predict_mask: this network has no mask head (model.mask_head=False)")
        rgb_ref = jnp.asarray(batch["rgb_ref"], jnp.float32)
        depth_raw = jnp.asarray(batch["depth_raw"], jnp.float32)
        h, w = rgb_ref.shape[1:3]
        pad = self._padding(h, w)
        rgb_ref, depth_raw = pad(rgb_ref, 1, "edge"), pad(depth_raw, 1)
        return self.mask_head(self.features(rgb_ref), depth_raw, FEATURE_SCALE, rgb_ref)[:, :h, :w]

    def _padding(self, h: int, w: int):
        """pad(x, hw_axis, mode) to the next multiple of the downsampling at the bottom and right (so the
        intrinsics still hold): images by edge replication, depth with holes (0), mask with background;
        outputs are cropped back to (H, W)."""
        pad_h, pad_w = -h % self.config.downsampling, -w % self.config.downsampling

        def pad(x, hw_axis, mode="constant"):
            widths = [(0, 0)] * x.ndim
            widths[hw_axis], widths[hw_axis + 1] = (0, pad_h), (0, pad_w)
            return jnp.pad(x, widths, mode=mode) if pad_h or pad_w else x

        return pad

    def _forward(
        self, rgb_ref, rgb_src, depth_raw, given_mask, K_ref, K_src, T_src_ref
    ) -> dict[str, jax.Array]:
        """`__call__` on inputs whose H and W are multiples of `config.downsampling` (given_mask None:
        use the mask head's prediction)."""
        cfg = self.config
        b, h, w, _ = rgb_ref.shape
        v = rgb_src.shape[1]
        depths = geometry.depth_hypotheses(cfg.depth_min, cfg.depth_max, cfg.num_planes)

        # Multi view: shared features for all views in one pass.
        feats = self.features(
            jnp.concatenate([rgb_ref[:, None], rgb_src], axis=1).reshape(b * (v + 1), h, w, 3)
        )
        feats = feats.reshape(b, v + 1, *feats.shape[1:])
        outputs = {}
        if self.mask_head is not None:
            outputs["mask_logits"] = self.mask_head(feats[:, 0], depth_raw, FEATURE_SCALE, rgb_ref)
        if given_mask is None:
            # sigmoid(logit) > 0.5, with no gradient into the head through the thresholded input.
            mask = jax.nn.sigmoid(jax.lax.stop_gradient(outputs["mask_logits"])) > 0.5
        else:
            mask = given_mask
        outputs["mask_input"] = mask

        # Single view: logits (B,H,W,D) -> probability volume (B,D,H,W), softmax in float32.
        logits_s = self.single_view(rgb_ref, depth_raw, mask)
        prob_single = jnp.moveaxis(jax.nn.softmax(logits_s, axis=-1), -1, 1)
        depth_single = geometry.soft_argmin(prob_single, depths)

        s = 1.0 / FEATURE_SCALE
        K_ref, K_src = geometry.scale_intrinsics(K_ref, s, s), geometry.scale_intrinsics(K_src, s, s)
        cost = build_cost_volume(feats[:, 0], feats[:, 1:], K_ref, K_src, T_src_ref, depths)
        # Area-averaging keeps prob_single a distribution at the cost volume's size.
        p_small = avg_pool_factor(prob_single, FEATURE_SCALE, axes=(2, 3)) if cfg.injection else None
        logits_m = self.cost(cost, p_small)
        prob_multi_small = jax.nn.softmax(logits_m, axis=1)
        prob_multi = upsample_bilinear(prob_multi_small, FEATURE_SCALE, axes=(2, 3))
        depth_multi = geometry.soft_argmin(prob_multi, depths)

        if self.fusion is not None:
            conf_multi, conf_single = self.fusion(feats[:, 0], prob_multi_small, FEATURE_SCALE)
            depth = conf_multi * depth_multi + conf_single * depth_single
        else:
            conf_multi, conf_single = jnp.ones_like(depth_multi), jnp.zeros_like(depth_multi)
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
