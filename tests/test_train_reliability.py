"""`tdc-jax train` under bad input and faults (issue 12): nothing is deleted, overwritten or compiled before
the run is known to be able to start, and every refusal says why.

Most cases are refused before anything is compiled, so they are fast. One short smoke run (2 steps, the
same network and optimizer as tests/test_train.py, so its compiled programs come from the persistent
cache when that file ran first) gives the run directory that the overwrite, lock and resume cases use.
The data is the smoke synthetic set rendered into a temporary folder (`data.root`) and copies of it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tdc_jax.cli import main

ROOT = Path(__file__).resolve().parents[1]
WORKERS = Path(__file__).resolve().parent / "workers"
STEPS = ["--steps", "2", "--checkpoint-every", "2"]


@pytest.fixture(autouse=True)
def _keep_signal_handlers():
    """`tdc-jax train` installs its Ctrl-C handler first thing; give pytest its own back afterwards."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


@pytest.fixture(scope="module")
def smoke_set(tmp_path_factory) -> Path:
    """The smoke config's synthetic set (TransCG layout), rendered into a temporary folder."""
    from tdc_jax.data import sources
    from tdc_jax.train.config import load_config

    root = tmp_path_factory.mktemp("data") / "smoke"
    config = load_config("smoke", [f"data.root={root}"])
    return sources.synthetic_root(config.data, config.model)


def _train_args(workdir: Path, data_root: Path | None, *extra: str) -> list[str]:
    """`tdc-jax train` of the 2-step smoke run; `data_root`: the synthetic set, set on purpose as data.root
    (None: the caller names the data)."""
    data = ["--set", f"data.root={data_root}"] if data_root is not None else []
    return ["train", "--config", "smoke", "--workdir", str(workdir), "--no-progress", *STEPS, *data, *extra]


@pytest.fixture(scope="module")
def finished_run(smoke_set, tmp_path_factory) -> Path:
    """A finished 2-step smoke run that `tdc-jax evaluate` has written eval/ into."""
    workdir = tmp_path_factory.mktemp("runs") / "finished"
    assert main(_train_args(workdir, smoke_set)) == 0
    assert main(["evaluate", "--workdir", str(workdir), "--no-progress", "--max-images", "1"]) == 0
    assert (workdir / "eval").is_dir() and (workdir / "checkpoints" / "2").is_dir()
    return workdir


def _snapshot(directory: Path) -> dict[str, str]:
    """Every file under `directory` by relative path -> SHA-1 of its bytes (the lock file by name only: it
    names whichever process held it last)."""
    from tdc_jax.train.rundir import LOCK_FILE

    return {
        str(p.relative_to(directory)): "" if p.name == LOCK_FILE else hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


@pytest.mark.parametrize(
    "case, error",
    [
        pytest.param(
            "missing data root", "TransCG root directory not found: /nonexistent/TransCG", id="no-data"
        ),
        pytest.param(
            "batch larger than the set",
            "the training set has [0-9]+ samples, fewer than batch_size=1000",
            id="batch-too-large",
        ),
        pytest.param(
            "a file that is not ours",
            r"not a tdc-jax run directory \(it holds \['notes.txt'\]\)",
            id="foreign-file",
        ),
    ],
)
def test_overwrite_that_cannot_start_deletes_nothing(finished_run, smoke_set, tmp_path, capsys, case, error):
    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    args = _train_args(workdir, smoke_set, "--overwrite")
    if case == "missing data root":
        args = _train_args(workdir, None, "--data", "/nonexistent/TransCG", "--overwrite")
    elif case == "batch larger than the set":
        args.extend(["--batch-size", "1000"])
    else:
        (workdir / "notes.txt").write_text("keep me")
    before = _snapshot(workdir)
    assert main(args) == 2
    assert re.search(error, capsys.readouterr().err)
    assert _snapshot(workdir) == before


def test_overwrite_deletes_eval_as_our_own(finished_run, smoke_set, tmp_path, capsys):
    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    (workdir / "metrics.jsonl").write_text('{"step": 1, "loss": 99.0}\n')  # marks the old run's log
    assert main([*_train_args(workdir, smoke_set), "--overwrite"]) == 0
    captured = capsys.readouterr()
    assert "not a tdc-jax run directory" not in captured.err
    assert not (workdir / "eval").exists()
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if "loss" in r] == [1, 2] and records[0]["loss"] != 99.0
    assert (workdir / "checkpoints" / "2").is_dir() and (workdir / "summary.json").is_file()


