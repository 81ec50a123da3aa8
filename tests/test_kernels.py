"""The C++ CPU gradient of bilinear sampling (tdc_jax.kernels) against XLA's own gradient of the gathers."""

from __future__ import annotations

import os
import stat
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tdc_jax import geometry, kernels

TARGET = "tdc_bilinear_sample_grad"


def sample_values(image, uv):
    return geometry.bilinear_sample(image, uv)[0]


def sample_vjp(image, uv, cotangent):
    return jax.vjp(sample_values, image, uv)[1](cotangent)


def run_both_ways(fn, *args, monkeypatch):
    """`fn(*args)` jitted with the kernel and without it; asserts the kernel is in the first program only."""
    results = []
    for use_kernel in (True, False):
        monkeypatch.setenv("TDC_JAX_CPU_KERNELS", "1" if use_kernel else "0")
        # A fresh function each time: jit's cache does not know the setting, which applies at trace time.
        compiled = jax.jit(lambda *a: fn(*a)).lower(*args).compile()
        assert (TARGET in compiled.as_text()) == use_kernel
        results.append(compiled(*args))
    return results


def coordinates(rng, shape, hs, ws):
    """Coordinates inside, on the border, at integers, just and far outside the image."""
    uv = rng.uniform([-3.0, -3.0], [ws + 2.0, hs + 2.0], (*shape, 2))
    flat = uv.reshape(-1, 2)
    special = [
        [0, 0],
        [ws - 1, hs - 1],
        [ws - 1, 0],
        [2, 3],
        [-0.5, 1.5],
        [ws - 0.5, 2.2],
        [-50, 1e9],
        [3, -1],
    ]
    flat[: len(special)] = special
    return jnp.asarray(uv, jnp.float32)


def assert_same_gradients(fn, *args, monkeypatch, rtol=1e-5, atol=1e-5):
    kernel, xla = run_both_ways(fn, *args, monkeypatch=monkeypatch)
    for k, x in zip(kernel, xla, strict=True):
        assert k.dtype == x.dtype and k.shape == x.shape
        np.testing.assert_allclose(np.asarray(k, np.float64), np.asarray(x, np.float64), rtol, atol)


def test_kernel_builds_here():
    # CI has g++: a kernel that silently stopped building would leave every CPU run on the slow path.
    assert kernels.cpu_kernels_available()
    assert kernels.use_cpu_kernels()


def test_gradient_matches_xla_on_edges_and_outside(monkeypatch):
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.standard_normal((7, 9, 5)), jnp.float32)
    uv = coordinates(rng, (6, 40), 7, 9)
    cotangent = jnp.asarray(rng.standard_normal((6, 40, 5)), jnp.float32)
    assert_same_gradients(sample_vjp, image, uv, cotangent, monkeypatch=monkeypatch)


