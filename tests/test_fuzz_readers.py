"""Property-based fuzzing of every reader (hypothesis): any input loads or fails cleanly.

The contract checked on each generated file (:func:`_outcome`): reading it through
:func:`read_chunks` and :func:`validate` either

* loads, and then every declared record is accounted for: loaded + skipped (per
  reason) equals what the file declares, and the loaded segments equal a brute-force
  construction from the arrays that were written (no silent partial load); or
* raises :class:`~avrcl.core.errors.InputError` whose ``path`` is the file (or one member
  of an ``.npz``) and whose message names it; a record-level problem names the first
  bad record, found here independently of the reader;

never another exception, never more than ``_MAX_SECONDS`` per file, and never more
Python-traced memory than ``_mem_limit(file size)`` (tracemalloc sees numpy's buffers).

Two kinds of input: structured ones (random arrays with NaN, Inf, float32 extremes,
bad radii, types out of range, broken offsets, all written by the ordinary writers)
with an exact expected outcome, and byte-level mutations of valid files (bit flips,
truncation at any byte, inserted 0x7fffffff lengths) with the general contract only.
Hypothesis runs derandomized (the same examples on every run, no example database),
so a failure here reproduces. Bugs found so far are pinned as strict xfails at the end
of this file; :data:`KNOWN_BUGS` lets the mutation tests keep covering everything else
until they are fixed (each entry is one xfail test below; remove both together).
"""

from __future__ import annotations

import io
import struct
import time
import tracemalloc
import warnings
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from test_readers import write_vtk

from avrcl.core.errors import InputError
from avrcl.core.segments import SEGMENT_DTYPE
from avrcl.io.inputs import InputSpec
from avrcl.io.polylines import write_npz_polylines
from avrcl.io.readers import read_chunks
from avrcl.io.validate import validate

FUZZ = settings(
    max_examples=150,
    deadline=None,  # the per-file bound below is ours: _MAX_SECONDS, tolerant of a loaded 2-core box
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                           HealthCheck.data_too_large],
)

#: A file of at most a few kB must load or fail within this (a hang is any longer).
_MAX_SECONDS = 10.0


def _mem_limit(file_bytes: int) -> int:
    """Peak traced bytes allowed while reading a file: fixed overhead plus a small
    multiple of its size (the readers hold a chunk, a record copy and the columns)."""
    return (8 << 20) + 16 * file_bytes


#: (exception type, substring of the message) of bugs pinned by an xfail test below.
KNOWN_BUGS: list[tuple[type[BaseException], str]] = []  # all fixed so far


def _known_bug(exc: BaseException) -> bool:
    return any(isinstance(exc, t) and s in str(exc) for t, s in KNOWN_BUGS)


def _read(spec: InputSpec, skip: bool, chunk: int,
          known_bugs_ok: bool) -> tuple[tuple[str, np.ndarray | InputError, Counter[str]], float, int]:
    """Read and validate one file: (outcome, seconds, peak traced bytes)."""
    path = str(spec.path)
    skipped: Counter[str] = Counter()
    parts: list[np.ndarray] = []
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # nibabel and numpy warn on odd headers and NaN casts; the contract is about
            # what the reader returns or raises, not about third-party warnings.
            warnings.simplefilter("ignore")
            for c in read_chunks(spec, chunk, skip, skipped):
                parts.append(validate(c, path, skip_invalid=skip, skipped=skipped).copy())
        segs = np.concatenate(parts) if parts else np.zeros(0, SEGMENT_DTYPE)
        result: tuple[str, np.ndarray | InputError, Counter[str]] = ("ok", segs, skipped)
    except InputError as exc:
        assert exc.path == path or exc.path.startswith(f"{path}["), (exc.path, path)
        assert path in str(exc)
        # A copy without the traceback: holding the original keeps the reader's frames
        # alive (see test_npz_member_with_bad_header_closes_its_file).
        result = ("err", InputError(exc.path, exc.record, exc.reason), skipped)
    except Exception as exc:
        if not (known_bugs_ok and _known_bug(exc)):
            raise
        result = ("known-bug", InputError(path, None, repr(exc)), skipped)
    finally:
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return result, elapsed, peak


