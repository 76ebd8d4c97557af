"""The coefficient store: per-block files of kept SH coefficients plus one manifest.

The store is the contract between preprocessing and rendering; its format is
documented, with a numpy-only reader, in ``docs/store.md`` (format version 1).

Layout of a store directory ``STORE.avr/``::

    manifest.json                      the only index: a block not listed here does not exist
    manifest.lock                      flock(2) target serialising manifest updates
    L{level}/T{type}/b{bx}_{by}_{bz}.npz   one block of one line type at one resolution level

A block file is an uncompressed (stored) ``.npz`` with fixed zip timestamps, so the
same coefficients always give the same bytes, and with every member's ``.npy`` data
64-byte aligned, so each array can be memory-mapped in place. It holds the block's
non-empty voxels only:

* ``voxel``   (n,) uint32, linear voxel index within the block, ``i + B*(j + B*k)``
  (block frame, x fastest), strictly increasing;
* ``offsets`` (n*nch + 1,) uint32, CSR row starts, row ``v*nch + c`` = voxel v, channel c;
* ``lm``      (ncoef,) uint16, flat SH index ``l*l + l + m``, increasing within a row;
* ``value``   (ncoef,) float32 or float16, the stored coefficient;
* ``scale``   (nch,) float32 powers of two, coefficient = ``value * scale[channel]``
  (all ones for float32; empty, shape (0,), in a block without voxels).

Writers: :func:`write_block` is a plain function for any worker process (temporary
file, fsync, rename, so a block is either complete or absent); the one coordinator
merges the returned :class:`BlockRecord` s into the manifest with
:meth:`StoreWriter.commit` (exclusive flock on ``manifest.lock``, temporary file,
fsync, rename). Readers: :func:`open_store` (lazy, one block at a time, checksums
verified on read).
"""
from __future__ import annotations

from .blockfile import write_block
from .cleanup import foreign_store_content, remove_store, store_temporary
from .files import atomic_write, sha256_fd, sync_files
from .format import (
    ALIGN,
    ARRAYS,
    FORMAT,
    LOCK,
    MANIFEST,
    PAD_EXTRA_ID,
    PRECISIONS,
    VERSION,
    ZIP_EPOCH,
    BlockRecord,
    BlockXYZ,
    StoreKey,
    block_path,
    dequantize,
    pack_coefficients,
    quantize,
    row_channel,
)
from .manifest import (
    StoreCheck,
    check_blocks,
    check_bytes,
    check_record,
    grid_dict,
    jsonable,
    manifest_lock,
    manifest_text,
    read_manifest,
    sort_blocks,
    write_manifest,
)
from .npz import npz_arrays, npz_arrays_fast, npz_bytes
from .reader import BlockData, Store, blocks_in_box, incomplete_text, open_store, raw_fields
from .writer import StoreWriter, store_header

__all__ = [
    "ALIGN",
    "ARRAYS",
    "BlockData",
    "BlockRecord",
    "BlockXYZ",
    "FORMAT",
    "LOCK",
    "MANIFEST",
    "PAD_EXTRA_ID",
    "PRECISIONS",
    "Store",
    "StoreCheck",
    "StoreKey",
    "StoreWriter",
    "VERSION",
    "ZIP_EPOCH",
    "atomic_write",
    "block_path",
    "blocks_in_box",
    "check_blocks",
    "check_bytes",
    "check_record",
    "dequantize",
    "foreign_store_content",
    "grid_dict",
    "incomplete_text",
    "jsonable",
    "manifest_lock",
    "manifest_text",
    "npz_arrays",
    "npz_arrays_fast",
    "npz_bytes",
    "open_store",
    "pack_coefficients",
    "quantize",
    "raw_fields",
    "read_manifest",
    "remove_store",
    "row_channel",
    "sha256_fd",
    "sort_blocks",
    "store_header",
    "store_temporary",
    "sync_files",
    "write_block",
    "write_manifest",
]