@pytest.mark.parametrize("batch", [1, 3], ids=["samples-split-across-threads", "batch-split-across-threads"])
def test_gradient_matches_xla_when_threads_share_the_work(batch, monkeypatch):
    # 20,000 samples per call is more than two of the kernel's 8,192-sample chunks: with one image the chunks
    # add into private copies of its gradient; with three, each chunk owns whole batch elements.
    rng = np.random.default_rng(1)
    image = jnp.asarray(rng.standard_normal((batch, 11, 13, 8)), jnp.float32)
    uv = coordinates(rng, (batch, 20_000 // batch), 11, 13)
    cotangent = jnp.asarray(rng.standard_normal((*uv.shape[:-1], 8)), jnp.float32)
    assert_same_gradients(
        jax.vmap(sample_vjp), image, uv, cotangent, monkeypatch=monkeypatch, rtol=2e-5, atol=2e-5
    )


def test_gradient_under_nested_vmap_of_plane_sweep(monkeypatch):
    # The network's use: vmap over the batch and over source views, one sampled volume per (batch, view).
    rng = np.random.default_rng(2)
    src = jnp.asarray(rng.standard_normal((2, 3, 6, 8, 4)), jnp.float32)
    K = jnp.array([[6.0, 0, 3.5], [0, 6.0, 2.5], [0, 0, 1]])
    T = jnp.tile(jnp.eye(4), (2, 3, 1, 1)).at[..., :3, 3].set(jnp.linspace(-0.2, 0.2, 18).reshape(2, 3, 3))
    depths = jnp.linspace(0.5, 2.0, 5)
    weights = jnp.asarray(rng.standard_normal((2, 3, 5, 6, 8, 4)), jnp.float32)

    def loss(src, depths):
        sweep = jax.vmap(jax.vmap(lambda s, t: geometry.plane_sweep(s, K, K, t, depths)[0]))
        return jnp.sum(sweep(src, T) * weights)

    assert_same_gradients(jax.grad(loss, argnums=(0, 1)), src, depths, monkeypatch=monkeypatch, atol=2e-4)


def test_bfloat16_image_gradient_is_computed_in_float32(monkeypatch):
    rng = np.random.default_rng(3)
    image = jnp.asarray(rng.standard_normal((5, 6, 4)), jnp.bfloat16)
    uv = coordinates(rng, (30,), 5, 6)
    cotangent = jnp.asarray(rng.standard_normal((30, 4)), jnp.bfloat16)
    # XLA's gradient runs in bfloat16 (8 mantissa bits), the kernel in float32 and rounds at the end.
    assert_same_gradients(sample_vjp, image, uv, cotangent, monkeypatch=monkeypatch, rtol=3e-2, atol=5e-2)


def test_float64_gradient_under_x64(monkeypatch):
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        image = jnp.asarray(rng.standard_normal((6, 5, 3)), jnp.float64)
        uv = jnp.asarray(coordinates(rng, (25,), 6, 5), jnp.float64)
        cotangent = jnp.asarray(rng.standard_normal((25, 3)), jnp.float64)
        tol = dict(rtol=1e-12, atol=1e-12)
        assert_same_gradients(sample_vjp, image, uv, cotangent, monkeypatch=monkeypatch, **tol)


def test_nan_coordinates_give_nan_coordinate_gradients_and_leave_the_image_gradient(monkeypatch):
    image = jnp.arange(24.0, dtype=jnp.float32).reshape(3, 4, 2)
    uv = jnp.array([[jnp.nan, 1.0], [1.5, jnp.nan], [1.5, 1.5], [jnp.inf, 1.0], [-jnp.inf, 0.5]])
    cotangent = jnp.ones((5, 2), jnp.float32)
    monkeypatch.setenv("TDC_JAX_CPU_KERNELS", "1")
    grad_image, grad_uv = jax.jit(lambda *a: sample_vjp(*a))(image, uv, cotangent)
    assert np.isnan(np.asarray(grad_uv[:2])).all()
    np.testing.assert_array_equal(grad_uv[2:], [[4.0, 16.0], [0.0, 0.0], [0.0, 0.0]])
    # Only the finite, inside sample (1.5, 1.5) contributes: a quarter of its cotangent to each of 4 pixels.
    np.testing.assert_array_equal(
        np.asarray(grad_image).sum(-1), [[0, 0, 0, 0], [0, 0.5, 0.5, 0], [0, 0.5, 0.5, 0]]
    )


def test_failed_build_names_the_command_and_leaves_no_partial_file(tmp_path, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path))
    failed = r"false .*bilinear_sample_grad_cpu\.cc .*conv_weight_grad_cpu\.cc failed \(exit 1\)"
    with pytest.raises(RuntimeError, match=failed):
        kernels.build("false")
    assert list((tmp_path / "kernels").iterdir()) == []


def test_no_compiler_or_a_failed_build_warns_and_falls_back(tmp_path, monkeypatch):
    check = kernels.cpu_kernels_available.__wrapped__  # the uncached function
    monkeypatch.setattr(kernels, "_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C.. compiler found"):
        assert check() is False
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernels, "_compiler", lambda: "false")
    with pytest.warns(RuntimeWarning, match=r"building the CPU gradient kernels failed(.|\n)*exit 1"):
        assert check() is False


def test_build_is_cached_by_source_flags_and_jaxlib(tmp_path, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path))
    compiler = kernels._compiler()
    first = kernels.build(compiler)
    stamp = first.stat().st_mtime_ns
    assert kernels.build(compiler) == first and first.stat().st_mtime_ns == stamp  # found, not rebuilt
    assert first.parent == tmp_path / "kernels" and first.suffix == ".so"


