"""The one Orbax module: checkpoints of the train state, the grain iterator and the config.

A checkpoint `<workdir>/checkpoints/<step>/` holds three items: `state` (the TrainState arrays),
`data` (the grain iterator position, so a resumed run sees exactly the next batch) and `config`
(TrainConfig as JSON, which makes a run directory self-describing for `tdc_jax.inference.load_run`).
Orbax writes each checkpoint into a temporary directory and renames it when complete, so a process killed
mid-save leaves the previous checkpoints intact (the leftover temporary directory is ignored and cleaned
up on the next start). Saves are asynchronous: `wait()` before the process exits.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import grain
import orbax.checkpoint as ocp

from tdc_jax.train.config import TrainConfig
from tdc_jax.train.state import TrainState

CHECKPOINT_DIR = "checkpoints"


class Checkpointer:
    """A CheckpointManager over `directory` keeping the `keep` most recent steps.

    create=False makes a reader (inference, evaluation) of a directory that a training run may be writing
    at the same time: nothing is created, deleted or cleaned up there (so a writer's in-progress
    temporary checkpoint stays untouched), and a missing directory is a FileNotFoundError.
    """

    def __init__(self, directory: str | Path, *, keep: int = 3, async_save: bool = True, create: bool = True):
        self.directory = Path(directory).absolute()
        if not create and not self.directory.is_dir():
            raise FileNotFoundError(f"checkpoint directory {self.directory} does not exist")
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

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state: TrainState, iterator: Any, config: TrainConfig) -> None:
        """Start saving `state`, the iterator position and `config` as checkpoint `step` (asynchronous)."""
        self._manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=grain.checkpoint.CheckpointSave(iterator),
                config=ocp.args.JsonSave(config.to_dict()),
            ),
            force=True,
        )

    def restore(self, step: int, abstract_state: TrainState, iterator: Any | None = None) -> TrainState:
        """Restore checkpoint `step` into the shapes/shardings of `abstract_state`; when `iterator` is
        given, also move it to the saved position (in place)."""
        items: dict[str, Any] = {"state": ocp.args.StandardRestore(abstract_state)}
        if iterator is not None:
            items["data"] = grain.checkpoint.CheckpointRestore(iterator)
        return self._manager.restore(step, args=ocp.args.Composite(**items)).state

    def read_config(self, step: int | None = None) -> TrainConfig:
        """The TrainConfig stored with checkpoint `step` (default: the latest)."""
        step = self.resolve_step(step)
        restored = self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return TrainConfig.from_dict(restored.config)

    def resolve_step(self, step: int | None) -> int:
        """`step` if a checkpoint has it, the latest step for None; FileNotFoundError otherwise."""
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step is None:
            return max(steps)
        if step not in steps:
            raise FileNotFoundError(
                f"no checkpoint for step {step} in {self.directory}; available: {sorted(steps)}"
            )
        return step

    def step_and_config(self, step: int | None = None) -> tuple[int, TrainConfig]:
        """(`resolve_step(step)`, the TrainConfig stored with it), without loading any array."""
        step = self.resolve_step(step)
        return step, self.read_config(step)

    def wait(self) -> None:
        """Block until pending asynchronous saves are on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()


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
