"""One process of a two-process smoke run (6 steps, global batch 2, one CPU device per process).

    python tests/workers/two_processes.py COORDINATOR PROCESS_ID WORKDIR INTERRUPT_AFTER

COORDINATOR: host:port of JAX's coordination service (process 0 serves it). PROCESS_ID: 0 or 1.
WORKDIR: the shared run directory. INTERRUPT_AFTER: 0, or the number of training-pipeline reads after
which process 1 alone gets SIGINT (a Ctrl-C to one process of a multi-process run).
Prints `RESULT {"process": id, **summary}` (the train() summary as JSON) on its last line.
"""

from __future__ import annotations

import json
import sys

from tdc_jax.train import distributed

if __name__ == "__main__":
    coordinator, process_id, workdir, interrupt_after = sys.argv[1:5]
    distributed.initialize(coordinator, 2, int(process_id))  # before anything touches a device

    import jax
    from interrupt import InterruptAfter

    from tdc_jax.data import sources
    from tdc_jax.train.config import load_config
    from tdc_jax.train.loop import train

    assert jax.process_count() == 2 and jax.device_count() == 2, jax.devices()
    config = load_config("smoke", ["steps=6", "checkpoint_every=6", "eval_batches=0", "batch_size=2"])
    train_source = sources.build(config.data, config.model, config.data.train_split)
    val_source = sources.build(config.data, config.model, config.data.val_split)
    if int(interrupt_after) and jax.process_index() == 1:
        train_source = InterruptAfter(train_source, int(interrupt_after))
    summary = train(config, workdir, train_source=train_source, val_source=val_source, progress=False)
    print("RESULT " + json.dumps({"process": jax.process_index(), **summary}))
