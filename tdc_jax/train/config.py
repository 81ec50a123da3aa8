"""Training configuration: one typed, frozen dataclass tree, loaded from small Python files.

A config module `tdc_jax/configs/<name>.py` defines `get_config(variant=None) -> TrainConfig`; its
docstring gives the command and the expected result (big_vision's convention). `load_config` finds it by
`name[:variant]` or path and applies `key=value` overrides (dotted for nested fields:
`model.num_planes=8`, `data.root=/data/transcg`).
The config is data: it goes into every checkpoint as JSON (`to_dict` / `from_dict`).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tdc_jax.data.sources import DATASETS
from tdc_jax.losses import LossWeights
from tdc_jax.model import ModelConfig

LR_SCHEDULES = ("constant", "cosine")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the samples come from. Image size and depth range are the model's (one source of truth).

    Attributes:
      dataset: "synthetic" (the built-in set, rendered once into the user cache with `tdc_jax.data.render`),
        "transcg" or "clearpose" (then `root` is required).
      root: dataset root directory; for "synthetic" an explicit root overrides the cache location.
      train_split, val_split: split names (TransCG layout: "train" / "test"; the synthetic set has both).
      clearpose_val_category: ClearPose test category for validation (None = all test scenes).
      frame_gap: ClearPose source frame = reference frame + frame_gap (the paper: 40).
      extrinsic_path: TransCG D435->L515 extrinsic when not at its standard place.
      augment: photometric augmentation of training samples (tdc_jax.data.pipeline); flip_prob: with
        augment, the probability of a geometry-consistent horizontal flip; border_prob: the probability
        of a sensor's invalid image border in a training sample's raw depth (border_right_prob: that
        its wide band is on the right, as a Kinect's, not on the left, as a D435's); rgb_augment: ClearGrasp's
        colour augmentation on top (hue, grey, coarse dropout of the reference's RGB);
        depth_dropout_prob: the probability of coarse dropout of the raw depth; depth_scale_range:
        (lo, hi) of a log-uniform scale of each training scene about its camera (depths and
        translations; None = off). All in `Augment`.
      crop_size: (W, H) of a random window of every training sample at the read size (intrinsics moved
        to match; None = whole views): the network is fully convolutional, so it trains on crops and runs
        on whole frames.
      resize: how a view reaches the model's image size: "stretch" (TransCG's protocol) or "crop" (the
        centred window of that aspect ratio first; for sets that mix 4:3 and 16:9 views).
      both_cameras: TransCG layout: each perspective gives two samples, each camera once the reference.
      num_workers: grain worker processes (0 = in-process; tests use 0).
      synthetic_scenes, synthetic_perspectives, synthetic_spp, synthetic_seed, synthetic_aspects,
        synthetic_size, synthetic_test_fraction: render parameters of the built-in set (their hash names
        its cache directory, so changing one renders a new set); synthetic_size None = the model's size;
        synthetic_version: the renderer's version (None = the newest; an older one renders its set again);
        synthetic_sensor: what makes its raw depth, one of `tdc_jax.data.render.SENSORS` ("stereo": the
        simulated active-stereo camera, `tdc-jax render --sensor stereo`).
    """

    dataset: str = "synthetic"
    root: str | None = None
    train_split: str = "train"
    val_split: str = "test"
    clearpose_val_category: str | None = None
    frame_gap: int = 40
    extrinsic_path: str | None = None
    augment: bool = False
    flip_prob: float = 0.0
    border_prob: float = 0.0
    border_right_prob: float = 0.0
    rgb_augment: bool = False
    depth_dropout_prob: float = 0.0
    depth_scale_range: tuple[float, float] | None = None
    crop_size: tuple[int, int] | None = None
    resize: str = "stretch"
    both_cameras: bool = False
    num_workers: int = 0
    synthetic_scenes: int = 12
    synthetic_perspectives: int = 6
    synthetic_spp: int = 16
    synthetic_seed: int = 0
    synthetic_aspects: tuple[str, ...] | None = None
    synthetic_size: tuple[int, int] | None = None
    synthetic_test_fraction: float = 0.2
    synthetic_version: int | None = None
    synthetic_sensor: str = "statistical"

    def __post_init__(self) -> None:
        from tdc_jax.data.render import SENSORS

        if self.dataset not in DATASETS:
            raise ValueError(f"data.dataset={self.dataset!r}: expected one of {DATASETS}")
        if self.dataset != "synthetic" and not self.root:
            raise ValueError(f"data.dataset={self.dataset!r} needs data.root (the dataset directory)")
        for name in ("flip_prob", "border_prob", "border_right_prob", "depth_dropout_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"data.{name}={getattr(self, name)}: must be in [0, 1]")
        if self.synthetic_sensor not in SENSORS:
            raise ValueError(f"data.synthetic_sensor={self.synthetic_sensor!r}: expected one of {SENSORS}")
        if self.num_workers < 0:
            raise ValueError(f"data.num_workers={self.num_workers}: must be >= 0")
        if self.resize not in ("stretch", "crop"):
            raise ValueError(f"data.resize={self.resize!r}: expected 'stretch' or 'crop'")
        if self.crop_size is not None:
            crop = tuple(self.crop_size)
            if len(crop) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 8 for v in crop):
                raise ValueError(f"data.crop_size={self.crop_size!r}: expected (W, H), integers >= 8")
            object.__setattr__(self, "crop_size", crop)
        if self.depth_scale_range is not None:
            scale = tuple(float(v) for v in self.depth_scale_range)
            if len(scale) != 2 or not 0 < scale[0] <= scale[1]:
                raise ValueError(
                    f"data.depth_scale_range={self.depth_scale_range!r}: expected (lo, hi), 0 < lo <= hi"
                )
            object.__setattr__(self, "depth_scale_range", scale)
        if self.synthetic_aspects is not None:
            object.__setattr__(self, "synthetic_aspects", tuple(self.synthetic_aspects))
        if self.synthetic_size is not None:
            object.__setattr__(self, "synthetic_size", tuple(self.synthetic_size))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (the paper's recipe: Adam, lr 1e-4, batch 4).

    Attributes:
      name: label of the recipe (printed and stored; not used for anything else).
      model, loss, data: the network, the loss weights (paper: 1, 0.8, 0.5, 0.0005) and the data source.
      batch_size: global batch (all processes and devices together); must divide by the device count.
      steps: number of optimizer steps; epochs: when set, overrides `steps` with
        ceil(epochs * len(train set) / batch_size) (the paper's recipes are stated in epochs).
      learning_rate: peak Adam learning rate; lr_schedule: "constant" or "cosine" (decay to 0 at the end);
        warmup_steps: linear warm-up from 0; grad_clip_norm: global-norm clipping (None = off).
      seed: parameter init, data order and step RNG all derive from it.
      init_from: start from trained weights instead of the seeded init (fine-tuning; the optimizer starts
        fresh): a run directory (its latest checkpoint) or a weights file (`inference.weights_of`'s layout
        in an .npz, as `tdc_jax.pretrained.weights_file(NAME)` ships; `tdc-jax train` also takes
        "pretrained:NAME"). The network must have the same weight shapes. A resumed run ignores it: its
        checkpoint holds the weights.
      log_every: steps between metrics.jsonl / TensorBoard records (each is the mean over those steps).
      checkpoint_every: steps between checkpoints (one is always written at the end);
        keep_checkpoints: how many recent checkpoints survive.
      eval_every: steps between validations (0 = only at the end); eval_batches: validation batches per
        validation (None = the whole split, 0 = no validation at all); eval_batch_size: validation batch;
        eval_images: images written at the final validation.
    """

    name: str = "custom"
    model: ModelConfig = dataclasses.field(default_factory=lambda: ModelConfig.preset("small"))
    loss: LossWeights = dataclasses.field(default_factory=LossWeights)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    batch_size: int = 4
    steps: int = 1000
    epochs: float | None = None
    learning_rate: float = 1e-4
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    grad_clip_norm: float | None = None
    seed: int = 0
    init_from: str | None = None
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    eval_every: int = 0
    eval_batches: int | None = None
    eval_batch_size: int = 4
    eval_images: int = 8

    def __post_init__(self) -> None:
        positive = (
            "batch_size",
            "steps",
            "log_every",
            "checkpoint_every",
            "keep_checkpoints",
            "eval_batch_size",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)}: must be >= 1")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError(f"TrainConfig.epochs={self.epochs}: must be > 0 (or None to use steps)")
        if self.learning_rate <= 0:
            raise ValueError(f"TrainConfig.learning_rate={self.learning_rate}: must be > 0")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig.lr_schedule={self.lr_schedule!r}: expected one of {LR_SCHEDULES}")
        if self.grad_clip_norm is not None and self.grad_clip_norm <= 0:
            raise ValueError(f"TrainConfig.grad_clip_norm={self.grad_clip_norm}: must be > 0 or None")
        for name in ("warmup_steps", "eval_every", "eval_images"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)}: must be >= 0")
        if self.eval_batches is not None and self.eval_batches < 0:
            raise ValueError(f"TrainConfig.eval_batches={self.eval_batches}: must be >= 0 or None")
        if self.init_from is not None and not str(self.init_from).strip():
            raise ValueError("TrainConfig.init_from='': expected a run directory, a weights file or None")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"TrainConfig.seed={self.seed}: must be in [0, 2**32) (the data order's seed)")
        if self.data.dataset != "clearpose" and self.model.num_source_views != 1:
            raise ValueError(
                f"model.num_source_views={self.model.num_source_views}: data.dataset={self.data.dataset!r} "
                "has one source view per sample (TransCG's camera 2); more source views need ClearPose"
            )

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able nested dict (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "model":
                value = value.to_dict()
            elif dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of `to_dict`; unknown keys are an error (a config from a newer/older version)."""
        d = dict(d)
        _check_keys(cls, d, "TrainConfig")
        if "model" in d:
            d["model"] = ModelConfig.from_dict(d["model"])
        if "loss" in d:
            _check_keys(LossWeights, d["loss"], "TrainConfig.loss")
            d["loss"] = LossWeights(**d["loss"])
        if "data" in d:
            _check_keys(DataConfig, d["data"], "TrainConfig.data")
            d["data"] = DataConfig(**d["data"])
        return cls(**d)


def _check_keys(cls: type, d: dict[str, Any], what: str) -> None:
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{what}: unknown fields {sorted(unknown)}")


def config_names() -> list[str]:
    """The names of the installed configs (modules of `tdc_jax.configs` other than `common`)."""
    import pkgutil

    import tdc_jax.configs

    return sorted(m.name for m in pkgutil.iter_modules(tdc_jax.configs.__path__) if m.name != "common")


def config_argument(name: str) -> str:
    """The --config that loads the installed config whose TrainConfig is named `name`: `name` itself, or
    MODULE:VARIANT for a variant named MODULE_VARIANT (pretrained_v2 -> pretrained:v2); `name` unchanged
    when neither loads (a config from a file)."""
    module, _, variant = name.rpartition("_")
    for candidate in [name] + ([f"{module}:{variant}"] if module else []):
        try:
            if load_config(candidate).name == name:
                return candidate
        except (FileNotFoundError, ValueError):
            pass
    return name


def _config_module(name_or_path: str) -> tuple[Any, str | None]:
    """(module defining get_config, variant) of `NAME[:VARIANT]` (an installed config) or of a .py path.

    A name is looked up only among the installed configs, never in the current directory; a path is
    executed as Python (only pass files you trust).
    """
    path = Path(name_or_path).expanduser()
    if path.suffix == ".py" or path.parent != Path("."):
        if path.is_dir():
            raise FileNotFoundError(f"--config {path} is a directory; give a config name or a .py file")
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} does not exist")
        spec = importlib.util.spec_from_file_location(f"tdc_jax_config_{path.stem}", path)
        if spec is None or spec.loader is None:
            raise ValueError(f"config file {path}: cannot be imported as a Python module")
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except Exception as e:  # noqa: BLE001 -- the user's file: any error, named in one line
            raise ValueError(f"config file {path}: {_error_in(e, path)}") from e
        return module, None
    name, _, variant = name_or_path.partition(":")
    if name not in config_names():
        raise FileNotFoundError(f"no config named {name!r}; known configs: {config_names()}")
    return importlib.import_module(f"tdc_jax.configs.{name}"), variant or None


def _error_in(error: BaseException, path: str | Path | None) -> str:
    """`error` in one line, with the line of the file `path` it was raised at (a syntax error's own line,
    and its file when that is another one)."""
    import traceback

    def same(filename: str | None) -> bool:
        return bool(path and filename) and Path(filename).resolve() == Path(path).resolve()

    if isinstance(error, SyntaxError):
        where = "" if same(error.filename) else f"{error.filename} "
        return f"{where}line {error.lineno}: SyntaxError: {error.msg}"
    lines = [f.lineno for f in traceback.extract_tb(error.__traceback__) if same(f.filename)]
    where = f"line {lines[-1]}: " if lines else ""
    return f"{where}{type(error).__name__}: {error}"


def _parse_value(text: str, current: Any, key: str) -> Any:
    """A literal (number, tuple, True/None, quoted string) or else the raw string, checked against the
    field's current type so `steps=10` stays an int and `learning_rate=1` becomes a float."""
    lowered = text.strip().lower()
    if lowered in ("none", "null"):
        return None
    if lowered in ("true", "false"):
        value: Any = lowered == "true"
    else:
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"override {key}={text!r}: expected true or false")
        return value
    if isinstance(current, tuple):
        if not isinstance(value, list | tuple):
            raise ValueError(f"override {key}={text!r}: expected a tuple like {current}")
        return tuple(value)
    if isinstance(current, int | float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"override {key}={text!r}: expected a number")
        if isinstance(current, int) and not float(value).is_integer():
            raise ValueError(f"override {key}={text!r}: expected an integer")
        return type(current)(value)
    return value


