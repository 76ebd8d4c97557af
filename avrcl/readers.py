"""Line-data readers: chunked, lazy, validating (formats documented in docs/input-formats.md).

Every reader turns one input file into a stream of :class:`Chunk` s of at most
``chunk_segments`` segments in ``SEGMENT_DTYPE`` (world frame, world units), in file
order, without holding the whole file in memory (except VTK, whose readers load the
whole file). Problems of the file as a whole (a wrong dtype, a truncated file) are
found here; problems of single records (NaN, bad radius, zero length, outside the
bounds) by :func:`validate`. Either raises :class:`~avrcl.errors.InputError` naming
file, record and reason, or, with ``skip_invalid``, counts the skipped segments per
reason in a :class:`collections.Counter` (never drops one silently).

Formats, chosen by extension: ``.npy`` native segments, ``.npz`` native polylines,
``.tck`` (MRtrix) and ``.trk`` (TrackVis) through nibabel, ``.vtp``/``.vtk`` polylines
through the optional ``vtk`` package.
"""

from __future__ import annotations

import io
import os
import struct
import tokenize
import zipfile
import zlib
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Protocol

import numpy as np

from .astlock import read_npy_header
from .errors import InputError
from .hostmem import huge_empty
from .segments import SEGMENT_DTYPE

#: How to give an input a radius, for the formats that have none.
RADIUS_HINT = " (--radius R on the command line, radius = R in the job file's [[inputs]] entry)"

# Skip reasons, in the order a record is tested: a record bad in several ways is
# counted once, under the first.
NON_FINITE = "non_finite"  # NaN or Inf in a coordinate
BAD_RADIUS = "bad_radius"  # radius <= 0, NaN or Inf
ZERO_LENGTH = "zero_length"  # p0 == p1
OUT_OF_BOUNDS = "out_of_bounds"  # a point outside the stated bounds
BAD_TYPE = "bad_type"  # type or material outside 0..65535
TRUNCATED = "truncated"  # segments a truncated file declares but lacks
TRUNCATED_LINES = "truncated_lines"  # lines a truncated tractogram lacks (segments unknown)
WRONG_DTYPE = "wrong_dtype"  # segments of a file skipped whole for its dtype
REASONS = (
    NON_FINITE,
    BAD_RADIUS,
    ZERO_LENGTH,
    OUT_OF_BOUNDS,
    BAD_TYPE,
    TRUNCATED,
    TRUNCATED_LINES,
    WRONG_DTYPE,
)

FORMATS = {
    ".npy": "segments",
    ".npz": "polylines",
    ".tck": "tck",
    ".trk": "trk",
    ".vtp": "vtk",
    ".vtk": "vtk",
}

DEFAULT_CHUNK_SEGMENTS = 1 << 16


class Tap(Protocol):
    """What a reader hands the bytes it reads to (:class:`avrcl.checksums.StreamedChecksum`):
    ``feed(buf)`` in file order from the first byte, ``buf`` unchanged until the next
    ``feed`` or ``wait``; ``wait()`` before the reader reuses a buffer."""

    def feed(self, buf: bytes | memoryview, /) -> None: ...
    def wait(self) -> None: ...


@dataclass(frozen=True)
class InputSpec:
    """One input file of a partition job.

    ``line_type``: line type index given to its segments (``None``: the file's own
    ``type`` field where it has one, else 0). ``radius`` (world units): radius of every
    segment, overriding the file's (required for formats without radii: .tck, .trk,
    .vtp without a ``radius`` array). ``material``: material index (``None``: the
    file's ``material`` field, else the line type). ``format``: override of the
    format that the extension implies (one of ``FORMATS``' values).
    """

    path: str | os.PathLike[str]
    line_type: int | None = None
    radius: float | None = None
    material: int | None = None
    format: str | None = None

    @property
    def overrides(self) -> bool:
        """Whether the reader writes some of these values into the records."""
        return self.radius is not None or self.line_type is not None or self.material is not None

    @property
    def kind(self) -> str:
        if self.format is not None:
            if self.format not in FORMATS.values():
                raise InputError(str(self.path), None, f"unknown format {self.format!r}")
            return self.format
        ext = Path(self.path).suffix.lower()
        if ext not in FORMATS:
            known = ", ".join(sorted(FORMATS))
            raise InputError(str(self.path), None, f"unknown extension {ext!r} (known: {known})")
        return FORMATS[ext]


