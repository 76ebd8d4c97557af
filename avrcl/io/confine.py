"""Touching folders that may not be ours: files opened below a folder without
following symlinks, and whether the process that left something behind still lives.

A store's or partition's files are opened through directory descriptors that never
follow a link (:func:`open_beneath`, :func:`dir_beneath`), so a folder swapped for a
link in the middle of a job sends nothing outside; what a dead process left (a
temporary, a ``.partial-*`` folder) is garbage only once :func:`pid_alive` says so.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from ..core.errors import StoreError


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` may still run on this host, so that what it left behind
    (a temporary, a ``.partial-*`` folder) is not yet garbage. Unsure counts as alive:
    another user's process (EPERM), or an id too large for the system (a name avrcl did
    not make, left alone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True



def _parts(rel: str) -> list[str]:
    """The components of a relative POSIX path; refuses absolute paths, ``..``, ``.`` and empties."""
    if not rel or rel.startswith("/") or "\\" in rel or "\0" in rel:
        raise StoreError(f"{rel!r}: not a plain relative path")
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise StoreError(f"{rel!r}: not a plain relative path")
    return parts


_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


@contextlib.contextmanager
def dir_beneath(root: str | os.PathLike[str], rel_dir: str | Sequence[str] = (), *,
                create: bool = False) -> Iterator[int]:
    """A descriptor of the folder ``root/rel_dir``, reached without following a symlink
    below ``root`` (``create``: make missing folders). A link or a file on the way raises
    StoreError naming the path: a folder swapped for a link mid-job stops the job there."""
    parts = _parts(rel_dir) if isinstance(rel_dir, str) else list(rel_dir)
    fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
    try:
        walked = Path(root)
        for part in parts:
            walked = walked / part
            if create:
                with contextlib.suppress(FileExistsError):
                    os.mkdir(part, 0o777, dir_fd=fd)
            try:
                nfd = os.open(part, _DIR_FLAGS, dir_fd=fd)
            except OSError as exc:
                if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise StoreError(f"{walked}: is a symbolic link or not a folder; avrcl writes and "
                                     "reads only real folders inside the store") from None
                raise
            os.close(fd)
            fd = nfd
        yield fd
    finally:
        os.close(fd)


def open_beneath(root: str | os.PathLike[str], rel: str, flags: int = os.O_RDONLY, mode: int = 0o644) -> int:
    """A descriptor of the file ``root/rel`` (a plain relative path), no symlink followed
    below ``root``, the file itself included (O_NOFOLLOW)."""
    parts = _parts(rel)
    with dir_beneath(root, parts[:-1]) as d:
        try:
            return os.open(parts[-1], flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), mode, dir_fd=d)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise StoreError(f"{Path(root) / rel}: is a symbolic link; avrcl reads only real files "
                                 "inside the store") from None
            raise
