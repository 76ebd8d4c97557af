"""The one durable-write helper: whole files or none, unique temporaries, one fsync policy."""

from __future__ import annotations

import errno
import os
import socket
import threading
from pathlib import Path

import pytest

from avrcl.io import durable
from avrcl.io.durable import TEMPORARY_RE, fsync_dir, replacing, temporary_name, write_atomic


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_temporary_names_are_unique_hidden_and_say_who_left_them() -> None:
    names = {temporary_name("manifest.json") for _ in range(1000)}
    assert len(names) == 1000
    m = TEMPORARY_RE.fullmatch(next(iter(names)))
    assert m is not None and m["final"] == "manifest.json" and m["suffix"] is None
    assert (m["host"], int(m["pid"])) == (socket.gethostname(), os.getpid())
    m = TEMPORARY_RE.fullmatch(temporary_name("x.exr", ".exr"))
    assert m is not None and m["final"] == "x.exr" and m["suffix"] == ".exr"


def test_write_atomic_replaces_and_leaves_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "f.bin"
    write_atomic(p, b"old")
    write_atomic(p, memoryview(b"new content"), durable=False)
    assert p.read_bytes() == b"new content" and _hidden(tmp_path) == []


def test_write_atomic_relative_to_a_folder_descriptor_never_follows_a_link(tmp_path: Path) -> None:
    (tmp_path / "outside").write_bytes(b"keep")
    (tmp_path / "d").mkdir()
    fd = os.open(tmp_path / "d", os.O_RDONLY | os.O_DIRECTORY)
    try:
        write_atomic("f", b"x" * 100_000, dir_fd=fd, mode=0o600)
        os.symlink(tmp_path / "outside", tmp_path / "d" / "link")
        write_atomic("link", b"y", dir_fd=fd)  # replaces the link itself
    finally:
        os.close(fd)
    assert (tmp_path / "d" / "f").read_bytes() == b"x" * 100_000
    assert (tmp_path / "d" / "f").stat().st_mode & 0o777 == 0o600 & ~_umask()
    assert not (tmp_path / "d" / "link").is_symlink() and (tmp_path / "outside").read_bytes() == b"keep"


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


@pytest.mark.parametrize("where", ["write", "fsync", "replace"])
def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                     where: str) -> None:
    p = tmp_path / "f"
    p.write_bytes(b"old")

    def fail(*args: object, **kwargs: object) -> None:
        raise OSError(errno.EIO, "injected")

    monkeypatch.setattr(durable.os, where, fail)
    with pytest.raises(OSError, match="injected"):
        write_atomic(p, b"new")
    monkeypatch.undo()
    assert p.read_bytes() == b"old" and _hidden(tmp_path) == []


@pytest.mark.parametrize(("code", "raised"), [(errno.EINVAL, False), (errno.ENOTSUP, False),
                                              (errno.EIO, True), (errno.ENOSPC, True)])
def test_fsync_dir_tolerates_only_file_systems_that_cannot_sync_folders(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, code: int, raised: bool) -> None:
    def fsync(fd: int) -> None:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(durable.os, "fsync", fsync)
    if raised:
        with pytest.raises(OSError) as info:
            fsync_dir(tmp_path)
        assert info.value.errno == code
    else:
        fsync_dir(tmp_path)
    fd = os.open(tmp_path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        if not raised:
            fsync_dir(fd)
        os.fstat(fd)  # a descriptor passed in stays open
    finally:
        os.close(fd)


def test_replacing_renames_on_success_and_cleans_up_on_error(tmp_path: Path) -> None:
    p = tmp_path / "img.exr"
    with replacing(p, suffix=".exr") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".exr") and tmp.exists()
        tmp.write_bytes(b"one")
    assert p.read_bytes() == b"one" and _hidden(tmp_path) == []
    with pytest.raises(RuntimeError), replacing(p, durable=False) as tmp:
        tmp.write_bytes(b"two")
        raise RuntimeError("writer failed")
    assert p.read_bytes() == b"one" and _hidden(tmp_path) == []


def test_threads_writing_one_file_never_share_a_temporary(tmp_path: Path) -> None:
    p = tmp_path / "shared"
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            for _ in range(50):
                write_atomic(p, bytes([i]) * 4096, durable=False)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    data = p.read_bytes()
    assert len(data) == 4096 and len(set(data)) == 1 and _hidden(tmp_path) == []