def test_cache_key_covers_source_compiler_version_and_jaxlib(tmp_path, monkeypatch):
    command = [kernels._compiler(), "-O3"]
    key = kernels._cache_key(command)
    assert kernels._cache_key(command) == key
    assert kernels._cache_key([*command, "-g"]) != key  # flags / compiler path
    monkeypatch.setattr(kernels.jaxlib, "__version__", "0.0.0")
    assert kernels._cache_key(command) != key
    monkeypatch.undo()
    fake = tmp_path / "c++"  # the same path reporting another version
    fake.write_text("#!/bin/sh\necho 'c++ 1.0'\n")
    fake.chmod(0o755)
    first = kernels._cache_key([str(fake)])
    fake.write_text("#!/bin/sh\necho 'c++ 2.0'\n")
    assert kernels._cache_key([str(fake)]) != first
    other = tmp_path / "other.cc"
    other.write_text("// another source\n")
    monkeypatch.setattr(kernels, "SOURCES", (*kernels.SOURCES[:-1], other))
    assert kernels._cache_key(command) != key
    monkeypatch.undo()
    header = tmp_path / "other.h"  # a changed header (each source includes it)
    header.write_text("// another header\n")
    monkeypatch.setattr(kernels, "HEADERS", (header,))
    assert kernels._cache_key(command) != key


def test_cache_directory_is_owner_only(tmp_path, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path / "cache"))
    library = kernels.build(kernels._compiler())
    assert library.parent == tmp_path / "cache" / "kernels"
    assert stat.S_IMODE(library.parent.stat().st_mode) == 0o700
    library.parent.chmod(0o755)  # a cache made before it was private is tightened
    assert kernels.build(kernels._compiler()) == library
    assert stat.S_IMODE(library.parent.stat().st_mode) == 0o700


def test_untrusted_reason(tmp_path, monkeypatch):
    mine = tmp_path / "mine.so"
    mine.write_bytes(b"x")
    mine.chmod(0o600)
    assert kernels.untrusted_reason(mine) is None
    mine.chmod(0o666)
    assert "writable by other users (mode 666)" in kernels.untrusted_reason(mine)
    link = tmp_path / "link.so"
    link.symlink_to(mine)
    assert kernels.untrusted_reason(link) == "is a symbolic link"
    mine.chmod(0o600)
    me = os.getuid()
    monkeypatch.setattr(kernels.os, "getuid", lambda: me + 1)  # as seen by another user
    assert f"belongs to another user (uid {me}" in kernels.untrusted_reason(mine)


def test_a_cache_entry_of_another_user_is_not_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path))
    compiler = kernels._compiler()
    cached = kernels.build(compiler)
    planted = cached.read_bytes()
    me = os.getuid()
    monkeypatch.setattr(kernels.os, "getuid", lambda: me + 1)  # the cache now belongs to someone else
    with pytest.warns(
        RuntimeWarning, match=r"not loading the CPU kernel from the cache: .*belongs to another user"
    ):
        private = kernels.build(compiler)
    assert private != cached and private.name == cached.name and private.parent != cached.parent
    assert private.parent.name.startswith("tdc-jax-kernels-") and private.is_file()
    assert stat.S_IMODE(private.parent.stat().st_mode) == 0o700
    assert cached.read_bytes() == planted  # the cache is left as it was


def test_a_library_others_can_write_is_not_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path))
    compiler = kernels._compiler()
    cached = kernels.build(compiler)
    cached.chmod(0o666)
    with pytest.warns(RuntimeWarning, match=rf"{cached.name} is writable by other users \(mode 666\)"):
        private = kernels.build(compiler)
    assert private.parent != cached.parent and private.is_file()


def fake_compiler(tmp_path, library: Path) -> str:
    """A "compiler" that answers --version and copies `library` to its -o argument (no real build)."""
    fake = tmp_path / "fake-c++"
    fake.write_text(
        "#!/bin/sh\n"
        '[ "$1" = --version ] && { echo fake 1.0; exit 0; }\n'
        'while [ $# -gt 1 ]; do [ "$1" = -o ] && exec cp "' + str(library) + '" "$2"; shift; done\n'
        "exit 1\n"
    )
    fake.chmod(0o755)
    return str(fake)


def test_a_cached_library_that_does_not_load_is_named_moved_aside_and_rebuilt(tmp_path, monkeypatch):
    real = kernels.build(kernels._compiler())  # this session's library, already built
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path / "cache"))
    compiler = fake_compiler(tmp_path, real)
    cached = kernels.build(compiler)
    garbage = tmp_path / "garbage"
    garbage.write_bytes(b"not a shared library")
    os.replace(garbage, cached)  # a new file: the one loaded at the build stays mapped
    with pytest.warns(RuntimeWarning) as warned:
        assert kernels.build(compiler) == cached
    (aside,) = cached.parent.glob(f"{cached.name}.unloadable-*")
    (message,) = [str(w.message) for w in warned]
    assert f"the cached CPU kernel library {cached} does not load (" in message
    assert f"moved it aside to {aside.name} and rebuilding it" in message
    assert aside.read_bytes() == b"not a shared library"
    assert kernels.load_problem(cached) is None  # the rebuilt one


