"""Readers: every format against a brute-force construction, streaming at awkward
chunk sizes, and every kind of bad input raising (strict) or counted (skip_invalid)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from avrcl.core.errors import InputError
from avrcl.core.segments import SEGMENT_DTYPE, make_segments
from avrcl.io.inputs import (
    BAD_RADIUS,
    BAD_TYPE,
    NON_FINITE,
    OUT_OF_BOUNDS,
    TRUNCATED,
    TRUNCATED_LINES,
    WRONG_DTYPE,
    ZERO_LENGTH,
    Chunk,
    InputSpec,
)
from avrcl.io.polylines import write_npz_polylines
from avrcl.io.readers import read_ahead, read_chunks
from avrcl.io.validate import validate


def _read_all(spec: InputSpec, chunk: int = 7, skip: bool = False, skipped: Counter[str] | None = None) -> np.ndarray:
    parts = [c.segments.copy() for c in read_chunks(spec, chunk, skip, skipped)]
    return np.concatenate(parts) if parts else np.zeros(0, SEGMENT_DTYPE)


def _random_segments(rng: np.random.Generator, n: int) -> np.ndarray:
    p0 = rng.random((n, 3))
    return make_segments(p0, p0 + rng.normal(0, 0.05, (n, 3)), rng.uniform(0.01, 0.1, n), rng.integers(0, 3, n))


def _lines(rng: np.random.Generator, lengths: list[int]) -> list[np.ndarray]:
    return [np.cumsum(rng.normal(0, 0.1, (k, 3)), axis=0).astype(np.float32) + 5 for k in lengths]


def _brute_segments(lines: list[np.ndarray], radius: list[np.ndarray] | None = None) -> np.ndarray:
    """Per-line Python construction of the segments, the reference for polyline readers."""
    rows = []
    for i, pts in enumerate(lines):
        for j in range(len(pts) - 1):
            r = 0.0 if radius is None else float(radius[i][j] + radius[i][j + 1]) / 2
            rows.append((pts[j], pts[j + 1], r, 0, 0))
    return np.array(rows, dtype=SEGMENT_DTYPE) if rows else np.zeros(0, SEGMENT_DTYPE)


# --------------------------------------------------------------------------- .npy


@pytest.mark.parametrize("n", [0, 1, 2, 27, 37])
@pytest.mark.parametrize("chunk", [1, 5, 64])
def test_npy_native_round_trip(tmp_path: Path, n: int, chunk: int) -> None:
    segs = _random_segments(np.random.default_rng(n), n)
    np.save(tmp_path / "s.npy", segs)
    got = _read_all(InputSpec(tmp_path / "s.npy"), chunk)
    assert got.dtype == SEGMENT_DTYPE
    assert got.tobytes() == segs.tobytes()  # exact: no conversion on the native path


def test_npy_other_dtypes_and_overrides(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    dt = np.dtype([("radius", ">f8"), ("p1", "<f8", 3), ("p0", "<f8", 3), ("type", "<i4")])
    a = np.zeros(11, dt)
    a["p0"], a["p1"] = rng.random((11, 3)), rng.random((11, 3))
    a["radius"], a["type"] = 0.5, np.arange(11) % 2
    np.save(tmp_path / "a.npy", a)
    got = _read_all(InputSpec(tmp_path / "a.npy"), 4)
    # float64 -> float32: compare at float32 resolution (relative 2**-24).
    np.testing.assert_allclose(got["p0"], a["p0"], rtol=2**-23)
    np.testing.assert_array_equal(got["type"], a["type"])
    np.testing.assert_array_equal(got["material"], a["type"])  # material defaults to type
    got = _read_all(InputSpec(tmp_path / "a.npy", line_type=3, radius=0.25, material=9))
    assert set(got["type"]) == {3} and set(got["material"]) == {9} and set(got["radius"]) == {0.25}


def test_npy_wrong_dtype(tmp_path: Path) -> None:
    np.save(tmp_path / "w.npy", np.zeros((5, 7), np.float32))
    with pytest.raises(InputError, match="w.npy.*shape"):
        _read_all(InputSpec(tmp_path / "w.npy"))
    bad = np.zeros(6, [("p0", "<i4", 3), ("p1", "<f4", 3), ("radius", "<f4")])
    np.save(tmp_path / "i.npy", bad)
    with pytest.raises(InputError, match="wrong dtype.*p0"):
        _read_all(InputSpec(tmp_path / "i.npy"))
    skipped: Counter[str] = Counter()
    assert len(_read_all(InputSpec(tmp_path / "i.npy"), skip=True, skipped=skipped)) == 0
    assert skipped == {WRONG_DTYPE: 6}


@pytest.mark.parametrize("pickled", [False, True], ids=["references", "pickled"])
def test_npy_object_field_among_others_is_an_input_error(tmp_path: Path, pickled: bool) -> None:
    """An object field beside p0, p1, radius: numpy cannot view it as bytes (TypeError before)."""
    dt = np.dtype(SEGMENT_DTYPE.descr + [("note", "O")])
    path = tmp_path / "o.npy"
    if pickled:
        np.save(path, np.zeros(4, dt), allow_pickle=True)
    else:  # the header alone says "object"; the body is bytes of the declared size
        with path.open("wb") as f:
            np.lib.format.write_array_header_1_0(
                f, {"descr": np.lib.format.dtype_to_descr(dt), "fortran_order": False, "shape": (4,)})
            f.write(b"\0" * 4 * dt.itemsize)
    with pytest.raises(InputError, match=r"o\.npy: wrong dtype: field 'note' holds Python objects"):
        _read_all(InputSpec(path))
    skipped: Counter[str] = Counter()
    assert len(_read_all(InputSpec(path), skip=True, skipped=skipped)) == 0
    assert skipped == {WRONG_DTYPE: 4}


def test_npy_truncated(tmp_path: Path) -> None:
    segs = _random_segments(np.random.default_rng(2), 20)
    np.save(tmp_path / "t.npy", segs)
    data = (tmp_path / "t.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[: len(data) - 3 * 32 - 5])  # 3 full records + 5 bytes
    with pytest.raises(InputError) as ei:
        _read_all(InputSpec(tmp_path / "t.npy"))
    assert ei.value.record == 16 and "truncated" in ei.value.reason and "t.npy" in ei.value.path
    skipped: Counter[str] = Counter()
    got = _read_all(InputSpec(tmp_path / "t.npy"), 3, skip=True, skipped=skipped)
    assert got.tobytes() == segs[:16].tobytes()
    assert skipped == {TRUNCATED: 4}


def test_npy_type_out_of_range(tmp_path: Path) -> None:
    a = np.zeros(4, [("p0", "<f4", 3), ("p1", "<f4", 3), ("radius", "<f4"), ("type", "<i4")])
    a["p1"] = 1
    a["radius"] = 1
    a["type"] = [0, 70000, -1, 2]
    np.save(tmp_path / "b.npy", a)
    with pytest.raises(InputError) as ei:
        _read_all(InputSpec(tmp_path / "b.npy"))
    assert ei.value.record == 1
    skipped: Counter[str] = Counter()
    got = _read_all(InputSpec(tmp_path / "b.npy"), skip=True, skipped=skipped)
    assert got["type"].tolist() == [0, 2] and skipped == {BAD_TYPE: 2}


@pytest.mark.parametrize("chunk", [2, 5, 1000])
def test_npy_chunk_errors_come_after_the_records_before_them(tmp_path: Path, chunk: int) -> None:
    # Whatever the chunk size, the records before a bad one are yielded before its
    # error, and the earliest bad field wins (the material here, before the type).
    a = np.zeros(9, [("p0", "<f4", 3), ("p1", "<f4", 3), ("radius", "<f4"), ("type", "<i4"), ("material", "<i4")])
    a["p1"] = 1
    a["radius"] = 1
    a["type"][7] = 70000
    a["material"][6] = -5
    np.save(tmp_path / "m.npy", a)
    seen = []
    with pytest.raises(InputError) as ei:
        for c in read_chunks(InputSpec(tmp_path / "m.npy"), chunk):
            seen.extend(range(c.first, c.first + len(c.segments)))
    assert ei.value.record == 6 and "material" in ei.value.reason
    assert seen == list(range(6))


# --------------------------------------------------------------------------- taps, buffers, read-ahead


def _tapped(path: Path, chunk: int, skip: bool = False, spec: InputSpec | None = None,
            **kw: object) -> tuple[list[np.ndarray], tuple[str, int]]:
    """Chunks read with a StreamedChecksum fed, and its result."""
    from concurrent.futures import ThreadPoolExecutor

    from avrcl.io import checksums

    with ThreadPoolExecutor(1) as pool:
        tap = checksums.StreamedChecksum(str(path), checksums.INPUT_KIND, pool)
        chunks = read_chunks(spec or InputSpec(path), chunk, skip, Counter(), tap, **kw)  # type: ignore[arg-type]
        parts = [c.segments.copy() for c in chunks]
        return parts, tap.result()


@pytest.mark.parametrize("n, chunk", [(0, 4), (1, 4), (37, 5), (64, 64), (300, 7)])
def test_tap_gets_every_byte_of_the_file(tmp_path: Path, n: int, chunk: int) -> None:
    from avrcl.io import checksums

    segs = _random_segments(np.random.default_rng(n), n)
    np.save(tmp_path / "s.npy", segs)
    parts, digest = _tapped(tmp_path / "s.npy", chunk, buffers=2)
    assert digest == checksums.file_checksum(str(tmp_path / "s.npy"), checksums.INPUT_KIND)
    got = np.concatenate(parts) if parts else np.zeros(0, SEGMENT_DTYPE)
    assert got.tobytes() == segs.tobytes()


def test_tap_hashes_the_file_not_the_overrides(tmp_path: Path) -> None:
    # A spec's radius, type and material are written into the chunk, which for a
    # native file is the buffer of bytes just read: the checksum must be of the file.
    from avrcl.io import checksums

    segs = _random_segments(np.random.default_rng(8), 3000)
    np.save(tmp_path / "s.npy", segs)
    want = checksums.file_checksum(str(tmp_path / "s.npy"), checksums.INPUT_KIND)
    for spec in (InputSpec(tmp_path / "s.npy", radius=0.07), InputSpec(tmp_path / "s.npy", line_type=3),
                 InputSpec(tmp_path / "s.npy", material=5)):
        parts, digest = _tapped(tmp_path / "s.npy", 256, spec=spec, buffers=2)
        assert digest == want
        got = np.concatenate(parts)
        assert got.tobytes() != segs.tobytes()  # the overrides did apply


def test_tap_completes_what_the_reader_left_unread(tmp_path: Path) -> None:
    # A wrong dtype skipped (the data never read), a non-native dtype (converted after
    # the bytes were fed), a truncated file skipped (a partial record left unread): the
    # checksum is still the whole file's.
    from avrcl.io import checksums

    bad = np.zeros(6, [("p0", "<i4", 3), ("p1", "<f4", 3), ("radius", "<f4")])
    np.save(tmp_path / "i.npy", bad)
    other = np.zeros(11, [("radius", ">f8"), ("p1", "<f8", 3), ("p0", "<f8", 3)])
    other["p1"] = 1
    np.save(tmp_path / "o.npy", other)
    segs = _random_segments(np.random.default_rng(2), 20)
    np.save(tmp_path / "t.npy", segs)
    data = (tmp_path / "t.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[: len(data) - 3 * 32 - 5])
    for name in ("i.npy", "o.npy", "t.npy"):
        _parts, digest = _tapped(tmp_path / name, 4, skip=True)
        assert digest == checksums.file_checksum(str(tmp_path / name), checksums.INPUT_KIND), name


def test_streamed_checksum_is_fed_once() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from avrcl.io import checksums

    with ThreadPoolExecutor(1) as pool:
        tap = checksums.StreamedChecksum("/dev/null", checksums.INPUT_KIND, pool)
        tap.feed(b"abc")
        assert tap.result() == (checksums.tag(checksums.INPUT_KIND, _xxh3_128(b"abc")), 3)
        with pytest.raises(RuntimeError, match="after its result"):
            tap.feed(b"d")


def _xxh3_128(data: bytes):  # type: ignore[no-untyped-def]
    import xxhash

    return xxhash.xxh3_128(data)


def test_two_buffers_keep_a_chunk_until_two_more_are_read(tmp_path: Path) -> None:
    segs = _random_segments(np.random.default_rng(5), 40)
    np.save(tmp_path / "s.npy", segs)
    it = read_chunks(InputSpec(tmp_path / "s.npy"), 10, buffers=2)
    a = next(it)
    b = next(it)
    assert a.segments.tobytes() == segs[:10].tobytes()  # intact after the next read
    assert not np.shares_memory(a.segments, b.segments)
    c = next(it)
    assert np.shares_memory(a.segments, c.segments)  # reused by the one after
    it.close()


def test_taps_and_buffers_only_where_the_reader_can(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).random((7, 3)).astype(np.float32)
    write_npz_polylines(tmp_path / "l.npz", pts, np.array([0, 3, 7]))
    with pytest.raises(ValueError, match="neither a tap nor buffers"):
        list(read_chunks(InputSpec(tmp_path / "l.npz"), 4, buffers=2))


@pytest.mark.parametrize("chunk", [2, 5, 1000])
def test_read_ahead_gives_the_same_chunks_and_errors_in_order(tmp_path: Path, chunk: int) -> None:
    from concurrent.futures import ThreadPoolExecutor

    a = np.zeros(9, [("p0", "<f4", 3), ("p1", "<f4", 3), ("radius", "<f4"), ("type", "<i4"), ("material", "<i4")])
    a["p1"] = 1
    a["radius"] = 1
    a["material"][6] = -5
    np.save(tmp_path / "m.npy", a)
    seen = []
    with ThreadPoolExecutor(1) as pool, pytest.raises(InputError) as ei:
        for c in read_ahead(read_chunks(InputSpec(tmp_path / "m.npy"), chunk, buffers=2), pool):
            seen.extend(range(c.first, c.first + len(c.segments)))
    assert ei.value.record == 6 and seen == list(range(6))
    segs = _random_segments(np.random.default_rng(6), 50)
    np.save(tmp_path / "s.npy", segs)
    with ThreadPoolExecutor(1) as pool:
        got = [c.segments.copy() for c in read_ahead(read_chunks(InputSpec(tmp_path / "s.npy"), chunk, buffers=2), pool)]
        assert np.concatenate(got).tobytes() == segs.tobytes()
        # Left early: the read ahead finishes and the reader is closed.
        it = read_ahead(read_chunks(InputSpec(tmp_path / "s.npy"), chunk, buffers=2), pool)
        next(it)
        it.close()


def test_read_ahead_interrupted_while_it_waits_closes_the_reader_after_the_read() -> None:
    """An exception raised in the thread waiting for the next chunk (SIGTERM's, as
    `avrcl preprocess` raises it from its handler) reaches the caller as itself, and the
    reader is closed once the pool's thread has left it (closing it while the thread is
    inside raised "generator already executing" instead, and the command exited 1, not 143)."""
    import signal
    import threading
    from concurrent.futures import ThreadPoolExecutor

    class Stop(Exception):
        pass

    inside, release, closed = threading.Event(), threading.Event(), []

    def chunks():
        try:
            yield 1
            inside.set()
            release.wait(10)  # the pool's thread is reading the second chunk
            yield 2
        finally:
            closed.append(threading.current_thread().name)

    def on_alarm(*_):
        threading.Timer(0.2, release.set).start()  # the read ends a little later
        raise Stop

    before = signal.signal(signal.SIGALRM, on_alarm)
    try:
        with ThreadPoolExecutor(1, thread_name_prefix="reader") as pool:
            it = read_ahead(chunks(), pool)
            assert next(it) == 1
            assert inside.wait(10)
            signal.setitimer(signal.ITIMER_REAL, 0.1)
            with pytest.raises(Stop):
                next(it)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, before)
    assert release.is_set() and closed == [threading.current_thread().name]


# --------------------------------------------------------------------------- validate


def _bad_batch() -> tuple[np.ndarray, dict[str, list[int]]]:
    segs = make_segments(np.zeros((12, 3)), np.full((12, 3), 0.5), 0.1)
    segs["p0"][1, 2] = np.nan
    segs["p1"][2, 0] = np.inf
    segs["radius"][3] = 0.0
    segs["radius"][4] = -1.0
    segs["radius"][5] = np.nan
    segs["p1"][6] = segs["p0"][6]
    segs["p1"][7, 1] = 2.0  # outside [0, 1]
    segs["p0"][8, 0] = -0.5
    segs["radius"][9] = 0.0  # both bad radius and NaN: counted once, as non-finite
    segs["p0"][9, 0] = np.nan
    return segs, {NON_FINITE: [1, 2, 9], BAD_RADIUS: [3, 4, 5], ZERO_LENGTH: [6], OUT_OF_BOUNDS: [7, 8]}


def test_validate_strict_names_first_bad_record() -> None:
    segs, _ = _bad_batch()
    with pytest.raises(InputError) as ei:
        validate(Chunk(segs, 100), "f.npy", np.zeros(3), np.ones(3))
    assert ei.value.record == 101 and ei.value.reason.startswith(NON_FINITE)
    assert "f.npy: record 101" in str(ei.value)


def test_validate_skip_counts_each_reason() -> None:
    segs, expect = _bad_batch()
    skipped: Counter[str] = Counter()
    good = validate(Chunk(segs, 0), "f.npy", np.zeros(3), np.ones(3), True, skipped)
    assert skipped == {k: len(v) for k, v in expect.items()}
    bad = sorted(i for v in expect.values() for i in v)
    assert good.tobytes() == np.delete(segs, bad).tobytes()
    # Without bounds, out-of-bounds segments are fine.
    skipped.clear()
    assert len(validate(Chunk(segs, 0), "f", None, None, True, skipped)) == 12 - 7


# --------------------------------------------------------------------------- .npz


@pytest.mark.parametrize("chunk", [2, 3, 7, 1000])
def test_npz_per_point_radius(tmp_path: Path, chunk: int) -> None:
    rng = np.random.default_rng(chunk)
    lengths = [5, 0, 1, 2, 13, 1, 0, 9, 4]
    lines = _lines(rng, lengths)
    radius = [rng.uniform(0.01, 0.1, k).astype(np.float32) for k in lengths]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    write_npz_polylines(tmp_path / "p.npz", np.concatenate(lines), offsets, np.concatenate(radius))
    got = _read_all(InputSpec(tmp_path / "p.npz"), chunk)
    ref = _brute_segments(lines, radius)
    np.testing.assert_array_equal(got["p0"], ref["p0"])
    np.testing.assert_array_equal(got["p1"], ref["p1"])
    # Mean of two float32 radii in float64, rounded once to float32.
    np.testing.assert_allclose(got["radius"], ref["radius"], rtol=2**-23)


def test_npz_per_line_radius_type_and_records(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    lengths = [3, 4, 2]
    lines = _lines(rng, lengths)
    write_npz_polylines(
        tmp_path / "p.npz",
        np.concatenate(lines),
        [0, 3, 7, 9],
        np.array([0.1, 0.2, 0.3]),
        type_=np.array([4, 5, 6]),
    )
    chunks = list(read_chunks(InputSpec(tmp_path / "p.npz"), 3))
    segs = np.concatenate([c.segments for c in chunks])
    assert segs["type"].tolist() == [4, 4, 5, 5, 5, 6]
    np.testing.assert_allclose(segs["radius"], [0.1, 0.1, 0.2, 0.2, 0.2, 0.3], rtol=1e-7)  # float32
    assert np.concatenate([c.records for c in chunks]).tolist() == [0, 0, 1, 1, 1, 2]
    # A NaN point is reported with its line.
    pts = np.concatenate(lines)
    pts[5, 1] = np.nan
    write_npz_polylines(tmp_path / "n.npz", pts, [0, 3, 7, 9], 0.1)
    with pytest.raises(InputError) as ei:
        for c in read_chunks(InputSpec(tmp_path / "n.npz"), 4):
            validate(c, "n.npz")
    assert ei.value.record == 1 and NON_FINITE in ei.value.reason


def test_npz_errors(tmp_path: Path) -> None:
    pts = np.zeros((4, 3), np.float32)
    write_npz_polylines(tmp_path / "a.npz", pts, [0, 3, 2, 4], 0.1)
    with pytest.raises(InputError, match="offsets decrease"):
        _read_all(InputSpec(tmp_path / "a.npz"))
    write_npz_polylines(tmp_path / "b.npz", pts, [0, 2, 3], 0.1)
    with pytest.raises(InputError, match="offsets"):
        _read_all(InputSpec(tmp_path / "b.npz"))
    write_npz_polylines(tmp_path / "c.npz", pts, [0, 4])
    with pytest.raises(InputError, match="radius"):
        _read_all(InputSpec(tmp_path / "c.npz"))
    assert len(_read_all(InputSpec(tmp_path / "c.npz", radius=0.2))) == 3
    data = (tmp_path / "c.npz").read_bytes()
    (tmp_path / "d.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        _read_all(InputSpec(tmp_path / "d.npz", radius=0.2))
    skipped: Counter[str] = Counter()
    _read_all(InputSpec(tmp_path / "d.npz", radius=0.2), skip=True, skipped=skipped)
    assert skipped == {TRUNCATED_LINES: 1}


# --------------------------------------------------------------------------- tractograms


@pytest.mark.parametrize("ext", [".tck", ".trk"])
def test_tractograms(tmp_path: Path, ext: str) -> None:
    import nibabel as nib

    rng = np.random.default_rng(7)
    lines = _lines(rng, [1, 2, 17, 5, 30])
    path = tmp_path / f"t{ext}"
    nib.streamlines.save(nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4)), str(path))
    with pytest.raises(InputError, match="radius"):
        _read_all(InputSpec(path))
    got = _read_all(InputSpec(path, radius=0.05, line_type=2), chunk=6)
    ref = _brute_segments(lines)
    # .trk stores voxel-mm float32 and shifts by half a voxel: a few float32 ulps at 5.
    np.testing.assert_allclose(got["p0"], ref["p0"], atol=1e-5)
    np.testing.assert_allclose(got["p1"], ref["p1"], atol=1e-5)
    assert set(got["type"]) == {2} and set(got["material"]) == {2}


def test_tck_truncated(tmp_path: Path) -> None:
    import nibabel as nib

    lines = _lines(np.random.default_rng(8), [10] * 20)
    path = tmp_path / "t.tck"
    nib.streamlines.save(nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4)), str(path))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 12 * 11 * 5])  # the last five streamlines and more
    with pytest.raises(InputError, match="truncated"):
        _read_all(InputSpec(path, radius=0.1))
    skipped: Counter[str] = Counter()
    got = _read_all(InputSpec(path, radius=0.1), skip=True, skipped=skipped)
    assert skipped[TRUNCATED_LINES] >= 5 and len(got) <= 15 * 9


# --------------------------------------------------------------------------- VTK


def write_vtk(path: Path, lines: list[np.ndarray], radius: list[np.ndarray] | float | None = None,
              types: list[int] | None = None, *, dtype: type = np.float64, binary: bool | None = None) -> None:
    """A ``.vtp`` or ``.vtk`` file (by ``path``'s suffix) of polylines ``lines``: points in
    ``dtype``, point data ``radius`` (per point, per line, or one value for all) and cell
    data ``type`` where given; ``binary``: the writer's data mode (None: its default).
    tests/test_fuzz_readers.py writes its files with it too."""
    import vtk
    from vtk.util import numpy_support

    pd = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    allp = np.concatenate(lines).astype(dtype) if lines else np.zeros((0, 3), dtype)
    pts.SetData(numpy_support.numpy_to_vtk(allp, deep=True))
    pd.SetPoints(pts)
    cells = vtk.vtkCellArray()
    base = 0
    for ln in lines:
        cells.InsertNextCell(len(ln))
        for j in range(len(ln)):
            cells.InsertCellPoint(base + j)
        base += len(ln)
    pd.SetLines(cells)
    if radius is not None:
        r = np.full(len(allp), radius) if np.isscalar(radius) else np.concatenate(radius)  # type: ignore[arg-type]
        a = numpy_support.numpy_to_vtk(r.astype(np.float32), deep=True)
        a.SetName("radius")
        pd.GetPointData().AddArray(a)
    if types is not None:
        t = numpy_support.numpy_to_vtk(np.array(types, dtype=np.int32), deep=True)
        t.SetName("type")
        pd.GetCellData().AddArray(t)
    w = vtk.vtkXMLPolyDataWriter() if path.suffix == ".vtp" else vtk.vtkPolyDataWriter()
    w.SetFileName(str(path))
    w.SetInputData(pd)
    if path.suffix == ".vtp" and binary is False:
        w.SetDataModeToAscii()
    elif path.suffix == ".vtk" and binary:
        w.SetFileTypeToBinary()
    w.Write()


@pytest.mark.parametrize("ext", [".vtp", ".vtk"])
def test_vtk_polylines(tmp_path: Path, ext: str) -> None:
    pytest.importorskip("vtk", reason="vtk is an optional extra")
    rng = np.random.default_rng(9)
    lengths = [4, 2, 11, 3]
    lines = _lines(rng, lengths)
    radius = [rng.uniform(0.01, 0.1, k).astype(np.float32) for k in lengths]
    path = tmp_path / f"l{ext}"
    write_vtk(path, lines, radius, [1, 0, 3, 2])
    got = _read_all(InputSpec(path), chunk=4)
    ref = _brute_segments(lines, radius)
    # legacy .vtk is ASCII with 6-ish significant digits; .vtp is binary and exact.
    tol = 1e-5 if ext == ".vtk" else 0
    np.testing.assert_allclose(got["p0"], ref["p0"], atol=tol * 10, rtol=tol)
    np.testing.assert_allclose(got["radius"], ref["radius"], rtol=max(tol, 2**-23) * 10)
    assert got["type"].tolist() == [1] * 3 + [0] + [3] * 10 + [2] * 2
    data = path.read_bytes()
    bad = tmp_path / f"bad{ext}"
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError):
        _read_all(InputSpec(bad))


def test_unknown_extension_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown extension"):
        _read_all(InputSpec(tmp_path / "x.csv"))
    with pytest.raises(InputError, match="no such file"):
        _read_all(InputSpec(tmp_path / "x.npy"))
    with pytest.raises(InputError, match="radius option"):
        _read_all(InputSpec(tmp_path / "x.npy", radius=-1))


@pytest.mark.parametrize("radius", [None, 0.25])
@pytest.mark.parametrize("line_type", [None, 3])
@pytest.mark.parametrize("material", [None, 7])
@pytest.mark.parametrize("has", [(False, False), (True, False), (True, True)])
def test_spec_overrides_in_one_store_equal_the_field_stores(radius, line_type, material, has):
    """apply_spec (a 64-bit store of radius, type and material where all three are
    constants) writes what the spec says field by field: the spec's radius, type (else the
    file's, else 0) and material (else the file's, else the type), and leaves p0 and p1."""
    import numpy as np

    from avrcl.core.segments import SEGMENT_DTYPE
    from avrcl.io.inputs import InputSpec, apply_spec

    rng = np.random.default_rng(5)
    base = np.zeros(37, SEGMENT_DTYPE)
    base["p0"], base["p1"] = rng.random((37, 3)), rng.random((37, 3))
    base["radius"], base["type"], base["material"] = 0.5, rng.integers(0, 9, 37), rng.integers(0, 9, 37)
    spec = InputSpec("x.tck", radius=radius, line_type=line_type, material=material)
    got = base.copy()
    apply_spec(got, spec, *has)
    want = base.copy()
    if radius is not None:
        want["radius"] = radius
    want["type"] = line_type if line_type is not None else (base["type"] if has[0] else 0)
    want["material"] = material if material is not None else (base["material"] if has[1] else want["type"])
    assert got.tobytes() == want.tobytes()
