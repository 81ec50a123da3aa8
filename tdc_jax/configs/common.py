"""Fields the configs share: how often a run logs, checkpoints and validates.

`paper_cadence` is for the paper's long recipes on an accelerator (hundreds of thousands of steps);
`cpu_cadence` for runs of a few hundred steps on a laptop CPU.
"""

from __future__ import annotations

from typing import Any


def paper_cadence() -> dict[str, Any]:
    """Log every 100 steps, checkpoint every 5000, validate on 100 test batches every 10000."""
    return dict(
        log_every=100,
        checkpoint_every=5000,
        keep_checkpoints=3,
        eval_every=10000,
        eval_batches=100,
        eval_batch_size=4,
    )


def cpu_cadence(steps: int) -> dict[str, Any]:
    """Log every 10 steps, checkpoint five times per run, validate once at the end on the whole split."""
    return dict(
        steps=steps,
        log_every=10,
        checkpoint_every=max(1, steps // 5),
        keep_checkpoints=2,
        eval_every=0,
        eval_batch_size=4,
        eval_images=8,
    )
