"""Nearest-valid filling of the raw depth's holes inside jit (DFNet's input fix: TransCG issue 4).

`fill_holes` gives every hole the depth of the nearest (Euclidean) valid pixel, what
`baselines.nearest_fill` gets from scipy's distance transform outside jit, by jump flooding (Rong & Tan
2006, "JFA+1"): every pixel carries the position of the nearest valid pixel it has seen so far; the pass
with step k offers it those of its 8 neighbours k pixels away, for k = the largest power of 2 <= max(H,
W), ..., 2, 1, and one more pass at k = 1 fixes most of the rare wrong picks; the depth is gathered at the
end. The passes are one `fori_loop` (dynamic slices of a padded copy): unrolled, the same program took
about 20x longer to compile and 8-10x longer to run on the CPU.

Cost (the 2-core Intel machine, shared): 6 ms for one 320x240 image, 29 ms for a batch of 4, 17 ms for
the pretrained recipe's batch (4 x 256x144; its training step takes 2.7-4.4 s), under 0.7 s to compile.
Against the distance transform, about 1 hole pixel in 13,000 gets a valid pixel up to 0.7 px farther than
the nearest (jump flooding's known misses).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

NO_SEED = 1e6  # the position of "no valid pixel seen yet": farther than any pixel of any image
_NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))


def fill_holes(depth: jax.Array, d_min: float, d_max: float) -> jax.Array:
    """(B, H, W) metres -> the same with every hole (0, or outside [d_min, d_max]) set to the depth of the
    nearest valid pixel; an image without a valid pixel comes back all 0 (as `baselines.nearest_fill`)."""
    depth = jnp.asarray(depth, jnp.float32)
    b, h, w = depth.shape
    valid = (depth >= d_min) & (depth <= d_max)
    ys = jnp.arange(h, dtype=jnp.float32)[:, None]
    xs = jnp.arange(w, dtype=jnp.float32)[None, :]
    levels = max(h, w).bit_length()  # the first step, 2**(levels - 1), is at least half the image
    reach = 2 ** (levels - 1)

    def one_pass(i, seeds):
        k = jnp.where(i < levels, 2 ** (levels - 1 - i), 1)
        padded = [
            jnp.pad(s, ((0, 0), (reach, reach), (reach, reach)), constant_values=NO_SEED) for s in seeds
        ]
        best_y, best_x = seeds
        best_d2 = (best_y - ys) ** 2 + (best_x - xs) ** 2
        for dy, dx in _NEIGHBOURS:
            corner = (0, reach + dy * k, reach + dx * k)
            y, x = (lax.dynamic_slice(p, corner, (b, h, w)) for p in padded)
            d2 = (y - ys) ** 2 + (x - xs) ** 2
            closer = d2 < best_d2
            best_y, best_x = jnp.where(closer, y, best_y), jnp.where(closer, x, best_x)
            best_d2 = jnp.where(closer, d2, best_d2)
        return best_y, best_x

    seeds = (jnp.where(valid, ys, NO_SEED), jnp.where(valid, xs, NO_SEED))
    seed_y, seed_x = lax.fori_loop(0, levels + 1, one_pass, seeds)
    found = seed_y < NO_SEED / 2
    index = jnp.where(found, seed_y * w + seed_x, 0).astype(jnp.int32).reshape(b, h * w)
    nearest = jnp.take_along_axis(depth.reshape(b, h * w), index, axis=1).reshape(b, h, w)
    return jnp.where(found, nearest, 0.0)
