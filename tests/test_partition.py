"""Partitioner: exact block assignment against brute force, the files and manifest it
writes, atomicity, refusal of damaged blocks, LRU/buffer independence, bad input,
and bounded memory on an input ten times the cap."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from avrcl.core.errors import InputError, StoreError
from avrcl.core.grid import Grid
from avrcl.core.segments import SEGMENT_DTYPE, make_segments
from avrcl.io.inputs import NON_FINITE, OUT_OF_BOUNDS, ZERO_LENGTH, InputSpec
from avrcl.partition import assign_blocks, open_partition, partition


def _clip_lengths(q0: np.ndarray, q1: np.ndarray, nb: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force reference, by the slab method in float64 over every (segment, block).

    Returns the length (block units) of each segment inside each half-open block
    ``[b, b+1)`` (the grid's rule: a segment lying in a face between two blocks
    belongs to the upper one; the last block of an axis is closed on top), and
    whether the segment touches the closed box ``[b, b+1]`` at all.
    """
    boxes = np.stack(np.meshgrid(*[np.arange(k) for k in nb], indexing="ij"), -1).reshape(-1, 3)
    top = boxes[None] == np.asarray(nb)[None, None] - 1
    d = (q1 - q0)[:, None, :]
    lo = boxes[None].astype(float) - q0[:, None, :]
    hi = lo + 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = lo / d, hi / d
    t0 = np.minimum(ta, tb)
    t1 = np.maximum(ta, tb)
    enter = np.maximum(np.where(d != 0, t0, -np.inf).max(-1), 0.0)
    leave = np.minimum(np.where(d != 0, t1, np.inf).min(-1), 1.0)
    closed_in = (lo <= 0) & (hi >= 0)  # constant coordinate inside the closed slab
    open_in = (lo <= 0) & ((hi > 0) | top)
    flat = d == 0
    touch = (leave >= enter) & np.all(~flat | closed_in, axis=-1)
    inside = np.all(~flat | open_in, axis=-1)
    length = np.where(inside, np.maximum(leave - enter, 0.0), 0.0) * np.linalg.norm(q1 - q0, axis=1)[:, None]
    return length, touch


def segments_on_lattice(rng: np.random.Generator, n: int, extent: float) -> tuple[np.ndarray, np.ndarray]:
    """Random segments, a third with ends snapped to block planes and a tenth lying in
    a block face: the cases where exactness matters."""
    p0 = rng.uniform(0, extent, (n, 3))
    p1 = np.clip(p0 + rng.normal(0, 1.0, (n, 3)), 0, extent)
    snap = rng.random((n, 3)) < 0.3
    p0[snap] = np.round(p0[snap])
    p1[snap[::-1]] = np.round(p1[snap[::-1]])
    face = rng.random(n) < 0.1
    p1[face, 0] = p0[face, 0] = np.round(p0[face, 0])
    keep = np.any(p0 != p1, axis=1)
    return p0[keep], p1[keep]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_assign_blocks_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = Grid((0.0, 0.0, 0.0), 0.5, (10, 8, 6), 2)  # block edge 1.0, 5 x 4 x 3 blocks
    p0, p1 = segments_on_lattice(rng, 3000 + seed, 5.0)
    p1[:, 1] = np.minimum(p1[:, 1], 3.999)
    p0[:, 1] = np.minimum(p0[:, 1], 3.999)
    p0[:, 2], p1[:, 2] = p0[:, 2] * 0.6, p1[:, 2] * 0.6
    p0, p1 = p0.astype(np.float32), p1.astype(np.float32)
    seg, bid = assign_blocks(p0, p1, g)
    length, touches = _clip_lengths(p0.astype(float), p1.astype(float), g.n_blocks)
    got = np.zeros_like(touches)
    got[seg, bid] = True
    # Every block a segment runs through for more than rounding (1e-9 block units,
    # far above float64 error, far below any real piece) is assigned ...
    assert not np.any((length > 1e-9) & ~got)
    # ... and every assigned block at least touches the segment (closed box).
    assert not np.any(got & ~touches)
    # No pair twice; order by segment.
    assert len(set(zip(seg.tolist(), bid.tolist(), strict=True))) == len(seg)
    assert np.all(np.diff(seg) >= 0)
    # Clipping every copy to its half-open block recovers each length exactly once,
    # to float64 rounding (relative 1e-9 is ample for sums of a few terms).
    total = np.linalg.norm(p1.astype(float) - p0, axis=1)
    np.testing.assert_allclose(np.bincount(seg, length[seg, bid], len(p0)), total, rtol=1e-9, atol=1e-12)


