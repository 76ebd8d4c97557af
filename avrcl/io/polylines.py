"""Native ``.npz`` polyline files: a streaming reader of the zip members and the writer."""

from __future__ import annotations

import os
import zipfile
import zlib
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..core.errors import InputError
from ..core.segments import SEGMENT_DTYPE
from .inputs import (
    BAD_TYPE,
    DEFAULT_CHUNK_SEGMENTS,
    RADIUS_HINT,
    TRUNCATED_LINES,
    Chunk,
    InputSpec,
    apply_spec,
    missing_field,
    segment_means,
    store_u16,
)
from .npy import read_npy_header

# What zipfile raises on damaged or unsupported archives besides BadZipFile: unknown
# compression or features (NotImplementedError), encrypted members (RuntimeError),
# undecodable names (UnicodeDecodeError), short or corrupt member data (EOFError, zlib.error).
_ZIP_ERRORS = (zipfile.BadZipFile, NotImplementedError, RuntimeError, UnicodeDecodeError, EOFError,
               zlib.error)


class _NpyStream:
    """Sequential row reader of one ``.npy`` member of a zip archive."""

    def __init__(self, zf: zipfile.ZipFile, member: str, path: str) -> None:
        self.path = f"{path}[{member}]"
        self.fp = zf.open(member)
        try:
            self.shape, fortran, self.dtype = read_npy_header(self.fp, self.path)  # type: ignore[arg-type]
            if fortran and len(self.shape) > 1:
                raise InputError(self.path, None, "Fortran-ordered arrays are not supported")
        except BaseException:
            self.fp.close()  # refused: no descriptor may outlive the error
            raise
        self.rows = int(self.shape[0]) if self.shape else 1
        self.row_shape = tuple(self.shape[1:])
        self.done = 0

    def read(self, n: int) -> np.ndarray:
        n = min(n, self.rows - self.done)
        item = int(np.prod(self.row_shape, dtype=np.int64)) * self.dtype.itemsize
        want = n * item
        data = self.fp.read(want)
        if len(data) < want:
            raise InputError(self.path, self.done + len(data) // max(item, 1), "truncated member")
        self.done += n
        return np.frombuffer(data, dtype=self.dtype).reshape((n, *self.row_shape))

    def close(self) -> None:
        self.fp.close()


def segments_between(
    pts: np.ndarray,
    line: np.ndarray,
    rad_pt: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Segments joining consecutive points of the same line; returns (segments, line ids).

    ``pts`` (n, 3) points in order, ``line`` (n,) their line index, ``rad_pt`` optional
    per-point radius (a segment gets the mean of its two ends).
    """
    keep = np.flatnonzero(line[1:] == line[:-1]) if len(line) > 1 else np.zeros(0, np.int64)
    segs = np.empty(len(keep), dtype=SEGMENT_DTYPE)
    segs["p0"] = pts[keep]
    segs["p1"] = pts[keep + 1]
    if rad_pt is not None:
        segs["radius"] = 0.5 * (rad_pt[keep].astype(np.float64) + rad_pt[keep + 1])
    return segs, line[keep]


def read_npz_polylines(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> Iterator[Chunk]:
    """Chunks of a native ``.npz`` polyline file, streamed member by member.

    Layout: ``points`` (N, 3) float; ``offsets`` (L+1,) integer, ``offsets[0] == 0``,
    non-decreasing, ``offsets[-1] == N``, line ``i`` is ``points[offsets[i]:offsets[i+1]]``;
    ``radius`` optional: scalar, (N,) per point or (L,) per line (per point wins when
    N == L); ``type``, ``material`` optional (L,) integers per line. A scalar field
    (:attr:`InputSpec.scalar_field`) is a member of that name, (N,) numbers per point
    (a segment gets the mean of its two ends) or (L,) per line (per point wins when N == L).
    """
    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    try:
        zf = zipfile.ZipFile(path)
    except _ZIP_ERRORS as exc:
        if not skip_invalid:
            raise InputError(path, None, f"truncated or not a .npz archive: {exc}") from exc
        skipped[TRUNCATED_LINES] += 1  # the number of lines lost is unknown; one file
        return
    with zf:
        try:
            names = {n.removesuffix(".npy"): n for n in zf.namelist()}
        except _ZIP_ERRORS as exc:
            raise InputError(path, None, f"corrupt .npz directory: {exc}") from exc
        for need in ("points", "offsets"):
            if need not in names:
                raise InputError(path, None, f"polyline .npz needs member {need!r}, has {sorted(names)}")
        streams: list[_NpyStream] = []
        try:
            yield from _polyline_stream(zf, names, path, spec, chunk_segments, skip_invalid, skipped, streams)
        except _ZIP_ERRORS as exc:
            if not skip_invalid:
                raise InputError(path, None, f"truncated or corrupt .npz: {exc}") from exc
            skipped[TRUNCATED_LINES] += 1
        finally:
            for s in streams:
                s.close()


def _polyline_stream(
    zf: zipfile.ZipFile,
    names: dict[str, str],
    path: str,
    spec: InputSpec,
    chunk_segments: int,
    skip_invalid: bool,
    skipped: Counter[str],
    streams: list[_NpyStream],
) -> Iterator[Chunk]:
    pts_s = _NpyStream(zf, names["points"], path)
    off_s = _NpyStream(zf, names["offsets"], path)
    streams += [pts_s, off_s]
    n_pts, n_lines = pts_s.rows, off_s.rows - 1
    if pts_s.row_shape != (3,) or pts_s.dtype.kind != "f":
        raise InputError(path, None, f"wrong dtype: points must be (N, 3) floats, got {pts_s.dtype} {pts_s.shape}")
    if len(off_s.shape) != 1 or off_s.dtype.kind not in "ui" or n_lines < 0:
        raise InputError(path, None, f"wrong dtype: offsets must be (L+1,) integers, got {off_s.dtype} {off_s.shape}")
    per_line: dict[str, _NpyStream] = {}
    rad_pt: _NpyStream | None = None
    rad_scalar: float | None = None
    if "radius" in names and spec.radius is None:
        r = _NpyStream(zf, names["radius"], path)
        streams.append(r)
        if r.dtype.kind != "f" or len(r.shape) > 1:
            raise InputError(path, None, f"wrong dtype: radius must be float, scalar or 1-D, got {r.dtype} {r.shape}")
        if r.shape == ():
            rad_scalar = float(r.read(1).reshape(()))
        elif r.rows == n_pts:
            rad_pt = r
        elif r.rows == n_lines:
            per_line["radius"] = r
        else:
            raise InputError(path, None, f"radius has {r.rows} values; expected 1, {n_pts} (points) or {n_lines} (lines)")
    elif spec.radius is None:
        raise InputError(path, None, "no radius in the file: give the input a radius option" + RADIUS_HINT)
    field = spec.scalar_field
    sc_pt: _NpyStream | None = None
    if field is not None:
        if field not in names or field in ("points", "offsets"):
            raise missing_field(path, field, set(names) - {"points", "offsets"})
        f = _NpyStream(zf, names[field], path)
        streams.append(f)
        if f.dtype.kind not in "fiu" or len(f.shape) != 1 or f.rows not in (n_pts, n_lines):
            raise InputError(path, None, f"scalar field {field!r} must be ({n_pts},) per point or ({n_lines},) "
                                         f"per line numbers, got {f.dtype} {f.shape}")
        if f.rows == n_pts:
            sc_pt = f
        else:
            per_line["scalar"] = f
    for name in ("type", "material"):
        if name in names:
            s = _NpyStream(zf, names[name], path)
            streams.append(s)
            if s.dtype.kind not in "ui" or s.shape != (n_lines,):
                raise InputError(path, None, f"wrong dtype: {name} must be ({n_lines},) integers, got {s.dtype} {s.shape}")
            per_line[name] = s

    first_off = off_s.read(1).astype(np.int64)
    if n_lines >= 0 and (len(first_off) == 0 or first_off[0] != 0):
        raise InputError(path, 0, "offsets[0] must be 0")
    # Window of offsets: offs[i] is the start of line line0 + i; per-line values alike.
    offs = first_off
    line0 = 0
    pl_buf: dict[str, np.ndarray] = {k: s.read(0) for k, s in per_line.items()}
    lines_read = 0  # per-line values read so far
    cs = max(2, int(chunk_segments))
    p_done = 0
    carry_pt: np.ndarray | None = None  # last point of the previous chunk
    carry_r: np.ndarray | None = None
    carry_s: np.ndarray | None = None
    seg_count = 0
    while p_done < n_pts:
        k = min(cs, n_pts - p_done)
        pts = pts_s.read(k)
        rp = rad_pt.read(k) if rad_pt is not None else None
        sp = sc_pt.read(k) if sc_pt is not None else None
        hi_idx = p_done + k - 1  # last global point index in this chunk
        # Read offsets until the window covers the line of hi_idx completely.
        while offs[-1] <= hi_idx and off_s.done < off_s.rows:
            more = off_s.read(cs).astype(np.int64)
            joined = np.concatenate([offs[-1:], more])
            bad = np.flatnonzero(np.diff(joined) < 0)
            if len(bad):
                raise InputError(path, line0 + len(offs) - 1 + int(bad[0]), "offsets decrease")
            offs = np.concatenate([offs, more])
            take = min(len(more), n_lines - lines_read)
            for name, s in per_line.items():
                pl_buf[name] = np.concatenate([pl_buf[name], s.read(take)])
            lines_read += take
        if offs[-1] <= hi_idx and off_s.done >= off_s.rows:
            raise InputError(path, n_lines, f"offsets[-1] = {int(offs[-1])}, expected {n_pts} points")
        g0 = p_done if carry_pt is None else p_done - 1
        gidx = np.arange(g0, p_done + k, dtype=np.int64)
        lid = line0 + np.searchsorted(offs, gidx, side="right") - 1
        allp = pts if carry_pt is None else np.concatenate([carry_pt, pts])
        allr = None
        if rp is not None:
            allr = rp if carry_r is None else np.concatenate([carry_r, rp])
        segs, seg_line = segments_between(allp, lid, allr)
        scal = None
        if sp is not None:
            scal = segment_means(sp if carry_s is None else np.concatenate([carry_s, sp]), lid)
        elif "scalar" in pl_buf:
            scal = pl_buf["scalar"][seg_line - line0].astype(np.float64)
        if rad_scalar is not None:
            segs["radius"] = rad_scalar
        if "radius" in pl_buf:
            segs["radius"] = pl_buf["radius"][seg_line - line0]
        has = {name: name in pl_buf for name in ("type", "material")}
        cols = [(name, pl_buf[name][seg_line - line0]) for name in ("type", "material") if has[name]]
        bad, drop = store_u16(segs, cols, skip_invalid)
        apply_spec(segs, spec, has["type"], has["material"])
        if bad is not None:
            # The segments before the bad line first, as the .npy reader does: the
            # file's first bad record is met first, whatever the chunk size.
            first_bad, reason = bad
            before = seg_line < seg_line[first_bad]
            if before.any():
                yield Chunk(segs[before], seg_count, seg_line[before], "line",
                            None if scal is None else scal[before])
            raise InputError(path, int(seg_line[first_bad]), reason)
        n_made = len(segs)
        if drop is not None:
            skipped[BAD_TYPE] += int(drop.sum())
            segs, seg_line = segs[~drop], seg_line[~drop]
            scal = None if scal is None else scal[~drop]
        if len(segs):
            yield Chunk(segs, seg_count, seg_line, "line", scal)
        seg_count += n_made
        carry_pt = pts[-1:].copy()
        carry_r = None if rp is None else rp[-1:].copy()
        carry_s = None if sp is None else sp[-1:].copy()
        p_done += k
        # Drop lines that end before the last point; keep the window small.
        cut = int(np.searchsorted(offs, hi_idx, side="right")) - 1
        if cut > 0:
            offs = offs[cut:]
            line0 += cut
            for name in pl_buf:
                pl_buf[name] = pl_buf[name][cut:]
    # Remaining offsets must all equal n_pts (trailing empty lines are fine).
    while off_s.done < off_s.rows:
        more = off_s.read(cs)
        if np.any(more != n_pts):
            raise InputError(path, None, f"offsets exceed the {n_pts} points")
    if int(offs[-1]) != n_pts and n_pts > 0:
        raise InputError(path, n_lines, f"offsets[-1] = {int(offs[-1])}, expected {n_pts}")


def write_npz_polylines(
    path: str | os.PathLike[str],
    points: np.ndarray,
    offsets: np.ndarray,
    radius: np.ndarray | float | None = None,
    type_: np.ndarray | None = None,
    material: np.ndarray | None = None,
    scalars: dict[str, np.ndarray] | None = None,
) -> None:
    """Write the native polyline layout (uncompressed .npz); see :func:`read_npz_polylines`.
    ``scalars``: named fields, (N,) per point or (L,) per line, stored as float32."""
    arrays: dict[str, Any] = {
        "points": np.asarray(points, dtype=np.float32).reshape(-1, 3),
        "offsets": np.asarray(offsets, dtype=np.int64),
    }
    if radius is not None:
        arrays["radius"] = np.asarray(radius, dtype=np.float32)
    if type_ is not None:
        arrays["type"] = np.asarray(type_, dtype=np.uint16)
    if material is not None:
        arrays["material"] = np.asarray(material, dtype=np.uint16)
    for name, v in (scalars or {}).items():
        if name in arrays:
            raise ValueError(f"scalar field {name!r} would replace the member of that name")
        arrays[name] = np.asarray(v, dtype=np.float32).reshape(-1)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


# --------------------------------------------------------------------------- tractograms
