"""The training loop: config -> data -> sharded state -> jitted step, with checkpoints, logs and validation.

Run directory (`workdir`) contents::

    checkpoints/<step>/   Orbax checkpoints (state, grain iterator position, config), the last few kept
    config.json           the run's TrainConfig (human-readable copy; each checkpoint carries its own)
    metrics.jsonl         one JSON object per logged step ("step", "loss", each loss term, "grad_norm",
                          "lr", "steps_per_sec") and per validation ("step", "val/<output>/<metric>")
    tb/                   TensorBoard event files (when tensorboardX is installed)
    images/step_<N>/      validation depth / confidence / error PNGs (tdc_jax.train.evaluate)
    loss_curve.png        training loss terms against the step, written at the end
    summary.json          final step, last training metrics and validation metrics

Workdir rules:
- a directory with checkpoints resumes from the latest one (the model config must match); if that run has
  already reached its last step it is only reported (pass a larger --steps to train on, or --overwrite);
- `overwrite=True` deletes the tdc-jax artefacts above first (nothing else in the directory);
- a non-empty directory holding anything else and no checkpoints is refused (it is not a run directory);
- a run directory with logs but no checkpoint (killed before its first checkpoint) starts from step 0.

Robustness: metrics of step N are fetched after step N+1 is dispatched (the host never stalls the
device); a non-finite loss or gradient stops the run naming the step, before any checkpoint of the bad
state (pending metrics are checked before every save); SIGINT/SIGTERM finish the current step, save a
checkpoint and exit (a second Ctrl-C aborts at once); with several processes, a signal to any one of them
stops all of them at one common step (JAX's preemption service). Only process 0 logs and writes files
other than checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from tdc_jax.cache import user_cache_dir
from tdc_jax.train import distributed, inputs
from tdc_jax.train.checkpoint import CHECKPOINT_DIR, Checkpointer, check_same_model
from tdc_jax.train.config import TrainConfig
from tdc_jax.train.state import (
    TrainState,
    abstract_train_state,
    create_train_state,
    make_optimizer,
    merge_model,
    train_graphdef,
)
from tdc_jax.train.step import jit_train_step, make_train_step

ARTEFACTS = ("checkpoints", "config.json", "metrics.jsonl", "tb", "images", "loss_curve.png", "summary.json")


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN/inf loss or gradient; `step` is the 1-based step that produced it."""

    def __init__(self, step: int, metrics: Mapping[str, float], last_checkpoint: int | None, where: Path):
        self.step = step
        bad = ", ".join(f"{k}={v}" for k, v in metrics.items() if not math.isfinite(v))
        kept = f"the last good checkpoint is step {last_checkpoint}" if last_checkpoint else "no checkpoint"
        super().__init__(
            f"non-finite training metrics at step {step} ({bad}); stopped. {kept} in {where}. Check the "
            "data (NaN/inf in inputs), lower the learning rate or set grad_clip_norm, then rerun to resume."
        )


def enable_compilation_cache() -> str:
    """Turn on JAX's persistent compilation cache (kept if already configured, e.g. by
    $JAX_COMPILATION_CACHE_DIR); default `<user cache>/jax`. Returns the directory."""
    current = jax.config.jax_compilation_cache_dir
    if not current:
        current = str(user_cache_dir() / "jax")
        jax.config.update("jax_compilation_cache_dir", current)
    return current


# ----------------------------------------------------------------------------------------------------------
# Run directory


def _prepare_workdir(workdir: Path, overwrite: bool) -> None:
    """Apply the workdir rules of the module docstring (process 0 only)."""
    if overwrite and workdir.exists():
        for name in ARTEFACTS:
            p = workdir / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    if (workdir / CHECKPOINT_DIR).is_dir() and any((workdir / CHECKPOINT_DIR).iterdir()):
        return
    if workdir.exists():
        foreign = sorted(p.name for p in workdir.iterdir() if p.name not in ARTEFACTS)
        if foreign:
            raise FileExistsError(
                f"--workdir {workdir} is not empty and is not a tdc-jax run directory "
                f"(it holds {foreign[:5]}); "
                "choose a new directory"
            )
    workdir.mkdir(parents=True, exist_ok=True)