def test_assign_blocks_far_from_origin_uses_exact_path() -> None:
    # World coordinates 1e4 with a block edge of 1e-2: float32 cannot resolve blocks,
    # so every segment must take the float64 path and still be exact.
    g = Grid((1e4, 1e4, 1e4), 1e-3, (40, 40, 40), 10)
    rng = np.random.default_rng(3)
    # float32 resolves only ~0.1 block here: keep the rounded ends inside the grid.
    q0 = rng.uniform(0, 3.8, (500, 3))
    q1 = np.clip(q0 + rng.normal(0, 0.7, (500, 3)), 0, 3.8)
    p0 = (1e4 + q0 * g.block_edge).astype(np.float32)
    p1 = (1e4 + q1 * g.block_edge).astype(np.float32)
    seg, bid = assign_blocks(p0, p1, g)
    qq0 = (p0.astype(float) - 1e4) / g.block_edge
    qq1 = (p1.astype(float) - 1e4) / g.block_edge
    length, touches = _clip_lengths(qq0, qq1, g.n_blocks)
    got = np.zeros_like(touches)
    got[seg, bid] = True
    assert not np.any((length > 1e-9) & ~got) and not np.any(got & ~touches)


def _write_inputs(tmp_path: Path, rng: np.random.Generator, n: int, name: str = "a.npy") -> tuple[Path, np.ndarray]:
    p0 = rng.random((n, 3))
    segs = make_segments(p0, np.clip(p0 + rng.normal(0, 0.08, (n, 3)), 0, 1), rng.uniform(1e-3, 1e-2, n), rng.integers(0, 3, n))
    path = tmp_path / name
    np.save(path, segs)
    return path, segs


def _copies(m) -> Counter:  # type: ignore[no-untyped-def]
    c: Counter = Counter()
    for b in m.blocks:
        recs = m.read_block(b.key)
        for r in recs.tobytes().hex(" ", 32).split() if len(recs) else []:
            c[(b.key, r)] += 1
    return c


def test_partition_end_to_end(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    path, segs = _write_inputs(tmp_path, rng, 5003)
    calls = []
    m = partition(
        [InputSpec(path)], tmp_path / "out", 40, 8, 8 << 20, 3,
        progress=lambda stage, done, total: calls.append(done), bounds=((0, 0, 0), (1, 1, 1)),
    )
    assert m.grid.shape == (40, 40, 40) and m.grid.n_blocks == (5, 5, 5)
    seg, bid = assign_blocks(segs["p0"], segs["p1"], m.grid)
    expect = Counter((m.grid.block_key(b), segs[s].tobytes().hex()) for s, b in zip(seg, bid, strict=True))
    got = _copies(m)
    assert got == expect  # the same multiset of (block, record), bit for bit
    assert m.report.segments_read == m.report.segments_written == 5003
    assert m.report.copies_written == len(seg) == sum(b.segments for b in m.blocks)
    for b in m.blocks:
        recs = m.read_block(b.key)
        assert isinstance(recs, np.memmap) and recs.dtype == SEGMENT_DTYPE
        assert b.counts_by_type == {int(k): int(v) for k, v in Counter(recs["type"].tolist()).items()}
    assert calls and calls[-1] == 5003
    # Re-opening gives the same manifest; the manifest lists the input's checksum.
    m2 = open_partition(tmp_path / "out")
    assert m2.blocks == m.blocks and m2.grid == m.grid
    import xxhash

    d = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert d["inputs"][0]["digest"] == "xxh3_128:" + xxhash.xxh3_128(path.read_bytes()).hexdigest()
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]


