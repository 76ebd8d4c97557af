"""VTK ``.vtp``/``.vtk`` polylines through the optional ``vtk`` package, read in a child process."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..core.errors import InputError
from ..core.segments import SEGMENT_DTYPE
from .inputs import (
    DEFAULT_CHUNK_SEGMENTS,
    RADIUS_HINT,
    TRUNCATED_LINES,
    Chunk,
    InputSpec,
    apply_spec,
    check_u16,
    missing_field,
)

# --------------------------------------------------------------------------- VTK


def _vtk_arrays(path: str, field: str | None = None) -> dict[str, Any]:
    """Points, line cells and the radius/type/material arrays of a VTK file, as numpy;
    with ``field``, its point-data (``field_pt``) or cell-data (``field_line``) array
    and the names of the arrays there are (``field_names``).

    ``error`` is a reason string when VTK reports one. Runs in a child process (see
    :func:`_vtk_arrays_isolated`): VTK's C++ readers can crash on corrupt files.
    """
    import vtk  # type: ignore[import-untyped]
    from vtk.util import numpy_support  # type: ignore[import-untyped]

    reader = vtk.vtkXMLPolyDataReader() if path.lower().endswith(".vtp") else vtk.vtkPolyDataReader()
    errors: list[str] = []
    # VTK reports errors through events and its output window, not exceptions.
    messages = vtk.vtkStringOutputWindow()
    vtk.vtkOutputWindow.SetInstance(messages)
    reader.AddObserver("ErrorEvent", lambda obj, event: errors.append(event))
    reader.SetFileName(path)
    reader.Update()
    pd = reader.GetOutput()
    out: dict[str, Any] = {"error": None, "pts": None}
    if errors or pd is None or (hasattr(reader, "GetErrorCode") and reader.GetErrorCode()):
        text = messages.GetOutput().strip().splitlines()
        out["error"] = f"truncated or corrupt VTK file: {text[-1] if text else 'reader error'}"
        return out
    if pd.GetPoints() is None or pd.GetNumberOfLines() == 0:
        return out
    cells = pd.GetLines()
    offsets = numpy_support.vtk_to_numpy(cells.GetOffsetsArray()).astype(np.int64)
    n_lines = len(offsets) - 1
    # Line cells come after vertex cells in VTK's cell numbering; cell data of lines
    # therefore starts at GetNumberOfVerts().
    cell0 = pd.GetNumberOfVerts()

    def cell_array(name: str) -> np.ndarray | None:
        a = pd.GetCellData().GetArray(name)
        return None if a is None else np.array(numpy_support.vtk_to_numpy(a)[cell0 : cell0 + n_lines])

    rad = pd.GetPointData().GetArray("radius")
    out.update(
        pts=numpy_support.vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float32).reshape(-1, 3),
        offsets=offsets,
        conn=numpy_support.vtk_to_numpy(cells.GetConnectivityArray()).astype(np.int64),
        rad_pt=None if rad is None else numpy_support.vtk_to_numpy(rad).astype(np.float32).reshape(-1),
        rad_line=cell_array("radius"),
        type_line=cell_array("type"),
        mat_line=cell_array("material"),
    )
    if field is not None:
        f = pd.GetPointData().GetArray(field)
        out["field_pt"] = None if f is None else np.array(numpy_support.vtk_to_numpy(f))
        out["field_line"] = None if f is not None else cell_array(field)
        out["field_names"] = [pd.GetPointData().GetArrayName(i) for i in range(pd.GetPointData().GetNumberOfArrays())] \
            + [pd.GetCellData().GetArrayName(i) for i in range(pd.GetCellData().GetNumberOfArrays())]
    return out


_vtk_pool: Any = None  # one child process kept for VTK reads: it pays VTK's import once


def _vtk_arrays_isolated(path: str, field: str | None = None) -> dict[str, Any]:
    """:func:`_vtk_arrays` in a child process, so a crash of VTK's C++ reader on a corrupt
    file (seen under fuzzing: a segmentation fault) is an InputError, not the end of ours.
    The child is reused across files and replaced after a crash."""
    global _vtk_pool
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    if _vtk_pool is None:
        import atexit

        _vtk_pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))
        atexit.register(_vtk_pool.shutdown, wait=False)
    try:
        return _vtk_pool.submit(_vtk_arrays, path, field).result()
    except BrokenProcessPool:
        _vtk_pool.shutdown(wait=False)
        _vtk_pool = None
        return {"error": "the VTK reader crashed on this file (corrupt or not a VTK polydata file)",
                "pts": None}


def read_vtk_polylines(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> Iterator[Chunk]:
    """Chunks of the polylines (line cells) of a VTK ``.vtp`` (XML) or legacy ``.vtk`` file.

    Needs the optional ``vtk`` package; the whole file is loaded (VTK's readers do not
    stream). Radius: the spec's, else a point-data (mean of the ends) or cell-data
    array named ``radius``. Type and material: cell-data integer arrays ``type``,
    ``material`` where present. A scalar field (:attr:`InputSpec.scalar_field`): a
    point-data array of that name (a segment gets the mean of its ends) or else a
    cell-data array (per line), one component.
    """
    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    import importlib.util

    if importlib.util.find_spec("vtk") is None:
        raise InputError(path, None, "reading VTK files needs the optional 'vtk' package (pip install vtk)")
    if not os.path.exists(path):
        raise InputError(path, None, "no such file")
    field = spec.scalar_field
    d = _vtk_arrays_isolated(path, field)
    if d["error"] is not None:
        if not skip_invalid:
            raise InputError(path, None, d["error"])
        skipped[TRUNCATED_LINES] += 1
        return
    if d["pts"] is None:
        return
    pts, offsets, conn = d["pts"], d["offsets"], d["conn"]
    n_lines = len(offsets) - 1
    steps = np.diff(offsets)
    if len(offsets) == 0 or offsets[0] != 0 or offsets[-1] != len(conn) or np.any(steps < 0):
        first = int(np.flatnonzero(steps < 0)[0]) if np.any(steps < 0) else None
        raise InputError(path, first, "corrupt line cells: offsets must rise from 0 to the "
                                      f"connectivity's length {len(conn)}")
    bad = np.flatnonzero((conn < 0) | (conn >= len(pts)))
    if len(bad):  # the file's connectivity indexes points it does not have
        line = int(np.searchsorted(offsets, bad[0], side="right") - 1)
        raise InputError(path, line, f"line {line} refers to point {int(conn[bad[0]])}, "
                                     f"but the file has {len(pts)} points")
    rad_pt = None
    rad_line = None
    if spec.radius is None:
        rad_pt = d["rad_pt"]
        if rad_pt is None:
            rad_line = d["rad_line"]
            if rad_line is None:
                raise InputError(path, None, "no 'radius' array in the file: give the input a radius option" + RADIUS_HINT)
    type_line = d["type_line"]
    mat_line = d["mat_line"]
    f_pt = f_line = None
    if field is not None:
        f_pt, f_line = d["field_pt"], d["field_line"]
        if f_pt is None and f_line is None:
            raise missing_field(path, field, d["field_names"])
        arr = f_pt if f_pt is not None else f_line
        want = len(pts) if f_pt is not None else n_lines
        if arr.dtype.kind not in "fiu" or arr.reshape(len(arr), -1).shape != (want, 1):
            raise InputError(path, None, f"scalar field {field!r} must be one number per point or line, "
                                         f"got {arr.dtype} {arr.shape}")
        arr = arr.reshape(-1).astype(np.float64)
        f_pt, f_line = (arr, None) if f_pt is not None else (None, arr)
    for name, v in (("type", type_line), ("material", mat_line)):
        if v is not None:
            check_u16(path, v, name)
    # Connectivity position k starts a segment unless k + 1 starts a new cell.
    cell_of = np.repeat(np.arange(n_lines, dtype=np.int64), np.diff(offsets))
    cs = max(1, int(chunk_segments))
    seg_count = 0
    for a in range(0, max(len(conn) - 1, 0), cs):
        b = min(a + cs + 1, len(conn))
        k = np.arange(a, b - 1)
        k = k[cell_of[k] == cell_of[k + 1]]
        segs = np.empty(len(k), dtype=SEGMENT_DTYPE)
        segs["p0"] = pts[conn[k]]
        segs["p1"] = pts[conn[k + 1]]
        lines = cell_of[k]
        if rad_pt is not None:
            segs["radius"] = 0.5 * (rad_pt[conn[k]].astype(np.float64) + rad_pt[conn[k + 1]])
        elif rad_line is not None:
            segs["radius"] = rad_line[lines]
        if type_line is not None:
            segs["type"] = type_line[lines]
        if mat_line is not None:
            segs["material"] = mat_line[lines]
        apply_spec(segs, spec, type_line is not None, mat_line is not None)
        scal = None
        if f_pt is not None:
            scal = 0.5 * (f_pt[conn[k]] + f_pt[conn[k + 1]])
        elif f_line is not None:
            scal = f_line[lines]
        if len(segs):
            yield Chunk(segs, seg_count, lines, "line", scal)
        seg_count += len(segs)
