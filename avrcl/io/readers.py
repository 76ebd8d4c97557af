"""Line-data readers: chunked, lazy, validating (formats documented in docs/input-formats.md).

Every reader turns one input file into a stream of :class:`Chunk` s of at most
``chunk_segments`` segments in ``SEGMENT_DTYPE`` (world frame, world units), in file
order, without holding the whole file in memory (except VTK, whose readers load the
whole file). Problems of the file as a whole (a wrong dtype, a truncated file) are
found here; problems of single records (NaN, bad radius, zero length, outside the
bounds) by :func:`validate`. Either raises :class:`~avrcl.core.errors.InputError` naming
file, record and reason, or, with ``skip_invalid``, counts the skipped segments per
reason in a :class:`collections.Counter` (never drops one silently).

Formats, chosen by extension: ``.npy`` native segments, ``.npz`` native polylines,
``.tck`` (MRtrix) and ``.trk`` (TrackVis) through nibabel, ``.vtp``/``.vtk`` polylines
through the optional ``vtk`` package.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Executor, Future
from typing import Any

import numpy as np

from ..core.errors import InputError, SceneError
from .inputs import DEFAULT_CHUNK_SEGMENTS, NON_FINITE, Chunk, InputSpec, Tap, check_spec
from .npy import read_npy_segments
from .polylines import read_npz_polylines
from .tractogram import check_tractogram_spec, read_tractogram
from .vtk import read_vtk_polylines

# --------------------------------------------------------------------------- dispatch


_READERS = {
    "segments": read_npy_segments,
    "polylines": read_npz_polylines,
    "tck": read_tractogram,
    "trk": read_tractogram,
    "vtk": read_vtk_polylines,
}


#: Formats whose reader reads the whole file in order and can feed a :class:`Tap`.
TAPPED_KINDS = frozenset({"segments"})


def check_input(spec: InputSpec) -> None:
    """What can be said of an input without reading it: a format avrcl reads, the file
    there, a radius where the format has none (tractograms). An entry point checks this
    before it resolves the device, so a job that cannot read its inputs says so first."""
    check_spec(spec)
    reader = _READERS[spec.kind]  # (an unknown extension is refused here, before the file)
    if not os.path.isfile(spec.path):
        raise InputError(str(spec.path), None, "no such file")
    if reader is read_tractogram:
        check_tractogram_spec(spec)


def read_chunks(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
    tap: Tap | None = None,
    buffers: int = 1,
    colour: bool = True,
) -> Iterator[Chunk]:
    """Chunks of any supported file, the format chosen by :attr:`InputSpec.kind`.

    Chunks are not validated record by record: pass them through :func:`validate`.
    For a format in :data:`TAPPED_KINDS` only: ``tap``, fed the bytes read, and
    ``buffers``, chunk buffers used in turn (see :func:`read_npy_segments`); other
    readers reuse theirs from chunk to chunk. With the spec's ``colouring`` (and
    ``colour``), each segment's material becomes its palette material
    (:func:`colour_chunk`); ``colour=False`` carries the scalar field only (the range
    pre-pass, :func:`avrcl.io.colour.scalar_range`).
    """
    check_input(spec)
    path = str(spec.path)
    reader = _READERS[spec.kind]
    if (tap is not None or buffers != 1) and spec.kind not in TAPPED_KINDS:
        raise ValueError(f"{path}: the {spec.kind} reader takes neither a tap nor buffers")
    try:
        extra: dict[str, Any] = {"tap": tap, "buffers": buffers} if spec.kind in TAPPED_KINDS else {}
        chunks = reader(spec, chunk_segments, skip_invalid, skipped, **extra)
        if spec.colouring is None:
            yield from chunks
            return
        for chunk in chunks:
            chunk = finite_scalars(spec, chunk, skip_invalid, skipped)
            if colour:
                colour_chunk(spec, chunk)
            yield chunk
    except OSError as exc:
        raise InputError(path, None, f"cannot read: {exc}") from exc


def finite_scalars(spec: InputSpec, chunk: Chunk, skip_invalid: bool,
                   skipped: Counter[str] | None) -> Chunk:
    """``chunk`` without its segments of a non-finite scalar (counted as ``non_finite``
    with ``skip_invalid``; else an InputError naming the first one's record)."""
    if chunk.scalar is None:
        return chunk
    bad = ~np.isfinite(chunk.scalar)
    if not bad.any():
        return chunk
    i = int(np.flatnonzero(bad)[0])
    if not skip_invalid:
        raise InputError(str(spec.path), chunk.record(i),
                         f"{NON_FINITE}: scalar {spec.scalar_field!r} is {chunk.scalar[i]!r}")
    if skipped is not None:
        skipped[NON_FINITE] += int(bad.sum())
    keep = np.flatnonzero(~bad)
    records = chunk.first + keep if chunk.records is None else chunk.records[keep]
    return Chunk(chunk.segments[keep], chunk.first, records, chunk.unit, chunk.scalar[keep])


def colour_chunk(spec: InputSpec, chunk: Chunk) -> None:
    """Give ``chunk``'s segments their palette materials, in place (docs/colour.md)."""
    assert spec.colouring is not None
    try:
        chunk.segments["material"] = spec.colouring.materials(chunk.segments, chunk.scalar)
    except SceneError as exc:
        raise InputError(str(spec.path), None, str(exc)) from None


_END = object()


def read_ahead(chunks: Iterator[Any], pool: Executor) -> Iterator[Any]:
    """``chunks``, each read on ``pool``'s thread while the caller works on the one
    before: reading then overlaps the caller's work (the reader must keep two buffers
    in turn, ``buffers=2``). The first is read from the call on, not from the first
    ``next``. Errors surface in order, when their chunk is asked for."""
    return _ahead(chunks, pool, pool.submit(next, chunks, _END))


def _ahead(chunks: Iterator[Any], pool: Executor, pending: Future[Any] | None) -> Iterator[Any]:
    # ``pending``: the read the pool's thread may be in, kept until its item is taken,
    # also while this thread waits for it: an exception raised in the wait (a signal's,
    # such as SIGTERM's Terminated) must still wait for the read before closing ``chunks``
    try:
        while pending is not None:
            item = pending.result()
            pending = None
            if item is _END:
                return
            pending = pool.submit(next, chunks, _END)
            yield item
    finally:
        # Not while the thread is inside the generator: closing it then would raise.
        if pending is not None and not pending.cancel():
            try:
                pending.result()
            except BaseException:  # noqa: BLE001 (the caller's own error is on its way)
                pass
        pending = None  # a failed future is not kept (its traceback holds this frame)
        close = getattr(chunks, "close", None)
        if close is not None:
            close()
