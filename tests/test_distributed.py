"""distributed.initialize's refusals: a multi-host launch that is not one must not quietly train alone.

Found by the red-team pass of 2026-12-15: --num-processes 0 and a --coordinator without --num-processes
were accepted (each process trained alone), and a non-integer $TDC_NUM_PROCESSES named no variable. Nothing
here starts jax.distributed: every case is refused (or is a single process) before that.
"""

from __future__ import annotations

import pytest

from tdc_jax.train import distributed


@pytest.fixture(autouse=True)
def _no_env(monkeypatch):
    for name in (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES, distributed.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)


@pytest.mark.parametrize(
    "args, message",
    [
        (("localhost:1234", None, None), "without num_processes"),
        ((None, None, 0), "without num_processes"),
        ((None, 0, None), "num_processes=0: must be >= 1"),
        (("localhost:1234", -2, 0), "num_processes=-2: must be >= 1"),
        (("localhost:1234", 2, 5), r"process_id=5: must be in \[0, 2\)"),
    ],
)
def test_inconsistent_flags_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        distributed.initialize(*args)


def test_environment_variables_are_named_when_malformed(monkeypatch):
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "abc")
    with pytest.raises(ValueError, match=r"\$TDC_NUM_PROCESSES='abc': expected an integer"):
        distributed.initialize()


def test_a_single_process_starts_nothing():
    distributed.initialize()
    distributed.initialize(None, 1, None)
    distributed.initialize("localhost:1234", 1, 0)
