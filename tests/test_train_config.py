"""TrainConfig, load_config and overrides: fast, nothing is compiled but the 2-step run of the v2 recipe
(on the tiny network)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import tdc_jax.configs
from tdc_jax.configs.clearpose import VARIANTS
from tdc_jax.configs.pretrained import VARIANTS as PRETRAINED_VARIANTS
from tdc_jax.train.config import DataConfig, TrainConfig, apply_overrides, config_names, load_config

CONFIGS = Path(tdc_jax.configs.__file__).parent
NAMES = config_names() + [f"clearpose:{v}" for v in sorted(VARIANTS)]
NAMES += [f"pretrained:{v}" for v in PRETRAINED_VARIANTS]


@pytest.mark.parametrize("name", NAMES)
def test_every_config_loads_and_round_trips_json(name: str):
    config = load_config(name)
    assert isinstance(config, TrainConfig)
    path = CONFIGS / f"{name.partition(':')[0]}.py"
    if ":" not in name:
        assert config == load_config(str(path))
    assert TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert path.read_text().lstrip().startswith('"""') and "tdc-jax train" in path.read_text(), (
        "each config's docstring gives its command"
    )


def test_paper_recipes_follow_the_paper():
    transcg, clearpose = load_config("transcg"), load_config("clearpose")
    for c in (transcg, clearpose):
        assert (c.batch_size, c.learning_rate, c.model.num_planes) == (4, 1e-4, 45)
        assert (c.loss.multi, c.loss.single, c.loss.normal) == (0.8, 0.5, 0.0005)
    assert (transcg.model.image_size, transcg.epochs, transcg.data.dataset) == ((320, 240), 20, "transcg")
    assert (clearpose.model.image_size, clearpose.epochs, clearpose.data.frame_gap) == ((640, 480), 4, 40)
    plain, unet = (
        load_config("clearpose:no_injection").model,
        load_config("clearpose:no_injection_unet").model,
    )
    assert (plain.injection, plain.cost_regularizer) == (False, "plain")
    assert (unet.injection, unet.cost_regularizer) == (False, "unet")
    assert unet.replace(injection=True, cost_regularizer=clearpose.model.cost_regularizer) == clearpose.model
    assert load_config("clearpose:no_refinement").model.refinement is False
    with pytest.raises(ValueError, match="has variants"):
        load_config("clearpose:no_such_variant")


def test_a_config_name_gives_back_the_argument_that_loads_it():
    """What an error message tells the user to pass as --config for weights trained with config `name`."""
    from tdc_jax.train.config import config_argument

    assert [config_argument(n) for n in ("pretrained", "pretrained_v2", "pretrained_v3", "smoke")] == [
        "pretrained",
        "pretrained:v2",
        "pretrained:v3",
        "smoke",
    ]
    assert config_argument("custom") == "custom" and config_argument("pretrained_v9") == "pretrained_v9"


def test_pretrained_v3_is_v2_with_the_input_depth_prior_over_500_steps():
    v2, v3 = load_config("pretrained:v2"), load_config("pretrained:v3")
    assert v3.model.input_depth_prior and not v2.model.input_depth_prior
    assert (v3.steps, v3.eval_every) == (500, 500)
    assert v3.replace(name=v2.name, model=v2.model, steps=v2.steps, eval_every=v2.eval_every) == v2


def test_pretrained_v4_is_v3_on_render_version_8_with_seed_1():
    v3, v4 = load_config("pretrained:v3"), load_config("pretrained:v4")
    assert (v3.data.synthetic_version, v4.data.synthetic_version, v4.seed) == (None, 8, 1)
    assert v4.replace(name=v3.name, data=v3.data, seed=v3.seed) == v3


def test_pretrained_v5_is_v4_trained_four_times_as_long():
    v4, v5 = load_config("pretrained:v4"), load_config("pretrained:v5")
    assert (v4.steps, v5.steps, v5.eval_every, v5.checkpoint_every) == (500, 2000, 500, 250)
    cadence = {"checkpoint_every": v4.checkpoint_every, "keep_checkpoints": v4.keep_checkpoints}
    assert v5.replace(name=v4.name, steps=v4.steps, **cadence) == v4


