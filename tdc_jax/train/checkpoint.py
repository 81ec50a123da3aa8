"""The one Orbax module: checkpoints of the train state, the grain iterator and the config.

A checkpoint `<workdir>/checkpoints/<step>/` holds four items: `state` (the TrainState arrays),
`data` (the grain iterator position, so a resumed run sees exactly the next batch), `config`
(TrainConfig as JSON, which makes a run directory self-describing for `load_run`) and
`integrity` (JSON: the SHA-256 of the state, see `state_sha256`).
Orbax writes each checkpoint into a temporary directory and renames it when complete, so a process killed
mid-save leaves the previous checkpoints intact (the leftover temporary directory is ignored and cleaned
up on the next start). Saves are asynchronous: `wait()` before the process exits.

Corruption: a restore verifies the restored state against the recorded SHA-256, and any unreadable file
(truncated, emptied, garbled) or checksum mismatch is a `CorruptCheckpointError` naming the checkpoint and
what failed, never a traceback of Orbax internals. Checkpoints written before checksums existed restore
unverified (said once). `restore_latest` falls back from a corrupt checkpoint to the newest good older one;
a writer then moves each corrupt newer one aside to `checkpoints/corrupt-<step>-<YYYYmmddTHHMMSS>/`, a name
Orbax does not take for a step: it stays out of `all_steps()`, is never rotated or cleaned up by Orbax
(kept for inspection; delete it by hand), and the next start does not try it again. New saves thus follow
only a verified restore (or an unverified one of an old checkpoint, said so), and rotation never drops
the last good checkpoint for one made from a corrupted state. The iterator is moved only after the state
verified, from the same checkpoint. A checkpoint of another tree structure or shapes than requested is a
ValueError (a caller's mistake), not corruption. Restore and read_config silence Orbax's logging for the
call; see `_install_orphaned_read_filter` for what a failed read would otherwise print later.

A reader (evaluate, predict) may run while a trainer writes the same run. A checkpoint being written is
invisible (Orbax renames it into place when complete): the latest step is the newest complete one, and
asking for the one in progress by number says that it is being written. A checkpoint that the trainer's
rotation deletes while it is being read is a `CheckpointRemovedError` (a FileNotFoundError) that says so
and lists what is there now, not a CorruptCheckpointError: a read that failed after files it had seen
went missing was not reading a corrupt checkpoint.

A failed save (a full disk or quota, a file-size limit, a permission change) is a `CheckpointSaveError`
naming the step, the directory and the cause (with the free space and a checkpoint's size when space ran
out); the partial temporary checkpoint is removed, and the earlier checkpoints are intact. Orbax's save
threads log each array write that failed for lack of space (hundreds of lines): a writer drops exactly
those records (`_OutOfSpaceFilter`), since the error says it once.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp

from tdc_jax.model import TDCNet
from tdc_jax.train.config import TrainConfig
from tdc_jax.train.state import TrainState, abstract_train_state, make_optimizer, merge_model, train_graphdef

CHECKPOINT_DIR = "checkpoints"
INTEGRITY_ITEM = "integrity"
CONFIG_ITEM = "config"
CORRUPT_PREFIX = "corrupt-"
# The loggers that Orbax (through absl) and the asyncio loops it runs report a failed read on.
_NOISY_LOGGERS = ("absl", "asyncio")
_ORBAX_DIR = Path(ocp.__file__).parent
# Orbax's words for a readable checkpoint of another tree structure or shape than the requested one: a
# caller's mistake, not corruption (no fallback to an older checkpoint, nothing moved aside).
_MISMATCH_SIGNS = ("Structure mismatch", "is not compatible with the stored shape")


# A write that failed for want of space: errno -> what to tell the user. tensorstore reports these as
# ValueErrors that quote the OS's text and the code; both are matched.
_OUT_OF_SPACE = {
    errno.ENOSPC: "out of disk space",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "a file grew past the file-size limit (ulimit -f)",
}
_OUT_OF_SPACE_SIGNS = {
    sign: code for code in _OUT_OF_SPACE for sign in (os.strerror(code), f"os_error_code='{code}'")
}


class CheckpointSaveError(OSError):
    """Checkpoint `step` could not be written to `directory`: `problem` says why and what is left."""

    def __init__(self, directory: str | Path, step: int, problem: str):
        self.directory = str(directory)
        self.step = step
        self.problem = problem
        super().__init__(f"cannot save checkpoint {step} in {directory}: {problem}")

    def __reduce__(self):
        return type(self), (self.directory, self.step, self.problem)


class CorruptCheckpointError(RuntimeError):
    """Checkpoint `where` (a step directory, a file in one, or the checkpoint directory) cannot be used:
    `problem` says what failed (an unreadable file, a checksum mismatch)."""

    def __init__(self, where: str | Path, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"corrupt checkpoint {where}: {problem}")

    def __reduce__(self):  # the default would call __init__ with the message alone
        return type(self), (self.where, self.problem)


class CheckpointRemovedError(FileNotFoundError):
    """Checkpoint `step` of `directory` was deleted while it was being read (a trainer writing the run
    rotated it out); `now` says what the directory holds instead."""

    def __init__(self, directory: str | Path, step: int, now: str):
        self.directory = str(directory)
        self.step = step
        self.now = now
        super().__init__(
            f"checkpoint {step} in {directory} was removed while it was being read: a trainer writing this "
            f"run deletes its oldest checkpoints as it saves new ones ({now}); rerun to use the newest, or "
            "pick a kept one with --step"
        )

    def __reduce__(self):
        return type(self), (self.directory, self.step, self.now)


def print_to_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def state_sha256(state: Any) -> str:
    """SHA-256 over every leaf of `state` (dtype, shape and bytes, in `jax.tree.leaves` order), computed
    on this process's host copy; with several processes each hashes its local copy of the replicated
    state. ValueError for a leaf that is sharded over processes (no process holds all of it)."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(state):
        host = np.ascontiguousarray(_host_copy(leaf))
        digest.update(f"{host.dtype.name}{host.shape};".encode())
        digest.update(host.reshape(-1).view(np.uint8))
    return digest.hexdigest()


