"""The numpy ``.tck`` reader (avrcl.io.tck) against nibabel's own streamlines.

Whatever the block size, the streamline lengths (empty ones, single points, lines
longer than a block), the points (NaN or inf in one coordinate is a point, all three
NaN a delimiter), the byte order, and which of its two copying routes a block takes,
the segments, their streamline indices and the streamline count must be exactly those
that nibabel's streamlines give, joined point to point.
"""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from avrcl.core.errors import InputError
from avrcl.io import tck
from avrcl.io.inputs import InputSpec
from avrcl.io.readers import read_chunks

COORD = st.one_of(st.floats(-10, 10, width=32), st.sampled_from([np.nan, np.inf, -np.inf]))
POINT = st.tuples(COORD, COORD, COORD).filter(lambda p: not all(np.isnan(p)))
LINE = st.lists(POINT, min_size=0, max_size=12)


def write_tck(path: Path, lines: list[list[tuple[float, float, float]]], big_endian: bool = False) -> None:
    """A ``.tck`` as MRtrix writes it (empty streamlines as two delimiters in a row)."""
    dtype = ">f4" if big_endian else "<f4"
    body = [np.asarray(ln, np.float64).reshape(-1, 3) for ln in lines]
    rows = []
    for b in body:
        rows += [b, np.full((1, 3), np.nan)]
    rows.append(np.full((1, 3), np.inf))
    data = np.concatenate(rows).astype(dtype).tobytes()
    head = (f"mrtrix tracks\ncount: {sum(len(b) > 0 for b in body):010d}\n"
            f"datatype: Float32{'BE' if big_endian else 'LE'}\nfile: . ")
    # The offset counts its own digits: try lengths until they agree.
    for digits in range(2, 8):
        offset = len(head) + digits + len("\nEND\n")
        if len(str(offset)) == digits:
            break
    path.write_bytes(f"{head}{offset}\nEND\n".encode() + data)


def expected(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """nibabel's streamlines joined point to point: (p0, p1) rows, line index, streamlines."""
    sl = list(nib.streamlines.load(str(path), lazy_load=True).streamlines)
    p0, p1, line = [], [], []
    for i, s in enumerate(sl):
        s = np.asarray(s, np.float32)
        p0.append(s[:-1])
        p1.append(s[1:])
        line.append(np.full(max(len(s) - 1, 0), i))
    def cat(parts: list, shape: tuple) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(shape)

    return np.hstack([cat(p0, (0, 3)), cat(p1, (0, 3))]), cat(line, (0,)), len(sl)


def ours(path: Path, block: int) -> tuple[np.ndarray, np.ndarray, int]:
    hdr = nib.streamlines.load(str(path), lazy_load=True).header
    layout = tck.tck_layout(str(path), hdr)
    assert layout is not None
    pairs, lines, started = [np.zeros((0, 6), np.float32)], [np.zeros(0)], 0
    for segs, line, now in tck.tck_segments(str(path), layout, block):
        pairs.append(np.hstack([segs["p0"], segs["p1"]]))
        lines.append(line.copy())  # valid until the next block (one buffer)
        started = now
    return np.concatenate(pairs), np.concatenate(lines), started


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(LINE, max_size=8), block=st.integers(2, 9), gather=st.booleans(),
       big_endian=st.booleans())
def test_same_as_nibabel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, lines, block, gather, big_endian) -> None:
    monkeypatch.setattr(tck, "GATHER_ABOVE", 0.0 if gather else 1e9)
    path = tmp_path / "t.tck"
    write_tck(path, lines, big_endian)
    want_pairs, want_line, want_n = expected(path)
    got_pairs, got_line, got_n = ours(path, block)
    assert got_n == want_n
    np.testing.assert_array_equal(got_line, want_line)
    assert got_pairs.tobytes() == want_pairs.astype(np.float32).tobytes()  # NaNs and infs bit for bit