def test_a_built_library_that_does_not_load_is_refused_and_not_cached(tmp_path, monkeypatch):
    garbage = tmp_path / "garbage.so"
    garbage.write_bytes(b"\x7fELF but nothing more")
    monkeypatch.setenv("TDC_JAX_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(
        RuntimeError, match="fake-c.. .* built a library that does not load: .*: file too short"
    ):
        kernels.build(fake_compiler(tmp_path, garbage))
    assert list((tmp_path / "cache" / "kernels").iterdir()) == []  # the next process builds afresh


def test_a_library_without_the_handlers_is_named(tmp_path):
    source = tmp_path / "other.cc"
    source.write_text('extern "C" int other() { return 0; }\n')
    other = tmp_path / "other.so"
    subprocess.run([kernels._compiler(), "-shared", "-fPIC", str(source), "-o", str(other)], check=True)
    assert kernels.load_problem(other) == "it does not export TdcBilinearSampleGrad, TdcConvWeightGrad"


@pytest.mark.parametrize("value", ["maybe", "2", "enabled"])
def test_an_unknown_cpu_kernels_setting_is_refused(value, monkeypatch):
    monkeypatch.setenv("TDC_JAX_CPU_KERNELS", value)
    with pytest.raises(
        ValueError, match=f"TDC_JAX_CPU_KERNELS='{value}': expected one of 1, true, yes, on, 0"
    ):
        kernels.use_cpu_kernels()
    for on, off in (("1", "0"), (" Yes", "off "), ("TRUE", "No")):
        monkeypatch.setenv("TDC_JAX_CPU_KERNELS", on)
        assert kernels.enabled()
        monkeypatch.setenv("TDC_JAX_CPU_KERNELS", off)
        assert not kernels.enabled()
    monkeypatch.setenv("TDC_JAX_CPU_KERNELS", "")
    assert kernels.enabled()


def sweep_energy(src, t):
    """A loss with non-zero second derivatives in the translation."""
    K = jnp.array([[5.0, 0, 2.2], [0, 5.0, 1.7], [0, 0, 1]], src.dtype)
    T = jnp.eye(4, dtype=src.dtype).at[:3, 3].set(t)
    warped = geometry.plane_sweep(src, K, K, T, jnp.array([0.9], src.dtype))[0]
    return jnp.sum(jnp.square(warped))


def test_second_derivatives_through_the_kernel_say_what_to_use(monkeypatch):
    src = jnp.asarray(np.random.default_rng(5).random((4, 5, 1)), jnp.float32)
    t = jnp.array([0.031, -0.012, 0.02], jnp.float32)
    monkeypatch.setenv("TDC_JAX_CPU_KERNELS", "1")
    grad_of_grad = jax.grad(lambda s, t: jax.grad(sweep_energy, argnums=1)(s, t).sum(), argnums=1)
    for second in (jax.hessian(sweep_energy, argnums=1), grad_of_grad):
        with pytest.raises(NotImplementedError, match="second derivatives .* set TDC_JAX_CPU_KERNELS=0"):
            jax.jit(second)(src, t)


def test_second_derivatives_with_the_kernel_off_are_right(monkeypatch):
    # What the message above advises: XLA's gradient of the gathers, checked against central differences.
    monkeypatch.setenv("TDC_JAX_CPU_KERNELS", "0")
    with jax.enable_x64(True):
        src = jnp.asarray(np.random.default_rng(5).random((4, 5, 1)))
        t = jnp.array([0.031, -0.012, 0.02])
        hessian = np.asarray(jax.jit(jax.hessian(sweep_energy, argnums=1))(src, t))
        grad = jax.jit(jax.grad(sweep_energy, argnums=1))
        eps = 1e-6
        columns = [(grad(src, t + eps * e) - grad(src, t - eps * e)) / (2 * eps) for e in jnp.eye(3)]
        np.testing.assert_allclose(hessian, np.stack(columns, axis=1), rtol=1e-5, atol=1e-5)
        assert np.abs(hessian).max() > 1e-2
