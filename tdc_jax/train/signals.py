"""Stopping a run on Ctrl-C or SIGTERM: finish the step, save a checkpoint, exit; rerun to resume.

`install()` records SIGINT / SIGTERM from the moment it is called; `tdc-jax train` calls it first thing,
before JAX is imported, so a Ctrl-C during start-up (imports, compiling) is not lost inside a callback of
JAX's and stops the run at its first step boundary. While the data is prepared (`raising`: rendering the
built-in set can take minutes) a signal stops the run at once. A second Ctrl-C raises KeyboardInterrupt
at once.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

_received: dict[str, str | None] = {"signal": None}
_WATCHED = (signal.SIGINT, signal.SIGTERM)


def _record(signum: int, frame: Any) -> None:
    if _received["signal"] is not None and signum == signal.SIGINT:
        raise KeyboardInterrupt
    _received["signal"] = signal.Signals(signum).name


def install() -> None:
    """Record SIGINT / SIGTERM from now on (main thread only; elsewhere signals stay as they are)."""
    try:
        for s in _WATCHED:
            signal.signal(s, _record)
    except ValueError:
        pass


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM (`signal`, its name) during work before the first step (`raising`)."""

    def __init__(self, name: str):
        super().__init__(name)
        self.signal = name


@contextmanager
def raising() -> Iterator[None]:
    """While active, SIGINT / SIGTERM raise `Interrupted` at once instead of waiting for a step boundary:
    for work before the first step, which has nothing to save and may take minutes (rendering the built-in
    set, which then stops its render processes and keeps only complete perspectives). A signal recorded
    before raises on entry. With several processes nothing changes: the others would wait for this one in
    a collective, while at the first step boundary every process stops together."""
    import jax

    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(signal.Signals(signum).name)

    if jax.process_count() > 1:
        yield
        return
    try:
        previous = {s: signal.signal(s, handler) for s in _WATCHED}
    except ValueError:  # not the main thread: signals stay as they are
        yield
        return
    try:
        if _received["signal"] is not None:
            raise Interrupted(_received["signal"])
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def forget() -> None:
    """Drop a recorded signal (one this process's next run must not see)."""
    _received["signal"] = None


@contextmanager
def stop_on_signals() -> Iterator[Callable[[int], str | None]]:
    """While active, SIGINT/SIGTERM ask the loop to save and exit; yields `should_stop(step)`, asked at every
    step boundary, which returns the signal's name once the loop should stop (else None). A signal
    recorded before (see `install`) counts.

    With several processes every one must stop at the same step, or the others would wait forever in the
    next collective. So there the signal goes to JAX's preemption service instead (SIGINT is passed on as
    SIGTERM, which the service watches): it tells every process, they agree on the next common step, and
    `should_stop` returns the signal on all of them at that step."""
    import jax
    from jax.experimental import multihost_utils

    several = jax.process_count() > 1 and jax.config.jax_enable_preemption_service
    watched = (signal.SIGINT,) if several else _WATCHED

    def handler(signum: int, frame: Any) -> None:
        _record(signum, frame)
        if several:
            signal.raise_signal(signal.SIGTERM)  # to the preemption service's own handler

    def should_stop(step: int) -> str | None:
        if not several:
            return _received["signal"]
        reached = multihost_utils.reached_preemption_sync_point(step)
        return (_received["signal"] or "a signal to another process") if reached else None

    try:
        previous = {s: signal.signal(s, handler) for s in watched}
    except ValueError:  # not the main thread: signals stay as they are
        yield should_stop
        return
    if several and _received["signal"] is not None:
        signal.raise_signal(signal.SIGTERM)  # a Ctrl-C during start-up: tell the other processes too
    try:
        yield should_stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        forget()  # consumed by this run; a later run in this process starts clean
