"""The partitioner's OpenCL block test (kernels/bin.cl, avrcl/partition/bin_kernel.py) against the
host's float64 decision, and partitions binned on the device against numpy's, byte
for byte.

The kernel decides in float32 with per-axis thresholds what the host decides in
float64 (floor of a rounded quotient): the data here sit on those thresholds and one
or two float32 steps either side, in block faces, on the grid's own faces, and break
every validity rule once."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_partition import segments_on_lattice

import avrcl.partition.bin_kernel as bk
import avrcl.partition.device as part  # where the pass looks up make_bin_kernel and AUTO_DEVICE_MIN_BYTES
from avrcl.core.errors import InputError, OpenCLUnavailable
from avrcl.core.grid import Grid
from avrcl.core.hostmem import aligned_empty
from avrcl.core.segments import SEGMENT_DTYPE, make_segments
from avrcl.io.inputs import Chunk
from avrcl.io.validate import valid_mask
from avrcl.ocl import get_runtime
from avrcl.partition import assign_blocks_exact
from avrcl.partition import partition as _partition
from avrcl.partition.bin_kernel import BinKernel, block_thresholds


def partition(*args, **kw):  # type: ignore[no-untyped-def]
    """``avrcl.partition.partition`` with the runtime an entry point would hand it (none
    for host binning, which needs no device: a coordinator without one bins so)."""
    return _partition(*args, rt=None if kw.get("binning") == "host" else get_runtime(), **kw)


def _host_index(x: np.ndarray, grid: Grid, axis: int) -> np.ndarray:
    """The host's clamped block index (partition.assign_blocks_exact), for float32 x."""
    with np.errstate(invalid="ignore"):
        q = np.floor((x.astype(np.float64) - grid.lo[axis]) / grid.block_edge)
        q = np.nan_to_num(q, nan=0.0)  # only invalid records (their keys say "bad")
    return np.clip(q, 0, grid.n_blocks[axis] - 1).astype(np.int64)


@settings(max_examples=60, deadline=None)
@given(lo=st.floats(-1e4, 1e4), edge=st.floats(1e-3, 50.0), nb=st.integers(1, 40), axis=st.integers(0, 2))
def test_thresholds_are_the_first_float32_of_each_block(lo: float, edge: float, nb: int, axis: int) -> None:
    shape = [8, 8, 8]
    shape[axis] = 8 * nb
    origin = [0.0, 0.0, 0.0]
    origin[axis] = lo
    g = Grid(tuple(origin), edge / 8, tuple(shape), 8)
    thr = block_thresholds(g)
    nbs = g.n_blocks
    t = thr[sum(n + 1 for n in nbs[:axis]) :][: nbs[axis] + 1]
    assert t[0] == -np.inf and t[-1] == np.inf and np.all(t[1:] > t[:-1])
    for j in range(1, nbs[axis]):
        at = np.float32(t[j])
        below = np.nextafter(at, np.float32(-np.inf))
        q = np.floor((np.array([at, below], np.float64) - g.lo[axis]) / g.block_edge)
        assert q[0] >= j > q[1]


def _adversarial(grid: Grid, rng: np.random.Generator, n: int) -> np.ndarray:
    """Segments whose ends sit on block thresholds, 0-2 float32 steps off them, on the
    grid's faces, or anywhere; some lying in a block face, some crossing one plane,
    some several."""
    thr = block_thresholds(grid)
    nbs = grid.n_blocks
    offs = np.cumsum([0] + [k + 1 for k in nbs])
    ends = []
    for _ in range(2):
        p = np.empty((n, 3), np.float32)
        for a in range(3):
            t = thr[offs[a] + 1 : offs[a] + nbs[a]]  # the inner thresholds
            x = rng.uniform(grid.lo[a], grid.hi[a], n).astype(np.float32)
            pick = rng.random(n)
            if len(t):
                on = pick < 0.5
                x[on] = rng.choice(t, int(on.sum()))
                steps = rng.integers(-2, 3, n)
                for s in (-2, -1, 1, 2):
                    m = on & (steps == s)
                    for _ in range(abs(s)):
                        x[m] = np.nextafter(x[m], np.float32(np.inf if s > 0 else -np.inf))
            x[(pick > 0.5) & (pick < 0.55)] = np.float32(grid.lo[a])
            p[:, a] = x
        ends.append(p)
    p0, p1 = ends
    near = rng.random(n) < 0.5  # short segments: one block, or one plane crossed
    p1[near] = p0[near] + rng.normal(0, 0.05 * grid.block_edge, (int(near.sum()), 3)).astype(np.float32)
    face = rng.random(n) < 0.15
    p1[face, 0] = p0[face, 0]
    lo32 = np.nextafter(grid.lo.astype(np.float32), np.float32(np.inf))
    hi32 = np.nextafter(grid.hi.astype(np.float32), np.float32(-np.inf))
    p0, p1 = np.clip(p0, lo32, hi32), np.clip(p1, lo32, hi32)
    return make_segments(p0, p1, rng.uniform(1e-4, 1e-3, n), rng.integers(0, 4, n))


