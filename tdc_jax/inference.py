"""The jitted eval-mode forward pass of a network, and the maps it hands back to the host.

`evaluate` (scoring a test set) and `predict` (the user's own frames) both stand on this module; it
imports only the model, so it stands below training (a run's network comes from
`tdc_jax.train.checkpoint.load_run`):

    maps = forward_maps(model, batch)                # (B, H, W) numpy-able maps, MAP_KEYS
    network = Network.of(model)                      # or Network(config, weights): no module built
    maps = network(batch)                            # the same maps, its program cached on disk

`batch` is a dict of numeric arrays with a leading batch axis in the layout of `tdc_jax.data.schema`
(string ids must stay on the host). Without a "mask" key, or with `predicted_mask=True`, a network with a
mask head feeds its own predicted transparent mask to the single-view branch.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pickle
import platform
import threading
import zipfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import flax
import jax
import jaxlib
import numpy as np
from flax import nnx

from tdc_jax import files
from tdc_jax.cache import user_cache_dir

# The per-pixel maps the forward pass hands back to the host (not the (B, D, H, W) probability volumes).
PRED_KEYS: tuple[str, ...] = ("depth", "depth_single", "depth_multi")
MAP_KEYS: tuple[str, ...] = (*PRED_KEYS, "conf_multi", "conf_single")
# Also returned when the network has a mask head: the predicted mask probability and the mask it was fed.
MASK_KEYS: tuple[str, ...] = ("mask_prob", "mask_input")


@functools.partial(jax.jit, static_argnums=(0, 3))
def forward_split(
    graphdef: nnx.GraphDef, state: nnx.State, batch: dict[str, jax.Array], predicted_mask: bool
) -> dict[str, jax.Array]:
    """`forward_maps` on a model already split by `eval_split` (loops over many batches split once)."""
    return _maps(nnx.merge(graphdef, state)(batch, predicted_mask=predicted_mask))


def _maps(out: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    maps = {k: out[k] for k in MAP_KEYS}
    if "mask_logits" in out:
        maps["mask_prob"] = jax.nn.sigmoid(out["mask_logits"])
    if "mask_input" in out:
        maps["mask_input"] = out["mask_input"]
    return maps


def eval_split(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State]:
    """GraphDef + state of `model` in eval mode, through a view: the caller's module is not modified."""
    view = nnx.view(model, deterministic=True, use_running_average=True, raise_if_not_found=False)
    return nnx.split(view)


def forward_maps(
    model: nnx.Module, batch: Mapping[str, np.ndarray], *, predicted_mask: bool = False
) -> dict[str, jax.Array]:
    """Jitted eval-mode forward pass: batch (leading B, numeric arrays only) -> maps (B, H, W).

    Returns MAP_KEYS (float32), plus MASK_KEYS when the network has a mask head ("mask_prob" float32 in
    [0, 1], "mask_input" bool: the mask the single-view branch was fed). One compiled program per
    (network structure, batch shapes, predicted_mask): the jit cache is keyed on the static GraphDef, so
    reloading a checkpoint of the same network reuses it.
    """
    graphdef, state = eval_split(model)
    return forward_split(graphdef, state, dict(batch), predicted_mask)


# ----------------------------------------------------------------------------------------------------------
# Weights by path, and networks whose forward programs are cached on disk


def _weight_vars(state: nnx.State) -> dict[str, nnx.Variable]:
    """{dotted path: variable} of every parameter and BatchNorm statistic in `state`."""
    return {
        ".".join(map(str, path)): var
        for path, var in nnx.to_flat_state(state)
        if isinstance(var, nnx.Param | nnx.BatchStat)
    }


def weights_of(model: nnx.Module) -> dict[str, np.ndarray]:
    """{dotted path: float32 array} of every parameter and BatchNorm statistic of `model`."""
    return {
        key: np.asarray(var.get_value(), np.float32) for key, var in _weight_vars(nnx.state(model)).items()
    }