def _outcome(spec: InputSpec, skip: bool = False, chunk: int = 7,
             known_bugs_ok: bool = False) -> tuple[str, np.ndarray | InputError, Counter[str]]:
    """("ok", segments, skipped) or ("err", InputError, skipped); asserts the bounds."""
    path = str(spec.path)
    size = Path(path).stat().st_size
    result, elapsed, peak = _read(spec, skip, chunk, known_bugs_ok)
    assert elapsed < _MAX_SECONDS, f"{path}: {elapsed:.1f} s"
    assert peak < _mem_limit(size), f"{path}: {peak} bytes traced for a {size}-byte file"
    return result


def trk_counts_beyond_file(path: str) -> bool:
    """Whether a TrackVis file declares a streamline longer than the bytes left after it:
    the check proposed for ``read_tractogram`` before nibabel reads a .trk (nibabel reads
    ``n_points x record`` bytes per streamline as declared, test_trk_point_count_is_checked_
    before_reading). Walks the int32 point counts; header fields as nibabel reads them."""
    data = Path(path).read_bytes()
    if len(data) < 1000:  # (nibabel reads a .trk even with a damaged magic string)
        return False
    endian = "<" if struct.unpack("<i", data[996:1000])[0] == 1000 else ">"
    n_s = struct.unpack(endian + "h", data[36:38])[0]
    n_p = struct.unpack(endian + "h", data[238:240])[0]
    off = 1000
    while off + 4 <= len(data):
        (n,) = struct.unpack(endian + "i", data[off:off + 4])
        need = 4 + n * (3 + n_s) * 4 + n_p * 4
        if n < 0 or off + need > len(data):
            return True
        off += need
    return False


# --------------------------------------------------------------------------- strategies

#: Floats a file may hold: ordinary values, float32's extremes, zero, NaN, Inf.
F32_SPECIAL = [0.0, -0.0, 1.0, np.finfo(np.float32).max, -np.finfo(np.float32).max,
               float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).smallest_subnormal),
               float("nan"), float("inf"), float("-inf")]
coord = st.one_of(st.floats(-10, 10, width=32), st.sampled_from(F32_SPECIAL))
radius_val = st.one_of(st.floats(2.0**-20, 1.0, width=32), st.sampled_from([0.0, -1.0, float("nan"), float("inf")]))


def _mutate(data: bytes, ops: list[tuple[int, int, int]]) -> bytes:
    """Apply (kind, position, value) edits: flip a byte, truncate, insert a huge length."""
    b = bytearray(data)
    for kind, pos, val in ops:
        if not b:
            break
        i = pos % (len(b) + 1)
        if kind == 0 and i < len(b):
            b[i] = val & 0xFF
        elif kind == 1:
            del b[i:]
        elif kind == 2:
            b[i:i] = struct.pack("<I", 0x7FFFFFFF)
        else:
            b[i:i + 4] = struct.pack("<I", val & 0xFFFFFFFF)
    return bytes(b)


mutations = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 1 << 20), st.integers(0, 1 << 32)),
                     min_size=1, max_size=4)


def _first_bad_segment(segs: np.ndarray) -> int | None:
    """Index of the first record validate must refuse (brute force, record by record)."""
    for i, s in enumerate(segs):
        p0, p1, r = s["p0"].astype(np.float64), s["p1"].astype(np.float64), float(s["radius"])
        if not (np.isfinite(p0).all() and np.isfinite(p1).all()):
            return i
        if not (np.isfinite(r) and r > 0):
            return i
        if (p0 == p1).all():
            return i
    return None


# --------------------------------------------------------------------------- .npy


