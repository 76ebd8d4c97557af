"""The OpenCL block test for the pass, started on a thread so the device's start overlaps the reading."""

from __future__ import annotations

import importlib.util
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

# Neither bin_kernel nor ocl imports pyopencl (that waits for get_runtime): the modules load with this one.
from ..bin_kernel import BinKernel
from ..grid import Grid
from ..ocl import get_runtime
from .settings import AUTO_DEVICE_MIN_BYTES, log


def make_bin_kernel(device: str | None, grid: Grid, lo: np.ndarray, hi: np.ndarray) -> Any:
    """The OpenCL block test (:class:`avrcl.bin_kernel.BinKernel`) for ``grid`` and the
    validity bounds ``[lo, hi]`` (world frame) on ``device``: the one place the
    partitioner makes it (a test replaces it to play a machine without OpenCL)."""
    return BinKernel(grid, lo, hi, get_runtime(device))


def _warm_runtime(device: str | None) -> None:
    get_runtime(device)  # the import of pyopencl, the platform and the context: the slow part


class DeviceStart:
    """The OpenCL block test for ``binning``.

    "device": always (an error if it cannot be made). "auto": on inputs large enough
    to gain from it, when pyopencl is installed; a failure leaves the pass in numpy,
    saying why in the log (and a device failing during the pass hands the rest to
    numpy: see partition()). "host": never. Importing pyopencl and making a context
    (~40-50 ms) start on a thread at once, overlapping the bounds pass and the set-up;
    the kernel is made there once the grid is known (~7 ms from a kept binary), while
    the first chunk is read (:class:`DeviceKeys` waits for it). (Binning the first chunks in numpy meanwhile was slower, the two
    competing for the cores: 0.47 against 0.42 s for 10M segments, and again with
    the kernel from a binary and the input hashed from its chunks, 0.54 against
    0.46 s.)
    """

    def __init__(self, binning: str, device: str | None, input_bytes: int) -> None:
        self.binning, self.device = binning, device
        self._warm: Future[None] | None = None
        self._kernel: Future[Any] | None = None
        self._ex: ThreadPoolExecutor | None = None
        big = binning == "device" or (input_bytes >= AUTO_DEVICE_MIN_BYTES and importlib.util.find_spec("pyopencl"))
        if binning != "host" and big:
            self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-opencl")
            self._warm = self._ex.submit(_warm_runtime, device)

    def start(self, grid: Grid, lo: np.ndarray, hi: np.ndarray) -> None:
        """Make the kernel on the thread, once the runtime is up (see :meth:`result`)."""
        if self._ex is not None and self._kernel is None:
            self._kernel = self._ex.submit(make_bin_kernel, self.device, grid, lo, hi)

    def result(self) -> Any:
        """The kernel (waiting for it), or None for numpy; "device" raises its error."""
        if self._kernel is None:
            return None
        try:
            self._warm.result()  # type: ignore[union-attr]
            return self._kernel.result()
        except Exception as exc:  # no pyopencl, no platform, a build error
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