def _listed(keys: list[str]) -> str:
    return ", ".join(keys[:3]) + (", ..." if len(keys) > 3 else "")


def weights_problem(model: nnx.Module, weights: Mapping[str, np.ndarray]) -> str | None:
    """Why `weights` do not fit `model` (arrays missing or unknown, or the first of the shapes that
    differ), None when they fit. `model` may be abstract (`nnx.eval_shape`): only its shapes are read."""
    have = {key: np.shape(var.get_value()) for key, var in _weight_vars(nnx.state(model)).items()}
    missing, unknown = sorted(set(have) - set(weights)), sorted(set(weights) - set(have))
    if missing or unknown:
        parts = [
            f"{len(keys)} {what} ({_listed(keys)})"
            for what, keys in (("of its arrays missing", missing), ("arrays it does not have", unknown))
            if keys
        ]
        return " and ".join(parts)
    differ = [key for key, shape in have.items() if np.shape(weights[key]) != shape]
    if differ:
        key = differ[0]
        return (
            f"{len(differ)} of its {len(have)} arrays of other shapes, e.g. {key} has shape "
            f"{np.shape(weights[key])}, the network {have[key]}"
        )
    return None


def set_weights(model: nnx.Module, weights: Mapping[str, np.ndarray]) -> None:
    """Set every parameter and BatchNorm statistic of `model` from `weights` (`weights_of`'s layout);
    ValueError (`weights_problem`) when they do not fit, before anything is changed."""
    if (problem := weights_problem(model, weights)) is not None:
        raise ValueError(f"the weights do not fit the network: {problem}")
    state = nnx.state(model)
    for key, var in _weight_vars(state).items():
        var.set_value(np.asarray(weights[key], np.float32))
    nnx.update(model, state)


