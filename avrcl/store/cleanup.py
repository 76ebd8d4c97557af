"""What avrcl wrote in a store directory: telling foreign content apart, removing a store, naming temporaries."""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

from ..core.errors import StoreError
from ..io.durable import TEMPORARY_RE
from .format import LOCK, MANIFEST
from .manifest import read_manifest

# ------------------------------------------------------------------ what avrcl wrote

_BLOCK_NAME_RE = re.compile(r"b\d+_\d+_\d+\.npz")


def _own_files(root: Path) -> tuple[list[Path], list[Path], str | None]:
    """(files, folders) of a store that avrcl wrote, deepest folders first, and None; or
    what in it avrcl did not write (then the lists are incomplete)."""
    files: list[Path] = []
    folders: list[Path] = []
    for folder, dirs, names in os.walk(root, topdown=True, followlinks=False):
        rel = Path(folder).relative_to(root).parts
        for d in dirs:
            ok = len(rel) < 2 and re.fullmatch(r"L\d+" if not rel else r"T\d+", d)
            if not ok or os.path.islink(os.path.join(folder, d)):
                return files, folders, f"{Path(folder, d).relative_to(root)} is not a folder avrcl wrote"
        for n in names:
            m = store_temporary(n)
            ours = (n in (MANIFEST, LOCK) or (m is not None and m["final"] == MANIFEST)) if not rel else \
                len(rel) == 2 and (_BLOCK_NAME_RE.fullmatch(n) or (m is not None and _BLOCK_NAME_RE.fullmatch(m["final"])))
            if not ours or os.path.islink(os.path.join(folder, n)):
                return files, folders, f"{Path(folder, n).relative_to(root)} is not a file avrcl wrote"
            files.append(Path(folder, n))
        folders.append(Path(folder))
    return files, folders[::-1], None


def foreign_store_content(root: str | os.PathLike[str]) -> str | None:
    """None if ``root`` is an avrcl store holding only what avrcl writes there (the
    manifest of this format, its lock, L*/T*/b*.npz and their temporaries), else why not."""
    r = Path(root)
    if r.is_symlink() or not r.is_dir():
        return "it is not a folder"
    try:
        read_manifest(r)
    except StoreError as exc:
        return str(exc)
    return _own_files(r)[2]


def remove_store(root: str | os.PathLike[str]) -> None:
    """Delete a store avrcl wrote, known file by known file; refuses (StoreError, naming
    what is foreign) before deleting anything when it holds anything else."""
    r = Path(root)
    why = foreign_store_content(r)
    if why is not None:
        raise StoreError(f"{r}: refusing to delete it: {why}")
    files, folders, _ = _own_files(r)
    for f in files:
        with contextlib.suppress(FileNotFoundError):
            f.unlink()
    for d in folders:
        d.rmdir()


def store_temporary(name: str) -> re.Match[str] | None:
    """``name`` parsed as a temporary of a store file (those carry no suffix), or None."""
    m = TEMPORARY_RE.fullmatch(name)
    return m if m is not None and m["suffix"] is None else None
