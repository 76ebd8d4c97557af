"""What the readers share: an input's spec (:class:`InputSpec`), the :class:`Chunk` they yield, the skip reasons, the formats by extension."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ..core.errors import InputError
from ..core.segments import SEGMENT_DTYPE

if TYPE_CHECKING:
    from ..core.colour import Colouring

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
    """What a reader hands the bytes it reads to (:class:`avrcl.io.checksums.StreamedChecksum`):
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
    format that the extension implies (one of ``FORMATS``' values). ``colouring``: the
    palette materials its segments get by direction or by a scalar field
    (:class:`avrcl.core.colour.Colouring`, docs/colour.md; None: materials as above); a
    scalar field is then carried per segment (:attr:`Chunk.scalar`).
    """

    path: str | os.PathLike[str]
    line_type: int | None = None
    radius: float | None = None
    material: int | None = None
    format: str | None = None
    colouring: Colouring | None = None

    @property
    def overrides(self) -> bool:
        """Whether the reader writes some of these values into the records."""
        return (self.radius is not None or self.line_type is not None or self.material is not None
                or self.colouring is not None)

    @property
    def scalar_field(self) -> str | None:
        """The scalar field the reader must carry per segment (None: none)."""
        return None if self.colouring is None else self.colouring.field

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
    ``first + arange(len(segments))``. ``unit``: "segment" or "line". ``scalar``: the
    input's scalar field per segment (float64; per-point values averaged over the
    segment's two ends), when its spec asks for one (:attr:`InputSpec.scalar_field`).
    """

    segments: np.ndarray
    first: int
    records: np.ndarray | None = None
    unit: str = "segment"
    scalar: np.ndarray | None = None

    def record(self, i: int) -> int:
        return int(self.first + i if self.records is None else self.records[i])


def check_u16(path: str, values: np.ndarray, what: str) -> None:
    """Raise :class:`InputError` if any of ``values`` (type or material indices) lies outside 0..65535."""
    v = np.asarray(values)
    if v.size and (v.min() < 0 or v.max() > 0xFFFF):
        raise InputError(path, None, f"{what} index outside 0..65535")


def store_u16(segs: np.ndarray, columns: list[tuple[str, np.ndarray]],
              skip_invalid: bool) -> tuple[tuple[int, str] | None, np.ndarray | None]:
    """Store each ``(name, values)`` of ``columns`` (type, material) in ``segs[name]``,
    values outside 0..65535 as 0.

    Returns the first bad segment, ``(index, reason)`` (the lowest index over the
    columns, the earlier column on a tie; None when none is bad or with
    ``skip_invalid``), and with ``skip_invalid`` the mask of the segments to drop (None
    when none is bad).
    """
    first: tuple[int, str] | None = None
    drop = None
    for name, values in columns:
        v = values.astype(np.int64)
        bad = (v < 0) | (v > 0xFFFF)
        if bad.any():
            if not skip_invalid:
                i = int(np.flatnonzero(bad)[0])
                if first is None or i < first[0]:
                    first = (i, f"{BAD_TYPE}: {name} outside 0..65535")
            else:
                drop = bad if drop is None else drop | bad
            v = np.where(bad, 0, v)
        segs[name] = v
    return first, drop


def apply_spec(segs: np.ndarray, spec: InputSpec, has_type: bool, has_material: bool) -> None:
    """Overrides of the spec, in place (type before material: material defaults to type)."""
    line_type = spec.line_type if spec.line_type is not None else (None if has_type else 0)
    material = spec.material if spec.material is not None else (None if has_material else line_type)
    if spec.radius is not None and line_type is not None and material is not None and _fill_tail(
            segs, spec.radius, line_type, material):
        return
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


def _fill_tail(segs: np.ndarray, radius: float, line_type: int, material: int) -> bool:
    """Set every record's radius, type and material, the record's last 8 bytes, with one
    64-bit store a record (4x faster than three strided field stores: a .tck's records
    get all three from the spec); False, doing nothing, where the records are not one
    contiguous ``SEGMENT_DTYPE`` array."""
    if segs.dtype != SEGMENT_DTYPE or not segs.flags.c_contiguous or len(segs) == 0:
        return False
    at = SEGMENT_DTYPE.fields["radius"][1]
    one = np.zeros(1, SEGMENT_DTYPE)
    one["radius"], one["type"], one["material"] = radius, line_type, material
    tail = np.ndarray((1,), np.uint64, one, at)[0]  # those 8 bytes, whatever the byte order
    np.ndarray((len(segs),), np.uint64, segs, at, (SEGMENT_DTYPE.itemsize,))[:] = tail
    return True


def missing_field(path: str, field: str, has: object) -> InputError:
    """The error for a scalar field the file lacks, naming the fields it has."""
    names = sorted(str(n) for n in has)  # type: ignore[attr-defined]
    return InputError(path, None, f"no scalar field {field!r} in the file (it has: {', '.join(names) or 'none'})")


def segment_means(values: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Per-segment means (float64) of per-point ``values`` (n,), for the segments that
    :func:`avrcl.io.polylines.segments_between` makes from points of lines ``line`` (n,)."""
    keep = np.flatnonzero(line[1:] == line[:-1]) if len(line) > 1 else np.zeros(0, np.int64)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    return 0.5 * (v[keep] + v[keep + 1])


def check_spec(spec: InputSpec) -> None:
    """Check an input's own options (line type, material, radius); :class:`InputError` naming the file if one is out of range."""
    p = str(spec.path)
    for what, v in (("line_type", spec.line_type), ("material", spec.material)):
        if v is not None and not (0 <= int(v) <= 0xFFFF):
            raise InputError(p, None, f"{what} {v} outside 0..65535")
    if spec.radius is not None and not (np.isfinite(spec.radius) and spec.radius > 0):
        raise InputError(p, None, f"radius option must be finite and > 0, got {spec.radius!r}")


# --------------------------------------------------------------------------- .npy
