"""The benchmark suite (experiments/bench/): every benchmark runs end to end through the one entry point on
tiny shapes (`--quick`) and writes its run record; the listing and each `--help` say what it measures and
how long it takes; and the arithmetic behind the reported figures (the roofline of the 0.5x goal, the
scaling fits, the batch estimate) on synthetic timings whose answers are known."""

import ast
import importlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # experiments/ is not installed
from experiments.bench import BENCHMARKS  # noqa: E402
from experiments.bench.__main__ import listing, main  # noqa: E402

POSITIONAL = {"ab": ["conv3d"]}  # a benchmark's required arguments


def _docstring(name: str) -> str:
    return ast.get_docstring(ast.parse((ROOT / "experiments" / "bench" / f"{name}.py").read_text()))


def test_every_benchmark_module_declares_what_it_measures_and_how_long_it_takes():
    files = {p.stem for p in (ROOT / "experiments" / "bench").glob("*.py")}
    assert files - {"__init__", "__main__", "common"} == set(BENCHMARKS)  # none outside the entry point
    for name in BENCHMARKS:
        doc = _docstring(name)
        assert "Takes here" in doc and "--quick" in doc, name
        module = importlib.import_module(f"experiments.bench.{name}")
        assert isinstance(module.QUICK, dict) and module.QUICK, name
        assert isinstance(module.NEEDS, tuple), name
        assert callable(module.add_arguments) and callable(module.run), name


def test_listing_and_help_name_every_benchmark_with_its_time(capsys):
    assert main([]) == 0
    listing = capsys.readouterr().out
    assert all(f"{name}: " in listing for name in BENCHMARKS)
    assert listing.count("Takes here") == len(BENCHMARKS)
    assert main(["no-such-benchmark"]) == 2
    for name in BENCHMARKS:
        with pytest.raises(SystemExit) as exit_:
            main([name, "--help"])
        assert exit_.value.code == 0
        assert "Takes here" in capsys.readouterr().out, name


@pytest.mark.parametrize(
    "argv, problem",
    [
        (["bogus"], "unknown benchmark 'bogus'"),
        (["--quick"], "a benchmark NAME is required before the options, got '--quick' first"),
        (["--json", "out.json", "scaling"], "a benchmark NAME is required before the options, got '--json'"),
    ],
)
def test_an_unknown_or_missing_name_is_said_before_the_listing(argv, problem, capsys):
    """Issue 35.14: the listing alone, exit 2, did not say what was wrong."""
    assert main(argv) == 2
    out, err = capsys.readouterr()
    first, *rest = err.splitlines()
    assert first.startswith(f"error: {problem}") and first.endswith("(the benchmarks are listed below)")
    assert "\n".join(rest) == listing() and out == ""


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_benchmark_runs_quick_through_the_entry_point(name, tmp_path):
    module = importlib.import_module(f"experiments.bench.{name}")
    for needed in module.NEEDS:
        if importlib.util.find_spec(needed) is None:
            pytest.skip(f"needs {needed} (pip install -e '.[bench]')")
    out = tmp_path / f"{name}.json"
    args = [name, *POSITIONAL.get(name, []), "--quick", "--json", str(out)]
    if name == "data":
        args += ["--out", str(tmp_path / "work")]  # its working files, kept by default
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.bench", *args], cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    # The run record: what reproduces the figures, where and when they were measured.
    assert result["command"] == " ".join(["python -m experiments.bench", *args])
    assert result["date"].endswith("+00:00") and result["machine"]["cores"] >= 1
    assert result["commit"] is None or len(result["commit"].split("+")[0]) >= 7
    assert len(result["load_average_start"]) == len(result["load_average_end"]) == 3
    record = {"command", "date", "machine", "commit", "load_average_start", "load_average_end"}
    assert set(result) - record, "no figures"
    if name == "ab":
        keys = {f"{v}.{what}" for v in ("per_tap", "side_by_side") for what in ("train_step", "inference")}
        assert set(result["median_s"]) == keys and all(len(t) == 2 for t in result["times_s"].values())
        # The switch changes the order of float sums only.
        assert result["train_loss_abs_diff"] < 1e-5 and result["grad_norm_rel_diff"] < 1e-4
        assert result["inference_depth_max_abs_diff_m"] < 1e-5
    if name == "train":  # a network preset and a config's own step, each cold and warm
        assert [(r["preset"], r["cache"]) for r in result["runs"]] == [
            (p, c) for p in ("tiny", "smoke") for c in ("cold", "warm")
        ]
    if name == "conv_grad":  # a config name: its network at its training crop size
        assert result["preset"] == "smoke" and len(result["convs"]) == 3
    if name == "scaling":
        assert [r["what"] for r in result["runs"]] == ["infer", "train"] and not result["failed"]
        assert out.with_suffix(".png").exists()


