"""The training loop: config -> data -> sharded state -> jitted step, with checkpoints, logs and validation.

    train(config, workdir)  =  open_run (check everything, then lock and prepare the run directory)
                             -> run_steps (the step loop: checkpoints, logs, validation, signals)
                             -> finish (final validation, loss curve, summary.json)

The run directory's contents and rules are in `tdc_jax.train.rundir`.

Robustness: everything that can be checked (the run directory, the data, the batch size, a resumed run's
config) is checked before anything is deleted or compiled; metrics of step N are fetched after step N+1
is dispatched (the host never stalls the device); a non-finite loss or gradient stops the run naming the
step, before any checkpoint of the bad state; SIGINT/SIGTERM finish the current step, save a checkpoint
and exit (`tdc_jax.train.signals`); only process 0 logs and writes files other than checkpoints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import IO, Any

import jax
import numpy as np
from tqdm import tqdm

from tdc_jax import files
from tdc_jax.cache import enable_compilation_cache
from tdc_jax.data import sources
from tdc_jax.data.check import raw_depth_in_range_problem
from tdc_jax.data.schema import ARRAY_KEYS
from tdc_jax.train import distributed, inputs, rundir, signals
from tdc_jax.train.checkpoint import (
    CHECKPOINT_DIR,
    Checkpointer,
    CorruptCheckpointError,
    check_same_model,
    start_weights,
)
from tdc_jax.train.config import TrainConfig, config_argument
from tdc_jax.train.state import (
    TrainState,
    abstract_train_state,
    create_train_state,
    make_optimizer,
    merge_model,
    train_graphdef,
)
from tdc_jax.train.step import jit_train_step, make_train_step

# Training samples looked at before compiling: a set without a single transparent pixel cannot train.
MASK_PROBE_SAMPLES = 16
# The keys of a training record that are not the loss or one of its terms: the step's own metrics besides
# them (train/step.py) and the log's. Named by exclusion so that a term the loss gains is never left out.
NOT_LOSS_TERMS = frozenset({"step", "grad_norm", "lr", "steps_per_sec"})


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN/inf loss or gradient; `step` is the 1-based step that produced it."""

    def __init__(self, step: int, metrics: Mapping[str, float], last_checkpoint: int | None, where: Path):
        self.step, self.metrics = step, dict(metrics)
        self.last_checkpoint, self.where = last_checkpoint, where
        bad = ", ".join(f"{k}={v}" for k, v in metrics.items() if not math.isfinite(v))
        kept = f"the last good checkpoint is step {last_checkpoint}" if last_checkpoint else "no checkpoint"
        super().__init__(
            f"non-finite training metrics at step {step} ({bad}); stopped. {kept} in {where}. Check the "
            "data (NaN/inf in inputs), lower the learning rate or set grad_clip_norm, then rerun to resume."
        )

    def __reduce__(self) -> tuple:  # picklable, like every error of ours
        return type(self), (self.step, self.metrics, self.last_checkpoint, self.where)


def itstime(step: int, every: int, total: int, *, last: bool = True) -> bool:
    """Whether a periodic action is due after `step` (big_vision's `itstime`): every `every` steps
    (0 = never periodically) and, with `last`, after the final step."""
    return (every > 0 and step % every == 0) or (last and step == total)