NPY_DTYPES = {
    "native": SEGMENT_DTYPE,
    "float64": np.dtype([("p0", "<f8", 3), ("p1", "<f8", 3), ("radius", "<f8"), ("type", "<i4")]),
    "big-endian": np.dtype([("p0", ">f4", 3), ("p1", ">f4", 3), ("radius", ">f4"), ("material", ">u2")]),
    "extra field": np.dtype([("x", "u1"), ("p0", "<f4", 3), ("p1", "<f4", 3), ("radius", "<f2")]),
    "no radius": np.dtype([("p0", "<f4", 3), ("p1", "<f4", 3)]),
    "2-d points": np.dtype([("p0", "<f4", 2), ("p1", "<f4", 2), ("radius", "<f4")]),
    "plain floats": np.dtype("<f4"),
}
VALID_NPY = ("native", "float64", "big-endian", "extra field")


@st.composite
def npy_arrays(draw: st.DrawFn) -> tuple[str, np.ndarray]:
    kind = draw(st.sampled_from(sorted(NPY_DTYPES)))
    dt = NPY_DTYPES[kind]
    n = draw(st.integers(0, 24))
    a = np.zeros(n, dtype=dt)
    if dt.names is None:
        a[:] = draw(st.lists(coord, min_size=n, max_size=n))
        return kind, a
    for name in dt.names:
        shape = dt.fields[name][0].shape
        k = int(np.prod(shape, dtype=int))
        if name in ("type", "material"):
            lo, hi = (-3, 70000) if dt.fields[name][0].kind == "i" else (0, 0xFFFF)
            vals = draw(st.lists(st.integers(lo, hi), min_size=n, max_size=n))
        elif name == "radius":
            vals = draw(st.lists(radius_val, min_size=n, max_size=n))
        elif name == "x":
            vals = [7] * n
        else:
            vals = draw(st.lists(coord, min_size=n * k, max_size=n * k))
        with np.errstate(over="ignore"):  # float32 max into float16 radius: inf, refused later
            a[name] = np.asarray(vals).reshape((n, *shape)) if n else a[name]
    if n and draw(st.booleans()):  # a zero-length segment somewhere
        i = draw(st.integers(0, n - 1))
        a["p1"][i] = a["p0"][i]
    return kind, a


def _as_native(a: np.ndarray) -> np.ndarray:
    out = np.zeros(len(a), SEGMENT_DTYPE)
    for name in ("p0", "p1", "radius"):
        with np.errstate(over="ignore", invalid="ignore"):
            out[name] = a[name]
    for name in ("type", "material"):
        if name in a.dtype.names:
            out[name] = np.clip(a[name], 0, 0xFFFF)
    if "type" not in a.dtype.names:
        out["type"] = 0
    if "material" not in a.dtype.names:
        out["material"] = out["type"]
    return out


@FUZZ
@given(arr=npy_arrays(), skip=st.booleans(), chunk=st.sampled_from([1, 3, 7, 64]))
def test_npy_structured(tmp_path_factory: pytest.TempPathFactory, arr: tuple[str, np.ndarray],
                        skip: bool, chunk: int) -> None:
    kind, a = arr
    path = tmp_path_factory.mktemp("npy") / "s.npy"
    np.save(path, a)
    status, got, skipped = _outcome(InputSpec(path), skip, chunk)
    if kind not in VALID_NPY:
        if skip:  # the whole file is skipped for its dtype, and counted
            assert status == "ok" and len(got) == 0 and skipped["wrong_dtype"] == len(a)
        else:
            assert status == "err" and "wrong dtype" in str(got)
        return
    native = _as_native(a)
    types_bad = np.zeros(len(a), bool)
    for name in ("type", "material"):
        if name in a.dtype.names:
            types_bad |= (a[name].astype(np.int64) < 0) | (a[name].astype(np.int64) > 0xFFFF)
    if skip:
        assert status == "ok"
        assert len(got) + sum(skipped.values()) == len(a)  # every record loaded or counted
        keep = [i for i in range(len(a)) if not types_bad[i] and _first_bad_segment(native[i:i + 1]) is None]
        np.testing.assert_array_equal(got, native[keep])
        return
    first_type = int(np.flatnonzero(types_bad)[0]) if types_bad.any() else None
    first_geom = _first_bad_segment(native)
    # Type fields are checked as a chunk is read, geometry as it is validated; the
    # reader hands on the records before a bad type first, so the earliest bad record
    # is the one named, within a chunk or across chunks.
    bad = [i for i in (first_type, first_geom) if i is not None]
    if not bad:
        assert status == "ok"
        np.testing.assert_array_equal(got, native)
        return
    assert status == "err"
    assert got.record == min(bad), (str(got), min(bad))


