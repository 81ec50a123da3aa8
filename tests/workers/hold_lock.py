"""Hold a run directory's trainer lock, as a running `tdc-jax train` does, until stdin closes.

    python tests/workers/hold_lock.py WORKDIR

Takes `tdc_jax.train.rundir.lock(WORKDIR)`, prints "locked" (flushed) and then blocks reading stdin; the
lock goes when the process ends (the test kills it with SIGKILL to leave a dead holder's lock file).
"""

from __future__ import annotations

import sys
from pathlib import Path

from tdc_jax.train import rundir

if __name__ == "__main__":
    held = rundir.lock(Path(sys.argv[1]))
    print("locked", flush=True)
    sys.stdin.read()
    held.close()