def worker(train_s, infer_s, matmul):
    return {"train_step_s": train_s, "infer_s": infer_s, "matmul_gflops": matmul}


def test_roofline_asks_for_the_rate_that_halves_pytorchs_time():
    from experiments.bench.network import roofline

    raw = {
        "jax_float32": {**worker(20.0, 2.0, 80.0), "train_gflop": 1000.0, "infer_gflop": 100.0},
        "torch_float32": worker(10.0, 1.0, 125.0),
        "jax_bfloat16": worker(16.0, 1.5, 70.0),
        "torch_bfloat16": {"infer_s": 4.0, "matmul_gflops": 500.0},  # train not timed
    }
    roof = roofline(raw)
    assert roof["achieved_gflops"]["jax_float32"] == {"train": 50.0, "infer": 50.0}
    assert roof["achieved_gflops"]["torch_float32"] == {"train": 100.0, "infer": 100.0}
    assert roof["achieved_gflops"]["torch_bfloat16"] == {"infer": 25.0}
    goal = roof["goal_train_float32"]
    assert goal["seconds"] == 5.0 and goal["gflops_needed"] == 200.0
    assert goal["fastest_matmul_gflops"] == 125.0 and goal["fraction_of_fastest_matmul"] == 1.6
    assert roof["goal_infer_bfloat16"]["gflops_needed"] == 50.0
    assert roof["goal_infer_bfloat16"]["fraction_of_fastest_matmul"] == 0.1
    assert "goal_train_bfloat16" not in roof  # PyTorch's bfloat16 step was not timed


def test_network_benchmark_runs_float32_alone_for_cpus_without_bfloat16():
    import argparse

    from experiments.bench.network import _dtypes, roofline

    assert _dtypes("bfloat16, float32") == ("float32", "bfloat16") and _dtypes("float32") == ("float32",)
    for bad in ("bfloat16", "float16", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="float32 is the reference"):
            _dtypes(bad)
    raw = {
        "jax_float32": {**worker(20.0, 2.0, 80.0), "train_gflop": 1000.0, "infer_gflop": 100.0},
        "torch_float32": worker(10.0, 1.0, 125.0),
    }
    roof = roofline(raw)
    assert roof["goal_train_float32"]["gflops_needed"] == 200.0
    assert not any("bfloat16" in key for key in roof)


def test_scaling_fits_recover_known_exponents():
    from experiments.bench.scaling import fit_exponents

    runs = []
    for w, h in ((160, 120), (320, 240), (640, 480)):
        for d in (24, 45, 90):
            px = w * h
            runs.append(
                {"what": "infer", "width": w, "height": h, "planes": d, "remat": False,
                 "infer_s": 1e-6 * px * d**0.5}
            )  # fmt: skip
    fits = fit_exponents(runs)
    assert fits["infer_time_exponent_pixels_at_planes_45"] == pytest.approx(1.0)
    assert fits["infer_time_exponent_planes_at_width_320"] == pytest.approx(0.5)
    assert 0.5 < fits["infer_time_exponent"] < 1.0  # against pixels x planes: in between


def test_batch_estimate_extrapolates_memory_linearly_in_pixels():
    from experiments.bench.scaling import batch_estimate

    runs = [
        {"what": "train", "remat": True, "planes": 45, "width": w, "height": h,
         "peak_rss_gib": 2.0 + 1e-5 * w * h, "train_xla_temp_gib": 1e-5 * w * h,
         "train_xla_argument_gib": 0.5, "train_xla_output_gib": 0.5}
        for w, h in ((160, 120), (320, 240))
    ]  # fmt: skip
    est = batch_estimate(runs, budget_gib=24.0, pixels=640 * 480)
    per_sample = 1e-5 * 640 * 480
    assert est["peak_rss"]["per_sample_gib"] == pytest.approx(per_sample)
    assert est["peak_rss"]["batch"] == int((24.0 - 2.0) // per_sample)
    assert est["xla_buffers"]["fixed_gib"] == pytest.approx(1.0)
    assert np.isfinite(est["xla_buffers"]["batch"])
