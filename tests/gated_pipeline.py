"""The fake pipeline (:mod:`test_service_fakes`) with a gate, for services in other processes:
while the file :func:`gate` names exists, block (1, 1, 1) of that job waits for it to go
(at most 60 s). A test so holds a service mid-job for certain, then kills it; the block
runs as soon as the gate is gone, in whichever service then has it."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from test_service_fakes import commit_blocks, partition_job, pending_blocks, prepare_store, warm_kernels
from test_service_fakes import voxelize_block as fake_voxelize_block

__all__ = ["commit_blocks", "partition_job", "pending_blocks", "prepare_store", "voxelize_block", "warm_kernels"]

GATED = (1, 1, 1)  # the last block of a 2 x 2 x 2 partition


def gate(output: str | Path) -> Path:
    """The gate of the job writing ``output``: a file beside its store."""
    out = Path(output)
    return out.parent / f".gate-{out.name}"


def voxelize_block(job: Any, key: Any) -> list[dict[str, Any]]:
    if tuple(key) == GATED:
        deadline = time.monotonic() + 60
        while gate(job.output).exists() and time.monotonic() < deadline:
            time.sleep(0.02)
    return fake_voxelize_block(job, key)