def _host_copy(leaf: Any) -> np.ndarray:
    if isinstance(leaf, jax.Array):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        if not leaf.is_fully_addressable:
            if not leaf.sharding.is_fully_replicated:
                raise ValueError(
                    f"cannot checksum a {leaf.shape} array sharded over processes: the train state "
                    "must be replicated"
                )
            leaf = leaf.addressable_data(0)
    return np.asarray(leaf)


@contextlib.contextmanager
def _quiet_orbax() -> Iterator[None]:
    """Silence what Orbax logs while a read fails: the CorruptCheckpointError raised says it once."""
    loggers = [logging.getLogger(name) for name in _NOISY_LOGGERS]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


# Step directories whose read failed (and was reported): what their orphaned reads log later is dropped.
_FAILED_READS: set[str] = set()
_NEVER_RETRIEVED = ("Future exception was never retrieved", "Task exception was never retrieved")


class _OrphanedReadLogFilter(logging.Filter):
    """Drops asyncio's record of a read's failure that nobody retrieved (logged with its traceback when
    the future is collected, at any later time) when the read was of a checkpoint whose read failed."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        return not (text.startswith(_NEVER_RETRIEVED) and any(d in text for d in _FAILED_READS))


def _install_orphaned_read_filter() -> None:
    """Keep quiet about the reads that Orbax leaves behind when one array of a restore fails.

    Orbax gathers the reads of all arrays on an event loop that it closes as soon as one fails; the
    other reads then complete into the closed loop (tensorstore reports each "Event loop is closed" as
    an unraisable exception), their coroutines are destroyed unfinished (unraisable too), and the failed
    ones are logged by asyncio as never retrieved. All arrive at any time after the failure, so the
    filters stay for the process's life; they drop only these signatures and hand every other unraisable
    exception to the hook it replaced."""
    asyncio_logger = logging.getLogger("asyncio")
    if not any(isinstance(f, _OrphanedReadLogFilter) for f in asyncio_logger.filters):
        asyncio_logger.addFilter(_OrphanedReadLogFilter())
    if getattr(sys.unraisablehook, "_tdc_orphaned_read_filter", False):
        return
    previous = sys.unraisablehook

    def unraisablehook(unraisable):
        code = getattr(unraisable.object, "cr_code", None)
        orphaned_coroutine = code is not None and _ORBAX_DIR in Path(code.co_filename).parents
        frames = [frame.f_code for frame, _ in traceback.walk_tb(unraisable.exc_traceback)]
        late_callback = (
            isinstance(unraisable.exc_value, RuntimeError)
            and str(unraisable.exc_value) == "Event loop is closed"
            and bool(frames)
            and frames[0].co_name == "call_soon_threadsafe"
            and all(Path(code.co_filename).parent.name == "asyncio" for code in frames)
        )
        if not (orphaned_coroutine or late_callback):
            previous(unraisable)

    unraisablehook._tdc_orphaned_read_filter = True
    sys.unraisablehook = unraisablehook


def _root_cause(error: BaseException) -> BaseException:
    while error.__cause__ is not None or (error.__context__ is not None and not error.__suppress_context__):
        error = error.__cause__ or error.__context__
    return error


def _file_in(error: BaseException, step_dir: Path) -> Path | None:
    """The file under `step_dir` that `error` is about, or None: the one its root cause quotes
    (tensorstore does), or for a JSON error (json names no file) the one the innermost frame that held a
    file path was parsing."""
    cause = _root_cause(error)
    candidates: list[Any] = re.findall(r'"([^"]+)"', str(cause))
    if isinstance(cause, (json.JSONDecodeError, UnicodeDecodeError)):
        for frame, _ in reversed(list(traceback.walk_tb(cause.__traceback__))):
            candidates += [v for v in frame.f_locals.values() if isinstance(v, (str, os.PathLike))]
    for candidate in candidates:
        path = Path(os.fspath(candidate))
        if path.is_relative_to(step_dir) and path.is_file():
            return path
    return None


def _summary(error: BaseException, limit: int = 300) -> str:
    """`error`'s root cause in one line (tensorstore appends a multi-line spec dump: cut it)."""
    cause = _root_cause(error)
    text = " ".join(str(cause).split()) or "(no message)"
    text = text.split(" See full TensorStore details", 1)[0]
    return f"{type(cause).__name__}: {text[:limit]}{'...' if len(text) > limit else ''}"


