"""The partition's manifest: per-block records, the pass's report, and :func:`open_partition`."""

from __future__ import annotations

import json
import os
import threading
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import SceneError, StoreError
from ..core.grid import BlockKey, Grid
from ..core.hostmem import huge_empty
from ..core.segments import SEGMENT_DTYPE
from ..io import checksums
from ..io.durable import boot_id
from .settings import BLOCK_DIR, FORMAT_NAME, FORMAT_VERSION, MANIFEST, log


@dataclass(frozen=True)
class BlockInfo:
    """One block file: its key (block index triple), counts and integrity data."""

    key: BlockKey
    file: str  # relative to the partition directory
    segments: int  # records in the file
    counts_by_type: dict[int, int]
    nbytes: int
    checksum: str  # "xxh3:" + 16 hex digits (see avrcl.io.checksums for older kinds)

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": list(self.key),
            "file": self.file,
            "segments": self.segments,
            "counts_by_type": {str(k): v for k, v in sorted(self.counts_by_type.items())},
            "bytes": self.nbytes,
            "checksum": self.checksum,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BlockInfo:
        key = tuple(int(x) for x in d["key"])
        if len(key) != 3 or str(d["file"]) != block_filename(key):  # type: ignore[arg-type]
            # The manifest cannot point a reader outside the partition.
            raise ValueError(f"block {list(key)}: file {str(d['file'])[:200]!r} is not its own "
                             f"{BLOCK_DIR}/b_X_Y_Z.seg")
        return cls(
            key,  # type: ignore[arg-type]
            str(d["file"]),
            int(d["segments"]),
            {int(k): int(v) for k, v in d["counts_by_type"].items()},
            int(d["bytes"]),
            str(d["checksum"] if "checksum" in d else d["blake2b"]),  # "blake2b": older partitions
        )