def _sync(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _say(msg: str) -> None:
    """Print on process 0 only, without tearing an active progress bar."""
    if distributed.is_main_process():
        tqdm.write(msg)


def _warn(msg: str) -> None:
    if distributed.is_main_process():
        tqdm.write(f"warning: {msg}", file=sys.stderr)


def _check_sources(config: TrainConfig, train_source: Any, val_source: Any) -> None:
    """Refuse data that cannot train or validate, before anything is compiled."""
    if len(train_source) == 0:
        raise ValueError(f"the training split {config.data.train_split!r} has no samples ({train_source!r})")
    if len(train_source) < config.batch_size:
        raise ValueError(
            f"the training set has {len(train_source)} samples, fewer than batch_size={config.batch_size}"
        )
    if config.eval_batches != 0 and len(val_source) == 0:
        raise ValueError(
            f"the validation split {config.data.val_split!r} has no samples ({val_source!r}); "
            "set eval_batches=0 to train without validation"
        )
    probe = np.unique(np.linspace(0, len(train_source) - 1, MASK_PROBE_SAMPLES).astype(int))
    samples = [train_source[int(i)] for i in probe]
    if not any(np.asarray(s["mask"]).any() for s in samples):
        raise ValueError(
            f"none of {len(probe)} training samples spread over the set has a transparent pixel with valid "
            "ground truth: the loss would be 0. Check the masks (tdc-jax check-data)."
        )
    # The readers set raw depth outside the plane range to 0: what is left lies in it.
    in_range = sum(int((np.asarray(s["depth_raw"]) > 0).sum()) for s in samples)
    d_range = (config.model.depth_min, config.model.depth_max)
    what = "training samples spread over the set"
    if (problem := raw_depth_in_range_problem(in_range, len(probe), what, d_range)) is not None:
        fmt = " --format clearpose" if config.data.dataset == "clearpose" else ""
        raise ValueError(
            f"{problem} (depth in other units, or all zero?). `tdc-jax check-data {config.data.root}{fmt} "
            f"--depth-range {d_range[0]:g} {d_range[1]:g}` names the depth's range and a scale that fits."
        )


def _refuse_another_run(
    saved: TrainConfig, config: TrainConfig, workdir: Path, intended: Collection[str]
) -> None:
    """A resumed run must be the same run: same network; a changed data root only when asked for."""
    check_same_model(saved, config, workdir)
    if saved.data.root != config.data.root and "data.root" not in intended:
        raise ValueError(
            f"the run in {workdir} trained on data.root={saved.data.root!r}, not {config.data.root!r}; "
            "pass --set data.root=... to change it on purpose, or use another --workdir"
        )


def _refuse_another_run_early(config: TrainConfig, workdir: Path, intended: Collection[str]) -> None:
    """`_refuse_another_run` against the latest checkpoint, read without taking the run: the data (maybe
    minutes of rendering) is prepared only for a run that can resume. An unreadable config is left to the
    start, which falls back to an older checkpoint."""
    reader = Checkpointer.of_run(workdir)
    try:
        if reader.latest_step() is not None:
            _refuse_another_run(reader.read_config(), config, workdir, intended)
    except CorruptCheckpointError:
        pass
    finally:
        reader.close()


def _check_resume(saved: TrainConfig, config: TrainConfig, workdir: Path, intended: Collection[str]) -> None:
    """`_refuse_another_run`, then a warning naming every other change."""
    _refuse_another_run(saved, config, workdir, intended)
    a, b = _flat(saved.to_dict()), _flat(config.to_dict())
    changed = {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}
    if changed:
        _warn(
            "resuming with a config that differs from the checkpoint's: "
            + ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in changed.items())
        )


