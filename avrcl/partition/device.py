"""The OpenCL block test for the pass, made on a thread so that its build overlaps the reading."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from ..core.errors import OpenCLUnavailable
from ..core.grid import Grid
from ..ocl import Runtime

# Neither bin_kernel nor ocl imports pyopencl (the runtime the caller made did): the modules load with this one.
from .bin_kernel import BinKernel
from .settings import AUTO_DEVICE_MIN_BYTES, log


def make_bin_kernel(rt: Runtime | None, grid: Grid, lo: np.ndarray, hi: np.ndarray) -> Any:
    """The OpenCL block test (:class:`avrcl.partition.bin_kernel.BinKernel`) for ``grid`` and the
    validity bounds ``[lo, hi]`` (world frame) on ``rt``: the one place the
    partitioner makes it (a test replaces it to play a machine without OpenCL)."""
    if rt is None:
        raise OpenCLUnavailable("binning='device' needs an OpenCL runtime (partition(rt=...)); none was given")
    return BinKernel(rt, grid, lo, hi)


class DeviceStart:
    """The OpenCL block test for ``binning``, on ``rt`` (the runtime the entry point
    resolved; None: no device).

    "device": always (an error if it cannot be made). "auto": on inputs large enough
    to gain from it, when a runtime is given; a failure leaves the pass in numpy,
    saying why in the log (and a device failing during the pass hands the rest to
    numpy: see partition()). "host": never. The runtime comes made from the entry
    point (which voxelizes on it too); the kernel is made on a thread once the grid is
    known (quick from a kept binary: :mod:`avrcl.ocl.program`), while the first chunk
    is read (:class:`DeviceKeys` waits for it). (The first chunks are not binned in
    numpy meanwhile: on a CPU device numpy and the kernel's start compete for the same
    cores, and the pass was slower that way; docs/performance.md, "Design
    measurements".)
    """

    def __init__(self, binning: str, rt: Runtime | None, input_bytes: int) -> None:
        self.binning, self.rt = binning, rt
        self._kernel: Future[Any] | None = None
        self._ex: ThreadPoolExecutor | None = None
        big = binning == "device" or (input_bytes >= AUTO_DEVICE_MIN_BYTES and rt is not None)
        if binning != "host" and big:
            self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-opencl")

    def start(self, grid: Grid, lo: np.ndarray, hi: np.ndarray, then: Callable[[], None] | None = None) -> None:
        """Make the kernel on the thread (see :meth:`result`); ``then()`` after it is made
        (or failed), or at once when there is no kernel to make: builds the caller starts
        there do not hold up the pass's own (both take the build lock)."""
        def after() -> None:
            if then is not None:
                try:
                    then()
                except Exception:  # the caller's work, not the pass's: said, not raised
                    log.exception("partition: the work started once the grid was known failed")

        if self._ex is not None and self._kernel is None:
            def made() -> Any:
                try:
                    return make_bin_kernel(self.rt, grid, lo, hi)
                finally:
                    after()

            self._kernel = self._ex.submit(made)
        else:
            after()

    def result(self) -> Any:
        """The kernel (waiting for it), or None for numpy; "device" raises its error."""
        if self._kernel is None:
            return None
        try:
            return self._kernel.result()
        except Exception as exc:  # no platform, a build error
            if self.binning == "device":
                raise
            log.info("partition: binning on the host (numpy): %s", exc)
            return None
        finally:
            self._kernel = None
            self.close()

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=False, cancel_futures=True)
            self._ex = None