@dataclass
class PartitionReport:
    """What the pass did. ``segments_read``: segments the readers decoded (valid or
    not); ``segments_written``: those that passed validation (each once);
    ``copies_written``: records written over all blocks (>= segments_written, a
    segment crossing k blocks counts k times). ``skipped``: per reason (see
    ``avrcl.io.inputs.REASONS``), in segments, except ``truncated_lines`` (lines).
    ``segments_read == segments_written + skipped`` of the record-level reasons.
    """

    segments_read: int = 0
    segments_written: int = 0
    copies_written: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    per_input: list[dict[str, Any]] = field(default_factory=list)
    flushes: int = 0  # appends to block files
    file_opens: int = 0  # opens of block files (LRU misses)
    seconds: float = 0.0
    bounds_pass: bool = False
    # segments whose radius is at least the voxel edge h: AVR assumes r < h (paper Sec. 4.1);
    # their opacity per voxel saturates (docs/model.md), so the pipeline warns about them
    thick_segments: int = 0
    binning: str = "host"  # where the block test ran: "host" or "device (<the device>)"

    def to_dict(self) -> dict[str, Any]:
        return {
            "binning": self.binning,
            "thick_segments": self.thick_segments,
            "segments_read": self.segments_read,
            "segments_written": self.segments_written,
            "copies_written": self.copies_written,
            "skipped": dict(sorted(self.skipped.items())),
            "per_input": self.per_input,
            "flushes": self.flushes,
            "file_opens": self.file_opens,
            "seconds": self.seconds,
            "bounds_pass": self.bounds_pass,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PartitionReport:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass
class PartitionManifest:
    """A finished partition: its grid, blocks and report, read from ``manifest.json``."""

    root: Path
    grid: Grid
    blocks: list[BlockInfo]
    inputs: list[dict[str, Any]]
    report: PartitionReport
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    #: Whether the block files were fsynced; when not, the boot they were written in.
    blocks_synced: bool = True
    boot_id: str | None = None
    #: Per thread, the buffer :meth:`iter_block` reads into, kept from block to block (a
    #: worker reads its job's manifest once): a new one each block faulted in up to
    #: 32 MiB of fresh memory, most of the voxelize stage's page faults.
    _reads: threading.local = field(default_factory=threading.local, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._by_key = {b.key: b for b in self.blocks}

    def blocks_intact(self) -> bool:
        """Whether every block file still holds what the manifest records, as far as a
        reuse must know: block files fsynced before the manifest, or written without
        fsync in this very boot of this machine (a crashed process leaves its writes in
        the page cache), are; after a reboot (a power loss can leave unsynced files short
        or zeroed under a manifest that was synced) each file's size and checksum decide,
        reading every block once."""
        if self.blocks_synced or (self.boot_id is not None and self.boot_id == boot_id()):
            return True
        for b in self.blocks:
            try:
                self.read_block(b, verify=True)
            except StoreError as exc:
                log.warning("%s: %s", self.root, exc)
                return False
        return True

    @property
    def keys(self) -> list[BlockKey]:
        return [b.key for b in self.blocks]

    def block(self, key: BlockKey | BlockInfo) -> BlockInfo:
        k = key.key if isinstance(key, BlockInfo) else tuple(int(x) for x in key)
        try:
            return self._by_key[k]  # type: ignore[index]
        except KeyError:
            raise StoreError(f"{self.root}: block {k} is not in the manifest") from None

    def read_block(self, key: BlockKey | BlockInfo, verify: bool = False) -> np.ndarray:
        """The block's segments, memory-mapped read-only (``SEGMENT_DTYPE``).

        Refuses blocks not in the manifest and files of the wrong size; with
        ``verify`` also checks the checksum (reads the whole file; any kind
        :mod:`avrcl.io.checksums` reads).
        """
        info = self.block(key)
        path = self.root / info.file
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise StoreError(f"{path}: block file missing: {exc}") from exc
        if size != info.nbytes or size != info.segments * SEGMENT_DTYPE.itemsize:
            raise StoreError(f"{path}: {size} bytes, the manifest says {info.nbytes}")
        if verify:
            if not checksums.matches(str(path), info.checksum):
                raise StoreError(f"{path}: checksum mismatch (corrupt block file)")
        if info.segments == 0:
            return np.zeros(0, dtype=SEGMENT_DTYPE)
        return np.memmap(path, dtype=SEGMENT_DTYPE, mode="r", shape=(info.segments,))

    def iter_block(self, key: BlockKey | BlockInfo, chunk_segments: int) -> Iterator[np.ndarray]:
        """The block's segments in chunks of at most ``chunk_segments``, read into one
        reused buffer (each chunk is valid until the next, or until this thread's next
        call reads its first; one buffer a thread, kept): memory bounded by the
        chunk, where :meth:`read_block`'s mapping makes the whole file resident.
        Refuses what :meth:`read_block` refuses (no checksum: see its ``verify``)."""
        info = self.block(key)
        path = self.root / info.file
        self.read_block(info)  # the manifest and size checks
        if info.segments == 0:
            return
        k = max(1, int(chunk_segments))
        buf = getattr(self._reads, "buf", None)
        if buf is None or len(buf) < min(k, info.segments):
            # a chunk's worth: pages are faulted in only as far as a block reaches
            buf = self._reads.buf = huge_empty(k, SEGMENT_DTYPE)
        raw = memoryview(buf.view(np.uint8))
        done = 0
        with open(path, "rb", buffering=0) as f:
            while done < info.segments:
                n = min(k, info.segments - done)
                want = n * SEGMENT_DTYPE.itemsize
                got = 0
                while got < want:
                    r = f.readinto(raw[got:want])
                    if not r:
                        raise StoreError(f"{path}: block file shrank while being read")
                    got += r
                done += n
                yield buf[:n]

    def counts_by_type(self) -> dict[int, int]:
        """Copies per line type over all blocks."""
        total: Counter[int] = Counter()
        for b in self.blocks:
            total.update(b.counts_by_type)
        return dict(sorted(total.items()))


def open_partition(out_dir: str | os.PathLike[str]) -> PartitionManifest:
    """Read the manifest of a finished partition (raises StoreError when there is none)."""
    root = Path(out_dir)
    mpath = root / MANIFEST
    try:
        d = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise StoreError(f"{root}: no {MANIFEST} (not a finished partition)") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"{mpath}: unreadable manifest: {exc}") from exc
    if d.get("format") != FORMAT_NAME or d.get("version") != FORMAT_VERSION:
        raise StoreError(
            f"{mpath}: format {d.get('format')!r} version {d.get('version')!r}, "
            f"expected {FORMAT_NAME!r} version {FORMAT_VERSION}"
        )
    if d.get("record_size") != SEGMENT_DTYPE.itemsize:
        raise StoreError(f"{mpath}: record size {d.get('record_size')}, expected {SEGMENT_DTYPE.itemsize}")
    try:
        b = d["bounds"]
        return PartitionManifest(
            root,
            Grid.from_dict(d["grid"]),
            [BlockInfo.from_dict(x) for x in d["blocks"]],
            list(d["inputs"]),
            PartitionReport.from_dict(d["report"]),
            (tuple(b[0]), tuple(b[1])),  # type: ignore[arg-type]
            bool(d.get("blocks_synced", True)),  # older partitions always synced their blocks
            None if d.get("boot_id") is None else str(d["boot_id"]),
        )
    except (KeyError, TypeError, ValueError, SceneError) as exc:
        raise StoreError(f"{mpath}: malformed manifest: {exc}") from exc


def block_filename(key: BlockKey) -> str:
    """A block's file, relative to the partition folder: ``blocks/b_BX_BY_BZ.seg``."""
    return f"{BLOCK_DIR}/b_{key[0]:04d}_{key[1]:04d}_{key[2]:04d}.seg"
