"""Checksums of partition files: tagged strings ``"kind:hex"`` so old kinds stay readable.

Inputs are identified by xxh3-128 (a partition is reused only for the very same input
bytes) and block files carry xxh3-64 (an integrity check). xxh3 because it hashes
many times faster than blake2b or zlib's CRC-32, and the partition is CPU-bound: every
byte read and every byte written is hashed on the pass's own cores, so the hash rate
shows in its wall time (docs/performance.md, "Design measurements"). Neither is
cryptographic; the partition is a cache the user's own job writes, not a trust
boundary (docs/partition.md).

Recorded values written by earlier versions stay valid: ``"crc32:xxxxxxxx"`` and a
bare blake2b hex digest.
"""

from __future__ import annotations

import hashlib
import zlib
from collections.abc import Iterator
from concurrent.futures import Executor, Future
from typing import Protocol

import xxhash

BLOCK_KIND = "xxh3"
INPUT_KIND = "xxh3_128"
_BUFSIZE = 1 << 20


class Hasher(Protocol):
    def update(self, data: bytes | memoryview, /) -> None: ...
    def hexdigest(self) -> str: ...


class _Crc32:
    """zlib's CRC-32 behind the hasher interface (partitions written before xxh3)."""

    def __init__(self) -> None:
        self.crc = 0

    def update(self, data: bytes | memoryview, /) -> None:
        self.crc = zlib.crc32(data, self.crc)

    def hexdigest(self) -> str:
        return f"{self.crc:08x}"


def new(kind: str) -> Hasher:
    """A streaming hasher of ``kind`` ("xxh3", "xxh3_128", "crc32" or "blake2b")."""
    if kind == "xxh3":
        return xxhash.xxh3_64()
    if kind == "xxh3_128":
        return xxhash.xxh3_128()
    if kind == "crc32":
        return _Crc32()
    if kind == "blake2b":
        return hashlib.blake2b()
    raise ValueError(f"unknown checksum kind {kind!r}")


def tag(kind: str, h: Hasher) -> str:
    """The recorded form: ``"kind:hex"`` (blake2b bare, as earlier versions wrote it)."""
    return h.hexdigest() if kind == "blake2b" else f"{kind}:{h.hexdigest()}"


def kind_of(recorded: str) -> str:
    """The kind of a recorded value; a bare hex digest is blake2b (older partitions)."""
    kind, sep, _ = recorded.partition(":")
    return kind if sep else "blake2b"


def file_chunks(path: str, bufsize: int = _BUFSIZE, offset: int = 0) -> Iterator[memoryview]:
    """A file's bytes from ``offset`` in one reused buffer of ``bufsize`` (bounded
    memory, no copies)."""
    buf = memoryview(bytearray(bufsize))
    with open(path, "rb", buffering=0) as f:
        f.seek(offset)
        while k := f.readinto(buf):
            yield buf[:k]


def file_checksum(path: str, kind: str) -> tuple[str, int]:
    """Recorded form of ``path``'s checksum of ``kind`` and its size in bytes (streamed)."""
    h = new(kind)
    n = 0
    for part in file_chunks(path):
        h.update(part)  # xxhash and hashlib release the GIL on large buffers
        n += len(part)
    return tag(kind, h), n


class StreamedChecksum:
    """A file's checksum from the bytes its reader reads anyway, hashed on a thread.

    The reader hands over each buffer it reads, in file order from the first byte, with
    :meth:`feed`, and calls :meth:`wait` before it reuses one. :meth:`result` hashes
    whatever the reader left unread (it stopped early, or skipped the data) and returns
    what :func:`file_checksum` would. This spares the partition a second read of its
    input, CPU time the pass would otherwise take from its own binning and writing
    (docs/performance.md, "Design measurements").
    """

    def __init__(self, path: str, kind: str, pool: Executor) -> None:
        self.path, self.kind = path, kind
        self._pool = pool
        self._h = new(kind)
        self._pending: Future[None] | None = None
        self.offset = 0  # bytes fed so far
        self._done: tuple[str, int] | None = None

    def feed(self, buf: bytes | memoryview) -> None:
        """Hash ``buf``, the file's bytes at :attr:`offset`; it must stay unchanged
        until the next :meth:`feed` or :meth:`wait`."""
        if self._done is not None:
            raise RuntimeError(f"{self.path}: checksum fed after its result")
        self.wait()
        self._pending = self._pool.submit(self._h.update, buf)
        self.offset += len(buf)

    def wait(self) -> None:
        """Until the last buffer fed is hashed (its error, if any, is raised here)."""
        if self._pending is not None:
            p, self._pending = self._pending, None
            p.result()

    def result(self) -> tuple[str, int]:
        """The recorded checksum and size of the whole file (the rest read here)."""
        if self._done is None:
            self.wait()
            n = self.offset
            for part in file_chunks(self.path, offset=n):
                self._h.update(part)
                n += len(part)
            self._done = (tag(self.kind, self._h), n)
        return self._done


def matches(path: str, recorded: str) -> bool:
    """Whether ``path`` has the checksum ``recorded`` (of whatever kind it names)."""
    try:
        kind = kind_of(recorded)
        return file_checksum(path, kind)[0] == recorded
    except ValueError:  # an unknown kind: cannot be vouched for
        return False
