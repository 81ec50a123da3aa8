"""`InterruptAfter`: a training source that sends its own process SIGINT (a Ctrl-C) after a given number of
reads by the training pipeline; shared by tests/test_train.py and the two-process worker.

The reads of the loop's start-up mask probe (`tdc_jax.train.loop.MASK_PROBE_SAMPLES` samples spread over
the set, all of them for a smaller set) are not counted: they come before the step loop listens for
signals, so a Ctrl-C there would only be recorded for the first step boundary.
"""

from __future__ import annotations

import os
import signal
from typing import Any

from tdc_jax.train.loop import MASK_PROBE_SAMPLES


class InterruptAfter:
    """Wraps a grain random-access source; returns its samples unchanged."""

    def __init__(self, source: Any, reads: int):
        self.source = source
        self.at = min(MASK_PROBE_SAMPLES, len(source)) + reads
        self.count = 0

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> Any:
        self.count += 1
        if self.count == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return self.source[index]