def test_long_streamlines_across_blocks(tmp_path: Path) -> None:
    """Streamlines of 1,000 points read 64 triplets at a time, by slices (the route of
    long streamlines) and by the index: both nibabel's segments."""
    rng = np.random.default_rng(5)
    lines = [rng.normal(size=(1000, 3)).tolist() for _ in range(3)] + [[]] + [rng.normal(size=(1, 3)).tolist()]
    path = tmp_path / "long.tck"
    write_tck(path, lines)
    want = expected(path)
    for gather in (0.0, 1e9):
        tck.GATHER_ABOVE, saved = gather, tck.GATHER_ABOVE
        try:
            got = ours(path, 64)
        finally:
            tck.GATHER_ABOVE = saved
        assert got[2] == want[2] == 4
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[0], want[0])


@pytest.mark.parametrize("cut", ["no terminator", "open last line", "half a triplet"])
def test_files_not_well_formed_go_through_nibabel(tmp_path: Path, cut: str) -> None:
    """A file not well formed at its ends takes nibabel's path, whose errors name the
    file: no layout for it here."""
    path = tmp_path / "bad.tck"
    write_tck(path, [[(0, 0, 0), (1, 1, 1)], [(2, 2, 2), (3, 3, 3)]])
    hdr = nib.streamlines.load(str(path), lazy_load=True).header
    assert tck.tck_layout(str(path), hdr) is not None
    raw = path.read_bytes()
    raw = {"no terminator": raw[:-12], "open last line": raw[:-24] + raw[-12:], "half a triplet": raw[:-6]}[cut]
    path.write_bytes(raw)
    assert tck.tck_layout(str(path), hdr) is None
    with pytest.raises(InputError, match="bad.tck"):
        list(read_chunks(InputSpec(path, radius=0.1)))


def test_reader_chunks_are_nibabels(tmp_path: Path) -> None:
    """Through read_chunks: the segments, the record of each (its streamline) and the
    spec's radius, type and material, in chunks of at most chunk_segments."""
    rng = np.random.default_rng(7)
    lines = [rng.normal(size=(int(rng.integers(0, 40)), 3)).tolist() for _ in range(200)]
    path = tmp_path / "many.tck"
    write_tck(path, lines)
    sizes, parts, recs = [], [], []
    for c in read_chunks(InputSpec(path, radius=0.25, line_type=2), chunk_segments=100):
        # a chunk (its records and their streamlines) is valid until the next: one buffer
        sizes.append(len(c.segments))
        parts.append(c.segments.copy())
        recs.append([c.record(i) for i in range(len(c.segments))])
    segs = np.concatenate(parts)
    rec = np.concatenate(recs)
    want_pairs, want_line, _ = expected(path)
    np.testing.assert_array_equal(np.hstack([segs["p0"], segs["p1"]]), want_pairs)
    np.testing.assert_array_equal(rec, want_line)
    assert (segs["radius"] == np.float32(0.25)).all() and (segs["type"] == 2).all() and (segs["material"] == 2).all()
    assert max(sizes) <= 100


# Finite, and often from two values, so that equal consecutive points (zero-length
# segments) occur; a non-finite coordinate is put in by the test, in some examples.
FEW = st.one_of(st.floats(-10, 10, width=32), st.sampled_from([0.0, 1.0]))
BOX_LINE = st.lists(st.tuples(FEW, FEW, FEW), min_size=0, max_size=10)
POISON = st.none() | st.tuples(st.integers(0, 80), st.integers(0, 2), st.sampled_from([np.nan, np.inf, -np.inf]))


def segments_box(path: Path, skip_invalid: bool, monkeypatch: pytest.MonkeyPatch):
    """The bounds pass over the segments (the triplets' path turned off)."""
    from avrcl.partition import reading

    with monkeypatch.context() as m:
        m.setattr(reading, "tractogram_box", lambda spec: None)
        return reading.scan_bounds([InputSpec(path, radius=0.1)], 64, skip_invalid)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(BOX_LINE, max_size=8), block=st.integers(2, 9), big_endian=st.booleans(), poison=POISON)
