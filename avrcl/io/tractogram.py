"""MRtrix ``.tck`` and TrackVis ``.trk`` tractograms through nibabel, one polyline per streamline."""

from __future__ import annotations

import os
import struct
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..core.errors import InputError
from .inputs import (
    DEFAULT_CHUNK_SEGMENTS,
    RADIUS_HINT,
    TRUNCATED_LINES,
    Chunk,
    InputSpec,
    apply_spec,
    missing_field,
    segment_means,
)
from .polylines import segments_between
from .tck import TckLayout, tck_box, tck_header, tck_layout, tck_segments
from .tsf import read_tsf, tsf_path

#: Size of a TrackVis header (trackvis.org file format, version 2).
TRK_HEADER_BYTES = 1000


def _trk_count_beyond_file(path: str) -> int | None:
    """Index of the first streamline of a TrackVis file whose declared point count runs
    past the end of the file, else None.

    nibabel allocates ``n_points x record`` bytes per streamline as declared, so a
    corrupt count (2^30 points in a 1 kB file) would ask for gigabytes; this walk reads
    only the 4-byte counts (one seek per streamline), never the points.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(TRK_HEADER_BYTES)
        if len(head) < TRK_HEADER_BYTES:
            return 0
        endian = "<" if struct.unpack("<i", head[996:1000])[0] == TRK_HEADER_BYTES else ">"
        n_s = struct.unpack(endian + "h", head[36:38])[0]  # scalars per point
        n_p = struct.unpack(endian + "h", head[238:240])[0]  # properties per streamline
        off, line = TRK_HEADER_BYTES, 0
        count = struct.Struct(endian + "i")
        while off + 4 <= size:
            f.seek(off)
            (n,) = count.unpack(f.read(4))
            need = 4 + n * (3 + n_s) * 4 + n_p * 4
            if n < 0 or off + need > size:
                return line
            off += need
            line += 1
    return None


def check_tractogram_spec(spec: InputSpec) -> None:
    """A tractogram's lines carry no radius: the spec must give one."""
    if spec.radius is None:
        raise InputError(str(spec.path), None, "tractograms have no radii: give the input a radius option"
                         + RADIUS_HINT)


