"""OpenCL device choice: the bottom layer; nothing above it touches platforms directly.

Selection, first match wins:

1. an explicit ``spec`` (the CLI's ``--device``), else ``$AVRCL_DEVICE``, else
   ``$PYOPENCL_CTX`` (pyopencl's own ``"P:D"`` index syntax, for test harnesses);
2. otherwise the PoCL CPU devices, the *newest* PoCL platform first (a newer PoCL's
   LLVM knows newer CPUs: Debian's PoCL 3.1 builds kernels on AMD Zen 5, where the
   PyPI wheel's 3.0 offers a generic device that fails every build, see
   :mod:`avrcl.ocl.probe`), then the other CPU devices, then any device.

Of these, the first that can build kernels (a trial build, its verdict kept on disk:
:mod:`avrcl.ocl.probe`) is used; each one skipped is named in one log line. When none
can, or the one asked for cannot, :class:`OpenCLUnavailable` names the cause (the
build log's error line) and the fix.

A ``spec`` is ``PLATFORM[:DEVICE]`` where each part is a case-insensitive
substring of the platform name/version or device name/type (``pocl``, ``pocl 3.1``,
``nvidia:gpu``), or an integer index. Platforms are chosen by name and version,
never blindly by index 0: their order changes with the ICDs installed.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import re
import socket
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from ..core.errors import OpenCLUnavailable
from . import probe

log = logging.getLogger(__name__)

NO_PLATFORM_FIX = (
    "No OpenCL platform found. Install the portable CPU runtime with "
    "`pip install 'pyopencl[pocl]'` (or `pip install -e '.[pocl]'` in this project), "
    "or Debian's `apt-get install pocl-opencl-icd`; for a GPU install its vendor ICD. "
    "`avrcl devices` lists what is visible."
)

CANNOT_BUILD_FIX = (
    "Fix: install Debian's PoCL, whose LLVM knows newer CPUs: `sudo apt-get install "
    "pocl-opencl-icd` (or `sudo make sysdeps` in the project). Without root (a cluster "
    "login node): install PoCL from conda-forge (`conda install -c conda-forge pocl`) or "
    "load your site's OpenCL module, and point the loader at its ICD folder, e.g. "
    "`export OCL_ICD_VENDORS=$CONDA_PREFIX/etc/OpenCL/vendors`. See README, 'OpenCL "
    "devices'; `avrcl devices` shows which devices can build."
)


def ensure_pocl_cache_dir() -> Path:
    """Point PoCL's kernel cache at a per-user, per-node directory unless set.

    Must run before the first context is made: PoCL reads the variable at start-up.
    Many nodes sharing one cache on a network file system have crashed PoCL, so the
    default includes the host name.
    """
    existing = os.environ.get("POCL_CACHE_DIR")
    if existing:
        return Path(existing)
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    path = base / "avrcl" / f"pocl-{socket.gethostname()}"
    path.mkdir(parents=True, exist_ok=True)
    os.environ["POCL_CACHE_DIR"] = str(path)
    return path


def _cl():  # imported lazily so that `avrcl --version` needs no OpenCL
    ensure_pocl_cache_dir()
    import pyopencl as cl

    return cl


@dataclass(frozen=True)
class DeviceInfo:
    """What `avrcl devices` prints and benchmarks record about a device."""

    platform_index: int
    device_index: int
    platform: str
    platform_version: str
    name: str
    type: str
    version: str
    fp64: bool
    compute_units: int
    max_work_group_size: int
    global_mem_bytes: int
    preferred_vector_width_float: int
    driver_version: str = ""

    @property
    def is_pocl(self) -> bool:
        return "pocl" in (self.platform + self.platform_version).lower()

    @property
    def is_cpu(self) -> bool:
        return "CPU" in self.type

    def describe(self) -> str:
        return f"{self.name} [{self.type}] on {self.platform} ({self.platform_version})"

    def short(self) -> str:
        """``PoCL 3.0-rc2 'pthread-AMD EPYC'``: enough to tell two platforms' devices apart."""
        m = re.search(r"pocl\s+(\S+)", self.platform_version, re.IGNORECASE)
        return f"{f'PoCL {m.group(1)}' if m else self.platform} '{self.name}'"

    def as_dict(self) -> dict[str, object]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _info(pi: int, di: int, platform, device) -> DeviceInfo:
    cl = _cl()
    return DeviceInfo(
        platform_index=pi,
        device_index=di,
        platform=platform.name.strip(),
        platform_version=platform.version.strip(),
        name=device.name.strip(),
        type=cl.device_type.to_string(device.type),
        version=device.version.strip(),
        fp64=bool(device.double_fp_config),
        compute_units=int(device.max_compute_units),
        max_work_group_size=int(device.max_work_group_size),
        global_mem_bytes=int(device.global_mem_size),
        preferred_vector_width_float=int(device.preferred_vector_width_float),
        driver_version=str(device.driver_version).strip(),
    )