def test_buffers_and_open_file_limit_do_not_change_the_output(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    a, _ = _write_inputs(tmp_path, rng, 4000, "a.npy")
    b, _ = _write_inputs(tmp_path, rng, 3001, "b.npy")
    specs = [InputSpec(a, line_type=0), InputSpec(b, line_type=1)]
    big = partition(specs, tmp_path / "big", 32, 8, 64 << 20, 1000, bounds=((0, 0, 0), (1, 1, 1)))
    small = partition(
        specs, tmp_path / "small", 32, 8, 4 << 20, 1, bounds=((0, 0, 0), (1, 1, 1)), flush_segments=3, pool_segments=500
    )
    assert small.report.file_opens > big.report.file_opens  # the LRU really churned
    assert small.report.flushes > big.report.flushes
    assert [(x.key, x.checksum, x.counts_by_type) for x in big.blocks] == [
        (x.key, x.checksum, x.counts_by_type) for x in small.blocks
    ]
    assert small.counts_by_type()[1] > 0 and small.counts_by_type()[0] > 0


def test_bounds_pass_and_given_grid(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    path, segs = _write_inputs(tmp_path, rng, 999)
    m = partition([path], tmp_path / "o1", 16, 4, 8 << 20, 8)
    assert m.report.bounds_pass
    lo = np.minimum(segs["p0"].min(0), segs["p1"].min(0))
    assert np.array_equal(np.asarray(m.bounds[0]), lo) and m.grid.origin == tuple(lo.astype(float))
    g = Grid((0.0, 0.0, 0.0), 1 / 16, (16, 16, 16), 4)
    m2 = partition([path], tmp_path / "o2", g, memory_cap_bytes=8 << 20)
    assert m2.grid == g and m2.report.copies_written >= 999


@pytest.mark.parametrize("bounds_pass", [True, False])
def test_input_checksums_whichever_pass_reads_first(tmp_path: Path, bounds_pass: bool) -> None:
    # .npy inputs are hashed from the chunks their first pass reads (the bounds pass
    # when there is one); other formats by a read of their own. Each digest is the
    # file's, and skipped records read ahead on a thread are counted once.
    from avrcl.io import checksums
    from avrcl.io.inputs import TRUNCATED
    from avrcl.io.polylines import write_npz_polylines

    rng = np.random.default_rng(16)
    a, _ = _write_inputs(tmp_path, rng, 3001, "a.npy")
    b, segs_b = _write_inputs(tmp_path, rng, 777, "b.npy")
    data = b.read_bytes()
    b.write_bytes(data[: len(data) - 2 * 32 - 7])  # truncated: 2 records and a partial one short
    pts = rng.random((9, 3)).astype(np.float32)
    c = tmp_path / "c.npz"
    write_npz_polylines(c, pts, np.array([0, 4, 9]), radius=np.full(9, 0.01, np.float32))
    # A's spec overrides fields the reader writes into the bytes it has just read.
    m = partition([InputSpec(a, radius=0.004, line_type=2), b, c], tmp_path / "out", 16, 4, 8 << 20, 8,
                  skip_invalid=True, bounds=None if bounds_pass else ((0, 0, 0), (1, 1, 1)))
    assert m.report.bounds_pass is bounds_pass
    for f, info in zip((a, b, c), json.loads((tmp_path / "out" / "manifest.json").read_text())["inputs"], strict=True):
        assert (info["digest"], info["bytes"]) == checksums.file_checksum(str(f), checksums.INPUT_KIND)
    assert m.report.per_input[1]["skipped"] == {TRUNCATED: 3}
    assert m.report.segments_read == 3001 + 774 + 7


def test_bad_input_strict_and_skipped(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    path, segs = _write_inputs(tmp_path, rng, 300)
    segs["p0"][10, 1] = np.nan
    segs["p1"][20] = segs["p0"][20]
    segs["p1"][30, 2] = 1.5
    np.save(path, segs)
    with pytest.raises(InputError) as ei:
        partition([path], tmp_path / "out", 16, 4, 8 << 20, 8, bounds=((0, 0, 0), (1, 1, 1)))
    assert ei.value.record == 10 and str(path) in ei.value.path
    assert not (tmp_path / "out").exists()  # nothing half-written is left
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]
    m = partition([path], tmp_path / "out", 16, 4, 8 << 20, 8, skip_invalid=True, bounds=((0, 0, 0), (1, 1, 1)))
    assert m.report.skipped == {NON_FINITE: 1, ZERO_LENGTH: 1, OUT_OF_BOUNDS: 1}
    assert m.report.segments_read == 300 and m.report.segments_written == 297
    assert m.report.per_input[0]["skipped"] == m.report.skipped


def test_reader_refuses_damaged_or_unlisted_blocks(tmp_path: Path) -> None:
    path, _ = _write_inputs(tmp_path, np.random.default_rng(8), 2000)
    out = tmp_path / "out"
    m = partition([path], out, 16, 8, 8 << 20, 8, bounds=((0, 0, 0), (1, 1, 1)))
    info = m.blocks[0]
    with pytest.raises(StoreError, match="not in the manifest"):
        m.read_block((99, 0, 0))
    f = out / info.file
    data = bytearray(f.read_bytes())
    data[5] ^= 0xFF
    f.write_bytes(bytes(data))
    m.read_block(info.key)  # same size: the cheap check passes ...
    with pytest.raises(StoreError, match="checksum"):
        m.read_block(info.key, verify=True)  # ... the checksum does not
    f.write_bytes(bytes(data[:-32]))
    with pytest.raises(StoreError, match="bytes"):
        m.read_block(info.key)
    with pytest.raises(StoreError, match="not empty"):
        partition([path], out, 16, 8, 8 << 20, 8)
    (out / "manifest.json").unlink()
    with pytest.raises(StoreError, match="no manifest"):
        open_partition(out)


def test_failure_in_second_input_leaves_nothing(tmp_path: Path) -> None:
    a, _ = _write_inputs(tmp_path, np.random.default_rng(9), 500)
    (tmp_path / "b.npy").write_bytes(b"not a numpy file at all")
    with pytest.raises(InputError, match="b.npy"):
        partition([a, tmp_path / "b.npy"], tmp_path / "out", 16, 4, 8 << 20, 8, bounds=((0, 0, 0), (1, 1, 1)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npy"]


_MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import numpy as np
    from avrcl.partition import partition
    from avrcl.io.inputs import InputSpec
    from avrcl.ocl import get_runtime

    src, out, cap, binning = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    if binning == "device":
        # The OpenCL runtime and the loaded program are the process's, like numpy's:
        # loaded before the baseline (avrcl preprocess has them for voxelizing anyway).
        from avrcl.partition.bin_kernel import BinKernel
        from avrcl.core.grid import Grid
        lo, hi = np.zeros(3), np.ones(3)
        BinKernel(get_runtime(), Grid.from_bounds(lo, hi, 256, 32), lo, hi)

    def status(key):
        for line in open("/proc/self/status"):
            if line.startswith(key):
                return int(line.split()[1]) * 1024
        raise KeyError(key)

    base = status("VmRSS:")
    # Reset the high-water mark to the current RSS (Linux >= 4.0), so VmHWM below
    # is the peak during partition() alone, not the import's.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    m = partition([InputSpec(src)], out, 256, 32, cap, 16, bounds=((0, 0, 0), (1, 1, 1)), fsync=False,
                  binning=binning, rt=get_runtime() if binning != "host" else None)
    print(json.dumps({"base": base, "peak": status("VmHWM:"), "copies": m.report.copies_written,
                      "read": m.report.segments_read, "flushes": m.report.flushes,
                      "binning": m.report.binning}))
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("binning", ["host", "device"])
def test_memory_stays_under_cap_on_input_ten_times_larger(tmp_path: Path, binning: str) -> None:
    cap = 32 << 20
    n = 10 * cap // SEGMENT_DTYPE.itemsize + 12345  # input > 10 x cap
    src = tmp_path / "big.npy"
    rng = np.random.default_rng(10)
    header = {"descr": np.lib.format.dtype_to_descr(SEGMENT_DTYPE), "fortran_order": False, "shape": (n,)}
    with open(src, "wb") as f:  # written in chunks: the test itself stays bounded
        np.lib.format.write_array_header_2_0(f, header)
        for a in range(0, n, 1 << 18):
            k = min(n - a, 1 << 18)
            p0 = rng.random((k, 3))
            f.write(make_segments(p0, np.clip(p0 + rng.normal(0, 0.01, (k, 3)), 0, 1), 1e-3, rng.integers(0, 2, k)).tobytes())
    assert src.stat().st_size > 10 * cap
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run(
        [sys.executable, "-c", _MEMORY_SCRIPT, str(src), str(tmp_path / "out"), str(cap), binning],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["read"] == n and res["copies"] >= n
    assert res["binning"].startswith(binning)
    # The partitioner's working memory (peak RSS minus the RSS before the call: the
    # interpreter, numpy, avrcl) stays under the cap; page cache of the input and
    # output files is not RSS because the partitioner reads and writes, never maps.
    assert res["peak"] - res["base"] <= cap, res


def test_fast_path_lattice_and_invalid_records_keep_exact_copies_in_order(tmp_path: Path) -> None:
    # Ends snapped to block planes, segments in faces, and invalid records spread over
    # several chunks (a 4 MiB cap gives 2048-segment chunks): the chunk binner's
    # float32 test, its exact fallback and the validation mask must give, per block,
    # exactly the copies assign_blocks gives, in input order.
    rng = np.random.default_rng(11)
    p0, p1 = segments_on_lattice(rng, 9000, 4.0)
    n = len(p0)
    segs = make_segments(p0.astype(np.float32) / 4, p1.astype(np.float32) / 4, rng.uniform(1e-3, 1e-2, n), rng.integers(0, 3, n))
    bad = rng.choice(n, 40, replace=False)
    segs["p0"][bad[:20], 0] = np.nan
    segs["p1"][bad[20:]] = segs["p0"][bad[20:]]
    path = tmp_path / "lat.npy"
    np.save(path, segs)
    m = partition([path], tmp_path / "out", 16, 4, 4 << 20, 5, skip_invalid=True, bounds=((0, 0, 0), (1, 1, 1)))
    good = np.ones(n, bool)
    good[bad] = False
    idx = np.flatnonzero(good)
    seg, bid = assign_blocks(segs["p0"][idx], segs["p1"][idx], m.grid)
    assert m.report.segments_written == len(idx) and m.report.copies_written == len(seg)
    assert m.report.skipped == {NON_FINITE: 20, ZERO_LENGTH: 20}
    for b in m.blocks:
        flat = np.ravel_multi_index(b.key, m.grid.n_blocks)
        want = segs[idx[seg[bid == flat]]]  # seg is sorted: input order
        assert m.read_block(b.key).tobytes() == want.tobytes()
    assert sum(b.segments for b in m.blocks) == len(seg)


@pytest.mark.parametrize("legacy", ["crc32", "blake2b"])
def test_block_checksums_are_xxh3_and_legacy_kinds_still_verify(tmp_path: Path, legacy: str) -> None:
    import hashlib
    import zlib

    import xxhash

    path, _ = _write_inputs(tmp_path, np.random.default_rng(12), 1500)
    out = tmp_path / "out"
    m = partition([path], out, 16, 8, 8 << 20, 8, bounds=((0, 0, 0), (1, 1, 1)))
    assert len(m.blocks) >= 2
    for b in m.blocks:
        data = (out / b.file).read_bytes()
        assert b.checksum == f"xxh3:{xxhash.xxh3_64(data).hexdigest()}"
        m.read_block(b.key, verify=True)
    # A manifest written by an earlier version (key "blake2b", holding a CRC-32 or a
    # bare blake2b digest) is still read and checked; one wrong value is caught.
    d = json.loads((out / "manifest.json").read_text())
    for x in d["blocks"]:
        del x["checksum"]
        data = (out / x["file"]).read_bytes()
        x["blake2b"] = f"crc32:{zlib.crc32(data):08x}" if legacy == "crc32" else hashlib.blake2b(data).hexdigest()
    d["blocks"][0]["blake2b"] = "crc32:00000000" if legacy == "crc32" else "0" * 128
    (out / "manifest.json").write_text(json.dumps(d))
    old = open_partition(out)
    old.read_block(old.blocks[1].key, verify=True)
    with pytest.raises(StoreError, match="checksum"):
        old.read_block(old.blocks[0].key, verify=True)


def test_large_line_type_numbers_are_counted(tmp_path: Path) -> None:
    # Type 60000 next to type 0: the writer's per-run type table must not be sized
    # by the largest type number times the runs (it falls back to per-run counts).
    rng = np.random.default_rng(13)
    path, segs = _write_inputs(tmp_path, rng, 3000)
    segs["type"] = np.where(rng.random(len(segs)) < 0.5, 0, 60000)
    np.save(path, segs)
    m = partition([path], tmp_path / "out", 32, 4, 8 << 20, 8, bounds=((0, 0, 0), (1, 1, 1)))
    for b in m.blocks:
        recs = m.read_block(b.key)
        assert b.counts_by_type == {int(k): int(v) for k, v in Counter(recs["type"].tolist()).items()}
    assert set(m.counts_by_type()) == {0, 60000}


def test_checksum_kinds_round_trip_and_unknown_kinds_never_match(tmp_path: Path) -> None:
    import hashlib

    from avrcl.io import checksums

    f = tmp_path / "x.bin"
    # 3 MiB and a bit: several of the streamed reader's 1 MiB buffers and a short tail
    data = np.random.default_rng(3).bytes((3 << 20) + 17)
    f.write_bytes(data)
    for kind in ("xxh3", "xxh3_128", "crc32", "blake2b"):
        rec, n = checksums.file_checksum(str(f), kind)
        assert n == len(data) and checksums.kind_of(rec) == kind
        assert checksums.matches(str(f), rec)
    assert checksums.file_checksum(str(f), "blake2b")[0] == hashlib.blake2b(data).hexdigest()
    assert not checksums.matches(str(f), "md5:" + hashlib.md5(data).hexdigest())
    f.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # one bit flipped in the tail
    for kind in ("xxh3", "xxh3_128", "crc32", "blake2b"):
        assert not checksums.matches(str(f), checksums.tag(kind, _hash_of(kind, data)))


def _hash_of(kind: str, data: bytes):  # type: ignore[no-untyped-def]
    from avrcl.io import checksums

    h = checksums.new(kind)
    h.update(data)
    return h


def test_iter_block_reads_the_block_in_chunks(tmp_path: Path) -> None:
    path, _ = _write_inputs(tmp_path, np.random.default_rng(21), 3001)
    m = partition([path], tmp_path / "out", 16, 8, 8 << 20, 8, bounds=((0, 0, 0), (1, 1, 1)))
    b = max(m.blocks, key=lambda x: x.segments)
    whole = np.array(m.read_block(b.key))
    for k in (1, 7, b.segments - 1, b.segments, b.segments + 5):
        parts = [np.array(c) for c in m.iter_block(b.key, k)]  # copies: the buffer is reused
        assert all(len(p) <= k for p in parts) and len(parts) == -(-b.segments // k)
        assert np.concatenate(parts).tobytes() == whole.tobytes()
    # One buffer a thread, kept from call to call: every block read after another, and two
    # threads reading blocks at once, each chunk the file's bytes.
    import threading

    def read_all(out: list) -> None:
        for _ in range(3):
            for blk in m.blocks:
                for c in m.iter_block(blk.key, 50):
                    out.append(c.tobytes())

    runs: list[list] = [[], []]
    threads = [threading.Thread(target=read_all, args=(r,)) for r in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    want = [np.array(m.read_block(blk.key))[i:i + 50].tobytes() for blk in m.blocks
            for i in range(0, blk.segments, 50)] * 3
    assert runs[0] == want and runs[1] == want
    # a file shorter than the manifest says is refused, as read_block refuses it
    with open(tmp_path / "out" / b.file, "r+b") as f:
        f.truncate(b.nbytes - 32)
    with pytest.raises(StoreError, match="bytes"):
        list(m.iter_block(b.key, 5))


def test_fast_box_is_the_box_of_valid_chunks_and_refuses_the_others() -> None:
    # The bounds pass's reductions over the records as they lie, against the box of
    # the ends by columns; any invalid record (NaN, inf, zero length, bad radius) must
    # send the chunk to the exact validation, two equal coordinates must not.
    from avrcl.partition import BOX_ROW, BOX_SLAB, fast_box

    rng = np.random.default_rng(21)
    scratch: list[np.ndarray] = []
    slab = BOX_SLAB * BOX_ROW  # records reduced at once
    for trial in range(200):
        # Within a row, and over several slabs with a tail (every third trial).
        n = int(rng.integers(1, 3 * BOX_ROW)) if trial % 3 else int(rng.integers(slab - 5, 3 * slab + 700))
        p0 = rng.normal(0, 10, (n, 3)).astype(np.float32)
        p1 = (p0 + rng.normal(0, 1, (n, 3))).astype(np.float32)
        segs = make_segments(p0, p1, rng.uniform(0.01, 1, n), rng.integers(0, 65536, n))
        segs["material"] = rng.integers(0, 65536, n)  # any bits in the last word
        kind, i = trial % 7, int(rng.integers(0, n))
        if trial % 3 == 0 and trial % 2:  # on a slab's last or first record, or the tail's
            i = min(n - 1, [slab - 1, slab, n - 1][trial % 3 if trial % 9 else 2])
        if kind == 1:
            segs["p0"][i, trial % 3] = np.nan
        elif kind == 2:
            segs["p1"][i] = segs["p0"][i]
        elif kind == 3:
            segs["radius"][i] = [0.0, -1.0, np.inf, np.nan][trial % 4]
        elif kind == 4:
            segs["p1"][i, 0] = -np.inf
        elif kind == 5:
            segs["p1"][i, :2] = segs["p0"][i, :2]  # valid: z differs
        got = fast_box(segs, scratch)
        if kind in (1, 2, 3, 4):
            assert got is None, trial
            continue
        assert got is not None, trial
        a, b = segs["p0"].astype(float), segs["p1"].astype(float)
        np.testing.assert_array_equal(got[0], np.minimum(a.min(0), b.min(0)))
        np.testing.assert_array_equal(got[1], np.maximum(a.max(0), b.max(0)))


def test_blocks_folder_swapped_for_a_link_gets_no_writes(tmp_path, monkeypatch):
    """Block files are opened relative to the blocks folder's descriptor, never through
    a link: a folder swapped for one before the first write stops the pass, clearly,
    and leaves nothing outside (issue 15 item 3)."""
    import avrcl.partition as part_mod

    rng = np.random.default_rng(5)
    p0 = rng.uniform(0.1, 0.9, (500, 3))
    src = tmp_path / "s.npy"
    np.save(src, make_segments(p0, np.clip(p0 + 0.03, 0, 1), 0.001))
    outside = tmp_path / "outside"
    outside.mkdir()
    real_add = part_mod.BlockWriter.add_runs

    def swap_then_add(self, *a, **kw):
        blocks = self.root / part_mod.BLOCK_DIR
        if not blocks.is_symlink():
            blocks.rmdir()
            os.symlink(outside, blocks)
        return real_add(self, *a, **kw)

    monkeypatch.setattr(part_mod.BlockWriter, "add_runs", swap_then_add)
    with pytest.raises(StoreError, match="partitioning into"):
        partition([src], tmp_path / "p", 16, 8, 8 << 20, binning="host", flush_segments=1)
    assert list(outside.iterdir()) == []
    assert not (tmp_path / "p").exists() and not list(tmp_path.glob(".p.partial-*"))