def _sync(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


class MetricsLog:
    """metrics.jsonl (+ TensorBoard when tensorboardX is importable), written by process 0 only.

    On resume the file is cut back to the records at or before the restored step, so it always describes
    the one run that the checkpoints continue (a killed run may have logged past its last checkpoint).
    """

    def __init__(self, workdir: Path, resume_step: int, enabled: bool):
        self.path = workdir / "metrics.jsonl"
        self.enabled = enabled
        self.records: list[dict[str, Any]] = []
        self._tb = None
        if not enabled:
            return
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut short by a kill
                if rec.get("step", math.inf) <= resume_step:
                    self.records.append(rec)
        tmp = self.path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in self.records))
        os.replace(tmp, self.path)
        self._file = self.path.open("a")
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            return
        self._tb = SummaryWriter(str(workdir / "tb"), purge_step=resume_step + 1)

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.records.append(record)
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._tb is not None:
            for k, v in record.items():
                if k != "step" and isinstance(v, int | float):
                    self._tb.add_scalar(k if "/" in k else f"train/{k}", v, record["step"])

    def close(self) -> None:
        if not self.enabled:
            return
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def train_records(self) -> list[dict[str, Any]]:
        return [r for r in self.records if "loss" in r]


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------------------
# Signals


@contextmanager
def _stop_on_signals() -> Iterator[Callable[[int], str | None]]:
    """While active, SIGINT/SIGTERM ask the loop to save and exit; yields `should_stop(step)`, asked at every
    step boundary, which returns the signal's name once the loop should stop (else None). A second SIGINT
    raises KeyboardInterrupt at once.

    With several processes every one must stop at the same step, or the others would wait forever in the
    next collective. So there the signal goes to JAX's preemption service instead (SIGINT is passed on as
    SIGTERM, which the service watches): it tells every process, they agree on the next common step, and
    `should_stop` returns True on all of them at that step."""
    seen: dict[str, str | None] = {"signal": None}
    several = jax.process_count() > 1 and jax.config.jax_enable_preemption_service
    watched = (signal.SIGINT,) if several else (signal.SIGINT, signal.SIGTERM)

    def handler(signum: int, frame: Any) -> None:
        if seen["signal"] is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        seen["signal"] = signal.Signals(signum).name
        if several:
            signal.raise_signal(signal.SIGTERM)  # to the preemption service's own handler

    def should_stop(step: int) -> str | None:
        if not several:
            return seen["signal"]
        reached = multihost_utils.reached_preemption_sync_point(step)
        return (seen["signal"] or "a signal to another process") if reached else None

    try:
        previous = {s: signal.signal(s, handler) for s in watched}
    except ValueError:  # not the main thread: signals stay as they are
        yield should_stop
        return
    try:
        yield should_stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


# ----------------------------------------------------------------------------------------------------------
# Validation


def _validate(
    config: TrainConfig,
    graphdef: Any,
    state: TrainState,
    val_source: Any,
    step: int,
    workdir: Path,
    *,
    images: bool,
    progress: bool,
) -> dict[str, Any]:
    """Score the current network on the validation set (process 0, on its first device)."""
    from tdc_jax.train.evaluate import eval_batches, evaluate

    model = merge_model(graphdef, distributed.local_copy(state), train=False)
    image_dir = workdir / "images" / f"step_{step}" if images and config.eval_images else None
    return evaluate(
        model,
        eval_batches(val_source, config.eval_batch_size, config.eval_batches),
        image_dir=image_dir,
        max_images=config.eval_images,
        progress=progress,
    )


def _flatten_val(results: Mapping[str, Mapping[str, Any]]) -> dict[str, float]:
    return {
        f"val/{out}/{k}": float(v)
        for out, metrics in results.items()
        for k, v in metrics.items()
        if isinstance(v, int | float | np.floating | np.integer)
    }