def _flat(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _trained_with(init_from: Path) -> str:
    """The --config that the weights `init_from` names were trained with, from the config.json that a run
    directory holds and that a network folder holds beside its weights."""
    saved = (init_from if init_from.is_dir() else init_from.parent) / "config.json"
    try:
        return f"--config {config_argument(json.loads(saved.read_text())['name'])} (the config in {saved})"
    except (OSError, ValueError, KeyError, TypeError):
        return "the config they were trained with"


def _check_init_from(config: TrainConfig) -> None:
    """Refuse an init_from that names nothing usable or weights that do not fit config's network, before
    any data is read or anything is cleared (the weights are read again when the state is made)."""
    from flax import nnx

    from tdc_jax.inference import weights_problem
    from tdc_jax.model import TDCNet

    try:
        weights = start_weights(config.init_from)
    except (ValueError, OSError) as e:
        raise ValueError(f"init_from={config.init_from!r}: {e}") from e
    network = nnx.eval_shape(lambda: TDCNet(config.model, rngs=nnx.Rngs(0)))  # shapes only: no init
    if (problem := weights_problem(network, weights)) is not None:
        raise ValueError(
            f"init_from={config.init_from!r}: the weights do not fit the network of config {config.name} "
            f"({problem}). Train with the config they were trained with: "
            f"{_trained_with(Path(config.init_from))}"
        )


@dataclasses.dataclass
class Run:
    """Everything `open_run` prepared for the step loop."""

    config: TrainConfig
    workdir: Path
    main: bool
    mesh: Any
    train_source: Any
    val_source: Any
    steps: int
    graphdef: Any
    step_fn: Any
    rng: jax.Array
    ckpt: Checkpointer
    iterator: Any
    start: int
    state: TrainState
    log: rundir.MetricsLog
    lock: IO[str] | None

    def close(self) -> None:
        """Wait for the last checkpoint (its failure is raised) and release everything, in any case."""
        with contextlib.ExitStack() as closing:  # runs the callbacks last-in first-out
            if self.lock is not None:
                closing.callback(self.lock.close)
            closing.callback(self.log.close)
            closing.callback(self.ckpt.close)


def _resumable_step(ckpt: Checkpointer, config: TrainConfig, workdir: Path, intended: Collection[str]) -> int:
    """The latest checkpoint step after checking its config against `config` (0: none; -1: its config is
    unreadable, so `restore_latest` must fall back)."""
    latest = ckpt.latest_step() or 0
    try:
        if latest:
            _check_resume(ckpt.read_config(latest), config, workdir, intended)
    except CorruptCheckpointError:
        return -1
    return latest


def _finished_summary(workdir: Path) -> dict[str, Any] | None:
    """summary.json of a finished run; None without one. An unreadable one is named in a warning and
    treated as missing: the run then validates again and rewrites it."""
    path = workdir / "summary.json"
    if not path.exists():
        return None
    try:
        summary = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        summary, problem = None, f"is unreadable ({e})"
    else:
        problem = f"holds a {type(summary).__name__}, not a run summary"
    if isinstance(summary, dict):
        return summary
    _warn(f"{path} {problem}; validating the finished run again to rewrite it")
    return None


def _restore_or_init(
    ckpt: Checkpointer, latest: int, config: TrainConfig, tx: Any, repl: Any, iterator: Any, **check: Any
) -> tuple[int, TrainState]:
    """(step, state) of the newest checkpoint that verifies (corrupt newer ones are named and moved
    aside), with `iterator` moved to its position; (0, a fresh state: seeded, or config.init_from's
    weights) without checkpoints."""
    restored = (
        ckpt.restore_latest(abstract_train_state(config, tx, repl), iterator, warn=_warn) if latest else None
    )
    if restored is None:
        if config.init_from is None:
            return 0, create_train_state(config, tx, repl)
        _say(f"starting from the weights of {config.init_from}")
        try:
            return 0, create_train_state(config, tx, repl, start_weights(config.init_from))
        except ValueError as e:
            raise ValueError(f"init_from={config.init_from!r}: {e}") from e
    start, state = restored
    if start != latest:
        _check_resume(ckpt.read_config(start), config, **check)
    _say(f"resuming {check['workdir']} from step {start}")
    return start, state


def open_run(
    config: TrainConfig,
    workdir: Path,
    *,
    overwrite: bool,
    train_source: Any | None,
    val_source: Any | None,
    intended: Collection[str],
    progress: bool = True,
) -> Run | dict[str, Any]:
    """Check the run directory, the data and a resumed run's config; only then lock the directory, clear
    it (overwrite) and build the state. Returns the Run, or the summary of a run that is already finished."""
    main = distributed.is_main_process()
    if main:
        rundir.check_workdir(workdir, overwrite)
    if (workdir / CHECKPOINT_DIR).is_dir() and not overwrite:
        _refuse_another_run_early(config, workdir, intended)
    if config.init_from is not None:  # before --overwrite clears anything
        _check_init_from(config)
    with signals.raising():  # nothing to save yet: a signal stops a render at once
        if train_source is None:
            train_source = sources.build(
                config.data, config.model, config.data.train_split, progress=progress
            )
        if val_source is None:
            val_source = sources.build(config.data, config.model, config.data.val_split, progress=progress)
    _check_sources(config, train_source, val_source)
    mesh = distributed.make_mesh()
    local_bs = distributed.local_batch_size(config.batch_size, mesh)
    existed = workdir.exists()
    new = main and not (existed and any(workdir.iterdir()))
    with contextlib.ExitStack() as opened:  # closes what was opened unless the Run takes it over
        lock = rundir.lock(workdir) if main else None
        if lock is not None:
            opened.callback(lock.close)
        if new:  # a run that cannot start leaves nothing behind (removed before the lock is let go)
            opened.push(lambda failed, *_: rundir.remove_unstarted(workdir, existed) if failed else None)
        if main and overwrite:
            rundir.clear_artefacts(workdir)
        _sync("tdc-jax workdir ready")
        steps = inputs.total_steps(config, len(train_source))
        ckpt = Checkpointer(workdir / CHECKPOINT_DIR, keep=config.keep_checkpoints)
        opened.callback(ckpt.close)
        latest = _resumable_step(ckpt, config, workdir, intended)
        summary = _finished_summary(workdir) if latest >= steps else None
        if summary is not None:  # finished: report it, restore nothing
            _say(
                f"{workdir} already holds a finished run ({latest} steps; config asks for {steps}). Pass a "
                "larger --steps to train on, or --overwrite to start afresh.\n"
                + _format_val(summary.get("val"))
            )
            return summary
        tx, schedule = make_optimizer(config, steps)
        repl = distributed.replicated(mesh)
        iterator = inputs.train_iterator(train_source, config, local_bs)
        start, state = _restore_or_init(
            ckpt, latest, config, tx, repl, iterator, workdir=workdir, intended=intended
        )
        if main:
            files.write_json(workdir / "config.json", config.to_dict())
        graphdef = train_graphdef(config.model)
        step_fn = jit_train_step(
            make_train_step(graphdef, tx, schedule, config.loss), repl, distributed.batch_sharding(mesh)
        )
        # Made by a jitted function so that it is a global array even when the mesh spans several processes.
        rng = jax.jit(lambda: jax.random.key(config.seed), out_shardings=repl)()
        log = rundir.MetricsLog(workdir, start, enabled=main)
        opened.pop_all()
    _say(
        f"training {config.name}: {steps} steps from step {start}, batch {config.batch_size} on "
        f"{mesh.devices.size} device(s) ({jax.process_count()} process(es)), {len(train_source)} train / "
        f"{len(val_source)} val samples"
    )
    return Run(config, workdir, main, mesh, train_source, val_source, steps, graphdef, step_fn, rng, ckpt,
               iterator, start, state, log, lock)  # fmt: skip


def _validate(run: Run, step: int, *, images: bool, progress: bool) -> dict[str, Any]:
    """Score the current network on the validation set (process 0, on its first device)."""
    from tdc_jax.train.evaluate import evaluate

    config = run.config
    model = merge_model(run.graphdef, distributed.local_copy(run.state), train=False)
    image_dir = run.workdir / "images" / f"step_{step}" if images and config.eval_images else None
    return evaluate(
        model,
        inputs.eval_batches(run.val_source, config.eval_batch_size, config.eval_batches),
        image_dir=image_dir,
        max_images=config.eval_images,
        progress=progress,
    )


def _flatten_val(result: Mapping[str, Any]) -> dict[str, float]:
    flat = {
        f"val/{row}/{k}": float(v)
        for row, metrics in result["rows"].items()
        for k, v in metrics.items()
        if isinstance(v, int | float | np.floating | np.integer)
    }
    if result.get("mask_iou") is not None:
        flat["val/mask_iou"] = float(result["mask_iou"])
    return flat


def _format_val(result: Mapping[str, Any] | None) -> str:
    from tdc_jax.train.evaluate import format_result

    return format_result(result) if result else "(no validation)"


def _host_metrics(metrics: Mapping[str, jax.Array]) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(dict(metrics)).items()}


