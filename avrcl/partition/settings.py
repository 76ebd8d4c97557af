"""Partition format names, defaults and the sizing constants that the memory cap is divided by."""

from __future__ import annotations

import logging
from collections.abc import Callable

from ..core.segments import SEGMENT_DTYPE

MANIFEST = "manifest.json"
BLOCK_DIR = "blocks"
FORMAT_NAME = "avrcl-partition"
FORMAT_VERSION = 1
DEFAULT_MEMORY_CAP = 1 << 30
DEFAULT_MAX_OPEN_FILES = 256  # as a job file's resources.max_open_files

# Working bytes per input segment of a chunk while it is binned (raw record, float64
# block coordinates of both ends, integer indices, copy lists, the validated copy);
# measured peak on scattered data is about 300, so 512 leaves room.
CHUNK_BYTES_PER_SEGMENT = 512
# Budget per buffered copy (bytes) when sizing the block buffers from the cap: a
# copy is its 32-byte record plus a share of its run's bookkeeping (counted as
# BlockWriter._RUN_OVERHEAD copies per run); generous, so the cap holds with room.
POOL_BYTES_PER_COPY = 2 * (SEGMENT_DTYPE.itemsize + 8) + 8 + 8 + 8
# Segments per chunk at most, whatever the cap (16 MiB of records): each launch of the
# OpenCL block test has a fixed cost however small, and sorting runs needs no cache-sized
# chunks (numpy binning gains nothing from smaller ones: docs/performance.md, "Design
# measurements"). One size for both binnings,
# so that they also raise the same first error (a reader's check of a whole chunk, a
# non-native type out of range say, against a bad record before it in that chunk).
CHUNK_SEGMENTS_MAX = 1 << 19
BINNING_MODES = ("auto", "device", "host")
# "auto" starts the OpenCL block test only for inputs of at least this many bytes: its
# start (importing pyopencl, the context, the program) takes longer than numpy takes
# to bin 32 MiB (docs/performance.md, "Design measurements").
AUTO_DEVICE_MIN_BYTES = 32 << 20
# Default copies a block gathers before an append (256 KiB): larger appends are no
# faster, and the buffers they need are memory touched for nothing.
FLUSH_SEGMENTS_MAX = 1 << 13

log = logging.getLogger("avrcl.partition")  # one logger for the package, as before the split

ProgressCallback = Callable[[str, int, "int | None"], None]


# --------------------------------------------------------------------------- binning
