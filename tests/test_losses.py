"""The paper's loss: masked L1 terms with the right weights, normal term, empty masks give 0 (not NaN);
the mask head's BCE + Dice term, present only with mask logits."""

import jax
import jax.numpy as jnp
import numpy as np

from tdc_jax.losses import LossWeights, depth_completion_loss, mask_loss, masked_mean

B, H, W = 2, 6, 8
K = np.array([[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]], np.float32)


def _batch(gt, mask):
    return {"depth_gt": gt, "mask": mask, "K_ref": np.tile(K, (B, 1, 1))}


def _outputs(depth, multi, single):
    return {"depth": depth, "depth_multi": multi, "depth_single": single}


def test_terms_are_masked_l1_and_weighted():
    gt = np.full((B, H, W), 1.0, np.float32)
    gt[0, 0, 0] = 0.0  # invalid ground truth inside the mask is left out
    mask = np.zeros((B, H, W), bool)
    mask[:, 1:4, 2:6] = True
    mask[0, 0, 0] = True
    far = np.full((B, H, W), 5.0, np.float32)  # outside the mask errors must not count
    depth = np.where(mask, 1.1, far).astype(np.float32)
    multi = np.where(mask, 0.8, far).astype(np.float32)
    single = gt.copy()  # identical planes: the normal term is 0 too
    total, terms = depth_completion_loss(_outputs(depth, multi, single), _batch(gt, mask), LossWeights())
    assert set(terms) == {"restored", "multi", "single", "normal"}  # the paper's terms, no mask term
    np.testing.assert_allclose(terms["restored"], 0.1, rtol=1e-5)
    np.testing.assert_allclose(terms["multi"], 0.2, rtol=1e-5)
    np.testing.assert_allclose(terms["single"], 0.0, atol=1e-7)
    np.testing.assert_allclose(terms["normal"], 0.0, atol=1e-7)
    np.testing.assert_allclose(total, 0.1 + 0.8 * 0.2, rtol=1e-5)
    w = LossWeights(restored=0.0, multi=1.0, single=0.0, normal=0.0)
    np.testing.assert_allclose(
        depth_completion_loss(_outputs(depth, multi, single), _batch(gt, mask), w)[0], 0.2
    )


def test_normal_term_sees_a_tilted_single_view_depth():
    gt = np.ones((B, H, W), np.float32)
    mask = np.ones((B, H, W), bool)
    tilted = (1.0 + 0.2 * np.arange(W, dtype=np.float32))[None, None].repeat(H, 1).repeat(B, 0)
    _, terms = depth_completion_loss(_outputs(gt, gt, tilted), _batch(gt, mask), LossWeights())
    assert terms["normal"] > 0.1
    # Its weight is applied: single-only weights give 0.5 * L1(single) + 0.0005 * L_normal.
    total, _ = depth_completion_loss(
        _outputs(gt, gt, tilted), _batch(gt, mask), LossWeights(restored=0, multi=0, single=0.5)
    )
    np.testing.assert_allclose(total, 0.5 * terms["single"] + 0.0005 * terms["normal"], rtol=1e-5)


def test_empty_mask_gives_zero_loss_and_finite_gradients():
    gt = np.ones((B, H, W), np.float32)
    mask = np.zeros((B, H, W), bool)
    pred = jnp.full((B, H, W), 0.7)

    def f(p):
        return depth_completion_loss(_outputs(p, p, p), _batch(gt, mask), LossWeights())[0]

    loss, grad = jax.value_and_grad(f)(pred)
    assert float(loss) == 0.0
    assert np.isfinite(np.asarray(grad)).all() and not np.any(np.asarray(grad))
    assert float(masked_mean(jnp.ones(3), jnp.zeros(3, bool))) == 0.0