def format_val(results: Mapping[str, Mapping[str, Any]]) -> str:
    """A small table: one row per output (depth, depth_single, depth_multi, raw), one column per metric."""
    keys = ("rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25")
    lines = [f"{'':14s}" + "".join(f"{k:>12s}" for k in keys)]
    for out, m in results.items():
        lines.append(
            f"{out:14s}" + "".join(f"{float(m[k]):12.4f}" if k in m else f"{'-':>12s}" for k in keys)
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# The loop


def _host_metrics(metrics: Mapping[str, jax.Array]) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(dict(metrics)).items()}


def _say(msg: str) -> None:
    """Print on process 0 only, without tearing an active progress bar."""
    if distributed.is_main_process():
        tqdm.write(msg)


def train(
    config: TrainConfig,
    workdir: str | Path,
    *,
    overwrite: bool = False,
    train_source: Any | None = None,
    val_source: Any | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train (or resume) `config` in `workdir`; returns the run summary (also written to summary.json).

    train_source / val_source: grain random-access sources overriding `config.data` (notebooks, tests).
    Raises NonFiniteLossError on NaN/inf, ValueError for a checkpoint of a different model config,
    FileExistsError for a non-run directory. After SIGINT/SIGTERM the summary has "interrupted": True.
    """
    from tdc_jax.data.pipeline import ARRAY_KEYS

    workdir = Path(workdir).absolute()
    main = distributed.is_main_process()
    enable_compilation_cache()
    if main:
        _prepare_workdir(workdir, overwrite)
    _sync("tdc-jax workdir ready")

    mesh = distributed.make_mesh()
    local_bs = distributed.local_batch_size(config.batch_size, mesh)
    if train_source is None or val_source is None:
        default_train, default_val = inputs.make_sources(config)
        train_source = train_source if train_source is not None else default_train
        val_source = val_source if val_source is not None else default_val
    steps = inputs.total_steps(config, len(train_source))
    tx, schedule = make_optimizer(config, steps)
    repl = distributed.replicated(mesh)
    graphdef = train_graphdef(config.model)

    ckpt = Checkpointer(workdir / CHECKPOINT_DIR, keep=config.keep_checkpoints)
    iterator = inputs.train_iterator(train_source, config, local_bs)
    start = ckpt.latest_step() or 0
    summary_path = workdir / "summary.json"
    if start:
        check_same_model(ckpt.read_config(start), config, workdir)
    if start >= steps and summary_path.exists():  # finished: report it, nothing to restore
        summary = json.loads(summary_path.read_text())
        _say(
            f"{workdir} already holds a finished run ({start} steps; config asks for {steps}). Pass a larger "
            "--steps to train on, or --overwrite to start afresh.\n" + format_val(summary.get("val", {}))
        )
        ckpt.close()
        return summary
    if start:
        state = ckpt.restore(start, abstract_train_state(config, tx, repl), iterator)
        _say(f"resuming {workdir} from step {start} of {steps}")
    else:
        state = create_train_state(config, tx, repl)

    if main:
        _write_json_atomic(workdir / "config.json", config.to_dict())
        _say(
            f"training {config.name}: {steps} steps, batch {config.batch_size} "
            f"on {mesh.devices.size} device(s) "
            f"({jax.process_count()} process(es)), {len(train_source)} train / {len(val_source)} val samples"
        )
    log = MetricsLog(workdir, start, enabled=main)
    step_fn = jit_train_step(
        make_train_step(graphdef, tx, schedule, config.loss), repl, distributed.batch_sharding(mesh)
    )
    # Made by a jitted function so that it is a global array even when the mesh spans several processes.
    rng = jax.jit(lambda: jax.random.key(config.seed), out_shardings=repl)()

    bar = tqdm(total=steps, initial=start, disable=not (progress and main), unit="step", dynamic_ncols=True)
    window: list[dict[str, float]] = []
    pending: tuple[int, Any] | None = None
    last_ckpt = start or None
    t_window = time.perf_counter()
    t0 = time.perf_counter()
    step = start
    interrupted: str | None = None

    def settle(item: tuple[int, Any] | None) -> None:
        """Fetch a dispatched step's metrics, stop on non-finite values, log every `log_every` steps."""
        nonlocal t_window
        if item is None:
            return
        n, device_metrics = item
        m = _host_metrics(device_metrics)
        if not all(math.isfinite(v) for v in m.values()):
            raise NonFiniteLossError(n, m, last_ckpt, workdir / CHECKPOINT_DIR)
        if n == start + 1:
            _say(f"first step (compile + run) took {time.perf_counter() - t0:.1f} s")
        window.append(m)
        bar.update(1)
        bar.set_postfix(loss=f"{m['loss']:.4f}")
        if n % config.log_every == 0 or n == steps:
            now = time.perf_counter()
            rec = {"step": n, **{k: float(np.mean([w[k] for w in window])) for k in window[0]}}
            rec["steps_per_sec"] = len(window) / max(now - t_window, 1e-9)
            log.write(rec)
            window.clear()
            t_window = now

    ok = False
    try:
        with _stop_on_signals() as should_stop:
            while step < steps:
                interrupted = should_stop(step)
                if interrupted:
                    break
                batch = next(iterator)
                batch = distributed.to_global({k: batch[k] for k in ARRAY_KEYS}, mesh)
                state, metrics = step_fn(state, batch, rng)
                step += 1
                settle(pending)  # step - 1's metrics, now that `step` is queued
                pending = (step, metrics)
                if step % config.checkpoint_every == 0 or step == steps:
                    settle(pending)
                    pending = None
                    ckpt.save(step, state, iterator, config)
                    last_ckpt = step
                if (
                    config.eval_batches != 0
                    and config.eval_every
                    and step % config.eval_every == 0
                    and step != steps
                ):
                    settle(pending)
                    pending = None
                    if main:
                        results = _validate(
                            config, graphdef, state, val_source, step, workdir, images=False, progress=False
                        )
                        log.write({"step": step, **_flatten_val(results)})
                        _say(f"validation at step {step}:\n{format_val(results)}")
                    _sync(f"tdc-jax validated {step}")
            settle(pending)
            pending = None
            ok = True
            if interrupted and step > 0 and last_ckpt != step:
                ckpt.save(step, state, iterator, config)
                last_ckpt = step
    finally:
        bar.close()
        ckpt.wait()
        ckpt.close()
        if not ok:
            log.close()

    if interrupted:
        log.close()
        _say(f"stopped by {interrupted} at step {step}; checkpoint saved. Rerun the same command to resume.")
        return {"step": step, "interrupted": True}

    summary: dict[str, Any] = {"step": step, "name": config.name, "params_sha256": params_fingerprint(state)}
    train_recs = log.train_records()
    if train_recs:
        summary["train"] = train_recs[-1]
    if main:
        if train_recs:
            _write_loss_curve(train_recs, workdir / "loss_curve.png", config.name)
        message = f"finished {config.name} at step {step}."
        if config.eval_batches != 0:
            results = _validate(
                config, graphdef, state, val_source, step, workdir, images=True, progress=progress
            )
            log.write({"step": step, **_flatten_val(results)})
            summary["val"] = results
            summary["images"] = str(workdir / "images" / f"step_{step}")
            message += f" Validation ({len(val_source)} samples):\n{format_val(results)}"
        _write_json_atomic(summary_path, summary)
        _say(message)
        _say(f"run directory: {workdir} (metrics.jsonl, loss_curve.png, images/step_{step}/)")
    log.close()
    _sync("tdc-jax finished")
    return summary


def params_fingerprint(state: TrainState) -> str:
    """SHA-256 of this process's copy of the parameters (bitwise identity of two runs or processes)."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(distributed.local_copy(state.params)):
        digest.update(np.ascontiguousarray(jax.device_get(leaf)).tobytes())
    return digest.hexdigest()


def _write_loss_curve(records: list[dict[str, Any]], path: Path, title: str) -> None:
    from tdc_jax.visualize import plot_loss_curve

    keys = [k for k in ("loss", "restored", "multi", "single", "normal") if k in records[0]]
    plot_loss_curve(
        [r["step"] for r in records], {k: [r[k] for r in records] for k in keys}, path, title=title
    )