def _out_of_space(error: BaseException | None) -> int | None:
    """The errno (a key of _OUT_OF_SPACE) when `error` or anything in its cause chain is a write that
    failed for want of space, else None."""
    while error is not None:
        if isinstance(error, OSError) and error.errno in _OUT_OF_SPACE:
            return error.errno
        for sign, code in _OUT_OF_SPACE_SIGNS.items():
            if sign in str(error):
                return code
        error = error.__cause__ or error.__context__
    return None


class _OutOfSpaceFilter(logging.Filter):
    """Drops the error records of Orbax's save threads (absl) and of the asyncio futures they leave
    unretrieved that report a write failed for want of space: one per array, each with a traceback. The
    failure reaches the trainer as a CheckpointSaveError, which says it once. Every other record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            return True
        if any(sign in record.getMessage() for sign in _OUT_OF_SPACE_SIGNS):
            return False
        return _out_of_space(record.exc_info[1] if record.exc_info else None) is None


def _install_out_of_space_filter() -> None:
    for name in _NOISY_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, _OutOfSpaceFilter) for f in logger.filters):
            logger.addFilter(_OutOfSpaceFilter())


def _tree_bytes(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.rglob("*") if p.is_file())


class Checkpointer:
    """A CheckpointManager over `directory` keeping the `keep` most recent steps.

    create=False makes a reader (inference, evaluation) of a directory that a training run may be writing
    at the same time: nothing is created, deleted, moved aside or cleaned up there (so a writer's
    in-progress temporary checkpoint stays untouched), and a missing directory is a FileNotFoundError.
    """

    def __init__(self, directory: str | Path, *, keep: int = 3, async_save: bool = True, create: bool = True):
        self.directory = Path(directory).absolute()
        if not create and not self.directory.is_dir():
            raise FileNotFoundError(f"checkpoint directory {self.directory} does not exist")
        self._writer = create
        self._said_unverified = False
        self._pending_step: int | None = None  # the save in flight, whose failure `wait` reports
        if create:
            _install_out_of_space_filter()
            _install_orphaned_read_filter()
        # Readers: no directory creation, no clean-up of temporary checkpoints (Orbax's read_only mode
        # would do the same but logs warnings on every open).
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            create=create,
            enable_async_checkpointing=async_save and create,
            cleanup_tmp_directories=create,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    @classmethod
    def of_run(cls, workdir: str | Path) -> Checkpointer:
        """A reader (create=False, synchronous) of the checkpoints of run directory `workdir`;
        FileNotFoundError naming what is missing when `workdir` is not a training run directory."""
        ckpt_dir = Path(workdir) / CHECKPOINT_DIR
        if not ckpt_dir.is_dir():
            raise FileNotFoundError(f"{workdir} is not a training run directory: {ckpt_dir} does not exist")
        return cls(ckpt_dir, create=False, async_save=False)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def _steps_on_disk(self) -> list[int]:
        """The complete checkpoints on disk now (Orbax's own list is read once, when it is opened)."""
        return sorted(int(p.name) for p in self.directory.iterdir() if p.name.isdigit())

    def _in_progress(self) -> list[int]:
        """Steps whose checkpoint is being written now (Orbax's temporary directories)."""
        names = (p.name.split(".", 1)[0] for p in self.directory.glob("*.orbax-checkpoint-tmp*"))
        return sorted({int(n) for n in names if n.isdigit()})

    def _on_disk_now(self, removed: int) -> str:
        """What the directory holds now, for a message: complete steps (not `removed`, which may be half
        deleted) and any being written."""
        kept, writing = [s for s in self._steps_on_disk() if s != removed], self._in_progress()
        return f"complete now: {kept or 'none'}" + (f"; being written: {writing}" if writing else "")

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, step: int, state: TrainState, iterator: Any, config: TrainConfig) -> None:
        """Start saving `state`, its SHA-256, the iterator position and `config` as checkpoint `step`
        (asynchronous; the checksum is computed before this returns). CheckpointSaveError when this
        save, or the one still in flight, fails."""
        self.wait()
        self._pending_step = step
        with self._reporting_save_failure():
            self._manager.save(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(state),
                    data=grain.checkpoint.CheckpointSave(iterator),
                    **{CONFIG_ITEM: ocp.args.JsonSave(config.to_dict())},
                    **{INTEGRITY_ITEM: ocp.args.JsonSave({"state_sha256": state_sha256(state)})},
                ),
                force=True,
            )

    def restore(self, step: int, abstract_state: TrainState, iterator: Any | None = None) -> TrainState:
        """Restore checkpoint `step` into the shapes/shardings of `abstract_state` and verify it against
        its checksum; when `iterator` is given, then move it to the saved position (in place).
        CorruptCheckpointError on any unreadable file or a checksum mismatch (`iterator` untouched when
        the state failed)."""
        return self._restore(step, abstract_state, iterator, print_to_stderr)

    def restore_latest(
        self,
        abstract_state: TrainState,
        iterator: Any | None = None,
        warn: Callable[[str], None] = print_to_stderr,
    ) -> tuple[int, TrainState] | None:
        """(step, state) of the newest checkpoint that restores and verifies, trying older ones after a
        corrupt one (each named in a `warn`ing); None when there is no checkpoint. A writer then moves the
        corrupt newer ones aside (module docstring). CorruptCheckpointError when every one is corrupt
        (then nothing is moved)."""
        failures: dict[int, CorruptCheckpointError] = {}
        steps = sorted(self.all_steps(), reverse=True)
        for step in steps:
            try:
                state = self._restore(step, abstract_state, iterator, warn)
            except CorruptCheckpointError as error:
                warn(f"{error}; trying an older checkpoint" if step != steps[-1] else str(error))
                failures[step] = error
                continue
            if failures:
                self._set_aside(list(failures), step, warn)
            return step, state
        if failures:
            problems = "; ".join(f"step {step}: {error}" for step, error in failures.items())
            raise CorruptCheckpointError(
                self.directory,
                f"every checkpoint is corrupt ({problems}); start afresh with another "
                "--workdir or --overwrite",
            )
        return None

    def read_config(self, step: int | None = None) -> TrainConfig:
        """The TrainConfig stored with checkpoint `step` (default: the latest); CorruptCheckpointError
        naming the file when it is unreadable."""
        step = self.resolve_step(step)
        return self._config_of(step, self._read(step, **{CONFIG_ITEM: ocp.args.JsonRestore()}))

    def _config_of(self, step: int, restored: Any) -> TrainConfig:
        saved = restored[CONFIG_ITEM]
        if not isinstance(saved, dict):
            where = self.step_dir(step) / CONFIG_ITEM
            raise CorruptCheckpointError(where, f"the config item holds a {type(saved).__name__}, not a dict")
        return TrainConfig.from_dict(saved)

    def resolve_step(self, step: int | None) -> int:
        """`step` if a checkpoint has it, the latest step for None; FileNotFoundError otherwise."""
        steps = self.all_steps()
        writing = self._in_progress()
        if step in writing or (step is None and not steps and writing):
            shown = step if step is not None else writing[-1]
            available = f"complete ones: {sorted(steps)}" if steps else "there is no complete one yet"
            raise FileNotFoundError(
                f"checkpoint {shown} in {self.directory} is still being written by a trainer; wait until it "
                f"is saved, or use a complete one ({available})"
            )
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step is None:
            return max(steps)
        if step not in steps:
            rotated = " (older than the oldest kept: training keeps the newest keep_checkpoints)"
            rotated = rotated if step < min(steps) else ""
            raise FileNotFoundError(
                f"no checkpoint for step {step} in {self.directory}; available: {sorted(steps)}{rotated}"
            )
        return step

    def step_and_config(self, step: int | None = None) -> tuple[int, TrainConfig]:
        """(`resolve_step(step)`, the TrainConfig stored with it), without loading any array."""
        step = self.resolve_step(step)
        return step, self.read_config(step)

    def wait(self) -> None:
        """Block until pending asynchronous saves are on disk; CheckpointSaveError when one failed (said
        once: a later wait has nothing pending)."""
        with self._reporting_save_failure():
            self._manager.wait_until_finished()
        self._pending_step = None

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._manager.close()

    @contextlib.contextmanager
    def _reporting_save_failure(self) -> Iterator[None]:
        """Turn a failure of the save of `_pending_step` into one CheckpointSaveError; remove its partial
        temporary directory (the run lock makes it ours) so that the space it took is free again."""
        try:
            yield
        except Exception as error:  # noqa: BLE001 -- Orbax and tensorstore raise many kinds
            step, self._pending_step = self._pending_step, None
            if step is None:
                raise
            _install_orphaned_read_filter()  # the failed save's other writes end in a closed loop too
            # ...and its unstarted writes are destroyed at exit, each a "never awaited" RuntimeWarning.
            warnings.filterwarnings("ignore", r"coroutine '.*' was never awaited", RuntimeWarning)
            if jax.process_index() == 0:
                for partial in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
                    shutil.rmtree(partial, ignore_errors=True)
            raise CheckpointSaveError(self.directory, step, self._save_problem(error)) from None

    def _save_problem(self, error: BaseException) -> str:
        good = self._steps_on_disk()
        kept = f"checkpoints up to step {max(good)} are intact" if good else "no earlier checkpoint exists"
        code = _out_of_space(error)
        if code is None:
            return f"{_summary(error)}; {kept}"
        free_mib = shutil.disk_usage(self.directory).free / 2**20
        size = f"; a checkpoint takes {_tree_bytes(self.step_dir(max(good))) / 2**20:.1f} MiB" if good else ""
        return (
            f"{_OUT_OF_SPACE[code]} ({free_mib:.1f} MiB free there{size}). The partial checkpoint was "
            f"removed and {kept}; make room, then rerun the same command to resume"
        )

    def _restore(
        self, step: int, abstract_state: TrainState, iterator: Any | None, warn: Callable[[str], None]
    ) -> TrainState:
        verified = (self.step_dir(step) / INTEGRITY_ITEM).is_dir()
        # The config comes with the state in one read: a resume needs it, so unreadable it makes the
        # checkpoint corrupt too.
        items: dict[str, Any] = {
            "state": ocp.args.StandardRestore(abstract_state),
            CONFIG_ITEM: ocp.args.JsonRestore(),
        }
        if verified:
            items[INTEGRITY_ITEM] = ocp.args.JsonRestore()
        restored = self._read(step, **items)
        self._config_of(step, restored)
        if verified:
            expected = restored[INTEGRITY_ITEM].get("state_sha256")
            actual = state_sha256(restored.state)
            if actual != expected:
                raise CorruptCheckpointError(
                    self.step_dir(step),
                    f"the restored state's SHA-256 {actual[:16]}... differs from the {str(expected)[:16]}... "
                    "recorded when it was saved (changed bytes on disk)",
                )
        elif not self._said_unverified:
            warn(f"checkpoint {self.step_dir(step)} predates state checksums: restored without verification")
            self._said_unverified = True
        if iterator is not None:  # only now: a failed state restore must leave the iterator untouched
            self._read(step, data=grain.checkpoint.CheckpointRestore(iterator))
        return restored.state

    def _read(self, step: int, **items: Any) -> Any:
        """Orbax's restore of `items` of checkpoint `step`, any failure a CorruptCheckpointError naming
        the file when the error lets us find it, else the step directory."""
        step_dir = self.step_dir(step)
        _install_orphaned_read_filter()
        try:
            seen = {p for p in step_dir.rglob("*") if p.is_file()}
        except FileNotFoundError:  # a folder went while it was listed
            raise CheckpointRemovedError(self.directory, step, self._on_disk_now(step)) from None
        with _quiet_orbax():
            try:
                return self._manager.restore(step, args=ocp.args.Composite(**items))
            except Exception as error:  # noqa: BLE001 -- Orbax, tensorstore and json raise many kinds
                if isinstance(_root_cause(error), KeyboardInterrupt):  # Ctrl-C during the read: not corrupt
                    raise KeyboardInterrupt from None
                if not step_dir.is_dir() or not all(p.is_file() for p in seen):  # files went during the read
                    raise CheckpointRemovedError(self.directory, step, self._on_disk_now(step)) from None
                if any(sign in str(_root_cause(error)) for sign in _MISMATCH_SIGNS):
                    raise ValueError(
                        f"checkpoint {step_dir} does not fit the requested state (another model or code "
                        f"version?): {_summary(error)}"
                    ) from None
                where = _file_in(error, step_dir) or step_dir
                _FAILED_READS.add(str(step_dir))
                raise CorruptCheckpointError(
                    where, f"cannot read item(s) {', '.join(items)}: {_summary(error)}"
                ) from None

    def _set_aside(self, corrupt_steps: list[int], good_step: int, warn: Callable[[str], None]) -> None:
        """Move corrupt checkpoints out of Orbax's step naming (a writer's primary process; a reader
        leaves them), so that the next start does not try them again."""
        if self._writer and jax.process_index() == 0:
            stamp = time.strftime("%Y%m%dT%H%M%S")
            for step in corrupt_steps:
                target = self.directory / f"{CORRUPT_PREFIX}{step}-{stamp}"
                self.step_dir(step).rename(target)
                warn(f"moved corrupt checkpoint {step} aside to {target}; resuming from step {good_step}")
        if self._writer:
            if jax.process_count() > 1:
                ocp.multihost.sync_global_processes("tdc_jax_set_aside_corrupt_checkpoints")
            self._manager.reload()