def apply_overrides(config: TrainConfig, overrides: Sequence[str]) -> TrainConfig:
    """Apply `key=value` overrides (dotted keys reach nested groups); unknown keys are an error.

    Every override is applied before anything is validated, so `data.dataset=transcg data.root=/x`
    works in either order; the result is then validated as one config.
    """
    tree = config.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value (e.g. model.num_planes=8)")
        key, text = (part.strip() for part in item.split("=", 1))
        *groups, field = key.split(".")
        obj: Any = config
        node = tree
        for g in groups:
            if not dataclasses.is_dataclass(obj) or g not in node:
                raise ValueError(f"override {key!r}: {type(obj).__name__} has no group {g!r}")
            obj, node = getattr(obj, g), node[g]
            if not dataclasses.is_dataclass(obj):
                raise ValueError(f"override {key!r}: {g} is not a group of fields")
        names = {f.name for f in dataclasses.fields(obj)}
        if field not in names:
            raise ValueError(
                f"override {key!r}: {type(obj).__name__} has no field {field!r}; fields: {sorted(names)}"
            )
        current = getattr(obj, field)
        if dataclasses.is_dataclass(current):
            raise ValueError(
                f"override {key!r}: {field} is a group; set one of its fields ({key}.<field>=...)"
            )
        node[field] = _parse_value(text, current, key)
    return TrainConfig.from_dict(tree)


def load_config(name_or_path: str, overrides: Sequence[str] = ()) -> TrainConfig:
    """Load config `NAME[:VARIANT]` from `tdc_jax.configs` (or a .py file path) and apply `key=value`
    overrides.

    Raises FileNotFoundError for a missing file/name, ValueError for a file without `get_config()`
    returning a TrainConfig, an unknown variant or a bad override.
    """
    module, variant = _config_module(name_or_path)
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ValueError(f"config {name_or_path}: defines no get_config() function")
    try:
        config = get_config(variant) if variant is not None else get_config()
    except ValueError:
        raise  # our configs' own refusals (an unknown variant) already say what is wrong
    except Exception as e:  # noqa: BLE001 -- a config file's get_config() may raise anything
        raise ValueError(
            f"config {name_or_path}: get_config() failed: {_error_in(e, module.__file__)}"
        ) from e
    if not isinstance(config, TrainConfig):
        raise ValueError(
            f"config {name_or_path}: get_config() returned {type(config).__name__}, not TrainConfig"
        )
    return apply_overrides(config, overrides)