class _StepLog:
    """Host side of the dispatched steps: fetch metrics one step late, stop on non-finite values, log the
    mean every `log_every` steps, drive the progress bar."""

    def __init__(self, run: Run, bar: tqdm):
        self.run, self.bar = run, bar
        self.window: list[dict[str, float]] = []
        self.pending: tuple[int, Any] | None = None
        self.last_ckpt = run.start or None
        self.t0 = self.t_window = time.perf_counter()

    def push(self, step: int, metrics: Any) -> None:
        """Queue step `step`'s metrics and settle the previous step's (now that `step` is dispatched)."""
        self.settle()
        self.pending = (step, metrics)

    def settle(self) -> None:
        if self.pending is None:
            return
        (n, device_metrics), self.pending = self.pending, None
        run = self.run
        m = _host_metrics(device_metrics)
        if not all(math.isfinite(v) for v in m.values()):
            raise NonFiniteLossError(n, m, self.last_ckpt, run.workdir / CHECKPOINT_DIR)
        if n == run.start + 1:
            _say(f"first step (compile + run) took {time.perf_counter() - self.t0:.1f} s")
        self.window.append(m)
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{m['loss']:.4f}")
        if itstime(n, run.config.log_every, run.steps):
            now = time.perf_counter()
            rec = {"step": n, **{k: float(np.mean([w[k] for w in self.window])) for k in self.window[0]}}
            rec["steps_per_sec"] = len(self.window) / max(now - self.t_window, 1e-9)
            run.log.write(rec)
            self.window.clear()
            self.t_window = now