def test_second_trainer_exits_at_once_and_a_dead_holders_lock_is_taken_over(
    finished_run, smoke_set, tmp_path, capsys
):
    from tdc_jax.train import rundir

    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    holder = subprocess.Popen(
        [sys.executable, str(WORKERS / "hold_lock.py"), str(workdir)],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = _snapshot(workdir)
        t0 = time.perf_counter()
        # Two more steps: without the lock this would resume and train.
        assert main([*_train_args(workdir, smoke_set), "--steps", "4"]) == 2
        seconds = time.perf_counter() - t0
        err = capsys.readouterr().err
        assert f"is in use by process {holder.pid}" in err and "another trainer" in err
        assert seconds < 30, f"the second trainer took {seconds:.1f} s to give up"
        assert _snapshot(workdir) == before  # metrics.jsonl and the checkpoints untouched
    finally:
        holder.kill()
        holder.wait()
    lock = rundir.lock(workdir)  # the kernel dropped the dead process's lock: the stale file is taken over
    try:
        assert (workdir / rundir.LOCK_FILE).read_text().startswith(f"process {os.getpid()} ")
    finally:
        lock.close()


def _copy_of(smoke_set: Path, where: Path) -> Path:
    return Path(shutil.copytree(smoke_set, where))


@pytest.mark.parametrize(
    "pngs, error",
    [
        pytest.param("depth*-gt-mask.png", "has a transparent pixel with valid ground truth", id="no-mask"),
        # All-zero raw depth, or depth in other units (the readers clip it to 0 outside the plane range).
        pytest.param("depth[12].png", "has raw depth inside the plane range", id="no-raw-depth"),
    ],
)
def test_a_set_that_cannot_train_is_refused_before_compiling(smoke_set, tmp_path, capsys, pngs, error):
    data = _copy_of(smoke_set, tmp_path / "zeroed")
    zeroed = sorted(data.glob(f"scene*/*/{pngs}"))
    assert zeroed
    for path in zeroed:
        cv2.imwrite(str(path), np.zeros_like(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)))
    workdir = tmp_path / "run"
    assert main(["train", "--config", "smoke", "--workdir", str(workdir), "--data", str(data)]) == 2
    assert error in capsys.readouterr().err
    assert not workdir.exists()  # refused before the run directory was even made


