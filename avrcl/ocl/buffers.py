"""Named device buffers that host wrappers reuse across calls (fresh memory is slow to touch)."""

from __future__ import annotations


class BufferPool:
    """Device buffers by name, reused across calls and grown (by 1.5x) only when too small."""

    def __init__(self, context: object) -> None:
        self.context = context
        self._buffers: dict[str, tuple[object, int]] = {}

    def get(self, name: str, nbytes: int) -> object:
        """A READ_WRITE buffer of at least ``nbytes`` (16 at least: OpenCL refuses size 0)."""
        import pyopencl as cl

        nbytes = max(int(nbytes), 16)
        buf, cap = self._buffers.get(name, (None, 0))
        if cap < nbytes:
            cap = max(nbytes, int(cap * 1.5))
            buf = cl.Buffer(self.context, cl.mem_flags.READ_WRITE, size=cap)
            self._buffers[name] = (buf, cap)
        return buf