def _break_some(segs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Every validity rule broken once or more, at random records."""
    segs = segs.copy()
    idx = rng.choice(len(segs), 60, replace=False)
    segs["p0"][idx[0:10], 1] = np.nan
    segs["p1"][idx[10:15], 2] = np.inf
    segs["p1"][idx[15:25]] = segs["p0"][idx[15:25]]
    segs["radius"][idx[25:30]] = 0.0
    segs["radius"][idx[30:35]] = -1.0
    segs["radius"][idx[35:40]] = np.nan
    segs["radius"][idx[40:45]] = np.inf
    segs["p0"][idx[45:50], 0] = np.float32(1e30)
    segs["p1"][idx[50:60], 2] = np.float32(-1e30)
    return segs


def _expected(segs: np.ndarray, grid: Grid, lo: np.ndarray, hi: np.ndarray, key_bits: int) -> tuple[np.ndarray, np.ndarray]:
    """The keys the kernel must give, from the host's own tests."""
    block_all = (1 << key_bits) - 1
    bad, slow = block_all << 16, (block_all - 1) << 16
    n = len(segs)
    key = np.full(n, bad, np.uint64)
    key2 = np.full(n, bad, np.uint64)
    valid = valid_mask(Chunk(segs, 0), "test", lo, hi, skip_invalid=True, skipped=Counter())
    ok = np.ones(n, bool) if valid is None else valid
    b0 = np.stack([_host_index(segs["p0"][:, a], grid, a) for a in range(3)], 1)
    b1 = np.stack([_host_index(segs["p1"][:, a], grid, a) for a in range(3)], 1)
    nb = grid.n_blocks
    flat0 = (b0[:, 0] * nb[1] + b0[:, 1]) * nb[2] + b0[:, 2]
    flat1 = (b1[:, 0] * nb[1] + b1[:, 1]) * nb[2] + b1[:, 2]
    planes = np.abs(b1 - b0).sum(1)
    t = segs["type"].astype(np.uint64)
    key |= t  # every first key carries the type; a missing second key does not
    key[ok & (planes <= 1)] = (flat0[ok & (planes <= 1)].astype(np.uint64) << 16) | t[ok & (planes <= 1)]
    key[ok & (planes > 1)] = slow | t[ok & (planes > 1)]
    one = ok & (planes == 1)
    key2[one] = (flat1[one].astype(np.uint64) << 16) | t[one]
    # The exact cut agrees: one block, or the two end blocks, in that order.
    idx = np.flatnonzero(ok & (planes <= 1))
    seg_s, bid_s = assign_blocks_exact(segs["p0"][idx], segs["p1"][idx], grid)
    want_first = flat0[idx]
    first = np.searchsorted(seg_s, np.arange(len(idx)))
    assert np.array_equal(bid_s[first], want_first)
    assert np.array_equal(np.bincount(seg_s, minlength=len(idx)), 1 + (planes[idx] == 1))
    return key, key2


@pytest.mark.parametrize(
    "resolution, gather",
    [(256, False), (256, True), (2048, True), (2048, False)],
    ids=["8-blocks-count", "8-blocks-gather", "64-blocks-key64-gather", "64-blocks-key64-count"],
)
def test_kernel_keys_match_the_host_float64_decision(resolution: int, gather: bool,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(resolution + gather)
    lo, hi = np.array([-3.25, 0.1, 17.0]), np.array([4.0, 2.7, 31.5])
    grid = Grid.from_bounds(lo, hi, resolution, 32)
    monkeypatch.setattr(bk, "COUNT_MAX_BLOCKS", 0 if gather else 10**6)
    kern = BinKernel(get_runtime(), grid, lo, hi)
    assert kern.gather == gather
    assert kern.key64 == (int(np.prod(grid.n_blocks)) > 65534)
    segs = _break_some(_adversarial(grid, rng, 20003), rng)  # not a multiple of 8
    recs = aligned_empty(len(segs), SEGMENT_DTYPE)
    recs[:] = segs
    key, key2 = kern.keys(recs)
    want, want2 = _expected(recs, grid, lo, hi, 48 if kern.key64 else 16)
    assert key.dtype == kern.key_dtype
    bad = want >> np.uint64(16) == np.uint64(kern.bad_key >> 16)
    assert bad.sum() >= 60
    np.testing.assert_array_equal(key.astype(np.uint64), want)
    np.testing.assert_array_equal(key2.astype(np.uint64), want2)
    # every kind of key occurs
    blk = want >> np.uint64(16)
    assert (blk == np.uint64(kern.slow_key >> 16)).any() and (want2 != want2.max()).any()


@pytest.mark.parametrize("n", [1, 7, 9, 513])
def test_short_chunks_and_partial_work_groups(n: int) -> None:
    # The kernel rereads record n - 1 past the end and writes whole groups of 8 keys:
    # the first n keys must still be the host's.
    rng = np.random.default_rng(n)
    lo, hi = np.zeros(3), np.ones(3)
    grid = Grid.from_bounds(lo, hi, 64, 16)
    kern = BinKernel(get_runtime(), grid, lo, hi)
    segs = _adversarial(grid, rng, n)
    recs = aligned_empty(n, SEGMENT_DTYPE)
    recs[:] = segs
    key, key2 = kern.keys(recs)
    want, want2 = _expected(recs, grid, lo, hi, 16)
    assert len(key) == n == len(key2)
    np.testing.assert_array_equal(key.astype(np.uint64), want)
    np.testing.assert_array_equal(key2.astype(np.uint64), want2)


def test_keys_stay_valid_until_the_next_call_but_one() -> None:
    # The partition makes a chunk's keys on its reading thread while the binning
    # thread still uses the chunk before's: two sets of outputs, used in turn.
    rng = np.random.default_rng(11)
    lo, hi = np.zeros(3), np.ones(3)
    grid = Grid.from_bounds(lo, hi, 64, 16)
    kern = BinKernel(get_runtime(), grid, lo, hi)
    recs = [aligned_empty(n, SEGMENT_DTYPE) for n in (700, 500, 900)]
    for r in recs:
        r[:] = _adversarial(grid, rng, len(r))
    wants = [_expected(r, grid, lo, hi, 16) for r in recs]
    got = [kern.keys(recs[0])]
    for i in (1, 2):
        got.append(kern.keys(recs[i]))
        prev, want_prev = got[i - 1], wants[i - 1]
        np.testing.assert_array_equal(prev[0].astype(np.uint64), want_prev[0])  # untouched by call i
        np.testing.assert_array_equal(prev[1].astype(np.uint64), want_prev[1])
    assert np.shares_memory(got[0][0], got[2][0])  # the next call but one reuses them


def test_devices_the_kernel_cannot_serve_are_refused_with_the_way_out() -> None:
    from avrcl.core.errors import AvrclError

    lo, hi = np.zeros(3), np.ones(3)
    rt = get_runtime()

    class NoSubnormals:  # a device that flushes float32 subnormals
        single_fp_config = 0

    class Flushing:
        device = NoSubnormals()
        info = rt.info

    with pytest.raises(AvrclError, match="subnormals"):
        BinKernel(Flushing(), Grid.from_bounds(lo, hi, 64, 16), lo, hi)
    # Coordinates far from the origin for tiny blocks: float32 cannot place them.
    far_lo, far_hi = np.full(3, 1e6), np.full(3, 1e6 + 0.5)
    with pytest.raises(AvrclError, match="binning='host'"):
        BinKernel(rt, Grid.from_bounds(far_lo, far_hi, 4096, 8), far_lo, far_hi)


def test_misaligned_records_are_copied_not_mapped() -> None:
    rng = np.random.default_rng(3)
    lo, hi = np.zeros(3), np.ones(3)
    grid = Grid.from_bounds(lo, hi, 64, 16)
    kern = BinKernel(get_runtime(), grid, lo, hi)
    segs = _adversarial(grid, rng, 5000)
    raw = aligned_empty(len(segs) * SEGMENT_DTYPE.itemsize + 16, np.uint8)
    shifted = raw[16 : 16 + segs.nbytes].view(SEGMENT_DTYPE)  # 16 bytes off alignment
    shifted[:] = segs
    assert shifted.ctypes.data % kern.align != 0
    got = [k.copy() for k in kern.keys(shifted)]
    aligned = aligned_empty(len(segs), SEGMENT_DTYPE)
    aligned[:] = segs
    want = kern.keys(aligned)
    for g_, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g_, w)
    with pytest.raises(ValueError, match="contiguous"):
        kern.keys(segs[::2])


def _partition_bytes(out: Path) -> tuple[list, dict[str, bytes]]:
    man = json.loads((out / "manifest.json").read_text())
    return man["blocks"], {b["file"]: (out / b["file"]).read_bytes() for b in man["blocks"]}


def _scenes(tmp: Path) -> list[tuple[str, Path, dict]]:
    rng = np.random.default_rng(5)
    out = []
    p0, p1 = segments_on_lattice(rng, 30000, 4.0)
    lat = make_segments(p0.astype(np.float32) / 4, p1.astype(np.float32) / 4, rng.uniform(1e-3, 1e-2, len(p0)),
                        rng.integers(0, 3, len(p0)))
    np.save(tmp / "lattice.npy", lat)
    out.append(("lattice", tmp / "lattice.npy", {"bounds": ((0, 0, 0), (1, 1, 1))}))
    broken = _break_some(lat, rng)
    np.save(tmp / "broken.npy", broken)
    out.append(("broken-skipped", tmp / "broken.npy", {"bounds": ((0, 0, 0), (1, 1, 1)), "skip_invalid": True}))
    # Long paths of short steps (the coherent case the run sort is for), one type each.
    steps = rng.normal(0, 0.004, (40000, 3)).astype(np.float32)
    path = np.cumsum(steps, 0) % 1.0
    cut = np.abs(np.diff(path, axis=0)).max(1) < 0.5
    walk = make_segments(path[:-1][cut], path[1:][cut], 1e-3, (np.arange(int(cut.sum())) // 5000) % 7)
    np.save(tmp / "walk.npy", walk)
    out.append(("walk-no-bounds", tmp / "walk.npy", {}))
    return out


@pytest.mark.parametrize("cap", [4 << 20, 64 << 20], ids=["4MiB-small-chunks", "64MiB"])
def test_device_binning_writes_the_host_partition(tmp_path: Path, cap: int) -> None:
    for name, path, kw in _scenes(tmp_path):
        res = {}
        for mode in ("host", "device"):
            out = tmp_path / f"{name}-{mode}"
            m = partition([path], out, 64, 8, cap, 7, binning=mode, **kw)
            assert m.report.binning.startswith(mode)
            res[mode] = (_partition_bytes(out), m.report)
        (bh, fh), rh = res["host"]
        (bd, fd), rd = res["device"]
        assert bh == bd, name  # keys, counts per type, sizes, checksums
        assert fh == fd, name
        assert (rh.segments_read, rh.segments_written, rh.copies_written, rh.skipped) == \
               (rd.segments_read, rd.segments_written, rd.copies_written, rd.skipped), name


def test_auto_uses_the_device_for_large_inputs_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (name, path, kw), *_ = _scenes(tmp_path)
    size = path.stat().st_size
    monkeypatch.setattr(part, "AUTO_DEVICE_MIN_BYTES", size + 1)
    small = partition([path], tmp_path / "small", 64, 8, 64 << 20, 7, binning="auto", **kw)
    assert small.report.binning == "host"
    monkeypatch.setattr(part, "AUTO_DEVICE_MIN_BYTES", size)
    large = partition([path], tmp_path / "large", 64, 8, 64 << 20, 7, binning="auto", **kw)
    assert large.report.binning.startswith("device (")
    assert _partition_bytes(tmp_path / "small") == _partition_bytes(tmp_path / "large")


def test_without_opencl_auto_uses_numpy_and_device_refuses(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (name, path, kw), *_ = _scenes(tmp_path)

    def unavailable(*a, **k):  # type: ignore[no-untyped-def]
        raise OpenCLUnavailable("no OpenCL platform (test)")

    monkeypatch.setattr(part, "make_bin_kernel", unavailable)
    monkeypatch.setattr(part, "AUTO_DEVICE_MIN_BYTES", 0)
    m = partition([path], tmp_path / "auto", 64, 8, 64 << 20, 7, binning="auto", **kw)
    assert m.report.binning == "host"
    with pytest.raises(OpenCLUnavailable, match="no OpenCL platform"):
        partition([path], tmp_path / "dev", 64, 8, 64 << 20, 7, binning="device", **kw)
    assert not (tmp_path / "dev").exists()
    with pytest.raises(Exception, match="binning must be one of"):
        partition([path], tmp_path / "bad", 64, 8, 64 << 20, 7, binning="gpu", **kw)


def test_device_refuses_without_a_kernel_even_with_nothing_to_bin(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def unavailable(*a, **k):  # type: ignore[no-untyped-def]
        raise OpenCLUnavailable("no OpenCL platform (test)")

    monkeypatch.setattr(part, "make_bin_kernel", unavailable)
    np.save(tmp_path / "empty.npy", np.zeros(0, SEGMENT_DTYPE))
    with pytest.raises(OpenCLUnavailable, match="no OpenCL platform"):
        partition([tmp_path / "empty.npy"], tmp_path / "dev", 64, 8, 64 << 20, 7, binning="device",
                  bounds=((0, 0, 0), (1, 1, 1)))
    assert not (tmp_path / "dev").exists()


def _open_files() -> set[str]:
    out = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            out.add(os.readlink(fd))
        except OSError:
            pass
    return out


def test_a_device_failure_mid_pass_leaves_the_rest_to_numpy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (name, path, kw), *_ = _scenes(tmp_path)
    real = BinKernel.keys
    calls = {"n": 0}

    def failing(self, segs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] > 2:
            raise OpenCLUnavailable("out of resources (test)")
        return real(self, segs)

    monkeypatch.setattr(BinKernel, "keys", failing)
    monkeypatch.setattr(part, "AUTO_DEVICE_MIN_BYTES", 0)
    # 4 MiB cap: 2048-segment chunks, so the device bins two and numpy the rest.
    m = partition([path], tmp_path / "auto", 64, 8, 4 << 20, 7, binning="auto", **kw)
    assert m.report.binning.startswith("host (the device failed at segment 4096 ")
    partition([path], tmp_path / "host", 64, 8, 4 << 20, 7, binning="host", **kw)
    assert _partition_bytes(tmp_path / "auto") == _partition_bytes(tmp_path / "host")
    calls["n"] = 0
    with pytest.raises(OpenCLUnavailable, match="out of resources"):
        partition([path], tmp_path / "dev", 64, 8, 4 << 20, 7, binning="device", **kw)
    # The input is closed when the error leaves partition(), not when a garbage
    # collection frees the traceback holding the read-ahead's frames.
    if Path("/proc/self/fd").is_dir():
        assert str(path) not in _open_files()


def test_both_binnings_raise_the_first_error_in_record_order(tmp_path: Path) -> None:
    # At the default cap, with a reader-level error (a type out of range in a
    # non-native dtype) after a bad record in the same chunk: the first bad record is
    # named either way.
    rng = np.random.default_rng(12)
    n = 200_000
    dt = np.dtype([("p0", "<f4", (3,)), ("p1", "<f4", (3,)), ("radius", "<f4"), ("type", "<i4")])
    recs = np.zeros(n, dt)
    recs["p0"] = rng.uniform(0, 1, (n, 3))
    recs["p1"] = np.clip(recs["p0"] + 0.001, 0, 1)
    recs["radius"] = 1e-3
    recs["p0"][10, 0] = np.nan
    recs["type"][100_000] = 70_000
    path = tmp_path / "i4.npy"
    np.save(path, recs)
    for mode in ("host", "device"):
        with pytest.raises(InputError) as e:
            partition([path], tmp_path / mode, 64, 8, binning=mode, bounds=((0, 0, 0), (1, 1, 1)))
        assert "record 10" in str(e.value) and "non_finite" in str(e.value), (mode, str(e.value))


@pytest.mark.parametrize("mode", ["host", "device"])
def test_invalid_record_error_names_file_and_record(tmp_path: Path, mode: str) -> None:
    rng = np.random.default_rng(8)
    p0 = rng.uniform(0, 1, (5000, 3)).astype(np.float32)
    segs = make_segments(p0, np.clip(p0 + 0.01, 0, 1), 1e-3, 0)
    segs["p1"][3217, 1] = np.nan
    path = tmp_path / "nan.npy"
    np.save(path, segs)
    with pytest.raises(InputError) as e:
        partition([path], tmp_path / "out", 32, 8, 64 << 20, binning=mode, bounds=((0, 0, 0), (1, 1, 1)))
    assert str(path) in str(e.value) and "3217" in str(e.value)
