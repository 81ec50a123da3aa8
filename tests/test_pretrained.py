"""Shipped networks: export from a run, load with the SHA-256 checked, the same outputs as the network
exported; a damaged or unknown one is refused by name. And the network the package ships loads."""

from __future__ import annotations

import json

import numpy as np
import pytest
from flax import nnx

from tdc_jax import pretrained
from tdc_jax.configs.smoke import get_config
from tdc_jax.inference import forward_maps
from tdc_jax.model import TDCNet, example_batch
from tdc_jax.pretrained import export as export_mod


@pytest.fixture
def shipped(tmp_path, monkeypatch):
    """A tiny network (random weights, BatchNorm statistics moved off their init) exported into a
    temporary package folder through `export`, with load_run standing in for a training run."""
    monkeypatch.setattr(pretrained, "HERE", tmp_path)
    monkeypatch.setattr(export_mod, "HERE", tmp_path)
    config = get_config()
    model = TDCNet(config.model, rngs=nnx.Rngs(7))
    for path, var in nnx.to_flat_state(nnx.state(model)):
        if isinstance(var, nnx.BatchStat):
            var.set_value(var.get_value() + 0.1 * len(path))  # a trained network's statistics differ
    nnx.update(model, nnx.state(model))
    model.eval()
    import tdc_jax.train.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint, "load_run", lambda run, step=None: (model, config, 8))
    out = export_mod.export("runs/x", "tiny-test")
    return out, model


def test_export_then_load_gives_the_same_network(shipped):
    folder, model = shipped
    assert pretrained.names() == ["tiny-test"]
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["step"] == 8 and set(manifest["sha256"]) == {"weights.npz", "config.json"}
    loaded, config = pretrained.load("tiny-test")
    assert config.name == "smoke"
    batch = example_batch(1, 1, config.model.image_size)
    a, b = forward_maps(model, batch), forward_maps(loaded, batch)
    for k in ("depth", "depth_single", "depth_multi", "mask_prob"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))


def test_a_damaged_file_or_an_unknown_name_is_refused(shipped):
    folder, _ = shipped
    with pytest.raises(pretrained.PretrainedError, match="no pretrained network 'nope'.*tiny-test"):
        pretrained.load("nope")
    weights = folder / "weights.npz"
    weights.write_bytes(weights.read_bytes()[:-10] + bytes(10))
    with pytest.raises(pretrained.PretrainedError, match="does not match the SHA-256"):
        pretrained.load("tiny-test")


def test_export_refuses_to_replace_a_shipped_network(shipped):
    with pytest.raises(FileExistsError, match="--overwrite"):
        export_mod.export("runs/x", "tiny-test")
    assert export_mod.main(["export", "runs/x", "tiny-test"]) == 2


@pytest.mark.skipif(not pretrained.names(), reason="no network shipped yet")
def test_the_shipped_network_loads_and_runs():
    model, config = pretrained.load()
    assert config.name == "pretrained_v5" and pretrained.DEFAULT_NAME in pretrained.names()
    size = (64, 36)  # fully convolutional: a small input keeps the test's compile short
    maps = forward_maps(model, example_batch(1, 1, size))
    assert np.isfinite(np.asarray(maps["depth"])).all()
    assert config.model.depth_min <= float(np.asarray(maps["depth"]).min())


