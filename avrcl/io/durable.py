"""Durable file writes: a file appears under its name whole, or not at all.

Every file avrcl writes in place of another (the partition's and the store's
manifests, block files, images, kept program binaries, device verdicts, generated
scenes) goes through :func:`write_atomic` (bytes in memory) or :func:`replacing` (a
writer that needs a path): the data go to a temporary name in the same folder (a
rename never crosses file systems), are flushed and, when ``durable``, fsynced;
``os.replace`` puts the file under its name, and the folder is fsynced
(:func:`fsync_dir`) so that the rename survives a power loss too. A failure at any
step removes the temporary.

Temporary names (:func:`temporary_name`): ``.<name>.tmp-<host>-<pid>-<8 hex>``,
matched by :data:`TEMPORARY_RE`. Hidden (a leading dot keeps them out of block
globs), unique per call (a random token, made with ``O_EXCL``: two threads or
processes never share one, unlike a fixed ``.tmp`` name), and saying who left them:
a later run removes only leftovers whose writer is gone (host and pid,
:func:`avrcl.io.confine.pid_alive`; :meth:`avrcl.store.StoreWriter.clean_temporaries`,
:func:`avrcl.partition.remove_partition_dir`).
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path

#: ``.<final>.tmp-<host>-<pid>-<token>[<suffix>]``, as :func:`temporary_name` makes them.
TEMPORARY_RE = re.compile(r"\.(?P<final>.+)\.tmp-(?P<host>.+)-(?P<pid>\d+)-(?P<token>[0-9a-f]{8})(?P<suffix>\.\w+)?")

# fsync(2) of a folder makes the creations and renames in it durable. File systems
# that cannot do that say so with EINVAL (some FUSE and network mounts) or ENOTSUP:
# there a rename is as durable as that file system makes anything, and refusing to
# write would only make avrcl unusable on it, so these are tolerated. Any other error
# (EIO, ENOSPC, EDQUOT, EROFS, ...) means the folder's update may not be on disk and
# is raised: Linux reports a writeback error to one fsync only, so swallowing it
# would lose it for good while the caller goes on to report success.
_CANNOT_SYNC_FOLDERS = frozenset({errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP})
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0)
_NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
_TRIES = 8  # fresh tokens before giving up on a taken temporary name (2**-32 each)


def temporary_name(name: str, suffix: str = "") -> str:
    """A fresh temporary file name for the final file name ``name`` (no folder): see
    the module's doc. ``suffix`` ends it (``".exr"``, for writers that go by it)."""
    return f".{name}.tmp-{socket.gethostname()}-{os.getpid()}-{os.urandom(4).hex()}{suffix}"


def fsync_dir(folder: str | os.PathLike[str] | int) -> None:
    """fsync a folder (a path, or an open descriptor, which stays open), making the
    renames and creations in it durable. Raises OSError, except where the file system
    cannot fsync a folder (EINVAL, ENOTSUP; see the comment above)."""
    fd = folder if isinstance(folder, int) else os.open(folder, _DIR_FLAGS)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in _CANNOT_SYNC_FOLDERS:
            raise
    finally:
        if not isinstance(folder, int):
            os.close(fd)


def _create_temporary(dir_fd: int, name: str, suffix: str, mode: int) -> tuple[str, int]:
    """A new temporary for ``name`` in the folder ``dir_fd``: (its name, a write descriptor)."""
    for _ in range(_TRIES - 1):
        tmp = temporary_name(name, suffix)
        with contextlib.suppress(FileExistsError):
            return tmp, os.open(tmp, _NEW_FILE, mode, dir_fd=dir_fd)
    tmp = temporary_name(name, suffix)
    return tmp, os.open(tmp, _NEW_FILE, mode, dir_fd=dir_fd)


@contextlib.contextmanager
def _put_in_place(dir_fd: int, tmp: str, name: str, durable: bool) -> Iterator[None]:
    """Around the temporary's writing: renamed to ``name`` when the block ends (and the
    folder fsynced when ``durable``), removed when anything fails."""
    try:
        yield
        os.replace(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp, dir_fd=dir_fd)
        raise
    if durable:
        fsync_dir(dir_fd)


@contextlib.contextmanager
def _folder(path: str | os.PathLike[str]) -> Iterator[int]:
    fd = os.open(Path(path).parent, _DIR_FLAGS)
    try:
        yield fd
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike[str], data: bytes | bytearray | memoryview, *, durable: bool = True,
                 dir_fd: int | None = None, mode: int = 0o666) -> None:
    """Write ``data`` to ``path``: afterwards it holds its old content (or nothing) or
    all of ``data``, whatever happens to this process.

    ``dir_fd``: ``path`` is then a plain file name in the folder that descriptor
    opens, and the temporary is made (``O_EXCL``, ``O_NOFOLLOW``) and renamed
    relative to it: nothing is reached through a symlink, wherever the folder's path
    now leads (the store writes so, see :func:`avrcl.io.confine.dir_beneath`). Otherwise
    ``path``'s folder must exist. ``durable``: fsync the file before the rename and
    the folder after it; without, the rename is still atomic for readers, but after a
    power loss the file may be short. ``mode``: the new file's permissions (less the
    umask). Raises OSError; a failed write removes its temporary.
    """
    if dir_fd is None:
        with _folder(path) as fd:
            write_atomic(Path(path).name, data, durable=durable, dir_fd=fd, mode=mode)
        return
    name = os.fspath(path)
    tmp, fd = _create_temporary(dir_fd, name, "", mode)
    with _put_in_place(dir_fd, tmp, name, durable):
        try:
            view = memoryview(data).cast("B")
            while view:
                view = view[os.write(fd, view):]
            if durable:
                os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def replacing(path: str | os.PathLike[str], *, durable: bool = True, suffix: str = "") -> Iterator[Path]:
    """The path of a new, empty temporary file beside ``path``, for a writer that opens
    its file by name (OpenEXR, a streamed ``.npy``): when the ``with`` block ends
    without error the temporary (fsynced when ``durable``) replaces ``path``, as in
    :func:`write_atomic`; when it raises, the temporary is removed. ``suffix`` ends
    the temporary's name. ``path``'s folder must exist.
    """
    final = Path(path)
    with _folder(final) as dir_fd:
        tmp, fd = _create_temporary(dir_fd, final.name, suffix, 0o666)
        os.close(fd)
        with _put_in_place(dir_fd, tmp, final.name, durable):
            yield final.with_name(tmp)
            if durable:
                fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), dir_fd=dir_fd)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)


def boot_id() -> str | None:
    """This boot of this machine (Linux's random ``boot_id``), or None where there is none.

    Files written without fsync survive a crash of the writing process (the page cache
    keeps them) but not of the machine: a file recorded under one boot and read under
    the same one is whole; under another it may be short or zeroed, and is checked."""
    try:
        with open("/proc/sys/kernel/random/boot_id", encoding="ascii") as f:
            return f.read().strip() or None
    except OSError:
        return None