def test_a_dangling_symlink_workdir_is_named(tmp_path, capsys):
    link = tmp_path / "run"
    link.symlink_to(tmp_path / "nowhere" / "run")
    assert main(["train", "--config", "smoke", "--workdir", str(link), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"is a symbolic link to {tmp_path / 'nowhere' / 'run'}, which does not exist" in err


@pytest.mark.parametrize("content", ["[1, 2]", "{not json"])
def test_an_unreadable_summary_of_a_finished_run_is_named_and_rewritten(
    finished_run, smoke_set, tmp_path, capsys, content
):
    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    (workdir / "summary.json").write_text(content)
    assert main(_train_args(workdir, smoke_set)) == 0
    assert f"{workdir / 'summary.json'} " in capsys.readouterr().err
    summary = json.loads((workdir / "summary.json").read_text())
    assert summary["step"] == 2 and "val" in summary


@pytest.mark.parametrize(
    "split, error",
    [
        pytest.param("train", "the training split 'train' has no samples", id="train"),
        pytest.param("test", "the validation split 'test' has no samples", id="validation"),
    ],
)
def test_an_empty_split_is_refused_before_compiling(smoke_set, tmp_path, capsys, split, error):
    data = _copy_of(smoke_set, tmp_path / f"no_{split}")
    meta = json.loads((data / "metadata.json").read_text())
    meta[split] = []
    (data / "metadata.json").write_text(json.dumps(meta))
    workdir = tmp_path / "run"
    assert main(["train", "--config", "smoke", "--workdir", str(workdir), "--data", str(data)]) == 2
    assert error in capsys.readouterr().err
    assert not workdir.exists()


def test_resume_refuses_another_data_root_unless_set_on_purpose(finished_run, smoke_set, tmp_path, capsys):
    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    moved = _copy_of(smoke_set, tmp_path / "moved")
    before = _snapshot(workdir)
    # --data names a dataset, it does not say that the run's data changed on purpose.
    assert main(_train_args(workdir, None, "--dataset", "synthetic", "--data", str(moved))) == 2
    err = capsys.readouterr().err
    assert f"trained on data.root={str(smoke_set)!r}, not {str(moved)!r}" in err and "--set data.root" in err
    assert _snapshot(workdir) == before
    assert main(_train_args(workdir, moved)) == 0  # --set data.root=...: on purpose
    captured = capsys.readouterr()
    assert f"data.root {str(smoke_set)!r} -> {str(moved)!r}" in captured.err
    assert "already holds a finished run" in captured.out


def test_resume_with_another_learning_rate_warns_naming_it(finished_run, smoke_set, tmp_path, capsys):
    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    assert main([*_train_args(workdir, smoke_set), "--set", "learning_rate=5e-4"]) == 0
    err = capsys.readouterr().err
    assert "warning: resuming with a config that differs" in err and "learning_rate 0.001 -> 0.0005" in err
    assert "data.root" not in err  # only what changed is named


@pytest.mark.parametrize("config", ["demo", "smoke"])
def test_train_data_option_from_the_command_line(smoke_set, tmp_path, monkeypatch, capsys, config):
    # `--data DIR` sets data.dataset and data.root together (this used to fail with "needs data.root").
    # A ./experiments/demo.py in the working directory is not the demo config and is never executed.
    (tmp_path / "experiments").mkdir()
    (tmp_path / "experiments" / "demo.py").write_text("raise SystemExit('executed ./experiments/demo.py')\n")
    monkeypatch.chdir(tmp_path)
    args = ["train", "--workdir", str(tmp_path / "run"), "--data", str(smoke_set), "--batch-size", "1000"]
    # The config validates and the data root is read; then the (deliberately) too large batch is refused
    # before anything is compiled.
    assert main([*args, *(["--config", config] if config != "demo" else [])]) == 2
    err = capsys.readouterr().err
    assert "needs data.root" not in err
    assert "the training set has" in err and "fewer than batch_size=1000" in err


def test_a_workdir_that_is_a_file_is_refused(tmp_path, capsys):
    afile = tmp_path / "run"
    afile.write_text("not a run")
    assert main(["train", "--config", "smoke", "--workdir", str(afile), "--no-progress"]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert afile.read_text() == "not a run"


def test_ctrl_c_while_jax_starts_stops_the_run(smoke_set, tmp_path):
    # A Ctrl-C during JAX's start-up used to be swallowed by a callback of JAX's, and the run trained to
    # its end. The signal is sent the moment jaxlib is loaded (`tdc-jax train` records signals from its
    # first instruction, before it imports JAX).
    workdir = tmp_path / "run"
    cmd = [sys.executable, "-m", "tdc_jax", *_train_args(workdir, smoke_set), "--steps", "50"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        maps = Path(f"/proc/{proc.pid}/maps")
        while proc.poll() is None and "jaxlib" not in maps.read_text():
            time.sleep(0.01)
        sent_after = time.perf_counter() - t0
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    seconds = time.perf_counter() - t0
    assert proc.returncode == 130, output[-3000:]
    assert "stopped by SIGINT" in output, output[-3000:]
    assert not any((workdir / "checkpoints").glob("[0-9]*")), "a checkpoint was written after Ctrl-C"
    print(f"SIGINT after {sent_after:.2f} s; the run exited after {seconds:.1f} s")


def _checkpoint_files(run: Path, step: int) -> list[Path]:
    return [p for p in (run / "checkpoints" / str(step)).rglob("*") if p.is_file()]


def _one_clear_line(stderr: str, step: int, cause: str) -> None:
    # Orbax's own warnings (e.g. "Waiting for previous save ... took 1.6 seconds" on a loaded machine) may
    # stand beside it; no traceback and no other error line may.
    lines = [line for line in stderr.splitlines() if line.strip() and not line.startswith("WARNING:")]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr[-3000:]
    assert lines[0].startswith(f"error: cannot save checkpoint {step} in "), lines[0]
    assert cause in lines[0], lines[0]


def test_file_size_limit_during_a_checkpoint_is_one_clear_line(finished_run, smoke_set, tmp_path):
    # Portable stand-in for a full disk (no privileges needed): a file-size limit below the checkpoint's
    # largest file makes its writes fail with EFBIG, through the same path as ENOSPC.
    # The limit is set by a small launcher that then execs the trainer (no fork of this JAX process);
    # SIGXFSZ is ignored so that the write fails instead of killing the process.
    limit = max(p.stat().st_size for p in _checkpoint_files(finished_run, 2)) // 2
    launcher = (
        "import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
        "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
    )
    workdir = tmp_path / "run"
    cmd = [sys.executable, "-c", launcher, "-m", "tdc_jax", *_train_args(workdir, smoke_set)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 2, done.stderr[-3000:]
    _one_clear_line(done.stderr, 2, "a file grew past the file-size limit")
    assert "no earlier checkpoint exists" in done.stderr
    assert not list((workdir / "checkpoints").iterdir()), "the partial checkpoint was left behind"


def _can_mount_tmpfs() -> bool:
    probe = "mount -t tmpfs -o size=1m tmpfs /mnt && touch /mnt/x"
    try:
        return subprocess.run(["unshare", "-rm", "sh", "-c", probe], capture_output=True).returncode == 0
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs `unshare -rm` to mount a small tmpfs")
def test_disk_full_during_training_is_one_clear_line_and_resumes_after_making_room(smoke_set, tmp_path):
    # A real ENOSPC: a tmpfs in a private mount namespace. A 2-step run writes checkpoint 2; ballast then
    # fills the tmpfs but for 256 KiB, room for the run's small files (lock, config, metrics) and not for a
    # checkpoint (its metadata files alone take 0.7 MiB), so that continuing to step 4 fails to save
    # checkpoint 4. Then the ballast is deleted and the same command resumes from checkpoint 2.
    # The ballast is sized from the space left once checkpoint 2 is written, not from another run's
    # checkpoint: checkpoint 2 of five runs of one command took 1.1 to 1.9 MiB (the OCDBT files depend on
    # how tensorstore batched the writes), so room sized beforehand let checkpoint 2 fail or 4 fit.
    page, left = 4096, 256 * 1024
    workdir = "/mnt/run"
    train = " ".join([sys.executable, "-m", "tdc_jax", *_train_args(Path(workdir), smoke_set)])
    fill = f"import shutil; free = shutil.disk_usage('/mnt').free; print((free - {left}) // {page} * {page})"
    script = f"""
        mount -t tmpfs -o size={64 * 2**20} tmpfs /mnt
        {train} > {tmp_path}/out0 2> {tmp_path}/err0; echo $? > {tmp_path}/rc0
        head -c $({sys.executable} -c "{fill}") /dev/zero > /mnt/ballast
        {train} --steps 4 > {tmp_path}/out1 2> {tmp_path}/err1; echo $? > {tmp_path}/rc1
        ls /mnt/run/checkpoints > {tmp_path}/kept1
        rm /mnt/ballast
        {train} --steps 4 > {tmp_path}/out2 2> {tmp_path}/err2; echo $? > {tmp_path}/rc2
        ls /mnt/run/checkpoints > {tmp_path}/kept2
    """
    subprocess.run(["unshare", "-rm", "sh", "-c", script], cwd=ROOT, check=True, timeout=900)
    names = ("rc0", "err0", "rc1", "out1", "err1", "kept1", "rc2", "out2", "kept2")
    read = {name: (tmp_path / name).read_text() for name in names}
    assert read["rc0"].strip() == "0", read["err0"][-3000:]
    assert read["rc1"].strip() == "2", read["err1"][-3000:]
    assert f"resuming {workdir} from step 2" in read["out1"]
    continued = "warning: resuming with a config that differs from the checkpoint's: steps 2 -> 4\n"
    assert continued in read["err1"]
    _one_clear_line(read["err1"].replace(continued, "", 1), 4, "out of disk space")
    assert "checkpoints up to step 2 are intact" in read["err1"]
    assert read["kept1"].split() == ["2"], read["kept1"]  # step 2 kept, no partial step 4 left
    assert read["rc2"].strip() == "0", read["out2"][-3000:]
    assert f"resuming {workdir} from step 2" in read["out2"]
    assert read["kept2"].split() == ["2", "4"], read["kept2"]


def test_out_of_memory_is_one_line_naming_what_to_lower(tmp_path, capsys, monkeypatch):
    """Red-team pass of 2026-12-15: the clearpose recipe on a small machine ended in XLA's traceback."""
    import jax

    from tdc_jax.train import loop

    def out_of_memory(*args, **kwargs):
        raise jax.errors.JaxRuntimeError(
            "RESOURCE_EXHAUSTED: Out of memory allocating 26324959088 bytes.\nmore"
        )

    monkeypatch.setattr(loop, "train", out_of_memory)
    assert main(["train", "--config", "smoke", "--workdir", str(tmp_path / "run"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(
        "error: out of memory (RESOURCE_EXHAUSTED: Out of memory allocating 26324959088 bytes.)"
    )
    assert "lower --batch-size or model.image_size" in err


def _shipped_weights() -> Path:
    from tdc_jax import pretrained

    if not pretrained.names():
        pytest.skip("no network shipped")
    return pretrained.weights_file()


def _truncated_copy(tmp_path: Path) -> str:
    weights = tmp_path / "broken" / "weights.npz"
    weights.parent.mkdir()
    weights.write_bytes(_shipped_weights().read_bytes()[:9000])
    return str(weights)


@pytest.mark.parametrize(
    "init_from, error",
    [
        pytest.param(
            lambda tmp_path: "pretrained:tabletop",
            r"init_from='\S+/tabletop/weights.npz': the weights do not fit the network of config smoke "
            r"\(\d+ arrays it does not have .*\)\. Train with the config they were trained with: "
            r"--config pretrained:v5",
            id="other-widths",
        ),
        pytest.param(
            _truncated_copy,
            r"init_from='(\S+)': \1 is not a readable weights file, damaged or not an .npz \(BadZipFile",
            id="truncated",
        ),
    ],
)
def test_unusable_init_from_weights_are_refused_before_the_data_leaving_nothing(
    tmp_path, capsys, init_from, error
):
    _shipped_weights()
    workdir, data = tmp_path / "run", tmp_path / "data"
    args = ["train", "--config", "smoke", "--workdir", str(workdir), "--no-progress"]
    assert main([*args, "--set", f"data.root={data}", "--set", f"init_from={init_from(tmp_path)}"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and re.fullmatch(f"error: {error}.*", lines[0]), captured.err
    assert "starting from the weights" not in captured.out
    assert not workdir.exists() and not data.exists()  # nothing rendered, no run directory made


def test_resume_with_another_config_is_refused_before_its_data_is_rendered(finished_run, tmp_path, capsys):
    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    before = _snapshot(workdir)
    demo_data = tmp_path / "demo"
    args = ["train", "--config", "demo", "--workdir", str(workdir), "--no-progress"]
    assert main([*args, "--set", f"data.root={demo_data}"]) == 2
    assert "were trained with a different model config" in capsys.readouterr().err
    assert not demo_data.exists() and _snapshot(workdir) == before


@pytest.mark.parametrize("existed", [False, True], ids=["new", "empty"])
def test_a_run_that_fails_after_taking_its_directory_leaves_nothing(
    smoke_set, tmp_path, monkeypatch, capsys, existed
):
    from tdc_jax.train import loop

    def fails(*args, **kwargs):
        raise ValueError("no optimizer today")

    monkeypatch.setattr(loop, "make_optimizer", fails)  # once the directory is locked, before a step
    workdir = tmp_path / "run"
    if existed:
        workdir.mkdir()
    assert main(_train_args(workdir, smoke_set)) == 2
    assert "no optimizer today" in capsys.readouterr().err
    assert (list(workdir.iterdir()) == []) if existed else not workdir.exists()


def test_sigterm_while_train_renders_its_data_stops_at_once_keeping_complete_perspectives(tmp_path):
    """A render of about a minute here; SIGTERM 3 s into it. It used to render on to its end."""
    from tdc_jax.data import render

    data, workdir = tmp_path / "data", tmp_path / "run"
    recipe = ["data.synthetic_scenes=6", "data.synthetic_perspectives=6", "data.synthetic_spp=32"]
    recipe += ["data.synthetic_size=(64, 48)", f"data.root={data}"]
    cmd = [sys.executable, "-m", "tdc_jax", "train", "--config", "smoke", "--workdir", str(workdir)]
    cmd += ["--no-progress", *(a for item in recipe for a in ("--set", item))]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (data / "render_config.json").is_file() and proc.poll() is None:
            assert time.monotonic() < deadline, "the render wrote no render_config.json in 300 s"
            time.sleep(0.05)
        time.sleep(3)
        proc.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        output, _ = proc.communicate(timeout=120)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, output[-3000:]
    assert "stopped by SIGTERM before the first step" in output and "Traceback" not in output, output[-3000:]
    assert took < 20, f"the run took {took:.1f} s to stop"
    assert not (data / "metadata.json").exists()  # the render did not run to its end
    config = json.loads((data / "render_config.json").read_text())
    settings = {k: config[k] for k in sorted(config)}
    for persp in data.glob("scene*/[0-9]"):
        if (persp / "render.json").is_file():
            assert render.perspective_problem(persp, settings) is None
    assert not workdir.exists()


def test_a_deleted_checkpoint_file_is_named_without_asyncio_tracebacks(finished_run, tmp_path, caplog):
    """When one read of a restore fails, Orbax's other reads of the checkpoint fail too, into a loop it
    closed; asyncio logged each with its traceback when it was collected (at any later time: seen twice
    while a run recovered from a deleted chunk file). Such a record of a read of that checkpoint is
    dropped; any other is kept. The collection is simulated: when it happens is up to the collector."""
    import asyncio
    import gc

    from tdc_jax.train.checkpoint import CorruptCheckpointError, load_run

    workdir = Path(shutil.copytree(finished_run, tmp_path / "run"))
    for chunk in (workdir / "checkpoints" / "2" / "state" / "d").iterdir():
        chunk.unlink()
    with pytest.raises(CorruptCheckpointError, match="checkpoints/2: cannot read item"):
        load_run(workdir)
    loop = asyncio.new_event_loop()
    for path in (workdir / "checkpoints" / "2" / "state" / "d" / "x", tmp_path / "other" / "x"):
        future = loop.create_future()
        future.set_exception(ValueError(f'NOT_FOUND: Error reading local file "{path}"'))
        del future
        gc.collect()
    loop.close()
    logged = [r.getMessage() for r in caplog.records if "never retrieved" in r.getMessage()]
    assert len(logged) == 1 and str(tmp_path / "other") in logged[0], logged


def test_a_data_root_of_an_older_render_version_is_read_as_that_version(tmp_path, capsys):
    # A run trained on a version 6 set (synthetic_version None, the newest then) keeps training and
    # evaluating on it after the generator moved to version 7, and says so.
    from tdc_jax.data import sources
    from tdc_jax.data.io import read_json
    from tdc_jax.data.render import RENDER_VERSION
    from tdc_jax.train.config import load_config

    root = tmp_path / "v6"
    old = load_config("smoke", [f"data.root={root}", "data.synthetic_version=6"])
    sources.build(old.data, old.model, "train", progress=False)  # train --no-progress: no render bar
    assert "render:" not in capsys.readouterr().err
    later = load_config("smoke", [f"data.root={root}"])
    for _ in range(2):  # as train reads the train and the val source
        assert sources.synthetic_root(later.data, later.model) == root and RENDER_VERSION > 6
    note = f"{root}: a render of the generator's version 6 (the newest is {RENDER_VERSION})"
    assert capsys.readouterr().out.count(note) == 1
    assert read_json(root / "render_config.json", "render config")["version"] == 6


def test_a_stereo_set_is_read_with_its_sensor_named_and_refused_without_it(tmp_path):
    # `tdc-jax render --sensor stereo` records its sensor; a run reads that set with
    # data.synthetic_sensor=stereo, and without it the refusal names the sensor (it named nothing).
    from tdc_jax.data import sources
    from tdc_jax.data.io import read_json
    from tdc_jax.train.config import load_config

    root = tmp_path / "stereo"
    stereo = load_config("smoke", [f"data.root={root}", "data.synthetic_sensor=stereo"])
    sources.build(stereo.data, stereo.model, "train", progress=False)
    assert read_json(root / "render_config.json", "render config")["sensor"] == "stereo"
    assert sources.synthetic_root(stereo.data, stereo.model, progress=False) == root  # checked, kept
    default = load_config("smoke", [f"data.root={root}"])
    assert "sensor" not in sources.synthetic_render_params(default.data, default.model)  # cache names kept
    with pytest.raises(ValueError, match=r"other settings \{'sensor': \('stereo', None\)\}"):
        sources.synthetic_root(default.data, default.model, progress=False)
    with pytest.raises(ValueError, match=r"data.synthetic_sensor='sonar': expected one of \('statistical'"):
        load_config("smoke", ["data.synthetic_sensor=sonar"])