def check_same_model(saved: TrainConfig, current: TrainConfig, where: str | Path) -> None:
    """Refuse to resume a checkpoint whose network differs from the requested one (its arrays would not
    fit, or would silently mean something else)."""
    a, b = saved.model.to_dict(), current.model.to_dict()
    diff = {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}
    if diff:
        lines = ", ".join(f"{k}: checkpoint {old!r} vs requested {new!r}" for k, (old, new) in diff.items())
        raise ValueError(
            f"the checkpoints in {where} were trained with a different model config ({lines}); "
            "use the same config to resume, or another --workdir (or --overwrite) to start afresh"
        )


def load_run(workdir: str | Path, step: int | None = None) -> tuple[TDCNet, TrainConfig, int]:
    """The trained network of run directory `workdir` (latest checkpoint, or `step`) in eval mode on this
    process's first device, the run's TrainConfig and the checkpoint step it came from."""
    checkpointer = Checkpointer.of_run(workdir)  # read-only: a training run may be writing meanwhile
    try:
        step, config = checkpointer.step_and_config(step)
        tx, _ = make_optimizer(config, config.steps)
        sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        state = checkpointer.restore(step, abstract_train_state(config, tx, sharding))
    finally:
        checkpointer.close()
    return merge_model(train_graphdef(config.model), state, train=False), config, step


def init_source(init_from: str) -> Path:
    """The path `TrainConfig.init_from` names, checked: a weights .npz file or a run directory with
    checkpoints; ValueError otherwise (the caller names `init_from`)."""
    path = Path(init_from)
    if path.suffix == ".npz" and path.is_file():
        return path
    if not (path / CHECKPOINT_DIR).is_dir():
        raise ValueError(
            f"neither a run directory with checkpoints (no {path / CHECKPOINT_DIR}/) nor a weights .npz file"
        )
    return path


def start_weights(init_from: str) -> dict[str, np.ndarray]:
    """The weights `TrainConfig.init_from` names (a run directory, or a weights file in
    `inference.weights_of`'s layout such as a shipped network's weights.npz); ValueError when it names
    nothing usable (the caller names `init_from`)."""
    from tdc_jax.inference import read_weights, weights_of

    path = init_source(init_from)
    return weights_of(load_run(path)[0]) if path.is_dir() else read_weights(path)
