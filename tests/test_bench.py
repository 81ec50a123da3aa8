"""The arithmetic behind the benchmark's reported figures (experiments/bench.py): the roofline of the
0.5x goal and the scaling fits, on synthetic timings whose answers are known; and the A/B script
(experiments/bench_ab.py) end to end on the tiny preset."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import bench  # noqa: E402  (experiments/ is not installed)


def worker(train_s, infer_s, matmul):
    return {"train_step_s": train_s, "infer_s": infer_s, "matmul_gflops": matmul}


def test_roofline_asks_for_the_rate_that_halves_pytorchs_time():
    raw = {
        "jax_float32": {**worker(20.0, 2.0, 80.0), "train_gflop": 1000.0, "infer_gflop": 100.0},
        "torch_float32": worker(10.0, 1.0, 125.0),
        "jax_bfloat16": worker(16.0, 1.5, 70.0),
        "torch_bfloat16": {"infer_s": 4.0, "matmul_gflops": 500.0},  # train not timed (--quick)
    }
    roof = bench.roofline(raw)
    assert roof["achieved_gflops"]["jax_float32"] == {"train": 50.0, "infer": 50.0}
    assert roof["achieved_gflops"]["torch_float32"] == {"train": 100.0, "infer": 100.0}
    assert roof["achieved_gflops"]["torch_bfloat16"] == {"infer": 25.0}
    goal = roof["goal_train_float32"]
    assert goal["seconds"] == 5.0 and goal["gflops_needed"] == 200.0
    assert goal["fastest_matmul_gflops"] == 125.0 and goal["fraction_of_fastest_matmul"] == 1.6
    assert roof["goal_infer_bfloat16"]["gflops_needed"] == 50.0
    assert roof["goal_infer_bfloat16"]["fraction_of_fastest_matmul"] == 0.1
    assert "goal_train_bfloat16" not in roof  # PyTorch's bfloat16 step was not timed


def test_scaling_fits_recover_known_exponents():
    runs = []
    for w, h in ((160, 120), (320, 240), (640, 480)):
        for d in (24, 45, 90):
            px = w * h
            runs.append(
                {"what": "infer", "width": w, "height": h, "planes": d, "remat": False,
                 "infer_s": 1e-6 * px * d**0.5}
            )  # fmt: skip
    fits = bench.fit_exponents(runs)
    assert fits["infer_time_exponent_pixels_at_planes_45"] == pytest.approx(1.0)
    assert fits["infer_time_exponent_planes_at_width_320"] == pytest.approx(0.5)
    assert 0.5 < fits["infer_time_exponent"] < 1.0  # against pixels x planes: in between


def test_batch_estimate_extrapolates_memory_linearly_in_pixels():
    runs = [
        {"what": "train", "remat": True, "planes": 45, "width": w, "height": h,
         "peak_rss_gib": 2.0 + 1e-5 * w * h, "train_xla_temp_gib": 1e-5 * w * h,
         "train_xla_argument_gib": 0.5, "train_xla_output_gib": 0.5}
        for w, h in ((160, 120), (320, 240))
    ]  # fmt: skip
    est = bench.batch_estimate(runs, budget_gib=24.0, pixels=640 * 480)
    per_sample = 1e-5 * 640 * 480
    assert est["peak_rss"]["per_sample_gib"] == pytest.approx(per_sample)
    assert est["peak_rss"]["batch"] == int((24.0 - 2.0) // per_sample)
    assert est["xla_buffers"]["fixed_gib"] == pytest.approx(1.0)
    assert np.isfinite(est["xla_buffers"]["batch"])


def test_ab_benchmark_times_both_variants_of_the_same_computation(tmp_path):
    import bench_ab  # noqa: E402  (beside bench.py)

    out = tmp_path / "ab.json"
    assert bench_ab.main(["conv3d", "--preset", "tiny", "--repeats", "2", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    keys = {f"{v}.{what}" for v in ("per_tap", "side_by_side") for what in ("train_step", "inference")}
    assert set(result["median_s"]) == keys and all(len(t) == 2 for t in result["times_s"].values())
    # The switch changes the order of float sums only.
    assert result["train_loss_abs_diff"] < 1e-5 and result["grad_norm_rel_diff"] < 1e-4
    assert result["inference_depth_max_abs_diff_m"] < 1e-5
    from tdc_jax.model import layers

    assert layers.SIDE_BY_SIDE_MAX_FEATURES == 64  # restored after the per-tap variant