def list_devices() -> list[tuple[DeviceInfo, object]]:
    """Every (info, pyopencl.Device) visible; empty when there is no platform."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error:  # "PLATFORM_NOT_FOUND_KHR" when no ICD is installed
        return []
    out = []
    for pi, p in enumerate(platforms):
        try:
            devices = p.get_devices()
        except cl.Error:
            continue
        for di, d in enumerate(devices):
            out.append((_info(pi, di, p, d), d))
    return out


def _pocl_version(info: DeviceInfo) -> tuple[int, ...]:
    m = re.search(r"pocl\s*(\d+)\.(\d+)", info.platform_version, re.IGNORECASE)
    return (int(m.group(1)), int(m.group(2))) if m else (0,)


def _matches(part: str, index: int, *texts: str) -> bool:
    part = part.strip().lower()
    if part.isdigit():
        return int(part) == index
    return any(part in t.lower() for t in texts)


def can_build(info: DeviceInfo, device: object) -> probe.Verdict:
    """Whether ``device`` builds kernels here (a trial build once, then the kept verdict)."""
    return probe.verdict(info, device, ensure_pocl_cache_dir())


def _default_order(found: list[tuple[DeviceInfo, object]]) -> list[tuple[DeviceInfo, object]]:
    """PoCL CPU devices, newest PoCL first (a stable sort: ties keep their order), then
    the other CPU devices, then the rest."""
    def rank(x: tuple[DeviceInfo, object]) -> tuple[int, tuple[int, ...]]:
        i = x[0]
        if i.is_pocl and i.is_cpu:
            return (0, tuple(-v for v in _pocl_version(i)))
        return (1 if i.is_cpu else 2, ())

    return sorted(found, key=rank)


def _verdicts_file() -> Path:
    return ensure_pocl_cache_dir() / probe.VERDICTS_FILE


def select_device(spec: str | None = None) -> tuple[DeviceInfo, object]:
    """Choose a device following the module's rules; raises OpenCLUnavailable."""
    found = list_devices()
    if not found:
        raise OpenCLUnavailable(NO_PLATFORM_FIX)
    spec = spec or os.environ.get("AVRCL_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
    if not spec:
        return _first_that_builds(_default_order(found), None)
    pspec, _, dspec = spec.partition(":")
    plat_ok = [
        (i, d)
        for i, d in found
        if _matches(pspec, i.platform_index, i.platform, i.platform_version)
    ]
    if dspec:
        # device indices count within the platform, as in PYOPENCL_CTX
        plat_ok = [(i, d) for i, d in plat_ok if _matches(dspec, i.device_index, i.name, i.type)]
    if not plat_ok:
        names = "; ".join(i.describe() for i, _ in found)
        raise OpenCLUnavailable(f"no OpenCL device matches {spec!r}; available: {names}")
    return _first_that_builds(plat_ok, spec)


def _first_that_builds(candidates: list[tuple[DeviceInfo, object]], spec: str | None
                       ) -> tuple[DeviceInfo, object]:
    skipped: dict[str, str] = {}  # short name -> cause (the wheel's PoCL can be listed twice)
    for info, device in candidates:
        v = can_build(info, device)
        if v.ok:
            # Pool workers repeat their parent's choice: only the parent says it aloud.
            level = logging.INFO if multiprocessing.parent_process() else logging.WARNING
            for name, cause in skipped.items():
                log.log(level, "skipping %s: cannot build kernels here (%s); using %s", name, cause, info.short())
            return info, device
        skipped.setdefault(info.short(), v.cause)
    causes = "; ".join(f"{name}: {cause}" for name, cause in skipped.items())
    what = (f"no OpenCL device matching {spec!r} (from --device, AVRCL_DEVICE or PYOPENCL_CTX) can"
            if spec else "no OpenCL device here can")
    raise OpenCLUnavailable(f"{what} build kernels ({causes}). {CANNOT_BUILD_FIX} "
                            f"(Verdicts are kept in {_verdicts_file()}; delete it to try again.)")


@dataclass(eq=False)  # one runtime is one context: compared and hashed by identity
class Runtime:
    """A context and an in-order profiling queue on one device: what host wrappers take.

    Resolved once at each entry point (the CLI's commands, ``run_job``, the Python API,
    the service's workers) and handed down; nothing below those chooses a device.
    """

    info: DeviceInfo
    context: object
    queue: object

    @property
    def device(self):
        return self.context.devices[0]  # type: ignore[attr-defined]

    @property
    def spec(self) -> str:
        """``"P:D"``, the platform and device indices: a spec that selects this very
        device again in another process on this host (a pool worker)."""
        return f"{self.info.platform_index}:{self.info.device_index}"


def new_runtime(spec: str | None = None) -> Runtime:
    """A runtime of its own for ``spec`` (:func:`select_device`), not the process-wide
    one: in the context the device's trial build was made in, where one ran just now."""
    cl = _cl()
    info, device = select_device(spec)
    ctx = probe.take_context(device) or cl.Context([device])
    queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
    return Runtime(info, ctx, queue)


@cache
def _runtime_for(spec: str | None) -> Runtime:
    return new_runtime(spec)


def get_runtime(spec: str | None = None) -> Runtime:
    """The process-wide runtime for ``spec`` (one context per worker process)."""
    return _runtime_for(spec or os.environ.get("AVRCL_DEVICE") or os.environ.get("PYOPENCL_CTX"))
