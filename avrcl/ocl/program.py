"""OpenCL program sources, build options and builds, with compile time and cache reporting.

Sources live in the top-level ``kernels/`` folder, installed as ``avrcl/kernels``.
A program is the concatenation of one or more ``.cl`` files (concatenated rather than
``#include``d so that PoCL's cache key, a hash of the source text, sees every change).

Caching across processes is the ICD's own: PoCL keeps compiled programs under
``$POCL_CACHE_DIR`` (set per node by :func:`avrcl.ocl.device.ensure_pocl_cache_dir`),
and pyopencl keeps a binary cache for other ICDs. Within a process, each
(source, options, device) is built once and reused.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..errors import KernelBuildError
from .device import Runtime

log = logging.getLogger(__name__)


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
    how: str  # "in-process", "pocl cache", "pocl compile", "pyopencl cache", "compile"


@dataclass
class Built:
    program: object
    info: BuildInfo


_memo: dict[tuple[str, tuple[str, ...], int], object] = {}


def _pocl_entries() -> set[tuple[str, int]]:
    """PoCL's cache as (first-level directory, its mtime): a compile adds a program
    directory under one of them, which changes that one's mtime. (Listing every
    program directory took 4-5 ms a call on a cache of 1900; this takes ~1.)"""
    root = os.environ.get("POCL_CACHE_DIR")
    if not root or not os.path.isdir(root):
        return set()
    return {(sub.name, sub.stat().st_mtime_ns) for sub in os.scandir(root) if sub.is_dir()}


def build(rt: Runtime, source: str, options: list[str]) -> Built:
    """Build ``source`` for ``rt``'s device once per process; report time and cache use."""
    import pyopencl as cl

    key = (hashlib.sha256(source.encode()).hexdigest(), tuple(options), rt.device.int_ptr)
    if key in _memo:
        return Built(_memo[key], BuildInfo(0.0, True, "in-process"))
    pocl = rt.info.is_pocl
    before = _pocl_entries() if pocl else set()
    t0 = time.perf_counter()
    try:
        prg = cl.Program(rt.context, source).build(options=options)
    except cl.RuntimeError as exc:  # build failures carry the compiler log
        raise KernelBuildError(f"OpenCL build failed with options {options}:\n{exc}") from exc
    seconds = time.perf_counter() - t0
    if pocl:
        hit = not (_pocl_entries() - before)
        how = "pocl cache" if hit else "pocl compile"
    else:
        hit = bool(getattr(prg, "_build_duration_info", (None, False))[1])
        how = "pyopencl cache" if hit else "compile"
    info = BuildInfo(seconds, hit, how)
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