def test_the_v2_switches_are_on_in_pretrained_v2_only():
    """The recipe of issue 34's fixes turns on the whole-map loss, input-hole filling, the augmentations
    and resize upsampling on stage 1's network, crop and batch; every other config keeps today's."""
    pretrained, v2 = load_config("pretrained"), load_config("pretrained:v2")
    assert (v2.loss.everywhere, v2.model.fill_input_holes, v2.model.upsampling) == (1.0, True, "resize")
    assert (v2.data.rgb_augment, v2.data.depth_dropout_prob, v2.data.depth_scale_range) == (
        True,
        0.3,
        (0.8, 1.25),
    )
    assert v2.model.replace(upsampling="icnr", fill_input_holes=False) == pretrained.model
    assert (v2.data.crop_size, v2.batch_size, v2.steps) == (pretrained.data.crop_size, 4, pretrained.steps)
    for name in ("transcg", "clearpose", "demo", "smoke", "study", "pretrained", "pretrained:stage2"):
        c = load_config(name)
        assert (c.loss.everywhere, c.model.fill_input_holes) == (0.0, False), name
        assert (c.data.rgb_augment, c.data.depth_dropout_prob, c.data.depth_scale_range) == (False, 0.0, None)
    c = load_config("smoke", ["data.depth_scale_range=(0.9, 1.1)", "model.fill_input_holes=true"])
    assert c.data.depth_scale_range == (0.9, 1.1) and c.model.fill_input_holes
    with pytest.raises(ValueError, match="depth_scale_range"):
        load_config("smoke", ["data.depth_scale_range=(1.1, 0.9)"])


def test_overrides_are_typed_and_dotted():
    c = load_config(
        "smoke",
        [
            "steps=3",
            "learning_rate=1",
            "model.num_planes=4",
            "data.augment=true",
            "model.image_size=(64, 48)",
            "grad_clip_norm=None",
            "name=x y",
        ],
    )
    assert c.steps == 3 and isinstance(c.steps, int)
    assert c.learning_rate == 1.0 and isinstance(c.learning_rate, float)
    assert c.model.num_planes == 4 and c.model.image_size == (64, 48)
    assert c.data.augment is True and c.grad_clip_norm is None and c.name == "x y"


@pytest.mark.parametrize(
    "override, message",
    [
        ("stepz=3", "has no field 'stepz'"),
        ("model.planes=3", "has no field 'planes'"),
        ("steps", "expected key=value"),
        ("steps=many", "expected a number"),
        ("data.augment=1", "expected true or false"),
        ("model=3", "is a group"),
        ("steps=0", "steps=0: must be >= 1"),
        ("model.image_size=(0, 24)", "both positive"),
        ("data.dataset=transcg", "needs data.root"),
        # Red-team pass of 2026-12-15: each was a vague message, a late error or silently ignored.
        ("model.image_size=(32, 24, 3)", "expected (W, H)"),
        ("model.image_size=(32.5, 24)", "expected a tuple of integers"),
        ("seed=-1", "seed=-1: must be in"),
        ("seed=4294967296", "seed=4294967296: must be in"),
        ("model.num_source_views=2", "has one source view per sample"),
        ("model.num_planes=8.5", "expected an integer"),
        ("model.image_size=32", "expected a tuple"),
        ("lr_schedule=linear", "lr_schedule"),
    ],
)
def test_bad_overrides_name_the_problem(override: str, message: str):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        apply_overrides(load_config("smoke"), [override])


def test_missing_and_malformed_config_files(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="known configs: .*smoke"):
        load_config("no_such_config")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_config(str(tmp_path / "missing.py"))
    bad = tmp_path / "bad.py"
    bad.write_text("X = 1\n")
    with pytest.raises(ValueError, match="defines no get_config"):
        load_config(str(bad))
    wrong = tmp_path / "wrong.py"
    wrong.write_text("def get_config():\n    return {}\n")
    with pytest.raises(ValueError, match="returned dict, not TrainConfig"):
        load_config(str(wrong))
    with pytest.raises(FileNotFoundError, match="is a directory"):
        load_config(str(tmp_path))