def run_steps(run: Run, *, progress: bool) -> tuple[int, str | None]:
    """The step loop from `run.start` to `run.steps`; returns (last step, the stopping signal or None)."""
    config, step = run.config, run.start
    bar = tqdm(
        total=run.steps, initial=step, disable=not (progress and run.main), unit="step", dynamic_ncols=True
    )
    steps_log = _StepLog(run, bar)
    try:
        with signals.stop_on_signals() as should_stop:
            while step < run.steps:
                interrupted = should_stop(step)
                if interrupted:
                    if step > 0 and steps_log.last_ckpt != step:
                        steps_log.settle()
                        run.ckpt.save(step, run.state, run.iterator, config)
                    return step, interrupted
                batch = next(run.iterator)
                batch = distributed.to_global({k: batch[k] for k in ARRAY_KEYS}, run.mesh)
                run.state, metrics = run.step_fn(run.state, batch, run.rng)
                step += 1
                steps_log.push(step, metrics)
                if itstime(step, config.checkpoint_every, run.steps):
                    steps_log.settle()  # never checkpoint a state whose metrics are not known finite
                    run.ckpt.save(step, run.state, run.iterator, config)
                    steps_log.last_ckpt = step
                if config.eval_batches != 0 and itstime(step, config.eval_every, run.steps, last=False):
                    steps_log.settle()
                    if run.main:
                        result = _validate(run, step, images=False, progress=False)
                        run.log.write({"step": step, **_flatten_val(result)})
                        _say(f"validation at step {step}:\n{_format_val(result)}")
                    _sync(f"tdc-jax validated {step}")
            steps_log.settle()
    finally:
        bar.close()
    return step, None


