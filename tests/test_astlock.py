"""The AST workaround (avrcl.core.astlock, python/cpython#106905): the operations it wraps
run from many threads at once without "AST constructor recursion depth mismatch"."""

from __future__ import annotations

import ast
import gc
import io
import threading
import time

import numpy as np

from avrcl.core.astlock import import_module, parsing, read_npy_header

THREADS = 16
ROUNDS = 60


class _Yields:
    """Garbage whose finaliser runs Python and sleeps: collected inside the AST
    constructor, it hands the GIL to another thread there (the race's opening)."""

    def __init__(self) -> None:
        self.me = self

    def __del__(self) -> None:
        time.sleep(0)


def _at_depth(n: int, fn) -> None:  # type: ignore[no-untyped-def]
    # Threads at different stack depths: the constructor's shared counter starts from
    # each caller's depth, so a mismatch shows only between unequal depths.
    if n:
        _at_depth(n - 1, fn)
    else:
        fn()


def _hammer(work) -> list[BaseException]:  # type: ignore[no-untyped-def]
    """``work()`` ROUNDS times on each of THREADS threads released together, at unequal
    stack depths, with the collector made eager and finalisers that switch threads;
    the errors raised."""
    errors: list[BaseException] = []
    start = threading.Barrier(THREADS)

    def rounds() -> None:
        start.wait()
        try:
            for _ in range(ROUNDS):
                junk = [_Yields() for _ in range(8)]
                del junk
                work()
        except BaseException as exc:  # noqa: BLE001 (collected for the assertion)
            errors.append(exc)

    old = gc.get_threshold()
    gc.set_threshold(10, 1, 1)
    try:
        threads = [threading.Thread(target=_at_depth, args=(5 * i, rounds)) for i in range(THREADS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        gc.set_threshold(*old)
    return errors


def test_npy_headers_read_by_many_threads_at_once() -> None:
    # A structured dtype of many fields: a long header, a large tree for literal_eval.
    dtype = np.dtype([(f"field{i}", "<f4", (2,)) for i in range(48)])
    buf = io.BytesIO()
    np.save(buf, np.zeros(3, dtype))
    data = buf.getvalue()

    def work() -> None:
        fp = io.BytesIO(data)
        major, _ = np.lib.format.read_magic(fp)
        shape, fortran, got = read_npy_header(fp, major)
        assert (shape, fortran, got) == ((3,), False, dtype)

    assert _hammer(work) == []


def test_parsing_guards_ast_parse_and_imports_from_many_threads() -> None:
    source = "f(" + ", ".join(f"[{i}, {{'k': ({i}, {i + 1})}}]" for i in range(60)) + ")"

    def work() -> None:
        with parsing():
            tree = ast.parse(source)
        assert isinstance(tree.body[0], ast.Expr)
        assert import_module("avrcl.core.segments").SEGMENT_DTYPE.itemsize == 32

    assert _hammer(work) == []