def test_overrides_apply_together_before_validation():
    # data.dataset=transcg alone is invalid (no root); with data.root in the same list it is not.
    c = apply_overrides(load_config("demo"), ["data.dataset=transcg", "data.root=/somewhere"])
    assert (c.data.dataset, c.data.root) == ("transcg", "/somewhere")


def test_from_dict_rejects_unknown_fields():
    d = TrainConfig().to_dict()
    with pytest.raises(ValueError, match="unknown fields"):
        TrainConfig.from_dict({**d, "extra": 1})
    with pytest.raises(ValueError, match="TrainConfig.data: unknown fields"):
        TrainConfig.from_dict({**d, "data": {**d["data"], "bogus": 2}})
    assert DataConfig().dataset == "synthetic"


@pytest.mark.parametrize(
    "source, message",
    [
        ("def get_config(:\n", r"bad\.py: line 1: SyntaxError"),
        (
            "import no_such_module_x\n",
            r"bad\.py: line 1: ModuleNotFoundError: No module named 'no_such_module_x'",
        ),
        (
            "def get_config():\n    raise RuntimeError('boom')\n",
            r"bad\.py: get_config\(\) failed: line 2: RuntimeError: boom",
        ),
    ],
)
def test_a_config_file_that_fails_is_one_error_naming_the_file_and_line(
    tmp_path, monkeypatch, source, message
):
    bad = tmp_path / "bad.py"
    bad.write_text(source)
    with pytest.raises(ValueError, match=message):
        load_config(str(bad))
    monkeypatch.chdir(tmp_path)  # a relative path: the line is still found, the file named once
    with pytest.raises(ValueError, match=message.replace(r"bad\.py", r"^config( file)? bad\.py")):
        load_config("bad.py")


def test_demo_and_study_configs_match_the_committed_study():
    """The demo trains at the learning rate the study chose, on the render the study's numbers came from:
    a rerun of the study that changes either must change the configs with it."""
    from tdc_jax.data.sources import synthetic_render_params

    record = json.loads((Path(__file__).parents[1] / "experiments/results/study.json").read_text())
    study = load_config("study:full")
    assert load_config("demo").learning_rate == record["config"]["tuning"]["chosen"]
    rendered = json.loads(json.dumps(synthetic_render_params(study.data, study.model)))
    measured = dict(record["config"]["data"]["render"])
    # study.json was measured on render version 5, which this code no longer renders: the study is to be
    # rerun on version 6 (issue 33); every other render setting must still match.
    assert measured.pop("version") == 5 and rendered.pop("version") == 6
    assert rendered == measured


class _Samples:
    """An in-memory source of `example_batch` samples (a slanted plane, holes in the raw depth)."""

    def __init__(self, n: int, seed: int):
        from tdc_jax.model import example_batch

        self.batch = example_batch(n, 1, (32, 24), seed=seed)

    def __len__(self) -> int:
        return len(self.batch["depth_raw"])

    def __getitem__(self, i: int) -> dict:
        return {**{k: v[i] for k, v in self.batch.items()}, "sample_id": f"s{i}"}


def test_the_v2_recipe_trains_two_steps(tmp_path):
    """Every v2 switch through the real loop (augmentations from the config into the pipeline, hole filling
    in the network, whole-map terms logged), on the tiny network instead of `small` (compiles in seconds)."""
    from tdc_jax.model import ModelConfig
    from tdc_jax.train.loop import train

    config = load_config(
        "pretrained:v2",
        ["steps=2", "warmup_steps=0", "log_every=1", "checkpoint_every=2", "eval_batches=0"],
    )
    model = ModelConfig.preset("tiny", fill_input_holes=True, depth_min=0.25, depth_max=2.0)
    config = config.replace(model=model, data=dataclasses.replace(config.data, crop_size=(24, 16)))
    summary = train(config, tmp_path, train_source=_Samples(8, 0), val_source=_Samples(1, 1), progress=False)
    assert summary["step"] == 2
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert len(steps) == 2 and all(np.isfinite(r["loss"]) and r["restored_all"] > 0 for r in steps)


def test_train_help_names_every_installed_config(capsys):
    from tdc_jax.cli import main

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert all(name in help_text for name in config_names()), (config_names(), help_text)
