"""A workaround: one lock around the operations that build Python syntax trees.

CPython 3.11 keeps the AST constructor's recursion counter in interpreter-wide state,
and the GIL can change hands inside the constructor (a garbage collection), so two
threads parsing at once fail now and then with "SystemError: AST constructor recursion
depth mismatch": python/cpython#106905, fixed upstream by python/cpython#113035
(merged 2023-12-13; this project's Python 3.11.7 predates it). Drop this module once
the oldest supported Python has the fix.

The operations that trigger it here, each wrapped once, in the layer that owns it:

* numpy's ``.npy`` header parse (``ast.literal_eval``): :func:`read_npy_header`, used
  by the readers and the store;
* pyopencl's program, kernel and template builds (mako and pyopencl generate and
  compile Python): taken inside :mod:`avrcl.ocl` (``program.build``,
  ``OpenclProcessing.get_kernel``, :func:`parsing` around the clipper's template
  kernels);
* a module's first import on a worker thread: :func:`import_module`.

Callers above those never take the lock: where an import sits encodes no rule. The
lock is re-entrant, so a guarded operation may run another.
"""

from __future__ import annotations

import contextlib
import importlib
import threading
from collections.abc import Iterator
from types import ModuleType
from typing import IO, Any

#: The one lock (python/cpython#106905); use :func:`parsing` rather than this.
AST_LOCK = threading.RLock()


@contextlib.contextmanager
def parsing() -> Iterator[None]:
    """Hold :data:`AST_LOCK` around work that builds Python syntax trees."""
    with AST_LOCK:
        yield


def read_npy_header(fp: IO[bytes], major: int) -> tuple[Any, bool, Any]:
    """``(shape, fortran_order, dtype)`` of the ``.npy`` header at ``fp`` (just after
    the magic of format ``major``): numpy's own parser, which uses ``ast.literal_eval``,
    under the lock. Format 3 differs from 2 only in allowing utf-8 field names."""
    import numpy as np

    with AST_LOCK:
        if major == 1:
            return np.lib.format.read_array_header_1_0(fp)
        return np.lib.format.read_array_header_2_0(fp)


def import_module(name: str) -> ModuleType:
    """``importlib.import_module`` under the lock: a first import compiles sources, and
    a worker thread of the service may do that beside another thread's parsing."""
    with AST_LOCK:
        return importlib.import_module(name)