@dataclass
class Chunk:
    """Consecutive segments of one file.

    ``records``: per segment, the file's record it came from (segment index for .npy,
    line index for polylines and tractograms), for error messages; ``None`` means
    ``first + arange(len(segments))``. ``unit``: "segment" or "line".
    """

    segments: np.ndarray
    first: int
    records: np.ndarray | None = None
    unit: str = "segment"

    def record(self, i: int) -> int:
        return int(self.first + i if self.records is None else self.records[i])


def _u16(path: str, values: np.ndarray, what: str) -> None:
    v = np.asarray(values)
    if v.size and (v.min() < 0 or v.max() > 0xFFFF):
        raise InputError(path, None, f"{what} index outside 0..65535")


def _apply_spec(segs: np.ndarray, spec: InputSpec, has_type: bool, has_material: bool) -> None:
    """Overrides of the spec, in place (type before material: material defaults to type)."""
    if spec.radius is not None:
        segs["radius"] = spec.radius
    if spec.line_type is not None:
        segs["type"] = spec.line_type
    elif not has_type:
        segs["type"] = 0
    if spec.material is not None:
        segs["material"] = spec.material
    elif not has_material:
        segs["material"] = segs["type"]


def _check_spec(spec: InputSpec) -> None:
    p = str(spec.path)
    for what, v in (("line_type", spec.line_type), ("material", spec.material)):
        if v is not None and not (0 <= int(v) <= 0xFFFF):
            raise InputError(p, None, f"{what} {v} outside 0..65535")
    if spec.radius is not None and not (np.isfinite(spec.radius) and spec.radius > 0):
        raise InputError(p, None, f"radius option must be finite and > 0, got {spec.radius!r}")


# --------------------------------------------------------------------------- .npy


#: numpy's own limit on a .npy header's length (numpy.lib.format._MAX_HEADER_SIZE).
NPY_MAX_HEADER = 10000