def tractogram_box(spec: InputSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """The box of a well-formed ``.tck``'s segment ends from its triplets
    (:func:`avrcl.io.tck.tck_box`), or None: then the bounds pass reads its segments,
    which also finds and reports whatever is wrong with the file."""
    path = str(spec.path)
    if not path.lower().endswith(".tck") or spec.radius is None:
        return None
    try:
        layout = tck_layout(path, _tck_header(path))
    except Exception:  # the segments' path reports it
        return None
    return None if layout is None else tck_box(path, layout)


def _tck_header(path: str) -> dict:
    """A ``.tck`` header's fields: :func:`avrcl.io.tck.tck_header` where it reads the
    header (no nibabel import), else nibabel's (which raises on a bad one)."""
    hdr = tck_header(path)
    if hdr is not None:
        return hdr
    import nibabel as nib

    return dict(nib.streamlines.load(path, lazy_load=True).header)


def read_tractogram(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> Iterator[Chunk]:
    """Chunks of an MRtrix ``.tck`` or TrackVis ``.trk`` file, loaded lazily by nibabel.

    Points are nibabel's RAS+ millimetres (world frame); the radius comes from the
    spec (tractograms carry none). A file with fewer streamlines than its header
    declares is truncated; the lost lines are counted under ``truncated_lines``.

    A scalar field (:attr:`InputSpec.scalar_field`): of a ``.trk``, a per-point scalar
    (averaged over each segment's ends) or a per-streamline property of that name, one
    value each, through nibabel; of a ``.tck``, the MRtrix ``.tsf`` file
    :func:`avrcl.io.tsf.tsf_path` names, whose tracks must match the streamlines point for point.
    """
    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    check_tractogram_spec(spec)
    cs = max(2, int(chunk_segments))
    # A plain .tck without a scalar field: header and data read here, nibabel not imported.
    fast = tck_header(path) if path.lower().endswith(".tck") and spec.scalar_field is None else None
    layout = tck_layout(path, fast) if fast is not None else None
    if fast is not None and layout is not None:
        count = [0]
        yield from _tck_chunks(path, layout, spec, cs, count)
        _check_declared(path, _declared_count(fast), count[0], skip_invalid, skipped)
        return

    import nibabel as nib  # a required dependency, imported late to keep imports light

    if path.lower().endswith(".trk") and os.path.getsize(path) < TRK_HEADER_BYTES:
        # nibabel may read a cut-off TrackVis header as an empty tractogram
        raise InputError(path, None, f"truncated: a .trk header is {TRK_HEADER_BYTES} bytes, "
                                     f"the file has {os.path.getsize(path)}")
    stop_at = _trk_count_beyond_file(path) if path.lower().endswith(".trk") else None
    if stop_at is not None and not skip_invalid:
        raise InputError(path, stop_at, "the streamline's point count runs past the end of the file "
                                        "(truncated or corrupt .trk)")
    try:
        tf = nib.streamlines.load(path, lazy_load=True)
    except Exception as exc:  # nibabel raises many types for bad headers
        raise InputError(path, None, f"not a readable tractogram: {exc}") from exc
    hdr = tf.header
    declared = _declared_count(hdr)
    if path.lower().endswith(".trk"):
        # nibabel reports the streamlines it found, not the header's n_count, for a
        # cut-off file: read the declared count from the header itself.
        with open(path, "rb") as f:
            head = f.read(TRK_HEADER_BYTES)
        endian = "<" if struct.unpack("<i", head[996:1000])[0] == TRK_HEADER_BYTES else ">"
        declared = struct.unpack(endian + "i", head[988:992])[0]
    if declared == 0:
        declared = None  # TrackVis writes 0 when the count is unknown
    field = spec.scalar_field
    items, values = _scalar_source(tf, path, field)
    # Well formed and no scalar field: read with numpy, no Python step per streamline.
    layout = tck_layout(path, hdr) if path.lower().endswith(".tck") and field is None else None
    count = [0]
    if layout is not None:
        yield from _tck_chunks(path, layout, spec, cs, count)
    else:
        yield from _nibabel_chunks(tf, path, spec, cs, stop_at, declared, skip_invalid, skipped, count,
                                   field, items, values)
        if count[1:]:
            declared = None  # cut short, and the lines lost counted already
    _check_declared(path, declared, count[0], skip_invalid, skipped)


def _declared_count(hdr: Any) -> int | None:
    """The streamline count a header declares, or None (absent, or "count: ?" and the like)."""
    declared = hdr.get("count", hdr.get("nb_streamlines"))
    try:
        return int(declared) if declared is not None else None
    except (TypeError, ValueError):
        return None


def _check_declared(path: str, declared: int | None, line: int, skip_invalid: bool, skipped: Counter[str]) -> None:
    """Fewer streamlines than declared: an error, or counted under ``truncated_lines``."""
    if declared is not None and line < declared:
        if not skip_invalid:
            raise InputError(path, line, f"truncated: header declares {declared} streamlines, file holds {line}")
        skipped[TRUNCATED_LINES] += declared - line


def _tck_chunks(path: str, layout: TckLayout, spec: InputSpec, cs: int, count: list[int]) -> Iterator[Chunk]:
    """Chunks of a well-formed ``.tck`` (:mod:`avrcl.io.tck`); ``count[0]``: the
    streamlines read, once done."""
    seg_count = 0
    for segs, seg_line, started in tck_segments(path, layout, cs):
        count[0] = started
        if len(segs):
            apply_spec(segs, spec, False, False)
            yield Chunk(segs, seg_count, seg_line, "line")
            seg_count += len(segs)


def _nibabel_chunks(tf: object, path: str, spec: InputSpec, cs: int, stop_at: int | None, declared: int | None,
                    skip_invalid: bool, skipped: Counter[str], count: list[int], field: str | None,
                    items: Iterator[object] | None, values: Iterator[np.ndarray] | None) -> Iterator[Chunk]:
    """Chunks of nibabel's streamlines, one Python step each (``.trk``, a ``.tck`` with a
    scalar field, or one not well formed at its ends, whose errors nibabel finds);
    ``count[0]``: the streamlines read, and a second entry when the lines lost were counted."""
    pts_list: list[np.ndarray] = []
    val_list: list[np.ndarray] = []
    n_pts = 0
    line = 0
    first_line = 0
    seg_count = 0

    def flush() -> Chunk:
        nonlocal pts_list, val_list, n_pts, first_line, seg_count
        counts = np.fromiter((len(p) for p in pts_list), dtype=np.int64, count=len(pts_list))
        pts = np.concatenate(pts_list) if pts_list else np.zeros((0, 3), np.float32)
        lid = np.repeat(np.arange(first_line, first_line + len(counts)), counts)
        segs, seg_line = segments_between(pts, lid, None)
        apply_spec(segs, spec, False, False)
        scal = None
        if field is not None:
            scal = segment_means(np.concatenate(val_list) if val_list else np.zeros(0), lid)
        chunk = Chunk(segs, seg_count, seg_line, "line", scal)
        seg_count += len(segs)
        first_line += len(counts)
        pts_list, val_list, n_pts = [], [], 0
        return chunk

    it = iter(tf.streamlines) if items is None else items
    while True:
        if line == stop_at:  # never ask nibabel for the streamline whose count is corrupt
            skipped[TRUNCATED_LINES] += max(1, (declared or 0) - line)
            count.append(1)  # the lines lost are counted: no check of the declared count
            break
        try:
            s = next(it)
        except StopIteration:
            break
        except Exception as exc:  # a truncated file fails inside nibabel's parser
            if not skip_invalid:
                raise InputError(path, line, f"truncated or corrupt tractogram: {exc}") from exc
            skipped[TRUNCATED_LINES] += max(1, (declared or 0) - line)
            count.append(1)  # the lines lost are counted: no check of the declared count
            break
        if items is not None:
            s, v = _item_values(s, field, path, line)  # type: ignore[arg-type]
            val_list.append(v)
        elif values is not None:
            v = next(values, None)
            if v is None or len(v) != len(s):
                raise InputError(path, line, f"the streamline has {len(s)} points but its track in the scalar "
                                             f"file has {'none' if v is None else len(v)}")
            val_list.append(v)
        pts_list.append(np.asarray(s, dtype=np.float32).reshape(-1, 3))
        n_pts += len(pts_list[-1])
        line += 1
        count[0] = line
        if n_pts >= cs:
            c = flush()
            if len(c.segments):
                yield c
    c = flush()
    if len(c.segments):
        yield c


def _scalar_source(tf: object, path: str, field: str | None) -> tuple[Iterator[object] | None, Iterator[np.ndarray] | None]:
    """Where a tractogram's scalar field comes from: nibabel's items (``.trk`` scalars and
    properties), or the tracks of a ``.tsf`` file (``.tck``); (None, None) without a field."""
    if field is None:
        return None, None
    if path.lower().endswith(".trk"):
        t = tf.tractogram  # type: ignore[attr-defined]
        has = list(t.data_per_point.keys()) + list(t.data_per_streamline.keys())
        if field not in has:
            raise missing_field(path, field, has)
        return iter(t), None
    tsf, cands = tsf_path(path, field)
    if not os.path.isfile(tsf):
        raise InputError(path, None, f"no track scalar file for field {field!r}: looked for "
                                     f"{' and '.join(cands)}")
    return None, read_tsf(tsf)


def _item_values(item: object, field: str, path: str, line: int) -> tuple[np.ndarray, np.ndarray]:
    """The points of a nibabel TractogramItem and its field per point (a property repeated)."""
    pts = np.asarray(item.streamline)  # type: ignore[attr-defined]
    per_point = item.data_for_points  # type: ignore[attr-defined]
    if field in per_point:
        v = np.asarray(per_point[field], dtype=np.float64)
    else:
        v = np.asarray(item.data_for_streamline[field], dtype=np.float64)  # type: ignore[attr-defined]
        v = np.repeat(v.reshape(-1)[:1], len(pts)) if v.size == 1 else v
    if v.ndim > 1 and v.shape[-1] == 1:
        v = v[..., 0]
    if v.shape != (len(pts),):
        raise InputError(path, line, f"scalar field {field!r} must be one value per point or streamline, "
                                     f"got shape {v.shape} for {len(pts)} points")
    return pts, v