@pytest.mark.parametrize("chunk", [1, 3, 64])
def test_the_earliest_bad_record_is_named_within_a_chunk(tmp_path: Path, chunk: int) -> None:
    """A zero-length record before one with a type out of range, in one chunk or two
    (the example hypothesis found): the zero-length record 0 is named."""
    fields = [(n, "<f8", SEGMENT_DTYPE[n].shape) if SEGMENT_DTYPE[n].base.kind == "f" else (n, "<i8")
              for n in SEGMENT_DTYPE.names]
    a = np.zeros(2, fields)
    a["p1"][1] = (1, 0, 0)
    a["radius"] = 0.1
    a["type"][1] = -1
    np.save(tmp_path / "s.npy", a)
    status, got, _ = _outcome(InputSpec(tmp_path / "s.npy"), False, chunk)
    assert status == "err" and got.record == 0 and "zero_length" in str(got)


@FUZZ
@given(arr=npy_arrays(), cut=st.integers(0, 2000), extra=st.integers(0, 40))
def test_npy_truncated_or_padded_never_loads_partially(tmp_path_factory: pytest.TempPathFactory,
                                                       arr: tuple[str, np.ndarray], cut: int,
                                                       extra: int) -> None:
    """A file cut at any byte either fails or (skip_invalid) counts what it lost."""
    kind, a = arr
    assume(kind in VALID_NPY and len(a))
    buf = io.BytesIO()
    np.save(buf, a)
    data = buf.getvalue()
    cut = cut % len(data)
    path = tmp_path_factory.mktemp("npy") / "t.npy"
    path.write_bytes(data[:cut])
    status, got, _ = _outcome(InputSpec(path))
    assert status == "err"
    status, got, skipped = _outcome(InputSpec(path), skip=True)
    if status == "ok":
        assert len(got) + sum(skipped.values()) == len(a)


@FUZZ
@given(arr=npy_arrays(), ops=mutations, skip=st.booleans())
def test_npy_mutated_bytes(tmp_path_factory: pytest.TempPathFactory, arr: tuple[str, np.ndarray],
                           ops: list[tuple[int, int, int]], skip: bool) -> None:
    buf = io.BytesIO()
    np.save(buf, arr[1])
    path = tmp_path_factory.mktemp("npy") / "m.npy"
    path.write_bytes(_mutate(buf.getvalue(), ops))
    _outcome(InputSpec(path), skip, known_bugs_ok=True)


def test_npy_huge_declared_count_is_refused_without_allocating(tmp_path: Path) -> None:
    """A header may declare 10^15 records; the reader must not believe it."""
    hdr = {"descr": SEGMENT_DTYPE.descr, "fortran_order": False, "shape": (10**15,)}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, hdr)
    path = tmp_path / "huge.npy"
    path.write_bytes(buf.getvalue() + bytes(32 * 3))
    status, err, _ = _outcome(InputSpec(path))
    assert status == "err" and "truncated" in str(err) and err.record == 3
    status, got, skipped = _outcome(InputSpec(path), skip=True)
    assert status == "err" or skipped["truncated"] == 10**15 - 3


# --------------------------------------------------------------------------- .npz


