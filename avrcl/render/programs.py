"""The render program: both stages' kernels in one build, compiled off a first image's path.

:class:`RenderKernels` builds ``kernels/evaluate.cl`` and ``kernels/raycast.cl`` as one
program (on PoCL every build costs 0.1 s whatever its size) and gets a kernel for its
work-group size compiled before a frame needs it: PoCL compiles each kernel once more at
its first launch, 0.2-0.4 s, and keeps the result in its cache. Three ways:

* :meth:`RenderKernels.warm` (``avrcl preprocess``, at the end): launch every kernel a
  default render launches once over nothing, so that the first render finds them compiled;
* :meth:`RenderKernels.compile_ahead`: while the renderer loads a region, a thread builds
  the program and compiles the ray caster the first frame takes;
* :meth:`RenderKernels.compile_packets_behind`: a program PoCL has just compiled from
  source draws its first frames with the scalar ray caster, which compiles in about half
  the time of the packets (the same image bit for bit), while a thread compiles the
  packets for the frames after them; joined at exit, so the next process finds them.

Threads hold this object and never the renderer, so that a renderer let go is freed while
they compile; each uses a queue and kernel objects of its own (kernel arguments are per
object) and leaves a failure to the main path, which meets it again and reports it.
Timings: docs/performance.md, "Fifth round (issue 18): the first image on a cold kernel cache".
"""

from __future__ import annotations

import atexit
import logging
import threading
from typing import Any

import numpy as np

from ..core.astlock import parsing
from ..ocl import OpenclProcessing, Runtime
from ..ocl.program import binaries_kept_later, build_options, keep_binaries_at_exit
from .settings import RenderSettings

log = logging.getLogger(__name__)

#: The render program's sources, in the order they are joined.
RENDER_SOURCES = ("evaluate.cl", "raycast.cl")

PACKETS, SCALAR = "avr_raycast_x8", "avr_raycast"

# Per render program (device, build options) in this process, whether PoCL has compiled
# its ray packets for their work-group size: "pending" from a build from source until a
# launch compiles them, "compiling" while a thread does, "ready" then and for a program
# from a cache (warm() and every render leave the packets compiled there).
_packets: dict[tuple[int, tuple[str, ...]], str] = {}
_packets_lock = threading.Lock()
_exit_joins: list[threading.Thread] = []


def join_at_exit(thread: threading.Thread) -> None:
    """Join ``thread`` when the interpreter exits (a daemon thread is not waited for):
    its kernels are then in PoCL's cache for the next process, and no thread is inside
    the compiler while the process ends."""
    if not _exit_joins:
        atexit.register(lambda: [t.join() for t in list(_exit_joins)])
    _exit_joins.append(thread)


def finish_compiling() -> None:
    """Wait for every thread of this process compiling packets behind first frames."""
    for thread in list(_exit_joins):
        thread.join()


