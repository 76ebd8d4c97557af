"""Durable file writes beneath a store root: atomic replace, fsync of files and their folders, file digests."""

from __future__ import annotations

import errno
import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

from ..core.errors import StoreError
from ..io.confine import dir_beneath, open_beneath
from ..io.durable import fsync_dir, write_atomic

# --------------------------------------------------------------------------------
# Durable file writes


def sync_files(root: Path, rels: Sequence[str]) -> None:
    """fsync files under ``root`` and then their directories (each once)."""
    try:
        for rel in rels:
            fd = open_beneath(root, rel)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        for d in sorted({rel.rpartition("/")[0] for rel in rels}):
            with dir_beneath(root, d.split("/") if d else ()) as dfd:
                fsync_dir(dfd)
    except OSError as exc:
        raise StoreError(f"{root}: syncing block files before the commit failed ({exc.strerror or exc})") from exc


def atomic_write(root: Path, rel: str, data: bytes | bytearray | memoryview, durable: bool = True) -> None:
    """Write ``data`` to ``root/rel`` with :func:`avrcl.io.durable.write_atomic`.

    The folders below ``root`` are made as needed and opened without following
    symlinks (:func:`avrcl.io.confine.dir_beneath`), and the file is made and renamed
    relative to its folder's descriptor: a folder swapped for a link mid-job makes
    the write fail instead of landing outside the store.

    ``durable=False`` skips the fsyncs (of the file and of its directory): the rename
    is still atomic for readers, but after a power loss the file may be short, so
    whoever relies on it must sync it first (:meth:`StoreWriter.commit` does).
    """
    final = root / rel
    folder, _, name = rel.rpartition("/")
    try:
        with dir_beneath(root, folder.split("/") if folder else (), create=True) as dfd:
            write_atomic(name, data, durable=durable, dir_fd=dfd, mode=0o644)
    except BaseException as exc:
        if isinstance(exc, OSError):
            full = exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
            what = "ran out of space (disk full, quota or file size limit)" if full else "failed"
            raise StoreError(
                f"writing {final} {what} ({exc.strerror or exc}); the store is unchanged, fix that and rerun"
            ) from exc
        raise


def sha256_fd(fd: int) -> str:
    """The SHA-256 hex digest of an open file's whole content (read through a duplicate of ``fd``)."""
    with os.fdopen(os.dup(fd), "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
