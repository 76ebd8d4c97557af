"""The base of the kernel wrappers: one processing step's program, buffers and timing.

Modelled on silx's ``OpenclProcessing`` (``silx/opencl/processing.py``): a wrapper
names its kernel files, builds them once (through :func:`avrcl.ocl.program.build`,
so the process memo, the kept binaries and the build notices apply), keeps its
device buffers by name, sizes work-groups from the device, holds a lock for callers
that share one instance between threads, and keeps its last kernel launch for
profiling. It also checks the two choices every wrapper offers its callers, the
kernel's float type and its vector width. Subclasses hold the arithmetic; this class
holds the preamble.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from ..core.astlock import parsing
from ..core.errors import KernelBuildError
from .buffers import BufferPool
from .device import Runtime
from .program import Built, build, build_options, load_source, work_group_size


class OpenclProcessing:
    """One processing step on one :class:`Runtime`'s device.

    ``rt``: the runtime (context, profiling queue, device info), resolved once at the
    entry point and handed down; a wrapper never chooses a device itself.
    ``kernel_files``: the ``.cl`` files its program joins (class attribute; one
    program per set of build options).
    """

    #: The ``.cl`` files of the step's program, in order (see :func:`load_source`).
    kernel_files: tuple[str, ...] = ()
    #: Set by :meth:`set_float_type`: whether the kernel computes in double, and the
    #: numpy dtype of its reals.
    fp64: bool
    real: np.dtype

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        #: Held by callers that share the instance between threads: kernel arguments
        #: and reused buffers belong to the instance (silx's ``OpenclProcessing.sem``).
        self.lock = threading.RLock()
        self._buffers = BufferPool(rt.context)
        self._kernels: dict[tuple[Any, ...], Any] = {}
        self._last_event: Any = None

    # -- float type and vector width ---------------------------------------------

    def set_float_type(self, dtype: str) -> None:
        """Take ``dtype`` ("float32" or "float64") as the kernel's float type: sets
        :attr:`fp64` and :attr:`real`; KernelBuildError where the device has no fp64."""
        if dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
        self.fp64 = dtype == "float64"
        if self.fp64 and not self.rt.info.fp64:
            raise KernelBuildError(f"{self.rt.info.describe()} has no fp64; use dtype='float32'")
        self.real = np.dtype(np.float64 if self.fp64 else np.float32)

    @staticmethod
    def checked_vector_width(vector_width: int | None, default: int) -> int:
        """``vector_width`` (``default`` where None or 0) as an int, one of OpenCL's
        vector sizes 1, 2, 4, 8, 16."""
        width = int(vector_width or default)
        if width not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, got {vector_width!r}")
        return width

    # -- programs ----------------------------------------------------------------

    def compile(self, defines: dict[str, int | float | str] | None = None, *, fp64: bool = False,
                files: tuple[str, ...] | None = None, options: list[str] | None = None) -> Built:
        """Build the step's program (``files``, default :attr:`kernel_files`) with
        ``options`` or the ones :func:`build_options` makes of ``defines`` and ``fp64``;
        once per process and device (:func:`avrcl.ocl.program.build`)."""
        opts = build_options(defines, fp64=fp64) if options is None else list(options)
        return build(self.rt, load_source(*(files or self.kernel_files)), opts)

    def get_kernel(self, name: str, defines: dict[str, int | float | str] | None = None, *, fp64: bool = False,
               files: tuple[str, ...] | None = None, options: list[str] | None = None) -> Any:
        """The instance's own kernel object ``name`` of the program :meth:`compile`
        builds (kernel arguments are per object: instances never share one)."""
        import pyopencl as cl

        opts = build_options(defines, fp64=fp64) if options is None else list(options)
        key = (name, files or self.kernel_files, tuple(opts))
        if key not in self._kernels:
            program = self.compile(files=files, options=opts).program
            with parsing():  # pyopencl generates and compiles the kernel's argument setter
                self._kernels[key] = cl.Kernel(program, name)
        return self._kernels[key]

    def work_group_size(self, kernel: Any, override: int | None = None) -> int:
        """``kernel``'s preferred work-group size on the device, unless overridden."""
        return work_group_size(kernel, self.rt, override)

    # -- buffers -----------------------------------------------------------------

    def buffer(self, name: str, nbytes: int) -> Any:
        """The device buffer ``name`` of at least ``nbytes``: kept between calls, grown
        when too small (READ_WRITE; see :class:`BufferPool`)."""
        return self._buffers.get(name, nbytes)

    def constant(self, array: np.ndarray, dtype: Any = None) -> Any:
        """A READ_ONLY copy of ``array`` on the device, uploaded once by the caller
        (an empty array becomes 4 zeros of its type: OpenCL has no empty buffers, and
        the kernel never reads it)."""
        import pyopencl as cl

        a = np.ascontiguousarray(array, dtype=dtype)
        if a.nbytes == 0:
            a = np.zeros(4, dtype=a.dtype)
        return cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)

    # -- profiling ---------------------------------------------------------------

    def profile(self, event: Any) -> Any:
        """Keep ``event`` as the last kernel launch (see :attr:`last_kernel_seconds`)."""
        self._last_event = event
        return event

    @property
    def last_kernel_seconds(self) -> float | None:
        """Device seconds of the last kernel launch (its profiling event: the kernel
        alone, without transfers); None before the first launch or when the queue does
        not profile."""
        import pyopencl as cl

        ev = self._last_event
        if ev is None:
            return None
        try:
            ev.wait()
            return (ev.profile.end - ev.profile.start) * 1e-9
        except cl.Error:  # PROFILING_INFO_NOT_AVAILABLE: a queue made without profiling
            return None
