"""Streaming out-of-core partitioner: line files -> per-block segment files + manifest.

One pass over the inputs in chunks (a first pass for the bounds only when neither a
grid nor bounds are given). Each segment goes to every block its centreline passes
through (exact segment/box test in the block frame; a segment touching a block only
on a face or edge may go to that block too, the clipper clips it to nothing there),
decided by an OpenCL kernel (``kernels/bin.cl``, :mod:`avrcl.partition.bin_kernel`) or in numpy,
the same either way. Each chunk's copies are sorted by block, as runs of equal keys,
into one of two reused buffers; a block's run is
appended to its file only once the block has accumulated ``flush_segments`` copies
(short runs wait in per-block buffers, written when the buffers are full: the
paper's scheme, Section 3), through an LRU of at most ``max_open_files`` open files.

Memory: the pool, the chunk and every temporary are sized from ``memory_cap_bytes``;
the cap counts the partitioner's working memory, not the interpreter and numpy.

Output (docs/partition.md): ``out_dir/manifest.json`` and ``out_dir/blocks/*.seg``,
raw little-endian ``SEGMENT_DTYPE`` records. Everything is written into a temporary
sibling directory that is renamed to ``out_dir`` only when complete, the manifest
last (temp file + fsync + rename), so a crash never leaves a partition that looks
complete.
"""
from __future__ import annotations

from .blocktest import Binner, assign_blocks, assign_blocks_cols, assign_blocks_exact, columns
from .blockwriter import BlockWriter, fsync_files
from .chunkbin import ChunkBinner, DeviceKeys, keyed_chunks
from .device import DeviceStart, make_bin_kernel
from .folders import (
    check_replaceable,
    clean_stale_partials,
    foreign_content,
    partial_prefix,
    remove_partition_dir,
    replace_dir,
)
from .manifest import BlockInfo, PartitionManifest, PartitionReport, block_filename, open_partition
from .reading import BOX_ROW, BOX_SLAB, as_specs, fast_box, input_chunks, input_size, scan_bounds
from .run import partition
from .settings import (
    AUTO_DEVICE_MIN_BYTES,
    BINNING_MODES,
    BLOCK_DIR,
    CHUNK_BYTES_PER_SEGMENT,
    CHUNK_SEGMENTS_MAX,
    DEFAULT_MAX_OPEN_FILES,
    DEFAULT_MEMORY_CAP,
    FLUSH_SEGMENTS_MAX,
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST,
    POOL_BYTES_PER_COPY,
    ProgressCallback,
    log,
)

__all__ = [
    "AUTO_DEVICE_MIN_BYTES",
    "BINNING_MODES",
    "BLOCK_DIR",
    "BOX_ROW",
    "BOX_SLAB",
    "Binner",
    "BlockInfo",
    "BlockWriter",
    "CHUNK_BYTES_PER_SEGMENT",
    "CHUNK_SEGMENTS_MAX",
    "ChunkBinner",
    "DEFAULT_MAX_OPEN_FILES",
    "DEFAULT_MEMORY_CAP",
    "DeviceKeys",
    "DeviceStart",
    "FLUSH_SEGMENTS_MAX",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MANIFEST",
    "POOL_BYTES_PER_COPY",
    "PartitionManifest",
    "PartitionReport",
    "ProgressCallback",
    "as_specs",
    "assign_blocks",
    "assign_blocks_cols",
    "assign_blocks_exact",
    "block_filename",
    "clean_stale_partials",
    "columns",
    "fast_box",
    "check_replaceable",
    "foreign_content",
    "fsync_files",
    "input_chunks",
    "input_size",
    "keyed_chunks",
    "log",
    "make_bin_kernel",
    "open_partition",
    "partial_prefix",
    "partition",
    "remove_partition_dir",
    "replace_dir",
    "scan_bounds",
]
