"""Checkpoints: bitwise round trip, and corrupt ones (flipped bytes, truncated or emptied files) detected,
named and skipped for the newest good one, which is then never rotated out for the corrupt one."""

import pickle
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import grain
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tdc_jax.train.checkpoint import (
    Checkpointer,
    CheckpointRemovedError,
    CheckpointSaveError,
    CorruptCheckpointError,
)
from tdc_jax.train.config import TrainConfig
from tdc_jax.train.state import TrainState


def tiny_state(step: int) -> TrainState:
    """A TrainState-shaped pytree of a few small arrays; random values, so that compression cannot
    turn flipped bytes into a decoding error."""
    k = jax.random.split(jax.random.key(step), 3)
    return TrainState(
        step=jnp.asarray(step, jnp.int32),
        params={
            "w": jax.random.normal(k[0], (32, 64)),
            "b": jax.random.normal(k[1], (64,)).astype(jnp.bfloat16),
        },
        rest={"mean": jax.random.uniform(k[2], (64,))},
        opt_state=(jnp.full((32, 64), 0.5), jnp.zeros((64,), jnp.bfloat16)),
    )


ABSTRACT = jax.eval_shape(lambda: tiny_state(0))


def iterator_at(position: int):
    iterator = iter(grain.MapDataset.range(100).to_iter_dataset())
    for _ in range(position):
        next(iterator)
    return iterator


def save_steps(directory: Path, steps, keep: int = 3) -> None:
    ckpt = Checkpointer(directory, keep=keep, async_save=False)
    for step in steps:
        ckpt.save(step, tiny_state(step), iterator_at(step), TrainConfig())
    ckpt.wait()
    ckpt.close()


