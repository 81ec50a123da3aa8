"""experiments/study.py: its aggregation over seeds, its baseline check, its tuning choice, and a whole study
at the test scale (tiny network at 32x24, 2 steps, 2 variants, 1 seed) through the code path of the full
one: study.json's layout, numbers that are the runs' own test metrics, disjoint scene sets, and a rerun
that reuses every run."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
METRICS = ["rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25"]
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _load_study():
    spec = importlib.util.spec_from_file_location("study", ROOT / "experiments" / "study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


study = _load_study()


def _rows(value: float) -> dict[str, dict[str, float]]:
    """Test rows of one fake run whose every metric of every row is `value` (+ the row's index)."""
    names = ["depth", "depth_multi", "depth_single", "raw", "fill"]
    return {row: {k: value + i for k in METRICS} for i, row in enumerate(names)}


def test_mean_and_sample_std_over_seeds():
    per_seed = [_rows(1.0), _rows(2.0), _rows(4.0)]
    got = study.aggregate(per_seed)
    assert set(got) == {"depth", "depth_multi", "depth_single"}
    for i, row in enumerate(["depth", "depth_multi", "depth_single"]):
        values = np.array([1.0, 2.0, 4.0]) + i
        for k in METRICS:
            assert got[row][k]["mean"] == pytest.approx(values.mean())
            # sample std (ddof=1): sqrt(((1-7/3)^2 + (2-7/3)^2 + (4-7/3)^2) / 2) = 1.5275
            assert got[row][k]["std"] == pytest.approx(1.5275252, rel=1e-6)
    assert study.mean_std([0.25]) == {"mean": 0.25, "std": None}


def test_baselines_must_agree_between_runs():
    runs = {"a": _rows(1.0), "b": _rows(1.0)}
    assert study.agreed_baselines(runs)["fill"]["rmse"] == 5.0
    runs["b"]["fill"]["mae"] += 1e-3
    with pytest.raises(ValueError, match="baseline fill/mae differs between runs a .* and b"):
        study.agreed_baselines(runs)


def test_learning_rate_choice_skips_non_finite_results():
    assert study.choose_learning_rate({1e-3: 0.2, 2e-3: 0.1, 4e-3: math.nan}) == 2e-3
    with pytest.raises(ValueError, match="no tuning run"):
        study.choose_learning_rate({1e-3: math.nan})


def test_orderings_read_the_means():
    variants = {
        name: study.aggregate([_rows(value)])
        for name, value in (("full", 1.0), ("no_injection", 2.0), ("no_refinement", 0.5), ("no_icnr", 1.5))
    }
    lines = study.orderings(variants)
    assert "full vs no_injection: depth_multi RMSE 2.0000 vs 3.0000: holds" in lines[0]
    # no_refinement's rmse/rel/mae are lower (better) and its deltas lower (worse): 3 of 6 for full.
    assert "better on 3 of 6 (delta_1.05, delta_1.10, delta_1.25): does not hold" in lines[1]
    assert lines[2].endswith("full (resize) vs no_icnr, fused depth: better on 3 of 6; RMSE 1.0000 vs 1.5000")


def _run_study(args: list[str], tmp_path: Path) -> None:
    """The study's command line in a subprocess (a private render cache; unoptimised XLA code, which halves
    the compile time of these 2-step runs; the session's compilation cache, see conftest)."""
    env = {**os.environ, "TDC_JAX_CACHE_DIR": str(tmp_path / "cache"), "XLA_FLAGS": FAST_COMPILE}
    done = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "study.py"), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


def test_study_at_the_test_scale(tmp_path):
    out = tmp_path / "results" / "study.json"
    args = ["--scale", "test", "--variants", "full", "no_refinement"]
    args += ["--json", str(out), "--workdir", str(tmp_path / "runs")]
    _run_study(args, tmp_path)

    result = json.loads(out.read_text())
    assert set(result) == {"variants", "baselines", "config"}
    assert set(result["variants"]) == {"full", "no_refinement"}
    runs = json.loads((tmp_path / "results" / "study_runs.json").read_text())
    for name, variant in result["variants"].items():
        assert set(variant) == {"seeds", "depth", "depth_multi", "depth_single"}
        assert variant["seeds"] == [0]
        (run,) = [r for r in runs.values() if r["variant"] == name and r["in_study"]]
        scored = json.loads((Path(run["workdir"]) / "eval" / "test" / "metrics.json").read_text())
        assert scored["split"] == "test"
        for row in ("depth", "depth_multi", "depth_single"):
            assert set(variant[row]) == set(METRICS)
            for k in METRICS:
                assert variant[row][k] == {"mean": pytest.approx(scored["rows"][row][k]), "std": None}
        assert run["val_curve"] and run["val_curve"][-1][0] == 2  # the final validation is on the curve
    assert set(result["baselines"]) == {"raw", "fill"}
    for row in ("raw", "fill"):
        assert set(result["baselines"][row]) == set(METRICS)
    # without refinement the fused depth is the multi-view depth
    nr = result["variants"]["no_refinement"]
    assert nr["depth"]["rmse"]["mean"] == pytest.approx(nr["depth_multi"]["rmse"]["mean"])

    config = result["config"]
    data = config["data"]
    scene_sets = [set(data[k]) for k in ("train_scenes", "val_scenes", "test_scenes")]
    assert all(scene_sets) and sum(map(len, scene_sets)) == len(set.union(*scene_sets))
    assert config["tuning"]["chosen"] in config["tuning"]["candidates"]
    assert config["command"] == "python experiments/study.py " + " ".join(args)
    assert "trained by an earlier command" not in out.with_suffix(".md").read_text()

    # Again: every run is reused from its run directory, with the same results, and the report says so.
    _run_study(args, tmp_path)
    assert json.loads(out.read_text())["variants"] == result["variants"]
    assert (
        f"{len(runs)} of {len(runs)} runs were trained by an earlier command"
        in out.with_suffix(".md").read_text()
    )
    for suffix in (".md", ".png"):
        assert out.with_suffix(suffix).stat().st_size > 0
    assert "| baseline | fill |" in out.with_suffix(".md").read_text()

    # A rerun reports the finished runs and reuses their test scores: nothing is trained again.
    _run_study(args, tmp_path)
    again = json.loads((tmp_path / "results" / "study_runs.json").read_text())
    assert not any(r["trained"] for r in again.values())
    assert json.loads(out.read_text())["variants"] == result["variants"]