def test_mask_term_is_bce_plus_dice_over_labelled_images_and_weighted():
    gt = np.ones((B, H, W), np.float32)
    gt[0, 0] = 0.0  # a raw-depth hole outside the mask (first image, first row): labelled not transparent
    gt[1] = 0.0  # the second image has no ground truth at all: left out of the mask term
    mask = np.zeros((B, H, W), bool)
    mask[0, 2:5, 3:7] = True
    logits = np.zeros((B, H, W), np.float32)
    logits[1] = 50.0  # confidently "transparent" where nothing is known: must not count
    depth = np.where(mask, 1.1, 1.0).astype(np.float32)
    paper_total, paper_terms = depth_completion_loss(_outputs(depth, depth, gt), _batch(gt, mask))
    outputs = {**_outputs(depth, depth, gt), "mask_logits": logits}
    total, terms = depth_completion_loss(outputs, _batch(gt, mask), LossWeights(mask=0.3))
    assert set(terms) == {*paper_terms, "mask"}
    for k in paper_terms:
        np.testing.assert_allclose(terms[k], paper_terms[k])
    # Logits 0 on the first image: p = 0.5, BCE = log 2; Dice with +1 smoothing over its pixels.
    t = mask[0].astype(np.float32)
    dice = 1 - (2 * np.sum(0.5 * t) + 1) / (np.sum(0.5 + t) + 1)
    np.testing.assert_allclose(terms["mask"], np.log(2) + dice, rtol=1e-5)
    np.testing.assert_allclose(total, paper_total + 0.3 * terms["mask"], rtol=1e-5)
    # The hole counts: calling it transparent raises the term.
    holed = logits.copy()
    holed[0, 0] = 50.0
    _, worse = depth_completion_loss(
        {**outputs, "mask_logits": holed}, _batch(gt, mask), LossWeights(mask=0.3)
    )
    assert float(worse["mask"]) > float(terms["mask"]) + 1.0


def test_mask_term_is_small_for_confident_right_logits():
    mask = np.zeros((B, H, W), bool)
    mask[:, 1:3] = True
    right = np.where(mask, 20.0, -20.0).astype(np.float32)
    valid = np.ones((B, H, W), bool)
    assert float(mask_loss(jnp.asarray(right), mask, valid)) < 1e-3
    assert float(mask_loss(jnp.asarray(-right), mask, valid)) > 10.0
    assert float(mask_loss(jnp.asarray(right), mask, np.zeros_like(valid))) == 0.0  # no valid pixel


def test_everywhere_adds_whole_map_l1_terms_weighted_like_the_papers():
    """`everywhere` adds L1 over every pixel with ground truth (inside the mask and out, holes left out)
    for the three depths, times the paper's 1 / 0.8 / 0.5; the masked terms stay; 0 is the paper's loss."""
    gt = np.full((B, H, W), 1.0, np.float32)
    gt[:, 0] = 0.0  # no ground truth in the first row: never counted
    mask = np.zeros((B, H, W), bool)
    mask[:, 2:4, 2:6] = True
    off = ~mask & (gt > 0)
    depth = np.where(mask, 1.1, np.where(off, 1.5, 9.0)).astype(np.float32)  # 0.1 on glass, 0.5 off it
    multi = np.where(mask, 1.2, 1.0).astype(np.float32)  # 0.2 on glass, 0 off it
    single = gt.copy()
    outputs, batch = _outputs(depth, multi, single), _batch(gt, mask)
    paper_total, paper_terms = depth_completion_loss(outputs, batch)
    total, terms = depth_completion_loss(outputs, batch, LossWeights(everywhere=2.0))
    assert set(terms) == {*paper_terms, "restored_all", "multi_all", "single_all"}
    for k in paper_terms:
        np.testing.assert_allclose(terms[k], paper_terms[k])
    share = mask.sum() / (gt > 0).sum()  # the glass's share of the pixels with ground truth
    np.testing.assert_allclose(terms["restored_all"], 0.1 * share + 0.5 * (1 - share), rtol=1e-5)
    np.testing.assert_allclose(terms["multi_all"], 0.2 * share, rtol=1e-5)
    np.testing.assert_allclose(terms["single_all"], 0.0, atol=1e-7)
    whole = terms["restored_all"] + 0.8 * terms["multi_all"] + 0.5 * terms["single_all"]
    np.testing.assert_allclose(total, paper_total + 2.0 * whole, rtol=1e-5)
    assert set(depth_completion_loss(outputs, batch, LossWeights(everywhere=0.0))[1]) == set(paper_terms)
