"""The OpenCL layer: device choice, program sources, builds and their caches.

Everything above this package takes a :class:`Runtime` and never makes pyopencl
contexts itself.
"""

from __future__ import annotations

from .buffers import BufferPool
from .device import (
    DeviceInfo,
    Runtime,
    can_build,
    ensure_pocl_cache_dir,
    get_runtime,
    list_devices,
    select_device,
)
from .processing import OpenclProcessing
from .program import (
    BuildInfo,
    Built,
    build,
    build_kernels,
    build_options,
    kernel_dir,
    load_source,
    work_group_size,
)

__all__ = [
    "BufferPool",
    "BuildInfo",
    "Built",
    "DeviceInfo",
    "OpenclProcessing",
    "Runtime",
    "build",
    "build_kernels",
    "build_options",
    "can_build",
    "ensure_pocl_cache_dir",
    "get_runtime",
    "kernel_dir",
    "list_devices",
    "load_source",
    "select_device",
    "work_group_size",
]