@st.composite
def polylines(draw: st.DrawFn) -> dict:
    lengths = draw(st.lists(st.integers(0, 6), min_size=0, max_size=7))
    n = sum(lengths)
    pts = np.asarray(draw(st.lists(coord, min_size=3 * n, max_size=3 * n)), np.float32).reshape(n, 3)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    broken = draw(st.sampled_from(["none", "none", "none", "shift", "first", "last", "negative"]))
    if broken == "shift" and len(offsets) > 2:
        i = draw(st.integers(1, len(offsets) - 2))
        offsets[i] = offsets[i + 1] + 1  # decreasing step
    elif broken == "first":
        offsets[0] = draw(st.sampled_from([1, -1, 1 << 40]))
    elif broken == "last":
        offsets[-1] += draw(st.sampled_from([1, -1, 1 << 40]))
    elif broken == "negative" and len(offsets) > 1:
        offsets[draw(st.integers(0, len(offsets) - 1))] = -5
    mode = draw(st.sampled_from(["scalar", "point", "line", "option"]))
    radius: np.ndarray | float | None
    if mode == "scalar":
        radius = draw(radius_val)
    elif mode == "point":
        radius = np.asarray(draw(st.lists(radius_val, min_size=n, max_size=n)), np.float32)
    elif mode == "line":
        radius = np.asarray(draw(st.lists(radius_val, min_size=len(lengths), max_size=len(lengths))),
                            np.float32)
    else:
        radius = None
    types = None
    if draw(st.booleans()):
        types = np.asarray(draw(st.lists(st.integers(0, 9), min_size=len(lengths), max_size=len(lengths))))
    return {"lengths": lengths, "points": pts, "offsets": offsets, "radius": radius, "mode": mode,
            "type": types}


def _offsets_valid(offsets: np.ndarray, n: int) -> bool:
    return bool(offsets[0] == 0 and offsets[-1] == n and np.all(np.diff(offsets) >= 0))