def _read_npy_header(fp: BinaryIO, path: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, Fortran order and dtype of a .npy header; every parser failure is an InputError.

    The magic and the header length are read here, so that a length field of 4 GiB is
    refused before anything reads that many bytes (numpy would try), and numpy only
    parses the bounded header text.
    """
    try:
        magic = fp.read(8)
        if len(magic) < 8 or not magic.startswith(b"\x93NUMPY"):
            raise ValueError("not a .npy file (bad magic string)")
        version = (magic[6], magic[7])
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
        fmt = "<H" if version == (1, 0) else "<I"
        raw = fp.read(struct.calcsize(fmt))
        if len(raw) < struct.calcsize(fmt):
            raise ValueError("truncated header length")
        (n,) = struct.unpack(fmt, raw)
        if n > NPY_MAX_HEADER:
            raise ValueError(f"header of {n} bytes exceeds numpy's limit of {NPY_MAX_HEADER}")
        buf = io.BytesIO(raw + fp.read(n))
        return read_npy_header(buf, version[0])
    except (ValueError, OSError, SyntaxError, TypeError, EOFError, UnicodeDecodeError,
            tokenize.TokenError) as exc:
        raise InputError(path, None, f"not a readable .npy header: {exc}") from exc


def _segment_dtype_problem(dt: np.dtype) -> str | None:
    """Why a structured dtype is not a native segment record, or None when it is."""
    if dt.names is None:
        return f"expected a structured dtype with fields p0, p1, radius, got {dt}"
    for name in dt.names:
        # Python objects (pickled, or references) cannot be read as bytes, nor trusted.
        if dt.fields[name][0].hasobject:
            return f"field {name!r} holds Python objects ({dt.fields[name][0]}); a segment file holds numbers only"
    for name in ("p0", "p1"):
        if name not in dt.names:
            return f"missing field {name!r} (fields: {dt.names})"
        f = dt.fields[name][0]
        if f.shape != (3,) or f.base.kind != "f":
            return f"field {name!r} must be 3 floats, got {f}"
    if "radius" not in dt.names:
        return f"missing field 'radius' (fields: {dt.names})"
    f = dt.fields["radius"][0]
    if f.shape != () or f.kind != "f":
        return f"field 'radius' must be a float, got {f}"
    for name in ("type", "material"):
        if name in dt.names:
            f = dt.fields[name][0]
            if f.shape != () or f.kind not in "ui":
                return f"field {name!r} must be an integer, got {f}"
    return None


def _read_exact(fp: BinaryIO, buf: memoryview) -> int:
    """Fill ``buf`` from ``fp``; returns bytes read (less only at end of file)."""
    got = 0
    while got < len(buf):
        n = fp.readinto(buf[got:])  # type: ignore[attr-defined]
        if not n:
            break
        got += n
    return got


def read_npy_segments(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
    tap: Tap | None = None,
    buffers: int = 1,
) -> Iterator[Chunk]:
    """Chunks of a native ``.npy`` segment file (structured records, see docs).

    The chunks' arrays are ``buffers`` buffers used in turn: a chunk is valid until
    ``buffers`` more have been read (with 2, a consumer may read the next chunk ahead,
    :func:`read_ahead`); copy what you keep. ``tap``: given the file's bytes as they
    are read, in order from the first (see :class:`Tap`).
    """
    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    with open(path, "rb") as fp:
        shape, _fortran, dt = _read_npy_header(fp, path)
        start = fp.tell()
        if tap is not None:
            tap.feed(os.pread(fp.fileno(), start, 0))
        if len(shape) != 1:
            raise InputError(path, None, f"expected a 1-D array of records, got shape {shape}")
        n = int(shape[0])
        problem = _segment_dtype_problem(dt)
        if problem is not None:
            if not skip_invalid:
                raise InputError(path, None, f"wrong dtype: {problem}")
            skipped[WRONG_DTYPE] += n
            return
        size = os.fstat(fp.fileno()).st_size
        complete = (size - start) // dt.itemsize
        if complete < n:
            if not skip_invalid:
                raise InputError(
                    path,
                    int(complete),
                    f"truncated: header declares {n} records, file holds {complete} complete",
                )
            skipped[TRUNCATED] += n - int(complete)
            n = int(complete)
        elif size - start > n * dt.itemsize:
            # More bytes than the header declares: a header rewritten short, or two files
            # concatenated. Loading only the declared records would drop the rest unseen.
            raise InputError(path, n, f"the header declares {n} records but the file holds "
                                      f"{size - start - n * dt.itemsize} trailing bytes after them")
        names = dt.names or ()
        native = dt == SEGMENT_DTYPE
        cs = max(1, int(chunk_segments))
        # Page-aligned (a CPU OpenCL device reads it in place) in huge pages (it faults
        # in ten times faster than 4 KiB pages): avrcl.hostmem.
        nbuf = max(1, int(buffers))
        raws = [huge_empty(min(cs, max(n, 1)), dt) for _ in range(min(nbuf, -(-n // cs) or 1))]
        outs = raws if native else [huge_empty(len(raws[0]), SEGMENT_DTYPE) for _ in raws]
        done = 0
        turn = 0
        while done < n:
            k = min(cs, n - done)
            raw, out = raws[turn], outs[turn]
            turn = (turn + 1) % len(raws)
            if tap is not None:
                tap.wait()  # done with the buffer's last contents
            got = _read_exact(fp, memoryview(raw[:k].view(np.uint8)))
            if tap is not None and got:
                tap.feed(memoryview(raw.view(np.uint8))[:got])
            # An error found in a chunk is raised after the records before it have been
            # yielded: a consumer then meets the file's first bad record first, whatever
            # the chunk size.
            error: InputError | None = None
            if got < k * dt.itemsize:  # the file shrank under us
                kk = got // dt.itemsize
                if not skip_invalid:
                    error = InputError(path, done + kk, "truncated while reading")
                else:
                    skipped[TRUNCATED] += n - done - kk
                k, n = kk, done + kk
            drop = None
            first_bad = k
            if not native:
                seg = out[:k]
                seg["p0"] = raw["p0"][:k]
                seg["p1"] = raw["p1"][:k]
                seg["radius"] = raw["radius"][:k]
                for name in ("type", "material"):
                    if name in names:
                        v = raw[name][:k].astype(np.int64)
                        bad = (v < 0) | (v > 0xFFFF)
                        if bad.any():
                            if not skip_invalid:
                                i = int(np.flatnonzero(bad)[0])
                                if i < first_bad:
                                    first_bad = i
                                    error = InputError(path, done + i, f"{BAD_TYPE}: {name} outside 0..65535")
                            else:
                                drop = bad if drop is None else drop | bad
                            v = np.where(bad, 0, v)
                        seg[name] = v
            seg = out[:k]
            if tap is not None and native and spec.overrides:
                tap.wait()  # the overrides write into the bytes being hashed
            _apply_spec(seg, spec, "type" in names, "material" in names)
            if error is not None:
                if first_bad:
                    yield Chunk(seg[:first_bad], done)
                raise error
            if drop is None:
                yield Chunk(seg, done)
            else:
                skipped[BAD_TYPE] += int(drop.sum())
                keep = np.flatnonzero(~drop)
                yield Chunk(seg[keep], done, done + keep)
            done += k


# --------------------------------------------------------------------------- polylines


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
            self.shape, fortran, self.dtype = _read_npy_header(self.fp, self.path)  # type: ignore[arg-type]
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


def _segments_between(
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
    N == L); ``type``, ``material`` optional (L,) integers per line.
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
    seg_count = 0
    while p_done < n_pts:
        k = min(cs, n_pts - p_done)
        pts = pts_s.read(k)
        rp = rad_pt.read(k) if rad_pt is not None else None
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
        segs, seg_line = _segments_between(allp, lid, allr)
        if rad_scalar is not None:
            segs["radius"] = rad_scalar
        if "radius" in pl_buf:
            segs["radius"] = pl_buf["radius"][seg_line - line0]
        has = {name: name in pl_buf for name in ("type", "material")}
        drop = None
        error: InputError | None = None
        first_bad = len(segs)
        for name in ("type", "material"):
            if has[name]:
                v = pl_buf[name][seg_line - line0].astype(np.int64)
                bad = (v < 0) | (v > 0xFFFF)
                if bad.any():
                    if not skip_invalid:
                        i = int(np.flatnonzero(bad)[0])
                        if i < first_bad:
                            first_bad = i
                            error = InputError(path, int(seg_line[i]), f"{BAD_TYPE}: {name} outside 0..65535")
                    else:
                        drop = bad if drop is None else drop | bad
                    v = np.where(bad, 0, v)
                segs[name] = v
        _apply_spec(segs, spec, has["type"], has["material"])
        if error is not None:
            # The segments before the bad line first, as the .npy reader does: the
            # file's first bad record is met first, whatever the chunk size.
            before = seg_line < seg_line[first_bad]
            if before.any():
                yield Chunk(segs[before], seg_count, seg_line[before], "line")
            raise error
        n_made = len(segs)
        if drop is not None:
            skipped[BAD_TYPE] += int(drop.sum())
            segs, seg_line = segs[~drop], seg_line[~drop]
        if len(segs):
            yield Chunk(segs, seg_count, seg_line, "line")
        seg_count += n_made
        carry_pt = pts[-1:].copy()
        carry_r = None if rp is None else rp[-1:].copy()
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
) -> None:
    """Write the native polyline layout (uncompressed .npz); see :func:`read_npz_polylines`."""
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
    with open(path, "wb") as f:
        np.savez(f, **arrays)


# --------------------------------------------------------------------------- tractograms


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
    """
    import nibabel as nib  # a required dependency, imported late to keep imports light

    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    if spec.radius is None:
        raise InputError(path, None, "tractograms have no radii: give the input a radius option" + RADIUS_HINT)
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
    declared = hdr.get("count", hdr.get("nb_streamlines"))
    try:
        declared = int(declared) if declared is not None else None
    except (TypeError, ValueError):  # .tck may say "count: ?" or similar
        declared = None
    if path.lower().endswith(".trk"):
        # nibabel reports the streamlines it found, not the header's n_count, for a
        # cut-off file: read the declared count from the header itself.
        with open(path, "rb") as f:
            head = f.read(TRK_HEADER_BYTES)
        endian = "<" if struct.unpack("<i", head[996:1000])[0] == TRK_HEADER_BYTES else ">"
        declared = struct.unpack(endian + "i", head[988:992])[0]
    if declared == 0:
        declared = None  # TrackVis writes 0 when the count is unknown
    cs = max(2, int(chunk_segments))
    pts_list: list[np.ndarray] = []
    n_pts = 0
    line = 0
    first_line = 0
    seg_count = 0

    def flush() -> Chunk:
        nonlocal pts_list, n_pts, first_line, seg_count
        counts = np.fromiter((len(p) for p in pts_list), dtype=np.int64, count=len(pts_list))
        pts = np.concatenate(pts_list) if pts_list else np.zeros((0, 3), np.float32)
        lid = np.repeat(np.arange(first_line, first_line + len(counts)), counts)
        segs, seg_line = _segments_between(pts, lid, None)
        _apply_spec(segs, spec, False, False)
        chunk = Chunk(segs, seg_count, seg_line, "line")
        seg_count += len(segs)
        first_line += len(counts)
        pts_list, n_pts = [], 0
        return chunk

    it = iter(tf.streamlines)
    while True:
        if line == stop_at:  # never ask nibabel for the streamline whose count is corrupt
            skipped[TRUNCATED_LINES] += max(1, (declared or 0) - line)
            declared = None
            break
        try:
            s = next(it)
        except StopIteration:
            break
        except Exception as exc:  # a truncated file fails inside nibabel's parser
            if not skip_invalid:
                raise InputError(path, line, f"truncated or corrupt tractogram: {exc}") from exc
            skipped[TRUNCATED_LINES] += max(1, (declared or 0) - line)
            declared = None
            break
        pts_list.append(np.asarray(s, dtype=np.float32).reshape(-1, 3))
        n_pts += len(pts_list[-1])
        line += 1
        if n_pts >= cs:
            c = flush()
            if len(c.segments):
                yield c
    c = flush()
    if len(c.segments):
        yield c
    if declared is not None and line < declared:
        if not skip_invalid:
            raise InputError(path, line, f"truncated: header declares {declared} streamlines, file holds {line}")
        skipped[TRUNCATED_LINES] += declared - line


# --------------------------------------------------------------------------- VTK


def _vtk_arrays(path: str) -> dict[str, Any]:
    """Points, line cells and the radius/type/material arrays of a VTK file, as numpy.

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
    return out


_vtk_pool: Any = None  # one child process kept for VTK reads: it pays VTK's import once


def _vtk_arrays_isolated(path: str) -> dict[str, Any]:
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
        return _vtk_pool.submit(_vtk_arrays, path).result()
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
    ``material`` where present.
    """
    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    import importlib.util

    if importlib.util.find_spec("vtk") is None:
        raise InputError(path, None, "reading VTK files needs the optional 'vtk' package (pip install vtk)")
    if not os.path.exists(path):
        raise InputError(path, None, "no such file")
    d = _vtk_arrays_isolated(path)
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
    for name, v in (("type", type_line), ("material", mat_line)):
        if v is not None:
            _u16(path, v, name)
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
        _apply_spec(segs, spec, type_line is not None, mat_line is not None)
        if len(segs):
            yield Chunk(segs, seg_count, lines, "line")
        seg_count += len(segs)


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


def read_chunks(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
    tap: Tap | None = None,
    buffers: int = 1,
) -> Iterator[Chunk]:
    """Chunks of any supported file, the format chosen by :attr:`InputSpec.kind`.

    Chunks are not validated record by record: pass them through :func:`validate`.
    For a format in :data:`TAPPED_KINDS` only: ``tap``, fed the bytes read, and
    ``buffers``, chunk buffers used in turn (see :func:`read_npy_segments`); other
    readers reuse theirs from chunk to chunk.
    """
    _check_spec(spec)
    path = str(spec.path)
    reader = _READERS[spec.kind]
    if (tap is not None or buffers != 1) and spec.kind not in TAPPED_KINDS:
        raise ValueError(f"{path}: the {spec.kind} reader takes neither a tap nor buffers")
    if not os.path.isfile(path):
        raise InputError(path, None, "no such file")
    try:
        extra: dict[str, Any] = {"tap": tap, "buffers": buffers} if spec.kind in TAPPED_KINDS else {}
        yield from reader(spec, chunk_segments, skip_invalid, skipped, **extra)
    except OSError as exc:
        raise InputError(path, None, f"cannot read: {exc}") from exc


_END = object()


def read_ahead(chunks: Iterator[Any], pool: Executor) -> Iterator[Any]:
    """``chunks``, each read on ``pool``'s thread while the caller works on the one
    before: reading then overlaps the caller's work (the reader must keep two buffers
    in turn, ``buffers=2``). The first is read from the call on, not from the first
    ``next``. Errors surface in order, when their chunk is asked for."""
    return _ahead(chunks, pool, pool.submit(next, chunks, _END))


def _ahead(chunks: Iterator[Any], pool: Executor, nxt: Future[Any] | None) -> Iterator[Any]:
    try:
        while nxt is not None:
            fut, nxt = nxt, None  # a failed future is not kept (its traceback holds this frame)
            item = fut.result()
            del fut
            if item is _END:
                return
            nxt = pool.submit(next, chunks, _END)
            yield item
    finally:
        # Not while the thread is inside the generator: closing it then would raise.
        if nxt is not None and not nxt.cancel():
            try:
                nxt.result()
            except BaseException:  # noqa: BLE001 (the caller's own error is on its way)
                pass
        nxt = None
        close = getattr(chunks, "close", None)
        if close is not None:
            close()


def validate(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> np.ndarray:
    """The chunk's valid segments; raises on the first bad one unless ``skip_invalid``.

    Tests, in order: finite coordinates, radius finite and > 0, non-zero length, both
    ends inside the closed box ``[lo, hi]`` (world frame; skipped when ``lo`` is None).
    """
    return validate_cols(chunk, path, lo, hi, skip_invalid, skipped)[0]


def validate_cols(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`validate`, also returning the valid segments' ends as contiguous (3, n)
    float32 columns (numpy is some 10 times faster on these than on record fields)."""
    segs = chunk.segments
    c0 = np.ascontiguousarray(segs["p0"].T)
    c1 = np.ascontiguousarray(segs["p1"].T)
    ok = _valid(chunk, path, lo, hi, skip_invalid, skipped, c0, c1)
    if ok is None:
        return segs, c0, c1
    keep = np.flatnonzero(ok)
    return segs[keep], c0[:, keep], c1[:, keep]


def valid_mask(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> np.ndarray | None:
    """Which of the chunk's segments are valid (bool per segment), or None when all are.

    The tests, errors and counts of :func:`validate`, without copying the segments.
    """
    segs = chunk.segments
    return _valid(chunk, path, lo, hi, skip_invalid, skipped, segs["p0"].T, segs["p1"].T)


def _valid(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None,
    hi: np.ndarray | None,
    skip_invalid: bool,
    skipped: Counter[str] | None,
    c0: np.ndarray,
    c1: np.ndarray,
) -> np.ndarray | None:
    """The record tests of :func:`validate` on (3, n) ends ``c0``, ``c1``: None when every
    segment passes, else the bool mask of those that do (after raising or counting)."""
    segs = chunk.segments
    r = np.ascontiguousarray(segs["radius"])
    with np.errstate(invalid="ignore"):
        f = np.isfinite(c0) & np.isfinite(c1)
        fin = f[0] & f[1] & f[2]
        rad_ok = np.isfinite(r) & (r > 0)
        eq = c0 == c1
        nonzero = ~(eq[0] & eq[1] & eq[2])
        ok = fin & rad_ok & nonzero
        inside = None
        if lo is not None and hi is not None:
            lo_a = np.asarray(lo, dtype=np.float64)
            hi_a = np.asarray(hi, dtype=np.float64)
            # Compare in float32 when the bounds are float32 numbers (the usual case:
            # bounds scanned from the data); else in float64, exactly.
            if np.array_equal(lo_a.astype(np.float32), lo_a) and np.array_equal(hi_a.astype(np.float32), hi_a):
                lo_a, hi_a = lo_a.astype(np.float32), hi_a.astype(np.float32)
            lo_c, hi_c = lo_a[:, None], hi_a[:, None]
            m = (c0 >= lo_c) & (c0 <= hi_c) & (c1 >= lo_c) & (c1 <= hi_c)
            inside = m[0] & m[1] & m[2]
            ok &= inside
    if ok.all():
        return None
    reasons = [(NON_FINITE, ~fin), (BAD_RADIUS, fin & ~rad_ok), (ZERO_LENGTH, fin & rad_ok & ~nonzero)]
    if inside is not None:
        reasons.append((OUT_OF_BOUNDS, fin & rad_ok & nonzero & ~inside))
    if not skip_invalid:
        i = int(np.flatnonzero(~ok)[0])
        reason = next(name for name, m in reasons if m[i])
        p0, p1 = segs["p0"], segs["p1"]
        detail = f"p0={p0[i].tolist()} p1={p1[i].tolist()} radius={float(r[i])!r}"
        if reason == OUT_OF_BOUNDS:
            detail += f" bounds=[{np.asarray(lo).tolist()}, {np.asarray(hi).tolist()}]"
        where = f" (segment {chunk.first + i} of the file)" if chunk.unit == "line" else ""
        raise InputError(path, chunk.record(i), f"{reason}: {detail}{where}")
    assert skipped is not None, "skip_invalid needs a Counter to count in"
    for name, m in reasons:
        k = int(m.sum())
        if k:
            skipped[name] += k
    return ok