def test_evaluate_and_predict_take_a_shipped_network(shipped, tmp_path, capsys):
    from tdc_jax.cli import main
    from tdc_jax.data.render import render_dataset

    data = render_dataset(
        tmp_path / "set", 2, image_size=(32, 24), spp=1, perspectives_per_scene=1, progress=False
    )
    out = tmp_path / "eval"
    args = [
        "evaluate",
        "--pretrained",
        "tiny-test",
        "--data",
        str(data),
        "--max-images",
        "0",
        "--no-progress",
    ]
    assert main([*args, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pretrained tiny-test on transcg test" in printed and "fill" in printed
    assert json.loads((out / "metrics.json").read_text())["pretrained"] == "tiny-test"
    assert main(args) == 2  # no run directory to write into
    assert "--pretrained needs --out" in capsys.readouterr().err


def test_train_init_from_pretrained_name_means_its_verified_weights_file(
    shipped, tmp_path, monkeypatch, capsys
):
    """`tdc-jax train --set init_from=pretrained:NAME` fine-tunes the shipped network: the loop gets its
    weights file, which holds the shipped weights (the loop's own use of init_from: tests/test_train.py)."""
    import tdc_jax.train.loop as loop
    from tdc_jax.cli import main
    from tdc_jax.inference import weights_of
    from tdc_jax.train.checkpoint import start_weights

    folder, model = shipped
    seen = {}
    monkeypatch.setattr(loop, "train", lambda config, *a, **k: seen.setdefault("config", config) and {})
    args = ["train", "--config", "smoke", "--workdir", str(tmp_path / "run"), "--no-progress"]
    assert main([*args, "--set", "init_from=pretrained:tiny-test"]) == 0
    assert seen["config"].init_from == str(folder / "weights.npz")
    weights, want = start_weights(seen["config"].init_from), weights_of(model)
    assert set(weights) == set(want) and all(np.array_equal(weights[k], want[k]) for k in want)
    assert main([*args, "--set", "init_from=pretrained:nope"]) == 2
    assert "no pretrained network 'nope'" in capsys.readouterr().err


def _copied(folder, to, change=None):
    """`folder` copied to `to`, `change(copy)` applied, and its manifest made to match again (a network
    copied elsewhere, or rewritten by hand: the SHA-256 then checks nothing)."""
    import shutil

    copy = shutil.copytree(folder, to)
    if change is not None:
        change(copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["sha256"] = {f: pretrained.sha256(copy / f) for f in pretrained.FILES}
    (copy / "manifest.json").write_text(json.dumps(manifest))
    return copy


def test_a_network_is_named_or_given_as_a_folder_and_anything_else_is_a_type_error(
    shipped, tmp_path, monkeypatch
):
    folder, _ = shipped
    copy = _copied(folder, tmp_path / "elsewhere" / "mine")
    monkeypatch.chdir(copy.parent)
    for name in ("./mine", str(copy), copy):  # relative to the current directory, absolute, a Path
        assert pretrained.load_network(name)[1].name == "smoke"
    with pytest.raises(pretrained.PretrainedError, match=r"no pretrained network 'mine'.*shipped: tiny-test"):
        pretrained.load("mine")  # a bare name is a shipped network's
    with pytest.raises(TypeError, match="by name or folder.*not 123"):
        pretrained.load(123)


def test_a_damaged_weights_file_whose_manifest_matches_is_one_error_naming_it(shipped, tmp_path, capsys):
    from tdc_jax.cli import main

    folder, _ = shipped

    def truncate(copy):
        weights = copy / "weights.npz"
        weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])

    copy = _copied(folder, tmp_path / "elsewhere" / "cut", truncate)
    with pytest.raises(
        pretrained.PretrainedError, match=rf"{copy}/weights.npz is not a readable weights file"
    ):
        pretrained.load(copy)
    out = tmp_path / "eval"
    args = ["evaluate", "--pretrained", str(copy), "--data", str(tmp_path / "none"), "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {copy}/weights.npz is not a readable weights file") and "export" in err
    assert "Traceback" not in err and not out.exists()


def _edit_config(copy):
    config = json.loads((copy / "config.json").read_text())
    config["model"]["num_planes"] += 3
    (copy / "config.json").write_text(json.dumps(config))


def _drop_one_weight(copy):
    with np.load(copy / "weights.npz") as weights:
        kept = {k: weights[k] for k in weights.files[1:]}
    np.savez(copy / "weights.npz", **kept)


@pytest.mark.parametrize(
    "change, problem",
    [
        (_edit_config, r"\d+ of its \d+ arrays of other shapes, e.g. \S+ has shape"),
        (_drop_one_weight, "1 of its arrays missing"),
    ],
    ids=["config-edited", "weight-missing"],
)
def test_weights_that_do_not_fit_their_config_name_the_file_and_the_fix_on_every_path(
    shipped, tmp_path, change, problem
):
    folder, _ = shipped
    copy = _copied(folder, tmp_path / "elsewhere" / "changed", change)
    said = (
        rf"{copy}/weights.npz does not fit the network of {copy}/config.json \({problem}.*export the network"
    )
    with pytest.raises(pretrained.PretrainedError, match=said):
        pretrained.load(copy)  # evaluate's path
    network, config = pretrained.load_network(copy)  # predict's: found when its program is traced
    with pytest.raises(pretrained.PretrainedError, match=said):
        network(example_batch(1, 1, config.model.image_size))


def test_a_manifest_without_its_checksums_is_named_not_the_weights(shipped):
    folder, _ = shipped
    manifest = json.loads((folder / "manifest.json").read_text())
    del manifest["sha256"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        pretrained.PretrainedError, match=r"manifest.json has no 'sha256' entry.*reinstall"
    ) as e:
        pretrained.load("tiny-test")
    assert "does not match" not in str(e.value)


def test_evaluate_with_a_pretrained_network_needs_the_data(shipped, tmp_path, monkeypatch, capsys):
    """Its config's data.root is relative: without --data it would render a training set into the current
    directory."""
    from tdc_jax.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--pretrained", "tiny-test", "--out", "eval", "--no-progress"]) == 2
    assert "give --data DIR" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny-test"]  # no data/, no eval/
