"""The partition folder: fsync of its files, the atomic replace, telling avrcl's folders apart, removing leftovers."""

from __future__ import annotations

import json
import os
import re
import socket
from pathlib import Path

from ..core.errors import StoreError
from ..io.confine import pid_alive
from ..io.durable import TEMPORARY_RE, fsync_dir
from .settings import BLOCK_DIR, FORMAT_NAME, MANIFEST, log


def replace_dir(tmp: Path, out: Path, fsync: bool) -> None:
    """Move the finished directory to ``out``; an existing ``out`` (empty, or a
    partition avrcl wrote: checked again here, just before) is replaced."""
    old = None
    if out.exists() or out.is_symlink():
        if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
            out.rmdir()
        else:
            why = foreign_content(out)
            if why is not None:
                raise StoreError(f"{out}: refusing to replace it: {why}")
            old = out.with_name(f"{partial_prefix(out, 'old')}{os.urandom(4).hex()}")
            os.replace(out, old)
    os.replace(tmp, out)
    if fsync:
        fsync_dir(out.parent)
    if old is not None:
        remove_partition_dir(old)


# ---------------------------------------------------------------- what avrcl wrote

_BLOCK_RE = re.compile(r"b_\d+_\d+_\d+\.seg")


def partial_prefix(out: Path, kind: str = "partial") -> str:
    """The name prefix of this process's temporary folders beside ``out`` (``kind``: partial or old)."""
    # Host and pid in the name: a later run removes the leftovers of a dead writer only.
    return f".{out.name}.{kind}-{socket.gethostname()}-{os.getpid()}-"


def _is_manifest_file(name: str) -> bool:
    """The manifest, or a temporary of it (:func:`avrcl.io.durable.temporary_name`; an
    older avrcl wrote it as ``manifest.json.tmp``)."""
    if name in (MANIFEST, MANIFEST + ".tmp"):
        return True
    m = TEMPORARY_RE.fullmatch(name)
    return m is not None and m["final"] == MANIFEST and m["suffix"] is None


def check_replaceable(out: Path) -> None:
    """Refuse ``out`` unless it is absent, an empty folder or a partition avrcl wrote
    (what a partition with ``overwrite`` replaces), naming why: before any work, and
    again where it is replaced."""
    if out.is_symlink() or (out.exists() and not (out.is_dir() and not any(out.iterdir()))):
        why = foreign_content(out)
        if why is not None:
            raise StoreError(f"{out}: refusing to replace it: {why}. avrcl replaces only an empty "
                             "folder or a partition it wrote; choose another working folder (workdir)")


def foreign_content(path: Path) -> str | None:
    """None if ``path`` is a partition avrcl wrote (its manifest, of this format, and
    block files, nothing else; no links), else what makes it someone else's."""
    if path.is_symlink():
        return "it is a symbolic link"
    if not path.is_dir():
        return "it is not a folder"
    try:
        with open(path / MANIFEST, "rb") as f:
            fmt = json.loads(f.read(1 << 26)).get("format")
    except (OSError, ValueError, AttributeError):
        fmt = None
    if fmt != FORMAT_NAME:
        return f"it holds files avrcl did not write (no {MANIFEST} of format {FORMAT_NAME!r})"
    with os.scandir(path) as entries:
        for entry in entries:
            if _is_manifest_file(entry.name) and entry.is_file(follow_symlinks=False):
                continue
            if entry.name == BLOCK_DIR and entry.is_dir(follow_symlinks=False):
                with os.scandir(entry.path) as blocks:
                    for b in blocks:
                        if not (_BLOCK_RE.fullmatch(b.name) and b.is_file(follow_symlinks=False)):
                            return f"{BLOCK_DIR}/{b.name} is not a block file avrcl wrote"
                continue
            return f"{entry.name} is not a file avrcl wrote"
    return None


def remove_partition_dir(path: Path) -> bool:
    """Delete a partition folder avrcl wrote, file by known file (never a tree walk of
    whatever is there): a file someone added survives, and so does its folder (logged)."""
    blocks = path / BLOCK_DIR
    try:
        if blocks.is_dir() and not blocks.is_symlink():
            with os.scandir(blocks) as it:
                names = [b.path for b in it if _BLOCK_RE.fullmatch(b.name) and b.is_file(follow_symlinks=False)]
            for b in names:
                os.unlink(b)
            blocks.rmdir()
        with os.scandir(path) as it:
            names = [e.path for e in it if _is_manifest_file(e.name) and e.is_file(follow_symlinks=False)]
        for name in names:
            os.unlink(name)
        path.rmdir()
    except OSError as exc:
        log.warning("partition folder %s was not removed (%s): it holds files avrcl did not write",
                    path, exc.strerror or exc)
        return False
    return True


def clean_stale_partials(out: Path) -> list[Path]:
    """Remove the ``.<out>.partial-*`` and ``.<out>.old-*`` folders beside ``out`` that a
    killed run of this host left (their writer's pid is gone); returns them."""
    host = socket.gethostname()
    pat = re.compile(rf"\.{re.escape(out.name)}\.(partial|old)-{re.escape(host)}-(\d+)-\w+")
    removed = []
    try:
        with os.scandir(out.parent) as it:
            entries = list(it)
    except OSError:
        return removed
    for e in entries:
        m = pat.fullmatch(e.name)
        if m is None or not e.is_dir(follow_symlinks=False) or pid_alive(int(m[2])):
            continue
        if remove_partition_dir(Path(e.path)):
            removed.append(Path(e.path))
    return removed
