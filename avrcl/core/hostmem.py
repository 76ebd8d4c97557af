"""Host arrays that OpenCL CPU devices use in place and that fault in cheaply.

Two facts of CPU OpenCL devices on Linux shape these: PoCL uses a host buffer in
place (``CL_MEM_USE_HOST_PTR``) only when it is aligned to its liking, and copies it
otherwise (PoCL 3.0 crashed outright on a 16 MiB buffer at numpy's usual 16-byte
offset); and the first write to each 4 KiB page of fresh memory takes a page fault,
where one fault maps a whole 2 MiB transparent huge page, so fresh buffers of many
MiB fault in far faster from huge pages (docs/performance.md, "Design measurements").
"""

from __future__ import annotations

import mmap
from typing import Any

import numpy as np

#: Arrays at least this big come from huge pages in :func:`huge_empty` (bytes).
HUGE_MIN_BYTES = 4 << 20
HUGE = 2 << 20  # x86-64 and arm64 transparent huge page size
PAGE = 4096


def aligned_empty(n: int, dtype: Any, align: int = PAGE) -> np.ndarray:
    """``np.empty(n, dtype)`` starting on an ``align``-byte boundary."""
    dt = np.dtype(dtype)
    raw = np.empty(n * dt.itemsize + align, dtype=np.uint8)
    start = -raw.ctypes.data % align
    return raw[start : start + n * dt.itemsize].view(dt)


def huge_empty(n: int, dtype: Any) -> np.ndarray:
    """An array (n,) of fresh anonymous memory, 2 MiB aligned, that the kernel may back
    with transparent huge pages (zero-filled: anonymous memory is).

    THP is usually in "madvise" mode, hence the advice. Small arrays and systems
    without ``madvise`` get :func:`aligned_empty`, zeroed. The mapping is unmapped when
    the array is freed.
    """
    dt = np.dtype(dtype)
    nbytes = n * dt.itemsize
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if nbytes < HUGE_MIN_BYTES or advice is None:
        a = aligned_empty(n, dt)
        a.fill(0)
        return a
    m = mmap.mmap(-1, nbytes + HUGE, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    raw = np.frombuffer(m, dtype=np.uint8)
    start = -raw.ctypes.data % HUGE
    try:
        m.madvise(advice)
    except OSError:  # THP disabled ("never") or not supported: 4 KiB pages then
        pass
    return raw[start : start + nbytes].view(dt)
