"""Writing one block file from any worker process: a plain function returning its :class:`BlockRecord`."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.errors import StoreError
from .files import atomic_write
from .format import BlockRecord, block_path, quantize_rows
from .manifest import read_manifest
from .npz import npz_buffer

# --------------------------------------------------------------------------------
# Worker side: one block


def write_block(
    store_path: str | os.PathLike[str],
    level: int,
    type_index: int,
    block_xyz: Sequence[int],
    voxel_ids: np.ndarray,
    offsets: np.ndarray,
    lm: np.ndarray,
    values: np.ndarray,
    precision: str | None = None,
    *,
    nch: int | None = None,
    durable: bool = True,
) -> BlockRecord:
    """Write one block file atomically; return its record for :meth:`StoreWriter.commit`.

    ``voxel_ids`` (n,): linear voxel indices within the block (block frame, x fastest),
    strictly increasing. ``offsets`` (n*nch + 1,), ``lm`` and ``values`` (ncoef,): CSR
    as from :func:`pack_coefficients`, ``values`` in float32. ``nch`` is inferred from
    ``offsets`` when omitted; ``precision`` is read from the manifest when omitted
    (pass it to spare workers the read). Overwrites an existing (say, corrupt) file of the same
    block. Equal input gives byte-identical files. Needs no shared state beyond the
    directory: safe in any worker process; the block is invisible to readers until
    the coordinator commits the record. ``durable=False`` leaves the fsyncs to that
    commit (which syncs every file it records), so a worker never waits on the disk.
    """
    where = f"block L{level}/T{type_index}/{tuple(int(x) for x in block_xyz)}"
    vox = np.asarray(voxel_ids)
    off = np.asarray(offsets)
    lmi = np.asarray(lm)
    val = np.asarray(values)
    n = len(vox)
    if vox.ndim != 1 or off.ndim != 1 or lmi.ndim != 1 or val.ndim != 1:
        raise StoreError(f"{where}: voxel_ids, offsets, lm and values must be 1-D")
    if n and nch is None:
        if (len(off) - 1) % n:
            raise StoreError(f"{where}: {len(off)} offsets do not fit {n} voxels")
        nch = (len(off) - 1) // n
    nch_i = int(nch) if n and nch is not None else 0
    if n and len(off) != n * nch_i + 1:
        raise StoreError(f"{where}: need n*nch+1 = {n * nch_i + 1} offsets, got {len(off)}")
    if n == 0 and (len(off) != 1 or len(lmi) or len(val)):
        raise StoreError(f"{where}: a block without voxels needs offsets [0] and no coefficients")
    if len(lmi) != len(val) or int(off[0]) != 0 or int(off[-1]) != len(val):
        raise StoreError(f"{where}: offsets [0, ..., {int(off[-1])}] do not span {len(val)} coefficients")
    if np.any(np.diff(off.astype(np.int64)) < 0):
        raise StoreError(f"{where}: offsets decrease")
    if n and (vox.min() < 0 or vox.max() >= 1 << 32 or np.any(np.diff(vox.astype(np.int64)) <= 0)):
        raise StoreError(f"{where}: voxel ids must be strictly increasing uint32")
    if len(lmi) and (lmi.min() < 0 or lmi.max() >= 1 << 16):
        raise StoreError(f"{where}: lm indices must fit uint16")
    if precision is None:
        precision = str(read_manifest(Path(store_path))["precision"])
    try:
        stored, scale = quantize_rows(val, off, nch_i, precision)
    except ValueError as exc:
        raise StoreError(f"{where}: {exc}") from exc
    buf = npz_buffer(
        {
            "voxel": vox.astype(np.uint32, copy=False),
            "offsets": off.astype(np.uint32, copy=False),
            "lm": lmi.astype(np.uint16, copy=False),
            "value": stored,
            "scale": scale,
        }
    )
    rel = block_path(level, type_index, block_xyz)
    with buf.getbuffer() as data:  # the zip's own memory: no copy to write and hash
        atomic_write(Path(store_path), rel, data, durable)
        digest, size = hashlib.sha256(data).hexdigest(), data.nbytes
    return BlockRecord(
        path=rel,
        level=int(level),
        type=int(type_index),
        block=tuple(int(x) for x in block_xyz),  # type: ignore[arg-type]
        sha256=digest,
        bytes=size,
        voxels=n,
        coeffs=len(val),
    )