def launch_items(n: int, wg: int) -> int:
    """Work-items of the evaluation's launch over ``n`` entries in work-groups of ``wg``
    (the renderer looks it up at each launch: a test imitates a large store's launch with it)."""
    return -(-n // wg) * wg


def float4(v: Any, w: float = 0.0) -> np.ndarray:
    """A kernel's ``float4`` argument from 3 or 4 numbers (``w`` where 3)."""
    import pyopencl.cltypes as cltypes

    a = [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]
    return cltypes.make_float4(a[0], a[1], a[2], a[3] if len(a) > 3 else w)


def int4(v: Any) -> np.ndarray:
    """A kernel's ``int4`` argument from 3 numbers (w 0)."""
    import pyopencl.cltypes as cltypes

    return cltypes.make_int4(int(v[0]), int(v[1]), int(v[2]), 0)


class RenderKernels(OpenclProcessing):
    """The render program's kernels on ``rt``: ``explicit_vectors`` (None: on CPU devices)
    and ``work_group`` as :class:`~avrcl.render.Renderer` takes them."""

    kernel_files = RENDER_SOURCES

    def __init__(self, rt: Runtime, explicit_vectors: bool | None, work_group: int | None) -> None:
        super().__init__(rt)
        self.explicit_vectors = self.is_cpu if explicit_vectors is None else bool(explicit_vectors)
        self.work_group = work_group
        #: coefficients a row sum takes at a time with ``explicit_vectors``: 16 (AVX-512's
        #: permute picks their basis values, where the device compiler targets AVX-512; the
        #: kernel takes 8 elsewhere) or 8 (a portable gather)
        self.row_lanes = 16

    @property
    def is_cpu(self) -> bool:
        return bool(getattr(getattr(self.rt, "info", None), "is_cpu", False))

    def defines(self, order: int, ntypes: int, nch: int, half_values: bool, per_voxel: bool,
                settings: RenderSettings) -> dict[str, int]:
        """The program's defines (evaluate.cl's and raycast.cl's)."""
        return {"AVR_SH_ORDER": order, "AVR_NTYPES": ntypes, "AVR_NCH": nch, "AVR_PER_VOXEL": int(per_voxel),
                # float16 rows 16 (AVX-512) or 8 at a time: their conversion and basis lookups
                # are what the vectors speed up; float32 rows are summed faster one at a time
                # (10M: 24.7 against 31.1 ms at 8 lanes, 21.7 against 31.2 at 16)
                "AVR_ROW_VECTORS": (2 if self.row_lanes == 16 else 1) if self.explicit_vectors and half_values else 0,
                "AVR_VOLUME_HALF": int(settings.volume_dtype == "float16"),
                "AVR_VALUE_HALF": 0 if not half_values else 2 if self.is_cpu else 1,
                "AVR_CURVE": int(not settings.transfer.is_identity)}

    def compile(self, defines: dict[str, int | float | str] | None = None, *, fp64: bool = False,
                files: tuple[str, ...] | None = None, options: list[str] | None = None) -> Any:
        """:meth:`OpenclProcessing.compile`, recording whether PoCL compiled the program from
        source (then none of its kernels is compiled for a work-group size yet). PoCL makes a
        program's binary by compiling its kernels once more, which on a cold first image's
        path is a quarter of the builds: the binaries are kept at exit instead."""
        opts = build_options(defines, fp64=fp64) if options is None else list(options)
        with binaries_kept_later() as pending:
            built = super().compile(files=files, options=opts)
        keep_binaries_at_exit(pending)
        if built.info.how != "in-process":  # the program's first build in this process
            with _packets_lock:
                _packets.setdefault((self.rt.device.int_ptr, tuple(opts)),
                                    "pending" if built.info.how == "pocl compile" else "ready")
        return built

    def kernel(self, name: str, defines: dict[str, int], *, own: bool = False) -> Any:
        """Kernel ``name`` of the program with ``defines``: this object's (its arguments
        are this object's to set), or with ``own`` a kernel object of its own."""
        if not own:
            return self.get_kernel(name, defines)
        import pyopencl as cl

        program = self.compile(defines).program
        with parsing():  # pyopencl generates and compiles the kernel's argument setter
            return cl.Kernel(program, name)

    def _key(self, defines: dict[str, int]) -> tuple[int, tuple[str, ...]]:
        return (self.rt.device.int_ptr, tuple(build_options(defines)))  # as compile() records it

    def packets_ready(self, defines: dict[str, int]) -> bool:
        """Whether the packets of the program with ``defines`` are compiled for their
        work-group size: not where PoCL compiled the program from source in this process
        and no launch has compiled them since."""
        self.kernel(SCALAR, defines)  # builds the program once, which records its state
        with _packets_lock:
            return _packets.get(self._key(defines), "ready") == "ready"

    def launch_over_nothing(self, defines: dict[str, int], raycaster: str | None, queue: Any,
                            evaluate: bool) -> None:
        """Launch the ray caster ``raycaster`` (None: none), and with ``evaluate`` the
        evaluation, once over nothing on ``queue``, with kernel objects of their own, so
        that PoCL compiles them for the work-group sizes a render launches them with. It
        also specialises a kernel for grids under 2^16 work-items wide, which a store's
        evaluation may or may not have: that is launched both ways."""
        import pyopencl as cl

        dummy = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, size=64)
        f0, i0, v0 = np.float32(0), np.int32(0), float4((0, 0, 0))
        if raycaster is not None:
            rc = self.kernel(raycaster, defines, own=True)
            local = (8, 8) if self.work_group_size(rc) >= 64 else None
            corners = (dummy,) if raycaster == PACKETS else ()  # the packets' corner bits
            rc(queue, (8, 8) if local else (1, 1), local, dummy, int4((0, 0, 0)), v0, f0, dummy, int4((0, 0, 0)),
               i0, *corners, v0, v0, v0, v0, i0, i0, i0, f0, f0, v0, dummy).wait()
            if raycaster == PACKETS:
                with _packets_lock:
                    _packets[self._key(defines)] = "ready"
        if evaluate:
            self.launch_evaluation_over_nothing(defines, queue, (1, 2**16))

    def launch_evaluation_over_nothing(self, defines: dict[str, int], queue: Any, entries: tuple[int, ...]) -> None:
        """Launch the evaluation over nothing on the grid a region of ``entries[i]`` entries
        takes, for each i (PoCL compiles one kernel for grids under 2^16 work-items wide and
        another for wider ones)."""
        import pyopencl as cl

        dummy = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, size=64)
        f0, i0, u0, v0 = np.float32(0), np.int32(0), np.uint32(0), float4((0, 0, 0))
        ev = self.kernel("avr_evaluate", defines, own=True)
        wg = min(self.work_group_size(ev, self.work_group), 256)
        for n in entries:  # n_entries = 0: every work-item returns at once
            ev(queue, (launch_items(max(n, 1), wg),), (wg,), *[dummy] * 7, dummy, i0, dummy, v0, v0, f0, u0, u0,
               dummy, dummy, f0, dummy, i0, f0, f0, u0, dummy).wait()

    def warm(self, defines: dict[str, int], raycaster: str) -> None:
        """Build the program and launch ``raycaster`` and the evaluation over nothing."""
        self.launch_over_nothing(defines, raycaster, self.rt.queue, evaluate=True)

    def _thread(self, name: str, work: Any) -> threading.Thread:
        import pyopencl as cl

        def run() -> None:
            try:
                work(cl.CommandQueue(self.rt.context))
            except Exception as exc:  # noqa: BLE001 - the render builds the kernel itself and says why
                log.debug("%s failed: %s", name, exc)

        thread = threading.Thread(target=run, name=name, daemon=True)
        thread.start()
        return thread

    def compile_ahead(self, defines: dict[str, int], raycaster: str, behind: bool,
                      entries: int | None = None) -> threading.Thread:
        """A thread building the program and compiling what a first frame takes, in its
        order: with ``entries`` (about the region's entry count) the evaluation for its grid,
        then the ray caster ``raycaster``, or with ``behind`` the scalar one where the packets
        are not ready. PoCL compiles one kernel at a time: the region's load is what they
        overlap with."""
        def work(queue: Any) -> None:
            if entries is not None:
                self.launch_evaluation_over_nothing(defines, queue, (entries,))
            name = SCALAR if raycaster == PACKETS and behind and not self.packets_ready(defines) else raycaster
            self.launch_over_nothing(defines, name, queue, evaluate=False)

        return self._thread("avrcl-compile-ahead", work)

    def compile_packets_behind(self, defines: dict[str, int]) -> None:
        """Compile the packets of the program with ``defines`` in a thread, once per
        process, for the frames after this one."""
        key = self._key(defines)
        with _packets_lock:
            if _packets.get(key) != "pending":
                return
            _packets[key] = "compiling"

        def work(queue: Any) -> None:
            try:
                self.launch_over_nothing(defines, PACKETS, queue, evaluate=False)
            finally:
                with _packets_lock:
                    _packets[key] = "ready"  # a failure is the next frame's to meet and report

        join_at_exit(self._thread("avrcl-compile-packets", work))
