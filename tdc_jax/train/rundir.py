"""The run directory: what tdc-jax keeps in it, the rules for reusing one, its lock, and metrics.jsonl.

    checkpoints/<step>/   Orbax checkpoints (state, grain iterator position, config), the last few kept
    config.json           the run's TrainConfig (human-readable copy; each checkpoint carries its own)
    metrics.jsonl         one JSON object per logged step ("step", "loss", each loss term, "grad_norm",
                          "lr", "steps_per_sec") and per validation ("step", "val/<row>/<metric>")
    tb/                   TensorBoard event files (when tensorboardX is installed)
    images/step_<N>/      validation depth / confidence / error PNGs
    eval/                 what `tdc-jax evaluate` wrote
    loss_curve.png        training loss terms against the step, written at the end
    summary.json          final step, last training metrics and validation metrics
    run.lock              held by the training process while it runs

Rules:
- a directory with checkpoints resumes from the latest one (the model config must match);
- `overwrite` deletes the tdc-jax artefacts above (nothing else), and only once the new run is known to
  be able to start (`check_workdir` first, `clear_artefacts` last);
- a run that cannot start leaves nothing in a directory that held nothing before (`remove_unstarted`);
- a non-empty directory holding anything else and no checkpoints is refused (it is not a run directory);
- one trainer at a time: a second one exits at once (an advisory lock; the kernel drops it when the
  holder dies, so a stale lock never blocks).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from tdc_jax import files
from tdc_jax.train.checkpoint import CHECKPOINT_DIR

LOCK_FILE = "run.lock"
ARTEFACTS = (
    CHECKPOINT_DIR,
    "config.json",
    "metrics.jsonl",
    "tb",
    "images",
    "eval",
    "loss_curve.png",
    "summary.json",
    LOCK_FILE,
)


class RunLockedError(RuntimeError):
    """Another process is training in this run directory."""


def has_checkpoints(workdir: Path) -> bool:
    d = workdir / CHECKPOINT_DIR
    return d.is_dir() and any(d.iterdir())


def check_workdir(workdir: Path, overwrite: bool) -> None:
    """Refuse a directory that is not a run directory (nothing is changed here)."""
    if workdir.is_symlink() and not workdir.exists():
        target = os.readlink(workdir)
        raise FileNotFoundError(f"--workdir {workdir} is a symbolic link to {target}, which does not exist")
    if workdir.exists() and not workdir.is_dir():
        raise FileExistsError(f"--workdir {workdir} exists and is not a directory")
    if not workdir.exists() or (has_checkpoints(workdir) and not overwrite):
        return
    foreign = sorted(p.name for p in workdir.iterdir() if p.name not in ARTEFACTS)
    if foreign:
        raise FileExistsError(
            f"--workdir {workdir} is not empty and is not a tdc-jax run directory (it holds {foreign[:5]}); "
            "choose a new directory"
        )


def clear_artefacts(workdir: Path) -> None:
    """Delete tdc-jax's own files in `workdir` (for --overwrite), keeping the lock this process holds."""
    for name in ARTEFACTS:
        p = workdir / name
        if name == LOCK_FILE:
            continue
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def remove_unstarted(workdir: Path, existed: bool) -> None:
    """Remove what a run that could not start made in `workdir`, which held nothing before: its files,
    the lock last (still held), and the directory when the run made it."""
    clear_artefacts(workdir)
    (workdir / LOCK_FILE).unlink(missing_ok=True)
    if not existed:
        with contextlib.suppress(OSError):  # not empty: someone else put a file there meanwhile
            workdir.rmdir()


def lock(workdir: Path) -> IO[str]:
    """Take the run directory's exclusive lock for this process's life; RunLockedError if another holds
    it. Returns the open lock file (keep it open; closing it releases the lock)."""
    workdir.mkdir(parents=True, exist_ok=True)
    f = open(workdir / LOCK_FILE, "a+")  # noqa: SIM115 -- held open for the whole run
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise RunLockedError(
            f"{workdir} is in use by {holder}: another trainer runs in this directory. Wait for it to end, "
            "or choose another --workdir."
        ) from None
    f.truncate(0)
    f.write(f"process {os.getpid()} on {os.uname().nodename}\n")
    f.flush()
    return f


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
        self._file = None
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
        files.write_text(self.path, "".join(json.dumps(r) + "\n" for r in self.records))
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
        with self._naming_the_file():
            self._file.write(json.dumps(record) + "\n")
            self._file.flush()
        if self._tb is not None:
            for k, v in record.items():
                if k != "step" and isinstance(v, int | float):
                    self._tb.add_scalar(k if "/" in k else f"train/{k}", v, record["step"])

    @contextlib.contextmanager
    def _naming_the_file(self) -> Iterator[None]:
        try:
            yield
        except OSError as e:  # e.g. a full disk
            raise files.cannot_write(self.path, e) from e

    def close(self) -> None:
        if self._file is not None:
            file, self._file = self._file, None
            with self._naming_the_file():
                file.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def train_records(self) -> list[dict[str, Any]]:
        return [r for r in self.records if "loss" in r]