def assert_bitwise_equal(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def largest_array_file(directory: Path, step: int) -> Path:
    files = [p for p in (directory / str(step) / "state").rglob("*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 8] = bytes(b ^ 0xFF for b in data[middle : middle + 8])
    path.write_bytes(bytes(data))


@pytest.fixture
def ckpt_dir(tmp_path) -> Path:
    directory = tmp_path / "checkpoints"
    save_steps(directory, [4, 8])
    return directory


def test_good_checkpoint_round_trips_bitwise_with_its_iterator(ckpt_dir):
    ckpt = Checkpointer(ckpt_dir, create=False)
    iterator = iterator_at(0)
    assert_bitwise_equal(ckpt.restore(8, ABSTRACT, iterator), tiny_state(8))
    assert next(iterator) == 8
    warnings = []
    step, state = ckpt.restore_latest(ABSTRACT, warn=warnings.append)
    assert step == 8 and warnings == []
    assert_bitwise_equal(state, tiny_state(8))
    assert ckpt.read_config(8) == TrainConfig()


def test_flipped_bytes_fail_the_checksum_and_fall_back_to_the_previous_checkpoint(ckpt_dir):
    flip_bytes(largest_array_file(ckpt_dir, 8))
    ckpt = Checkpointer(ckpt_dir)
    iterator = iterator_at(0)
    with pytest.raises(CorruptCheckpointError, match="SHA-256") as raised:
        ckpt.restore(8, ABSTRACT, iterator)
    assert str(ckpt_dir / "8") in str(raised.value)
    assert next(iterator) == 0  # a state that failed its check moves no iterator

    warnings = []
    iterator = iterator_at(0)
    step, state = ckpt.restore_latest(ABSTRACT, iterator, warn=warnings.append)
    assert step == 4
    assert_bitwise_equal(state, tiny_state(4))
    assert next(iterator) == 4  # the iterator of the same checkpoint as the state
    assert any(str(ckpt_dir / "8") in w and "SHA-256" in w for w in warnings), warnings
    ckpt.close()


def test_truncated_file_falls_back_with_a_short_stderr(ckpt_dir):
    truncated = largest_array_file(ckpt_dir, 8)
    with truncated.open("r+b") as f:
        f.truncate(truncated.stat().st_size // 2)
    # A fresh process, so that whatever Orbax or asyncio print at exit is counted too.
    script = textwrap.dedent(f"""
        import jax
        from tests.test_checkpoint import tiny_state
        from tdc_jax.train.checkpoint import Checkpointer
        ckpt = Checkpointer({str(ckpt_dir)!r})
        step, _ = ckpt.restore_latest(jax.eval_shape(lambda: tiny_state(0)))
        ckpt.close()
        print("resumed", step)
    """)
    root = Path(__file__).parent.parent
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=root, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "resumed 4"
    lines = done.stderr.strip().splitlines()
    assert len(lines) < 20, done.stderr
    assert "Traceback" not in done.stderr and "Event loop is closed" not in done.stderr
    assert any(f"corrupt checkpoint {ckpt_dir / '8'}" in line for line in lines), done.stderr


def test_emptied_metadata_names_the_file(ckpt_dir, capfd):
    metadata = ckpt_dir / "8" / "state" / "_METADATA"
    metadata.write_text("")
    ckpt = Checkpointer(ckpt_dir, create=False)
    with pytest.raises(CorruptCheckpointError) as raised:
        ckpt.restore(8, ABSTRACT)
    assert raised.value.where == str(metadata)
    assert "Expecting value" in str(raised.value)  # json's reason, now with the file it is about
    warnings = []
    assert ckpt.restore_latest(ABSTRACT, warn=warnings.append)[0] == 4
    assert len(warnings) == 1 and str(metadata) in warnings[0]
    assert "Traceback" not in capfd.readouterr().err


def test_garbled_config_names_the_file(ckpt_dir):
    config_file = ckpt_dir / "8" / "config" / "metadata"
    config_file.write_text('{"name": "dem')
    with pytest.raises(CorruptCheckpointError) as raised:
        Checkpointer(ckpt_dir, create=False).read_config(8)
    assert raised.value.where == str(config_file)
    config_file.write_text("[1, 2]")
    with pytest.raises(CorruptCheckpointError, match="not a dict"):
        Checkpointer(ckpt_dir, create=False).read_config(8)


def test_an_unreadable_config_item_makes_the_checkpoint_corrupt_and_falls_back(tmp_path):
    # A resume needs the checkpoint's config: with a good state but a garbled config, the newest
    # checkpoint is set aside like any corrupt one, and the older one (whose config reads) is used.
    directory = tmp_path / "checkpoints"
    save_steps(directory, [4, 8], keep=2)
    (directory / "8" / "config" / "metadata").write_text("")
    warnings = []
    step, state = Checkpointer(directory).restore_latest(ABSTRACT, warn=warnings.append)
    assert step == 4
    assert_bitwise_equal(state, tiny_state(4))
    assert str(directory / "8" / "config" / "metadata") in warnings[0]
    assert any(p.name.startswith("corrupt-8-") for p in directory.iterdir())
    assert Checkpointer(directory, create=False).read_config().name == TrainConfig().name


def test_ctrl_c_during_a_read_is_not_called_corruption(ckpt_dir, monkeypatch):
    # tensorstore / asyncio hand a KeyboardInterrupt on as the cause of their own error: a good
    # checkpoint must not be reported as corrupt (or set aside) because the user pressed Ctrl-C.
    ckpt = Checkpointer(ckpt_dir, create=False)

    def interrupted(*args, **kwargs):
        raise RuntimeError("read cancelled") from KeyboardInterrupt()

    monkeypatch.setattr(ckpt._manager, "restore", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ckpt.restore(8, ABSTRACT)


def test_corrupt_checkpoint_is_moved_aside_and_the_run_continues_from_the_good_one(tmp_path):
    directory = tmp_path / "checkpoints"
    save_steps(directory, [4, 8], keep=2)
    flip_bytes(largest_array_file(directory, 8))
    ckpt = Checkpointer(directory, keep=2, async_save=False)
    iterator = iterator_at(0)
    step, state = ckpt.restore_latest(ABSTRACT, iterator, warn=lambda _: None)
    assert step == 4
    (aside,) = directory.glob("corrupt-8-*")
    assert ckpt.all_steps() == [4]
    # The run goes on from step 4 and saves twice: the new checkpoints rotate out 4, never for the
    # corrupt 8, whose number the run reuses.
    for new_step in (8, 12):
        ckpt.save(new_step, state.replace(step=jnp.asarray(new_step, jnp.int32)), iterator, TrainConfig())
    ckpt.wait()
    assert ckpt.all_steps() == [8, 12]
    ckpt.close()

    restarted = Checkpointer(directory, keep=2)  # a new start: Orbax's clean-up leaves the corrupt copy
    warnings = []
    step, state = restarted.restore_latest(ABSTRACT, warn=warnings.append)
    assert (step, warnings) == (12, [])
    assert_bitwise_equal(state.params, tiny_state(4).params)
    assert restarted.all_steps() == [8, 12] and aside.is_dir()
    restarted.close()


def test_a_reader_falls_back_but_moves_nothing(ckpt_dir):
    flip_bytes(largest_array_file(ckpt_dir, 8))
    ckpt = Checkpointer(ckpt_dir, create=False)
    assert ckpt.restore_latest(ABSTRACT, warn=lambda _: None)[0] == 4
    assert ckpt.all_steps() == [4, 8] and not list(ckpt_dir.glob("corrupt-*"))


def test_all_corrupt_raises_naming_the_directory_and_each_step(ckpt_dir):
    for step in (4, 8):
        flip_bytes(largest_array_file(ckpt_dir, step))
    ckpt = Checkpointer(ckpt_dir)
    with pytest.raises(CorruptCheckpointError, match="every checkpoint is corrupt") as raised:
        ckpt.restore_latest(ABSTRACT, warn=lambda _: None)
    assert (
        raised.value.where == str(ckpt_dir)
        and "8: " in raised.value.problem
        and "4: " in raised.value.problem
    )
    assert ckpt.all_steps() == [4, 8]  # nothing moved when there is nothing to resume from


def test_no_checkpoint_gives_none(tmp_path):
    assert Checkpointer(tmp_path / "checkpoints").restore_latest(ABSTRACT) is None


def test_checkpoint_without_checksum_restores_unverified_said_once(ckpt_dir, capsys):
    for step in (4, 8):
        shutil.rmtree(ckpt_dir / str(step) / "integrity")
    ckpt = Checkpointer(ckpt_dir, create=False)
    assert_bitwise_equal(ckpt.restore(8, ABSTRACT), tiny_state(8))
    assert_bitwise_equal(ckpt.restore(4, ABSTRACT), tiny_state(4))
    err = capsys.readouterr().err
    assert err.count("without verification") == 1 and str(ckpt_dir / "8") in err


def test_error_pickles_with_its_fields():
    error = pickle.loads(pickle.dumps(CorruptCheckpointError("/run/checkpoints/8", "bad checksum")))
    assert (error.where, error.problem) == ("/run/checkpoints/8", "bad checksum")
    assert str(error) == "corrupt checkpoint /run/checkpoints/8: bad checksum"


def test_save_error_pickles_with_its_fields():
    error = pickle.loads(pickle.dumps(CheckpointSaveError("/run/checkpoints", 8, "out of disk space")))
    assert (error.directory, error.step, error.problem) == ("/run/checkpoints", 8, "out of disk space")
    assert str(error) == "cannot save checkpoint 8 in /run/checkpoints: out of disk space"
    assert isinstance(error, OSError)  # the CLI's "cannot write" handling covers it


def test_out_of_space_filter_drops_only_out_of_space_errors():
    import errno
    import logging

    from tdc_jax.train.checkpoint import _OutOfSpaceFilter

    def record(level: int, message: str, error: BaseException | None = None) -> logging.LogRecord:
        exc_info = (type(error), error, None) if error is not None else None
        return logging.LogRecord("absl", level, __file__, 1, message, (), exc_info)

    keep = _OutOfSpaceFilter().filter
    tensorstore = "RESOURCE_EXHAUSTED: Failed writing: No space left on device [os_error_code='28']"
    assert not keep(record(logging.ERROR, f"_SignalingThread.run() raised an exception: {tensorstore}"))
    assert not keep(record(logging.ERROR, "raised", OSError(errno.ENOSPC, "No space left on device")))
    assert not keep(record(logging.ERROR, "raised", OSError(errno.EDQUOT, "quota")))
    assert keep(record(logging.ERROR, "raised", OSError(errno.EACCES, "Permission denied")))
    assert keep(record(logging.ERROR, "something else failed"))
    assert keep(record(logging.WARNING, tensorstore))  # below ERROR: not ours to judge


def test_late_reads_into_a_closed_loop_are_not_printed(monkeypatch):
    """What Orbax leaves behind when one read fails: tensorstore completes another read into the loop
    that Orbax already closed, and reports "Event loop is closed" as unraisable. Only that is dropped."""
    import asyncio
    import gc

    import tensorstore as ts

    from tdc_jax.train.checkpoint import _install_orphaned_read_filter

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    _install_orphaned_read_filter()

    promise, future = ts.Promise.new()

    async def wait_for_read():
        await future

    loop = asyncio.new_event_loop()
    task = loop.create_task(wait_for_read())
    loop.run_until_complete(asyncio.sleep(0.01))  # the task now waits on the tensorstore future
    loop.close()
    promise.set_result(1)  # the read completes into the closed loop
    del task
    gc.collect()

    class FailsOnDelete:
        def __del__(self):
            raise ValueError("another problem")

    FailsOnDelete()
    assert [type(u.exc_value).__name__ for u in seen] == ["ValueError"]


def test_a_state_of_another_shape_is_a_mismatch_not_corruption(ckpt_dir):
    wider = jax.eval_shape(lambda: tiny_state(0).replace(rest={"mean": jnp.zeros((65,))}))
    ckpt = Checkpointer(ckpt_dir)
    with pytest.raises(ValueError, match="does not fit the requested state") as raised:
        ckpt.restore_latest(wider, warn=lambda _: None)
    assert not isinstance(raised.value, CorruptCheckpointError)
    assert ckpt.all_steps() == [4, 8] and not list(ckpt_dir.glob("corrupt-*"))


def test_unreadable_iterator_position_falls_back_with_the_iterator_of_the_good_one(ckpt_dir):
    (position,) = (ckpt_dir / "8" / "data").glob("*.json")
    position.write_text("")
    warnings = []
    iterator = iterator_at(0)
    step, _ = Checkpointer(ckpt_dir).restore_latest(ABSTRACT, iterator, warn=warnings.append)
    assert step == 4 and next(iterator) == 4
    assert str(ckpt_dir / "8") in warnings[0]


def test_a_checkpoint_being_written_is_named_as_in_progress(ckpt_dir):
    # What a reader sees while a trainer saves step 12: Orbax's temporary directory, renamed when complete.
    partial = ckpt_dir / "12.orbax-checkpoint-tmp-1765000000000000"
    shutil.copytree(ckpt_dir / "8", partial)
    (partial / "state" / "_METADATA").unlink()
    ckpt = Checkpointer(ckpt_dir, create=False)
    assert ckpt.step_and_config()[0] == 8  # the latest complete one
    with pytest.raises(FileNotFoundError, match=r"checkpoint 12 in .* is still being written by a trainer"):
        ckpt.step_and_config(12)
    for step in (4, 8):
        shutil.rmtree(ckpt_dir / str(step))
    with pytest.raises(FileNotFoundError, match=r"checkpoint 12 .* being written .*no complete one yet"):
        Checkpointer(ckpt_dir, create=False).step_and_config()


def test_a_checkpoint_rotated_out_during_the_read_is_not_called_corrupt(ckpt_dir, monkeypatch):
    # A trainer that saves step 12 deletes its oldest checkpoint while an evaluation reads it.
    ckpt = Checkpointer(ckpt_dir, create=False)
    read = ckpt._manager.restore

    def rotated_out_midway(step, **kwargs):
        shutil.rmtree(ckpt_dir / str(step) / "state")  # Orbax's deleter removes the files, then the folder
        (ckpt_dir / "12.orbax-checkpoint-tmp-1").mkdir()
        return read(step, **kwargs)

    monkeypatch.setattr(ckpt._manager, "restore", rotated_out_midway)
    with pytest.raises(CheckpointRemovedError) as raised:
        ckpt.restore(4, ABSTRACT)
    message = str(raised.value)
    assert message.startswith(f"checkpoint 4 in {ckpt_dir} was removed while it was being read")
    assert "complete now: [8]; being written: [12]" in message
    assert isinstance(raised.value, FileNotFoundError) and not isinstance(
        raised.value, CorruptCheckpointError
    )
    again = pickle.loads(pickle.dumps(raised.value))
    assert str(again) == message
    # Files missing before the read started are corruption, as before (nothing went missing meanwhile).
    monkeypatch.undo()
    with pytest.raises(CorruptCheckpointError):
        Checkpointer(ckpt_dir, create=False).restore(4, ABSTRACT)


def test_a_step_older_than_the_kept_ones_says_why_it_is_gone(ckpt_dir):
    ckpt = Checkpointer(ckpt_dir, create=False)
    with pytest.raises(
        FileNotFoundError, match=r"step 2 .* available: \[4, 8\] \(older than the oldest kept"
    ):
        ckpt.step_and_config(2)
    with pytest.raises(FileNotFoundError, match=r"step 6 .* available: \[4, 8\]$"):
        ckpt.step_and_config(6)