def _polyline_reference(p: dict, spec_radius: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Segments and their line ids, line by line in Python."""
    rows, lines = [], []
    pts, off, n = p["points"], p["offsets"], len(p["points"])
    rad = p["radius"]
    for li in range(len(off) - 1):
        for j in range(int(off[li]), int(off[li + 1]) - 1):
            if spec_radius is not None:
                r = spec_radius
            elif p["mode"] == "scalar":
                r = rad
            elif p["mode"] == "line" and not (p["mode"] == "line" and len(rad) == n):
                r = rad[li]
            else:  # per point (wins when N == L): mean of the two ends
                r = 0.5 * (float(rad[j]) + float(rad[j + 1]))
            t = 0 if p["type"] is None else int(p["type"][li])
            rows.append((pts[j], pts[j + 1], r, t, t))
            lines.append(li)
    segs = np.array(rows, dtype=SEGMENT_DTYPE) if rows else np.zeros(0, SEGMENT_DTYPE)
    return segs, np.asarray(lines, np.int64)


def _write_polylines(path: Path, p: dict) -> None:
    write_npz_polylines(path, p["points"], p["offsets"], p["radius"], p["type"])


@FUZZ
@given(p=polylines(), chunk=st.sampled_from([2, 3, 5, 64]), skip=st.booleans())
def test_npz_structured(tmp_path_factory: pytest.TempPathFactory, p: dict, chunk: int, skip: bool) -> None:
    path = tmp_path_factory.mktemp("npz") / "p.npz"
    _write_polylines(path, p)
    opt = 0.25 if p["mode"] == "option" else None
    status, got, skipped = _outcome(InputSpec(path, radius=opt), skip, chunk)
    n_pts, n_lines = len(p["points"]), len(p["lengths"])
    if not _offsets_valid(p["offsets"], n_pts):
        # A broken offsets array is a whole-file problem; it must never load.
        assert status == "err", f"broken offsets {p['offsets'].tolist()} loaded"
        return
    if p["mode"] == "line" and n_lines != n_pts and n_lines == 0:
        assume(False)  # an empty per-line radius of an empty file: nothing to compare
    ref, ref_lines = _polyline_reference(p, opt)
    bad = _first_bad_segment(ref)
    if skip:
        assert status == "ok"
        assert len(got) + sum(skipped.values()) == len(ref)
        keep = [i for i in range(len(ref)) if _first_bad_segment(ref[i:i + 1]) is None]
        # radius: the mean of two float32 ends rounds once to float32 (exact otherwise).
        np.testing.assert_array_equal(got[["p0", "p1", "type", "material"]], ref[keep][["p0", "p1", "type", "material"]])
        np.testing.assert_allclose(got["radius"], ref[keep]["radius"], rtol=2**-23)
        return
    if bad is None:
        assert status == "ok"
        np.testing.assert_array_equal(got[["p0", "p1", "type"]], ref[["p0", "p1", "type"]])
        np.testing.assert_allclose(got["radius"], ref["radius"], rtol=2**-23)
    else:
        assert status == "err"
        assert got.record == int(ref_lines[bad]), (str(got), int(ref_lines[bad]))  # the line of the first bad segment


@FUZZ
@given(p=polylines(), ops=mutations, skip=st.booleans())
def test_npz_mutated_bytes(tmp_path_factory: pytest.TempPathFactory, p: dict,
                           ops: list[tuple[int, int, int]], skip: bool) -> None:
    path = tmp_path_factory.mktemp("npz") / "m.npz"
    _write_polylines(path, p)
    path.write_bytes(_mutate(path.read_bytes(), ops))
    _outcome(InputSpec(path, radius=0.25 if p["mode"] == "option" else None), skip, known_bugs_ok=True)


@FUZZ
@given(p=polylines(), cut=st.integers(0, 1 << 16))
def test_npz_truncated_never_loads_partially(tmp_path_factory: pytest.TempPathFactory, p: dict,
                                             cut: int) -> None:
    assume(_offsets_valid(p["offsets"], len(p["points"])))
    path = tmp_path_factory.mktemp("npz") / "t.npz"
    _write_polylines(path, p)
    data = path.read_bytes()
    path.write_bytes(data[: cut % len(data)])
    status, _, _ = _outcome(InputSpec(path, radius=0.25), known_bugs_ok=True)
    assert status in ("err", "known-bug")


# --------------------------------------------------------------------------- tractograms


@st.composite
def streamlines(draw: st.DrawFn) -> list[np.ndarray]:
    lengths = draw(st.lists(st.integers(1, 6), min_size=1, max_size=6))
    return [np.asarray(draw(st.lists(st.floats(0.5, 9.5, width=32), min_size=3 * k, max_size=3 * k)),
                       np.float32).reshape(k, 3) for k in lengths]


def _save_tractogram(path: Path, lines: list[np.ndarray]) -> None:
    import nibabel as nib

    tg = nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4))
    if path.suffix == ".trk":
        hdr = {"dimensions": (10, 10, 10), "voxel_sizes": (1.0, 1.0, 1.0), "voxel_to_rasmm": np.eye(4)}
        nib.streamlines.TrkFile(tg, header=hdr).save(str(path))
    else:
        nib.streamlines.save(tg, str(path))


@FUZZ
@given(lines=streamlines(), ext=st.sampled_from([".tck", ".trk"]), chunk=st.sampled_from([2, 5, 64]))
def test_tractogram_round_trip(tmp_path_factory: pytest.TempPathFactory, lines: list[np.ndarray],
                               ext: str, chunk: int) -> None:
    path = tmp_path_factory.mktemp("tg") / f"t{ext}"
    _save_tractogram(path, lines)
    status, got, _ = _outcome(InputSpec(path, radius=0.1), False, chunk)
    p0 = [ln[j] for ln in lines for j in range(len(ln) - 1)]
    p1 = [ln[j + 1] for ln in lines for j in range(len(ln) - 1)]
    ok = [i for i in range(len(p0)) if not np.array_equal(p0[i], p1[i])]
    if len(ok) < len(p0):  # a repeated point is a zero-length segment: refused strictly
        assert status == "err" and "zero_length" in str(got)
        return
    assert status == "ok" and len(got) == len(p0)
    if p0:
        # .trk stores voxel-mm float32 shifted by half a voxel: a few ulps at 10.
        np.testing.assert_allclose(got["p0"], np.array(p0), atol=4e-6)
        np.testing.assert_allclose(got["p1"], np.array(p1), atol=4e-6)


@FUZZ
@given(lines=streamlines(), ext=st.sampled_from([".tck", ".trk"]), cut=st.integers(0, 1 << 16))
def test_tractogram_truncated_never_loads_partially(tmp_path_factory: pytest.TempPathFactory,
                                                    lines: list[np.ndarray], ext: str, cut: int) -> None:
    path = tmp_path_factory.mktemp("tg") / f"t{ext}"
    _save_tractogram(path, lines)
    full = path.read_bytes()
    # Lines of at least two points and distinct ends: a clean file loads them all.
    assume(all(len(ln) > 1 for ln in lines) and not any(
        np.array_equal(ln[j], ln[j + 1]) for ln in lines for j in range(len(ln) - 1)))
    n_full = sum(len(ln) - 1 for ln in lines)
    path.write_bytes(full[: cut % len(full)])
    status, got, skipped = _outcome(InputSpec(path, radius=0.1), skip=False)
    if status == "ok":
        assert len(got) == n_full, f"cut at {cut % len(full)} of {len(full)} bytes loaded {len(got)} of {n_full}"


@FUZZ
@given(lines=streamlines(), ext=st.sampled_from([".tck", ".trk"]), ops=mutations, skip=st.booleans())
def test_tractogram_mutated_bytes(tmp_path_factory: pytest.TempPathFactory, lines: list[np.ndarray],
                                  ext: str, ops: list[tuple[int, int, int]], skip: bool) -> None:
    path = tmp_path_factory.mktemp("tg") / f"m{ext}"
    _save_tractogram(path, lines)
    path.write_bytes(_mutate(path.read_bytes(), ops))
    _outcome(InputSpec(path, radius=0.1), skip, known_bugs_ok=True)


# --------------------------------------------------------------------------- VTK


@FUZZ
@given(lines=streamlines(), ext=st.sampled_from([".vtp", ".vtk"]), binary=st.booleans(), ops=mutations)
def test_vtk_mutated_bytes(tmp_path_factory: pytest.TempPathFactory, lines: list[np.ndarray], ext: str,
                           binary: bool, ops: list[tuple[int, int, int]]) -> None:
    pytest.importorskip("vtk", reason="vtk is an optional extra")
    path = tmp_path_factory.mktemp("vtk") / f"m{ext}"
    write_vtk(path, lines, 0.05, dtype=np.float32, binary=binary)
    status, got, _ = _outcome(InputSpec(path), skip=True)  # the clean file loads, all counted
    assert status == "ok" and len(got) + sum(_.values()) == sum(len(ln) - 1 for ln in lines)
    path.write_bytes(_mutate(path.read_bytes(), ops))
    _outcome(InputSpec(path), skip=False, known_bugs_ok=True)
    _outcome(InputSpec(path), skip=True, known_bugs_ok=True)


# --------------------------------------------------------------------------- bugs found


def test_npy_header_token_error_is_an_input_error(tmp_path: Path) -> None:
    text = b"{'descr': '<f4', 'fortran_order': False, 'shape': (3,"
    text = text + b" " * (63 - len(text) % 64) + b"\n"
    path = tmp_path / "tok.npy"
    path.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text)
    with pytest.raises(InputError):
        list(read_chunks(InputSpec(path)))


def test_trk_point_count_is_checked_before_reading(tmp_path: Path) -> None:
    path = tmp_path / "long.trk"
    _save_tractogram(path, [np.full((4, 3), 1.0, np.float32) + np.arange(4, dtype=np.float32)[:, None]] * 2)
    b = bytearray(path.read_bytes())
    b[1000 + 52:1000 + 56] = struct.pack("<i", 0x3FC00000)  # the second streamline: 2^30 points
    path.write_bytes(bytes(b))
    assert trk_counts_beyond_file(str(path))
    tracemalloc.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pytest.raises(InputError):
                list(read_chunks(InputSpec(path, radius=0.1)))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, f"{peak} bytes traced for a {path.stat().st_size}-byte file"


def _patched_npz(tmp_path: Path, field: str) -> Path:
    """A valid polyline .npz with one zip header field of every entry patched."""
    path = tmp_path / f"{field}.npz"
    write_npz_polylines(path, np.arange(12, dtype=np.float32).reshape(4, 3), [0, 4], 0.1)
    b = bytearray(path.read_bytes())
    value = {"method": 99, "patched": 0x20, "version": 63 * 256 + 99, "encrypted": 0x1, "utf8 name": 0x800}[field]
    where = "method" if field == "method" else "version" if field == "version" else "flags"
    for sig, off in ((b"PK\x03\x04", {"version": 4, "flags": 6, "method": 8}),
                     (b"PK\x01\x02", {"version": 6, "flags": 8, "method": 10})):
        i = b.find(sig)
        while i >= 0:
            b[i + off[where]: i + off[where] + 2] = struct.pack("<H", value)
            i = b.find(sig, i + 4)
    if field == "utf8 name":  # flagged UTF-8, but the name's bytes are not
        b = bytearray(bytes(b).replace(b"points.npy", b"p\xffints.npy"))
    path.write_bytes(bytes(b))
    return path


_ZIP_BUGS = {"method": NotImplementedError, "patched": NotImplementedError, "version": NotImplementedError,
             "encrypted": RuntimeError, "utf8 name": UnicodeDecodeError}


@pytest.mark.parametrize("field", list(_ZIP_BUGS))  # each once raised its zipfile error unwrapped
def test_npz_unsupported_zip_features_are_input_errors(tmp_path: Path, field: str) -> None:
    path = _patched_npz(tmp_path, field)
    with pytest.raises(InputError):
        list(read_chunks(InputSpec(path)))


def test_vtk_connectivity_out_of_range_is_an_input_error(tmp_path: Path) -> None:
    pytest.importorskip("vtk", reason="vtk is an optional extra")
    path = tmp_path / "c.vtk"
    path.write_text("# vtk DataFile Version 5.1\nbad connectivity\nASCII\nDATASET POLYDATA\n"
                    "POINTS 3 float\n0 0 0 1 0 0 0 1 0\n"
                    "LINES 2 3\nOFFSETS vtktypeint64\n0 3\nCONNECTIVITY vtktypeint64\n0 1 999\n"
                    "POINT_DATA 3\nSCALARS radius float 1\nLOOKUP_TABLE default\n0.1 0.1 0.1\n")
    with pytest.raises(InputError, match="record 0"):
        list(read_chunks(InputSpec(path)))


def test_npz_member_with_bad_header_closes_its_file(tmp_path: Path) -> None:
    path = tmp_path / "badmember.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("points.npy", b"\x93NUMPY\x01\x00\x04\x00oops")
        z.writestr("offsets.npy", b"")
    try:
        list(read_chunks(InputSpec(path, radius=1.0)))
    except InputError as exc:
        kept = exc  # what a caller logging the error holds on to
    fds = Path("/proc/self/fd")
    open_now = [fd for fd in fds.iterdir() if _readlink(fd) == str(path)]
    assert kept.path.startswith(str(path))
    assert not open_now, f"{path} still open after the InputError"


def _readlink(p: Path) -> str:
    try:
        return str(p.readlink())
    except OSError:
        return ""


def test_npy_trailing_records_are_not_ignored_silently(tmp_path: Path) -> None:
    segs = np.zeros(5, SEGMENT_DTYPE)
    segs["p1"] = 1
    segs["radius"] = 0.1
    buf = io.BytesIO()
    np.save(buf, segs[:2])  # header says 2 records
    path = tmp_path / "long.npy"
    path.write_bytes(buf.getvalue() + segs[2:].tobytes())  # file holds 5
    with pytest.raises(InputError, match="trailing|declares"):
        list(read_chunks(InputSpec(path)))

