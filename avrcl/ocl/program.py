"""OpenCL program sources, build options and builds, with compile time and cache reporting.

Sources live in the top-level ``kernels/`` folder, installed as ``avrcl/kernels``.
A program is the concatenation of one or more ``.cl`` files (concatenated rather than
``#include``d so that PoCL's cache key, a hash of the source text, sees every change).

Caching across processes: PoCL keeps compiled programs under ``$POCL_CACHE_DIR`` (set
per node by :func:`avrcl.ocl.device.ensure_pocl_cache_dir`), and pyopencl keeps a
binary cache for ICDs that keep none themselves (``$POCL_CACHE_DIR/pyopencl-cache``,
see :func:`_pyopencl_cache_dir`). On PoCL, each program's binary is also kept, in
``$POCL_CACHE_DIR/pyopencl-binaries``: a program made from its binary skips PoCL's own
cache, which hashes the source and reloads its bitcode at every build and is several
times slower (docs/performance.md, "Design measurements"), and the binning kernel's
build sits on the partition's critical path.
Within a process, each (source, options, device) is built once and reused.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import logging
import os
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import xxhash

from ..core import progress  # progress.BUILD_LISTENERS: who hears builds (the front ends' notices)
from ..core.astlock import parsing
from ..core.errors import KernelBuildError
from ..io.durable import write_atomic
from .device import Runtime

log = logging.getLogger(__name__)

# Program binaries, under $POCL_CACHE_DIR (per node or worker, as PoCL's cache is).
BINARY_CACHE = "pyopencl-binaries"
# pyopencl's own cache, where it keeps one, beside them (see _pyopencl_cache_dir).
PYOPENCL_CACHE = "pyopencl-cache"


def kernel_dir() -> Path:
    """Folder holding the ``.cl`` sources, in an installed wheel or a source tree."""
    try:
        path = Path(str(resources.files("avrcl.kernels")))
        if path.is_dir():
            return path
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parents[2] / "kernels"


def load_source(*names: str) -> str:
    """Concatenate kernel sources by file name (``"sh.cl"``), with line markers."""
    parts = []
    for name in names:
        path = kernel_dir() / name
        if not path.is_file():
            raise KernelBuildError(f"kernel source {name!r} not found in {kernel_dir()}")
        parts.append(f"#line 1 \"{name}\"\n" + path.read_text())
    return "\n".join(parts)


def build_options(defines: dict[str, int | float | str] | None = None, *, fp64: bool = False,
                  extra: tuple[str, ...] = ()) -> list[str]:
    """The one place build options are made: ``-D`` defines, float type, extras.

    Only what changes the generated code belongs here (lighting terms, channel
    count, vector width, float type); everything else is a kernel argument.
    """
    opts = [f"-D{k}={v}" for k, v in sorted((defines or {}).items())]
    opts.append(f"-DAVR_FP64={int(fp64)}")
    opts.extend(extra)
    return opts


@dataclass(frozen=True)
class BuildInfo:
    """How a build went: wall seconds and whether a cache served it."""

    seconds: float
    cache_hit: bool
    how: str  # "in-process", "binary cache", "pocl cache", "pocl compile", "pyopencl cache", "compile"


@dataclass
class Built:
    program: object
    info: BuildInfo


_memo: dict[tuple[str, tuple[str, ...], int], object] = {}

def notify_build(event: str, detail: dict[str, object]) -> None:
    """Tell :data:`avrcl.core.progress.BUILD_LISTENERS` about a build from source (one
    that neither this process's memo nor the binary cache served); also for builds made elsewhere (pyopencl's templates)."""
    for fn in list(progress.BUILD_LISTENERS):
        fn(event, detail)


def _cache_entries(root: str | os.PathLike[str] | None) -> set[tuple[str, int]]:
    """A compiler cache folder as (first-level folder, its mtime): a compile adds a
    folder there (pyopencl's cache) or under one of them, changing that one's mtime
    (PoCL's), so a build that changes nothing was served from the cache. (Only the
    first level: listing every program folder of PoCL's cache costs time that grows
    with the cache, around every build; docs/performance.md, "Design measurements".)"""
    if not root or not os.path.isdir(root):
        return set()
    return {(sub.name, sub.stat().st_mtime_ns) for sub in os.scandir(root)
            if sub.is_dir() and sub.name not in (BINARY_CACHE, PYOPENCL_CACHE)}


def _pyopencl_cache_dir(rt: Runtime) -> Path | None:
    """The folder given to pyopencl's binary cache, or None where pyopencl keeps none.

    pyopencl caches builds itself only for ICDs without a cache of their own
    (:func:`pyopencl.characterize.has_src_build_cache`: not PoCL, not NVIDIA's) and
    unless ``PYOPENCL_NO_CACHE`` is set. Naming its folder (``Program.build``'s
    ``cache_dir``) puts it beside PoCL's, per node or worker, and lets :func:`build`
    see whether a build was served from it (:func:`_cache_entries`).
    """
    from pyopencl.characterize import has_src_build_cache

    root = os.environ.get("POCL_CACHE_DIR")
    if not root or os.environ.get("PYOPENCL_NO_CACHE") or has_src_build_cache(rt.device):
        return None
    return Path(root) / PYOPENCL_CACHE


def _binary_path(rt: Runtime, source: str, options: list[str]) -> Path | None:
    """Where the program's binary is kept: ``$POCL_CACHE_DIR/pyopencl-binaries/<key>``,
    the key a hash of the source, the options and everything that identifies the
    compiler (platform and device names and versions, driver, pyopencl)."""
    import pyopencl as cl

    root = os.environ.get("POCL_CACHE_DIR")
    if not root:
        return None
    d, p = rt.device, rt.device.platform
    ident = [_MAGIC.decode(), source, *options, p.vendor, p.name, p.version, d.vendor, d.name, d.version,
             d.driver_version, cl.VERSION_TEXT]  # the file format first: versions never read each other's
    h = hashlib.sha256("\0".join(ident).encode()).hexdigest()
    return Path(root) / BINARY_CACHE / f"{h}.bin"


# A kept binary's header: magic, the binary's length and its xxh3-64, checked before
# the ICD sees the bytes (PoCL 3.0 segfaults on a binary cut short).
_MAGIC = b"AVRCLBIN"
_HEADER = struct.Struct("<8sQQ")


def _from_binary(rt: Runtime, path: Path | None, options: list[str]) -> object | None:
    """The program made from its kept binary, or None (none kept, or a damaged or stale
    file: removed, so that the next build replaces it)."""
    import pyopencl as cl

    if path is None:
        return None
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if len(data) >= _HEADER.size:
        magic, n, digest = _HEADER.unpack_from(data)
        binary = data[_HEADER.size :]
        intact = magic == _MAGIC and n == len(binary) and digest == xxhash.xxh3_64_intdigest(binary)
    else:
        intact = False
    if not intact:
        log.warning("OpenCL program binary %s is damaged; building from source", path)
        path.unlink(missing_ok=True)
        return None
    try:
        return cl.Program(rt.context, [rt.device], [binary]).build(options=options)
    except (cl.Error, ValueError) as exc:
        log.warning("OpenCL program binary %s refused (%s); building from source", path, exc)
        path.unlink(missing_ok=True)
        return None


def _keep_binary(prg: object, path: Path | None) -> None:
    """Write the program's binary for the next process: the whole file or none (a
    temporary file, fsynced, renamed); a failure only costs the next process a
    rebuild."""
    if path is None:
        return
    try:
        binary = bytes(prg.binaries[0])  # type: ignore[attr-defined]
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, _HEADER.pack(_MAGIC, len(binary), xxhash.xxh3_64_intdigest(binary)) + binary)
    except Exception as exc:  # noqa: BLE001 (a cache: never fatal)
        log.warning("could not keep the OpenCL program binary %s: %s", path, exc)


_deferred = threading.local()  # .pending: this thread's binaries to keep later (binaries_kept_later)


@contextlib.contextmanager
def binaries_kept_later() -> Iterator[list[tuple[object, Path | None]]]:
    """Within the block, this thread's builds from source keep their binaries later:
    each (program, path) is appended to the list yielded, for :func:`keep_binaries`.
    (PoCL makes a program's binary by compiling its kernels once more, which a build on
    the first image's path can leave to after the image: docs/performance.md, "Open to
    first image with a cold kernel cache".)"""
    pending: list[tuple[object, Path | None]] = []
    before = getattr(_deferred, "pending", None)
    _deferred.pending = pending
    try:
        yield pending
    finally:
        _deferred.pending = before


def keep_binaries(pending: list[tuple[object, Path | None]]) -> None:
    """Keep the binaries :func:`binaries_kept_later` collected (and empty the list)."""
    while pending:
        _keep_binary(*pending.pop(0))


_at_exit: list[tuple[object, Path | None]] = []
_at_exit_lock = threading.Lock()


def keep_binaries_at_exit(pending: list[tuple[object, Path | None]]) -> None:
    """Keep the binaries :func:`binaries_kept_later` collected when the interpreter exits
    (and empty the list): they serve the next process, and making them now would cost
    this one's next images (a thread making them beside the next frames slowed a second
    image by up to 0.3 s, docs/performance.md). A process that ends without running
    ``atexit`` (killed, ``os._exit``) keeps none; the next one builds them again."""
    with _at_exit_lock:
        if not _at_exit and pending:
            atexit.register(_keep_at_exit)
        _at_exit.extend(pending)
        pending.clear()


def _keep_at_exit() -> None:
    # Only into caches that still exist: a POCL_CACHE_DIR removed before exit (a test's
    # temporary folder, a job's scratch) is not made again for binaries nobody will read.
    with _at_exit_lock:
        keep_binaries([(prg, path) for prg, path in _at_exit if path is None or path.parent.parent.is_dir()])
        _at_exit.clear()


def build(rt: Runtime, source: str, options: list[str]) -> Built:
    """Build ``source`` for ``rt``'s device once per process; report time and cache use.

    On PoCL the program's binary is kept under ``$POCL_CACHE_DIR`` and later
    processes make the program from it (see the module's doc): pyopencl's own binary
    cache would do this, but it defeats PoCL's cache on every miss (it appends a
    random constant to the source) and, in pyopencl 2026.1, raises ``KeyError`` on
    a damaged entry instead of rebuilding.
    """

    key = (hashlib.sha256(source.encode()).hexdigest(), tuple(options), rt.device.int_ptr)
    if key in _memo:
        return Built(_memo[key], BuildInfo(0.0, True, "in-process"))
    pocl = rt.info.is_pocl
    t0 = time.perf_counter()
    with parsing():  # pyopencl's build path generates Python (avrcl.core.astlock)
        return _build(rt, source, options, key, pocl, t0)


def _build(rt: Runtime, source: str, options: list[str], key: tuple[str, tuple[str, ...], int], pocl: bool,
           t0: float) -> Built:
    import pyopencl as cl

    path = _binary_path(rt, source, options) if pocl else None
    prg = _from_binary(rt, path, options)
    if prg is not None:
        hit, how = True, "binary cache"
    else:
        cache_dir = None if pocl else _pyopencl_cache_dir(rt)
        watched = os.environ.get("POCL_CACHE_DIR") if pocl else cache_dir
        before = _cache_entries(watched)
        notify_build("start", {"device": rt.info.name})
        try:
            prg = cl.Program(rt.context, source).build(
                options=options, cache_dir=None if cache_dir is None else str(cache_dir))
        except BaseException as exc:
            notify_build("done", {"device": rt.info.name, "seconds": time.perf_counter() - t0, "how": "failed"})
            if isinstance(exc, cl.RuntimeError):  # build failures carry the compiler log
                raise KernelBuildError(f"OpenCL build failed with options {options}:\n{exc}") from exc
            raise
        if pocl:
            hit = not (_cache_entries(watched) - before)
            how = "pocl cache" if hit else "pocl compile"
            later = getattr(_deferred, "pending", None)
            if later is None:
                _keep_binary(prg, path)
            else:
                later.append((prg, path))
        elif watched is not None:
            hit = not (_cache_entries(watched) - before)
            how = "pyopencl cache" if hit else "compile"
        else:  # the ICD's own cache (NVIDIA's) does not say whether it served the build
            hit, how = False, "compile"
    seconds = time.perf_counter() - t0
    info = BuildInfo(seconds, hit, how)
    if how != "binary cache":
        notify_build("done", {"device": rt.info.name, "seconds": seconds, "how": how})
    log.info("built OpenCL program in %.3f s (%s) with %s", seconds, how, " ".join(options))
    _memo[key] = prg
    return Built(prg, info)


def build_kernels(rt: Runtime, names: tuple[str, ...], defines: dict[str, int | float | str] | None = None,
                  *, fp64: bool = False) -> Built:
    """Load the named ``.cl`` files and build them with :func:`build_options`."""
    return build(rt, load_source(*names), build_options(defines, fp64=fp64))


def work_group_size(kernel: object, rt: Runtime, override: int | None = None) -> int:
    """The kernel's preferred work-group size from the device, unless overridden."""
    import pyopencl as cl

    if override:
        return int(override)
    wg = kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, rt.device)  # type: ignore[attr-defined]
    return int(wg)