def finish(run: Run, step: int, *, progress: bool) -> dict[str, Any]:
    """Final validation (with images), the loss curve and summary.json (process 0)."""
    run.ckpt.wait()  # the final checkpoint is on disk (or its failure raised) before anything says finished
    config = run.config
    summary: dict[str, Any] = {
        "step": step,
        "name": config.name,
        "params_sha256": params_fingerprint(run.state),
    }
    train_recs = run.log.train_records()
    if train_recs:
        summary["train"] = train_recs[-1]
    if run.main:
        if train_recs:
            _write_loss_curve(train_recs, run.workdir / "loss_curve.png", config.name)
        message = f"finished {config.name} at step {step}."
        if config.eval_batches != 0:
            result = _validate(run, step, images=True, progress=progress)
            run.log.write({"step": step, **_flatten_val(result)})
            summary["val"] = result
            summary["images"] = str(run.workdir / "images" / f"step_{step}")
            message += f" Validation ({len(run.val_source)} samples):\n{_format_val(result)}"
            message += f"\nrun directory: {run.workdir} (metrics.jsonl, loss_curve.png, images/step_{step}/)"
        else:
            message += f"\nrun directory: {run.workdir} (metrics.jsonl, loss_curve.png; no validation)"
        files.write_json(run.workdir / "summary.json", summary)
        _say(message)
    _sync("tdc-jax finished")
    return summary


def train(
    config: TrainConfig,
    workdir: str | Path,
    *,
    overwrite: bool = False,
    train_source: Any | None = None,
    val_source: Any | None = None,
    progress: bool = True,
    intended: Collection[str] = (),
) -> dict[str, Any]:
    """Train (or resume) `config` in `workdir`; returns the run summary (also written to summary.json).

    train_source / val_source: grain random-access sources overriding `config.data` (notebooks, tests).
    intended: dotted config keys the user changed on purpose (`--set`); a resumed run refuses a changed
    data.root otherwise. Raises NonFiniteLossError on NaN/inf, ValueError for bad data or a checkpoint of
    a different model config, FileExistsError for a non-run directory, rundir.RunLockedError when another
    trainer holds the directory. After SIGINT/SIGTERM the summary has "interrupted": True.
    """
    enable_compilation_cache()
    try:
        opened = open_run(
            config,
            Path(workdir).absolute(),
            overwrite=overwrite,
            train_source=train_source,
            val_source=val_source,
            intended=intended,
            progress=progress,
        )
    except signals.Interrupted as e:
        signals.forget()
        _say(f"stopped by {e.signal} before the first step; nothing to save. Rerun the command to resume.")
        return {"step": 0, "interrupted": True}
    except BaseException:
        signals.forget()  # a signal recorded during a refused start must not stop the next run
        raise
    if not isinstance(opened, Run):
        return opened
    try:
        step, interrupted = run_steps(opened, progress=progress)
        if interrupted:
            saved = "checkpoint saved" if step else "before the first step; nothing to save"
            _say(f"stopped by {interrupted} at step {step}; {saved}. Rerun the command to resume.")
            return {"step": step, "interrupted": True}
        return finish(opened, step, progress=progress)
    finally:
        opened.close()


def params_fingerprint(state: TrainState) -> str:
    """SHA-256 of this process's copy of the parameters (bitwise identity of two runs or processes)."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(distributed.local_copy(state.params)):
        digest.update(np.ascontiguousarray(jax.device_get(leaf)).tobytes())
    return digest.hexdigest()


def loss_curve_series(records: list[dict[str, Any]]) -> dict[str, list[float]]:
    """The total loss and every term the loss returned (the paper's, the mask head's, the whole-map
    `*_all`: whatever `depth_completion_loss` gave) over the training records; NaN where one lacks it."""
    keys = dict.fromkeys(k for r in records for k in r if k not in NOT_LOSS_TERMS)
    return {k: [r.get(k, math.nan) for r in records] for k in keys}


def _write_loss_curve(records: list[dict[str, Any]], path: Path, title: str) -> None:
    from tdc_jax.visualize import plot_loss_curve

    plot_loss_curve([r["step"] for r in records], loss_curve_series(records), path, title=title)