def test_box_from_triplets_is_the_segments_box(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, lines, block,
                                               big_endian, poison) -> None:
    """Where the triplets' box is given, the bounds pass over the segments finds the
    same box, and accepts every segment (so nothing the validation would
    refuse or skip was in it); where it is None, the segments decide."""
    points = [p for ln in lines for p in ln]
    if poison is not None and points:
        i, axis, value = poison
        where = [(a, b) for a, ln in enumerate(lines) for b in range(len(ln))][i % len(points)]
        bad = list(lines[where[0]][where[1]])
        bad[axis] = value
        lines[where[0]][where[1]] = tuple(bad)
    path = tmp_path / "b.tck"
    write_tck(path, lines, big_endian)
    hdr = nib.streamlines.load(str(path), lazy_load=True).header
    box = tck.tck_box(str(path), tck.tck_layout(str(path), hdr), block)
    if box is None:
        return
    for skip in (False, True):
        lo, hi = segments_box(path, skip, monkeypatch)
        # Equal values (the sign of a zero may differ: which of 0.0 and -0.0 is the minimum)
        np.testing.assert_array_equal(lo, box[0])
        np.testing.assert_array_equal(hi, box[1])


def test_box_from_triplets_leaves_out_one_point_streamlines_and_falls_back(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A one-point streamline ends no segment: its point is outside the box. A NaN in
    one coordinate, or a repeated point, leaves the box to the segments' path."""
    path = tmp_path / "p.tck"
    lines = [[(0, 0, 0), (1, 2, 3)], [(50, 50, 50)], [(-1, 0, 0), (0, 0, 0), (0, 0, 4)]]
    write_tck(path, lines)
    layout = tck.tck_layout(str(path), nib.streamlines.load(str(path), lazy_load=True).header)
    for block in (2, 3, 64):
        lo, hi = tck.tck_box(str(path), layout, block)
        assert lo.tolist() == [-1, 0, 0] and hi.tolist() == [1, 2, 4]
    assert [x.tolist() for x in segments_box(path, False, monkeypatch)] == [lo.tolist(), hi.tolist()]
    for bad in ([(0, 0, 0), (0, np.nan, 0)], [(0, 0, 0), (0, 0, 0), (1, 1, 1)], [(7, 7, 7)]):
        write_tck(path, [bad] if len(bad) > 1 else [bad, bad])
        layout = tck.tck_layout(str(path), nib.streamlines.load(str(path), lazy_load=True).header)
        assert tck.tck_box(str(path), layout) is None


def test_the_bounds_pass_takes_the_triplets_box(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """scan_bounds asks for the triplets' box of a .tck and makes no segments when it is given."""
    from avrcl.partition import reading

    rng = np.random.default_rng(3)
    path = tmp_path / "r.tck"
    write_tck(path, [rng.normal(size=(30, 3)).tolist() for _ in range(20)])
    want = segments_box(path, False, monkeypatch)
    monkeypatch.setattr(reading, "input_chunks", lambda *a, **k: pytest.fail("segments were read"))
    got = reading.scan_bounds([InputSpec(path, radius=0.1)], 64)
    np.testing.assert_array_equal(np.array(got), np.array(want))


# Header lines as MRtrix and others write them, and the odd ones nibabel also reads.
KEY = st.sampled_from(["count", "datatype", "file", "timestamp", "step_size", "", "roi", "a b"])
TEXT = st.text(st.sampled_from("abc 019.:-+?\t\r\u00e9"), max_size=12)
DATATYPE = st.sampled_from(["Float32LE", "Float32BE", "Float32", "Float64LE", "float32le", " Float32LE "])


MOSTLY = st.sampled_from([True, True, True, False])  # most examples near MRtrix's own header
RARELY = st.sampled_from([False, False, False, True])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(extra=st.lists(st.tuples(KEY, TEXT), max_size=3), datatype=st.sampled_from([None, "Float32LE", "Float32BE"]) | DATATYPE,
       file_kind=st.sampled_from(["ok", "ok", "ok", "none", "name", "extra", "sign", "garbage"]),
       count=st.none() | st.sampled_from(["0000000002", "2", "?", " 7 "]), blank=st.booleans(),
       continuation=RARELY, end=MOSTLY, magic=MOSTLY, sep=st.sampled_from(["\n", "\r\n"]),
       raw_bytes=st.booleans())
def test_header_read_without_nibabel_is_nibabels(tmp_path: Path, extra, datatype, file_kind, count, blank,
                                                   continuation, end, magic, sep, raw_bytes) -> None:
    """tck_header takes a header only where nibabel reads it the same way and without a
    warning: the data's offset and dtype and the declared count are then nibabel's."""
    import warnings

    lines = [f"{k}: {v}" for k, v in extra]
    if datatype is not None:
        lines.append(f"datatype: {datatype}")
    if count is not None:
        lines.append(f"count: {count}")
    if blank:
        lines.insert(0, "")
    if continuation:
        lines.append("a line without a colon")
    # the data in the declared byte order (nibabel's load also looks at it)
    order = ">f4" if datatype is not None and datatype.strip().endswith("BE") else "<f4"
    body = np.array([[0, 0, 0], [1, 2, 3], [np.nan] * 3, [np.inf] * 3], order).tobytes()

    def header(offset: int) -> bytes:
        where = {"ok": f"file: . {offset}", "none": None, "name": f"file: other.dat {offset}",
                 "extra": f"file: . {offset} 4", "sign": f"file: . +{offset}", "garbage": "file: . x"}[file_kind]
        text = sep.join(["mrtrix tracks" if magic else "mrtrix track", *lines, *([where] if where else []),
                         *(["END"] if end else [])]) + sep
        return text.encode() + (b"\xff\xfe" + sep.encode() if raw_bytes else b"")

    offset = len(header(0))
    for _ in range(3):  # the offset counts its own digits
        offset = len(header(offset))
    path = tmp_path / "h.tck"
    path.write_bytes(header(offset) + body)
    ours = tck.tck_header(str(path))
    event("taken" if ours is not None else "left to nibabel")  # --hypothesis-show-statistics
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            theirs = dict(nib.streamlines.load(str(path), lazy_load=True).header)
        except Exception:
            theirs = None
    if ours is None:
        return
    assert theirs is not None and not caught, "taken by tck_header but refused or warned about by nibabel"
    assert ours["_offset_data"] == theirs["_offset_data"]
    assert ours["_dtype"] == theirs["_dtype"]
    assert ours.get("count") == theirs.get("count")
    assert tck.tck_layout(str(path), ours) == tck.tck_layout(str(path), theirs)


def test_a_plain_tck_is_read_without_importing_nibabel(tmp_path: Path) -> None:
    """The bounds pass's box and the chunks of a plain .tck (MRtrix's header) need no
    nibabel; a scalar field (a .tsf beside it) still goes through nibabel."""
    import subprocess
    import sys

    path = tmp_path / "plain.tck"
    write_tck(path, [[(0, 0, 0), (1, 1, 1), (2, 1, 0)], [(5, 5, 5), (6, 5, 5)]])
    code = ("import sys\n"
            "from avrcl.io.inputs import InputSpec\n"
            "from avrcl.io.readers import read_chunks\n"
            "from avrcl.io.tractogram import tractogram_box\n"
            "spec = InputSpec(sys.argv[1], radius=0.1)\n"
            "box = tractogram_box(spec)\n"
            "n = sum(len(c.segments) for c in read_chunks(spec))\n"
            "print(n, box is not None, 'nibabel' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["3", "True", "False"]


def test_header_cases_taken_and_left_to_nibabel(tmp_path: Path) -> None:
    """MRtrix's own header (both byte orders) is taken; what nibabel reads differently or
    with a warning is left to it (the property test above checks what is taken)."""
    path = tmp_path / "t.tck"
    for big in (False, True):
        write_tck(path, [[(0, 0, 0), (1, 1, 1)]], big_endian=big)
        hdr = tck.tck_header(str(path))
        assert hdr is not None and hdr["_dtype"] == np.dtype(">f4" if big else "<f4")
        theirs = nib.streamlines.load(str(path), lazy_load=True).header
        assert hdr["_offset_data"] == theirs["_offset_data"] and hdr["count"] == theirs["count"]
    write_tck(path, [[(0, 0, 0), (1, 1, 1)]])
    head, body = path.read_bytes().split(b"END\n", 1)
    for bad in (head.replace(b"datatype: Float32LE\n", b"") + b"END\n",  # nibabel warns, assumes LE
                head.replace(b"Float32LE", b"Float64LE") + b"END\n",  # nibabel refuses
                head + b"count: 5\nEND\n",  # a key twice: nibabel joins the values
                head + b"an old continuation line\nEND\n",
                head,  # no END
                b"mrtrix trackz" + head[13:] + b"END\n"):
        path.write_bytes(bad + body)
        assert tck.tck_header(str(path)) is None, bad
