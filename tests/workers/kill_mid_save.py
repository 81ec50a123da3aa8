"""Run `tdc-jax train` and SIGKILL this process in the middle of writing its second checkpoint.

    python tests/workers/kill_mid_save.py WORKDIR TRAIN_ARGS...

WORKDIR: the run directory that TRAIN_ARGS train in (watched for WORKDIR/checkpoints/). TRAIN_ARGS: the
`tdc-jax` command line (`train --config smoke --workdir WORKDIR ...`) with checkpoints at steps 4 and 8.
A watcher thread kills the process (SIGKILL, no clean-up) once checkpoint 4 is complete and Orbax has
created checkpoint 8's temporary directory, i.e. before that write is complete. Exit status: -SIGKILL.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path


def kill_mid_save(checkpoints: Path) -> None:
    while True:
        names = os.listdir(checkpoints) if checkpoints.is_dir() else []
        if "4" in names and any(n.startswith("8.") and "tmp" in n for n in names):
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(0.0005)


if __name__ == "__main__":
    threading.Thread(target=kill_mid_save, args=(Path(sys.argv[1]) / "checkpoints",), daemon=True).start()
    from tdc_jax.cli import main

    sys.exit(main(sys.argv[2:]))
