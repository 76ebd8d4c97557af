"""Imported first by the forkserver of the local pools (:class:`avrcl.jobs.executors.LocalExecutor`).

The forkserver is the one process the pools' workers are forked from, after it has
imported what they need once (its preload). A ``SIGTERM`` to the whole process group
(``timeout``, ``kill -- -PGID``) would end it by default, and every pool whose workers
it forked would then read as broken (their exit statuses come through it), although the
workers themselves ignore the signal and the service is still handing its job back: so
here it ignores ``SIGTERM`` too (Python's forkserver already ignores ``SIGINT``). It
still exits when the process that started it does, and then without the interpreter's
teardown (that process waits for it at its own exit: ``executors._stop_forkserver``).

Its workers run one BLAS thread each (:func:`avrcl.jobs.pipeline.one_blas_thread`), so
OpenBLAS is told so before the preload imports numpy: otherwise it starts a thread per
core at the import, in the forkserver and again in every worker, each spinning about
0.1 s before it sleeps, on the cores the coordinator is partitioning on
(docs/performance.md, "Ninth round").
"""

from __future__ import annotations

import atexit
import os
import signal
import sys


def _in_forkserver() -> bool:
    """Whether this import runs inside ``multiprocessing.forkserver.main`` (the preload)."""
    f = sys._getframe()
    while f is not None:
        if f.f_code.co_name == "main" and f.f_code.co_filename.replace("\\", "/").endswith("multiprocessing/forkserver.py"):
            return True
        f = f.f_back
    return False


IN_FORKSERVER = _in_forkserver()
if IN_FORKSERVER:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    atexit.register(os._exit, 0)  # the workers it forked end with os._exit: never here
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # read as numpy loads, next in the preload