def read_weights(path: str | Path) -> dict[str, np.ndarray]:
    """The weights in an .npz file of `weights_of`'s layout (a shipped network's weights.npz); ValueError
    naming the file when it is damaged or not such a file (a missing one is a FileNotFoundError)."""
    try:
        with np.load(path, allow_pickle=False) as weights:
            return {k: weights[k] for k in weights.files}
    except (ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        first = str(e).split(". ")[0] or "no message"
        raise ValueError(
            f"{path} is not a readable weights file, damaged or not an .npz ({type(e).__name__}: {first})"
        ) from e


@functools.cache
def _source_digest() -> str:
    """SHA-256 of tdc_jax's Python source: a cached program is never run by other code than traced it."""
    h = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        h.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


@functools.cache
def _host_digest() -> str:
    """The machine an executable was compiled for: XLA compiles CPU code for this processor's features, so
    a cache shared by other machines (a home directory on a cluster) must not hand theirs to this one."""
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    device = jax.devices()[0]
    return hashlib.sha256(f"{platform.machine()}|{flags}|{device.device_kind}".encode()).hexdigest()[:16]


_PROGRAMS: dict[str, jax.stages.Compiled | jax.stages.Wrapped] = {}  # this process's programs, by key
MAX_PROGRAMS = 64  # of each kind kept in the user cache, the newest (a program 0.2-2 MB, an executable 1-3)
_PROGRAMS_LOCK = threading.Lock()


def _keep_newest(folder: Path, pattern: str) -> None:
    for old in sorted(folder.glob(pattern), key=lambda f: f.stat().st_mtime)[:-MAX_PROGRAMS]:
        old.unlink(missing_ok=True)


def _compile_uncached(lowered: jax.stages.Lowered) -> jax.stages.Compiled:
    """Compile past JAX's persistent cache: an executable it hands back serialises without its code (the
    reload fails with "Function ... not found"). The cache is back on for every other compile."""
    from jax.experimental.compilation_cache import compilation_cache

    enabled = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()  # the cache's on/off is decided once per process, at its first use
    try:
        return lowered.compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", enabled)
        compilation_cache.reset_cache()


def _executable(blob: bytes) -> jax.stages.Compiled:
    from jax.experimental import serialize_executable

    return serialize_executable.deserialize_and_load(*pickle.loads(blob))


def _load_executable(key: str) -> jax.stages.Compiled | None:
    """The executable of `key` in the user cache; None when there is none or it is damaged."""
    try:
        return _executable((user_cache_dir() / "programs" / f"{key}.xla").read_bytes())
    except Exception:  # a cache: the caller compiles again
        return None


def _run_checked(program: jax.stages.Compiled, *args: object) -> dict[str, jax.Array] | None:
    """program(*args), finished; None when it fails at run time (an executable from disk that lacks its
    code, "Function ... not found"): the caller compiles again."""
    try:
        return jax.block_until_ready(program(*args))
    except jax.errors.JaxRuntimeError:
        return None


@dataclasses.dataclass
class Network:
    """An eval-mode network as `predict` runs it: its ModelConfig and its weights (`weights_of`).

    Calling it runs `forward_split`'s pass through a program exported with `jax.export` into
    `<user cache>/programs/KEY.jax`, and its compiled executable beside it (KEY.xla, serialised with
    `jax.experimental.serialize_executable`), keyed by all they depend on (the config, the weights' paths,
    shapes and dtypes, the batch's shapes, the outputs asked for, jax / jaxlib / flax, tdc_jax's source and
    the machine). A later process on the same shapes loads the executable: it neither traces, lowers nor
    compiles (0.15 s against 0.85 s for the exported program per pass on the 2-core CPU), and builds no
    module (`model`, built only when a program must be traced). The weights are the program's inputs, not
    constants: other weights of the same shapes share it. Both files are a cache: a damaged or unusable one
    is made again. (An executable is loaded with pickle: like JAX's own compilation cache, the cache
    directory must be the user's.)
    """

    config: object  # ModelConfig
    weights: Mapping[str, np.ndarray]
    model: nnx.Module | None = None
    # The error for weights that do not fit `config`, from `weights_problem`'s text: the one who read them
    # names the file and what to do (`pretrained.load_network`); None: `set_weights`' ValueError. Found
    # when a program is traced (a cached program was traced from weights of the same shapes).
    misfit: Callable[[str], Exception] | None = None

    @classmethod
    def of(cls, model: nnx.Module) -> Network:
        return cls(model.config, weights_of(model), model)

    def __post_init__(self) -> None:
        self.weights = jax.device_put(dict(self.weights))  # on the device once, in one transfer

    def __call__(self, batch: Mapping[str, np.ndarray], predicted_mask: bool = False) -> dict[str, jax.Array]:
        """Jitted eval-mode forward: batch (leading B, numeric arrays only) -> maps, as `forward_maps`."""
        return self._run("predicted_mask" if predicted_mask else "maps", batch)

    def mask_prob(self, batch: Mapping[str, np.ndarray]) -> jax.Array:
        """The mask head's probability (B, H, W) alone (`TDCNet.predict_mask`: no depth branch), from
        batch's rgb_ref and depth_raw."""
        return self._run("mask", {k: batch[k] for k in ("rgb_ref", "depth_raw")})["mask_prob"]

    def _run(self, mode: str, batch: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
        batch = {k: np.asarray(v) for k, v in batch.items()}
        key = self.program_key(batch, mode)
        with _PROGRAMS_LOCK:
            program = _PROGRAMS.get(key)
            if program is None:
                loaded = _load_executable(key)
                maps = None if loaded is None else _run_checked(loaded, self.weights, batch)
                if maps is None:
                    loaded, maps = self._compile(key, batch, mode)
                _PROGRAMS[key] = loaded
                if maps is not None:
                    return maps
                program = loaded
        return program(self.weights, batch)

    def _compile(
        self, key: str, batch: Mapping[str, np.ndarray], mode: str
    ) -> tuple[jax.stages.Compiled | jax.stages.Wrapped, dict[str, jax.Array] | None]:
        """(the program of `key` compiled here, its maps on `batch` when they were computed). Its
        executable is written for later processes once a copy reloaded from the bytes has run (that run's
        maps are the ones returned). A backend that cannot serialise executables compiles through JAX's
        persistent cache instead, as every later process on it then does."""
        from jax.experimental import serialize_executable

        wrapped = jax.jit(self._exported(key, batch, mode).call)
        if not getattr(jax.devices()[0].client, "supports_executable_serialization", True):
            return wrapped, None
        compiled = _compile_uncached(wrapped.lower(self.weights, batch))
        try:
            blob = pickle.dumps(serialize_executable.serialize(compiled))
            reloaded = _executable(blob)
            maps = _run_checked(reloaded, self.weights, batch)
        except Exception:  # not serialisable after all: later processes compile again
            return compiled, None
        if maps is None:
            return compiled, None
        folder = user_cache_dir() / "programs"
        try:
            files.write_bytes(folder / f"{key}.xla", blob)
            _keep_newest(folder, "*.xla")
        except OSError:  # an unwritable cache costs the next process a compile, nothing else
            pass
        return reloaded, maps

    def program_key(self, batch: Mapping[str, np.ndarray], mode: str) -> str:
        """The cache key of the program of `mode` ("maps", "predicted_mask" or "mask") on batch's shapes."""
        spec = {
            "config": self.config.to_dict(),
            "weights": sorted((k, list(v.shape), str(v.dtype)) for k, v in self.weights.items()),
            "batch": sorted((k, list(np.shape(v)), str(np.asarray(v).dtype)) for k, v in batch.items()),
            "mode": mode,
            "versions": [jax.__version__, jaxlib.__version__, flax.__version__, jax.default_backend()],
            "source": _source_digest(),
            "host": _host_digest(),
        }
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:40]

    def _exported(self, key: str, batch: Mapping[str, np.ndarray], mode: str) -> jax.export.Exported:
        folder = user_cache_dir() / "programs"
        path = folder / f"{key}.jax"
        try:
            return jax.export.deserialize(bytearray(path.read_bytes()))
        except Exception:  # none yet, or a damaged file (a cache: trace it again and replace it)
            pass
        exported = jax.export.export(jax.jit(self._forward_fn(mode)))(
            jax.tree.map(lambda v: jax.ShapeDtypeStruct(v.shape, v.dtype), self.weights),
            {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch.items()},
        )
        try:
            files.write_bytes(path, bytes(exported.serialize()))
            _keep_newest(folder, "*.jax")
        except OSError:  # an unwritable cache costs the next process a trace, nothing else
            pass
        return exported

    def _forward_fn(self, mode: str):
        if self.model is None:
            from tdc_jax.model import TDCNet

            model = TDCNet(self.config, rngs=nnx.Rngs(0))
            weights = {k: np.asarray(v) for k, v in self.weights.items()}
            if self.misfit is not None and (problem := weights_problem(model, weights)) is not None:
                raise self.misfit(problem)
            set_weights(model, weights)
            self.model = model
        graphdef, state = eval_split(self.model)
        flat = list(nnx.to_flat_state(state))

        def forward(weights: dict[str, jax.Array], batch: dict[str, jax.Array]) -> dict[str, jax.Array]:
            named = ((p, v, ".".join(map(str, p))) for p, v in flat)
            given = [(p, v.replace(weights[k]) if k in weights else v) for p, v, k in named]
            model = nnx.merge(graphdef, nnx.from_flat_state(given))
            if mode == "mask":
                return {"mask_prob": jax.nn.sigmoid(model.predict_mask(batch))}
            return _maps(model(batch, predicted_mask=mode == "predicted_mask"))

        return forward


__all__ = [
    "MAP_KEYS",
    "MASK_KEYS",
    "PRED_KEYS",
    "Network",
    "eval_split",
    "forward_maps",
    "forward_split",
    "read_weights",
    "set_weights",
    "weights_of",
    "weights_problem",
]
