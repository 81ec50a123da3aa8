"""Spike (issue 36): the decoders' bilinear 2x resize + 3x3(x3) conv against the same work as a phase
conv at the low resolution (2**ndim times the output channels) and a pixel shuffle, forward + backward,
at the shapes the shipped network's SubPixelUp layers see at the pretrained recipe's batch 4 and
256x144 crop. The phase form's borders differ from the resize form's (edge-clamped resize, then the
conv's zero padding), so this times the work only; it is not a drop-in replacement.

    python experiments/results/spike_phase_upsampling/bench_phase.py

Prints each layer's time with XLA's convolutions and, for the 3D layers, with the model's `conv3d`
(its C++ weight gradient), and the sums. Takes here: about 2 min on the 2-core machine, idle.
"""

import functools
import os
import time

import jax
from jax import lax

from tdc_jax import pretrained
from tdc_jax.inference import forward_maps
from tdc_jax.model import layers
from tdc_jax.model.example_batch import example_batch


def subpixel_up_shapes() -> list[tuple[tuple[int, ...], int, int]]:
    """(input shape, ndim, conv output channels) of each SubPixelUp call of the shipped network."""
    shapes, call = [], layers.SubPixelUp.__call__

    def record(self, x, out_shape):
        shapes.append((tuple(x.shape), self.ndim, int(self.conv.kernel.shape[-1])))
        return call(self, x, out_shape)

    layers.SubPixelUp.__call__ = record
    try:
        model, _ = pretrained.load()
        forward_maps(model, example_batch(4, 1, (256, 144)))
    finally:
        layers.SubPixelUp.__call__ = call
    return shapes


def xla_conv(x, w):
    dn = ("NHWC", "HWIO", "NHWC") if x.ndim == 4 else ("NDHWC", "DHWIO", "NDHWC")
    return lax.conv_general_dilated(x, w, (1,) * (x.ndim - 2), "SAME", dimension_numbers=dn)


def model_conv(x, w):
    return layers.conv3d(x, w, (1, 1, 1), "auto")


def resize_form(conv, axes, x, w):
    return conv(layers.upsample_bilinear(x, 2, axes=axes), w)


def phase_form(conv, x, w):
    return layers.pixel_shuffle(conv(x, w), 2)


def seconds_per_call(f, x, w, repeats: int = 20) -> float:
    """Fastest of two timings of `repeats` calls of the jitted gradient of mean(f(x, w)**2)."""
    grad = jax.jit(jax.grad(lambda x, w: (f(x, w) ** 2).mean(), argnums=(0, 1)))
    jax.block_until_ready(grad(x, w))
    times = []
    for _ in range(2):
        start = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(grad(x, w))
        times.append((time.perf_counter() - start) / repeats)
    return min(times)


def main() -> None:
    print(f"load average {os.getloadavg()[0]:.2f}; jax {jax.__version__}")
    key, shapes = jax.random.PRNGKey(0), subpixel_up_shapes()
    for label, conv in (("XLA conv", xla_conv), ("model conv3d", model_conv)):
        sums = [0.0, 0.0]
        for shape, ndim, cout in shapes:
            if conv is model_conv and ndim != 3:
                continue
            axes = tuple(range(1, 1 + ndim))
            x = jax.random.normal(key, shape)
            w = 0.1 * jax.random.normal(key, (*(3,) * ndim, shape[-1], cout))
            w_phase = 0.1 * jax.random.normal(key, (*(3,) * ndim, shape[-1], cout * 2**ndim))
            resize = seconds_per_call(functools.partial(resize_form, conv, axes), x, w)
            phase = seconds_per_call(functools.partial(phase_form, conv), x, w_phase)
            sums[0] += resize
            sums[1] += phase
            print(f"{label} {shape} -> {cout}: resize + conv {resize * 1e3:.1f} ms, phase {phase * 1e3:.1f}")
        print(f"{label}, sum: resize + conv {sums[0] * 1e3:.1f} ms, phase {sums[1] * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
