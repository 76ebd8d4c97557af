"""The coefficient store: round trips, precision, atomicity, checksums, concurrency, info."""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import re
import signal
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import avrcl.store as store_mod
from avrcl.cli.preprocess import configure_info, info_command
from avrcl.core.errors import StoreError
from avrcl.core.grid import Grid
from avrcl.store import (
    StoreWriter,
    block_path,
    open_store,
    pack_coefficients,
    quantize,
    write_block,
)

REPO = Path(__file__).resolve().parents[1]
CH3 = ["area", "colour_area", "optical_depth"]
CH5 = ["area", "colour_area", "colour_area_g", "colour_area_b", "optical_depth"]
# An awkward grid: partial last blocks on every axis (70 = 2*32 + 6, ...).
GRID = Grid((-1.0, 0.5, 2.0), 0.125, (70, 40, 33), 32)


def _make(tmp_path: Path, precision: str = "float32", channels=CH3, order: int = 4, **kw) -> StoreWriter:
    return StoreWriter.create(
        tmp_path / "s.avr",
        [GRID],
        ["electric", "magnetic"],
        channels,
        order,
        precision,
        {"name": "test"},
        **kw,
    )


def _random_block(
    rng: np.random.Generator,
    n: int,
    nch: int,
    nc: int,
    block_size: int = 32,
    keep: float = 0.3,
    scale: float = 1.0,
):
    vox = np.sort(rng.choice(block_size**3, n, replace=False)).astype(np.uint32)
    dense = (rng.normal(size=(n, nch, nc)) * scale).astype(np.float32)
    mask = rng.random((n, nch, nc)) < keep
    return vox, dense, mask


def _write_random(root: Path, rng, key, n, nch=3, nc=25, precision="float32", **kw):
    vox, dense, mask = _random_block(rng, n, nch, nc, **kw)
    off, lm, val = pack_coefficients(vox, dense, mask)
    rec = write_block(root, key[0], key[1], key[2], vox, off, lm, val, precision, nch=nch)
    return rec, vox, np.where(mask, dense, 0)


# --------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize(("n", "channels", "order"), [(1, CH3, 0), (2, CH5, 3), (37, CH3, 8), (1029, CH5, 4)])
def test_float32_round_trip_is_exact(tmp_path, rng, n, channels, order):
    w = _make(tmp_path, channels=channels, order=order)
    nc = (order + 1) ** 2
    rec, vox, expect = _write_random(w.path, rng, (0, 1, (2, 1, 0)), n, len(channels), nc)
    w.commit([rec])
    s = open_store(w.path)
    ids, got = s.dense_block((0, "magnetic", (2, 1, 0)))
    np.testing.assert_array_equal(ids, vox)
    np.testing.assert_array_equal(got, expect)  # float32 is stored as is: exact
    assert got.dtype == np.float32 and got.shape == (n, len(channels), nc)
    assert rec.voxels == n and rec.coeffs == np.count_nonzero(expect)  # N(0,1) draws are never 0
    b = s.read_block(rec)
    assert isinstance(b.voxel, np.memmap)  # lazy: mapped, not read
    xyz = b.voxel_xyz()
    assert np.all(xyz // 32 == np.array([2, 1, 0]))
    np.testing.assert_array_equal(b.voxel_local() @ np.array([1, 32, 32 * 32]), vox)


def test_pack_matches_mask_counts(rng):
    vox, dense, mask = _random_block(rng, 11, 5, 16)
    off, lm, val = pack_coefficients(vox, dense, mask)
    assert off.dtype == np.uint32 and lm.dtype == np.uint16 and val.dtype == np.float32
    np.testing.assert_array_equal(np.diff(off), mask.reshape(-1, 16).sum(axis=1))
    np.testing.assert_array_equal(val, dense[mask])  # row-major order, lm increasing in a row
    for r in range(len(off) - 1):
        assert np.all(np.diff(lm[off[r] : off[r + 1]].astype(int)) > 0)


def test_empty_block(tmp_path):
    w = _make(tmp_path)
    rec = write_block(
        w.path,
        0,
        0,
        (0, 0, 0),
        np.zeros(0, np.uint32),
        np.zeros(1, np.uint32),
        np.zeros(0, np.uint16),
        np.zeros(0, np.float32),
        "float32",
    )
    w.commit([rec])
    s = open_store(w.path)
    ids, coeffs = s.dense_block((0, 0, (0, 0, 0)))
    assert ids.shape == (0,) and coeffs.shape == (0, 3, 25)
    assert rec.voxels == 0 and rec.coeffs == 0
    assert w.done_blocks() == {(0, 0, (0, 0, 0))}  # an empty block is done, not to be redone


def test_one_voxel_in_partial_last_block(tmp_path, rng):
    w = _make(tmp_path, precision="float16")
    last = tuple(n - 1 for n in GRID.n_blocks)  # holds voxels (64..69, 32..39, 32..32)
    vox = np.array([5 + 32 * (7 + 32 * 0)], np.uint32)
    dense = rng.normal(size=(1, 3, 25)).astype(np.float32)
    mask = np.zeros((1, 3, 25), bool)
    mask[0, :, 0] = True  # one coefficient per channel
    off, lm, val = pack_coefficients(vox, dense, mask)
    w.commit([write_block(w.path, 0, 0, last, vox, off, lm, val, "float16")])
    b = open_store(w.path).read_block((0, 0, last))
    np.testing.assert_array_equal(b.voxel_xyz(), [[69, 39, 32]])
    # One float16 rounding (relative 2**-11) of each value: the scale maps the
    # channel's one value into [2**14, 2**15), well inside the normal range.
    np.testing.assert_allclose(b.dense()[0, :, 0], dense[0, :, 0], rtol=2.0**-11)


def test_region_yields_overlapping_blocks(tmp_path, rng):
    w = _make(tmp_path)
    keys = [(0, 0, (0, 0, 0)), (0, 0, (1, 0, 0)), (0, 0, (2, 1, 1)), (0, 1, (1, 0, 0))]
    w.commit([_write_random(w.path, rng, k, 3)[0] for k in keys])
    s = open_store(w.path)
    got = {b.record.key for b in s.region(0, (40, 0, 0), (64, 32, 32))}  # inside block (1,0,0)
    assert got == {(0, 0, (1, 0, 0)), (0, 1, (1, 0, 0))}
    got = {b.record.key for b in s.region(0, (31, 31, 31), (65, 33, 33), type="electric")}
    assert got == {(0, 0, (0, 0, 0)), (0, 0, (1, 0, 0)), (0, 0, (2, 1, 1))}
    assert [r.key for r in s.blocks(0, "magnetic")] == [(0, 1, (1, 0, 0))]


def test_levels(tmp_path, rng):
    coarse = Grid(GRID.origin, GRID.h * 2, (35, 20, 17), 32)
    w = StoreWriter.create(tmp_path / "m.avr", [GRID, coarse], ["lines"], CH3, 2)
    w.commit([_write_random(w.path, rng, (1, 0, (0, 0, 0)), 4, nc=9)[0]])
    s = open_store(w.path)
    assert s.levels == 2 and s.grid(1) == coarse and s.grid(0) == GRID
    assert len(s.blocks(level=1)) == 1 and s.blocks(level=0) == []
    with pytest.raises(StoreError, match="outside"):  # 35 coarse voxels = 2 blocks along x
        w.commit([_write_random(w.path, rng, (1, 0, (2, 0, 0)), 2, nc=9)[0]])


# --------------------------------------------------------------------------------
# Precision


def test_float16_error_within_bound(tmp_path, rng):
    """Per value |stored - v| <= 2**-11 |v| + 2**-25 s_c (s_c: the channel's scale).

    2**-11 is float16's unit roundoff (11-bit significand, round to nearest); 2**-25 s_c
    is half the subnormal spacing 2**-24 for values below 2**-14 s_c. The data span
    1e-9..1e7 (past float16's 65504) so that scaling, not luck, keeps them finite.
    """
    w = _make(tmp_path, precision="float16", channels=CH5, order=6)
    n, nch, nc = 517, 5, 49
    vox = np.sort(rng.choice(32**3, n, replace=False)).astype(np.uint32)
    mag = 10.0 ** rng.uniform(-9, 7, size=(n, nch, nc))
    dense = (rng.choice([-1, 1], size=mag.shape) * mag).astype(np.float32)
    dense[:, 4] *= 1e-6  # a channel far smaller than the others gets its own scale
    mask = rng.random((n, nch, nc)) < 0.5
    off, lm, val = pack_coefficients(vox, dense, mask)
    rec = write_block(w.path, 0, 0, (1, 1, 1), vox, off, lm, val, "float16")
    w.commit([rec])
    b = open_store(w.path).read_block(rec)
    assert b.value.dtype == np.float16
    got = b.values_float32()
    assert np.all(np.isfinite(got))
    chan = np.repeat(np.arange(n * nch) % nch, np.diff(off.astype(np.int64)))
    s_c = b.scale.astype(np.float64)[chan]
    err = np.abs(got.astype(np.float64) - val)
    assert np.all(err <= 2.0**-11 * np.abs(val) + 2.0**-25 * s_c)
    rel = err / np.abs(val)
    big = np.abs(val) >= 2.0**-14 * s_c  # normal range after scaling
    rms = float(np.sqrt(np.mean(rel[big] ** 2)))
    # The bound is also reached: this is really float16 (uniform rounding gives an RMS
    # relative error of about 2**-11 / sqrt(3) ~ 2.8e-4 for log-uniform data).
    assert 2.0**-12 < rel[big].max() <= 2.0**-11
    assert 1.5e-4 < rms < 3.5e-4
    # Scales are powers of two, so multiplying by them adds no rounding.
    assert np.all(np.frexp(b.scale)[0] == 0.5)


def test_float16_scale_keeps_largest_in_range(rng):
    v = np.array([65504.0 * 4, -1e30, 3.0, 1e-30], np.float32)
    stored, scale = quantize(v, np.array([0, 1, 2, 3]), 4, "float16")
    assert np.all(np.isfinite(stored))
    assert np.all((np.abs(stored.astype(np.float64)) >= 2**14) & (np.abs(stored.astype(np.float64)) < 2**15))
    np.testing.assert_allclose(stored.astype(np.float64) * scale, v, rtol=2.0**-11)  # one rounding


def test_non_finite_values_refused(tmp_path):
    w = _make(tmp_path)
    vox = np.array([3], np.uint32)
    dense = np.full((1, 3, 25), np.nan, np.float32)
    off, lm, val = pack_coefficients(vox, dense, np.ones_like(dense, bool))
    with pytest.raises(StoreError, match="not finite"):
        write_block(w.path, 0, 0, (0, 0, 0), vox, off, lm, val, "float16")
    assert not (w.path / block_path(0, 0, (0, 0, 0))).exists()


def test_bad_block_arrays_refused(tmp_path):
    w = _make(tmp_path)
    z = np.zeros

    def write(voxels: list[int], offsets_len: int, **kw):
        """Block (0, 0, 0) of level 0 with these voxel ids, offsets of zeros, no data."""
        write_block(w.path, 0, 0, (0, 0, 0), np.array(voxels, np.uint32), z(offsets_len, np.uint32),
                    z(0, np.uint16), z(0, np.float32), **kw)

    with pytest.raises(StoreError, match="strictly increasing"):
        write([5, 2], 7)
    with pytest.raises(StoreError, match="offsets"):
        write([2, 5], 6, nch=3)


# --------------------------------------------------------------------------------
# Determinism and the container


def test_rewrite_is_byte_identical_and_aligned(tmp_path, rng):
    w = _make(tmp_path, precision="float16")
    vox, dense, mask = _random_block(rng, 300, 3, 25)
    off, lm, val = pack_coefficients(vox, dense, mask)
    r1 = write_block(w.path, 0, 0, (1, 0, 1), vox, off, lm, val, "float16")
    first = (w.path / r1.path).read_bytes()
    r2 = write_block(w.path, 0, 0, (1, 0, 1), vox.copy(), off.copy(), lm.copy(), val.copy(), "float16")
    assert r1 == r2 and (w.path / r2.path).read_bytes() == first
    assert hashlib.sha256(first).hexdigest() == r1.sha256 and len(first) == r1.bytes
    with zipfile.ZipFile(w.path / r1.path) as zf, open(w.path / r1.path, "rb") as f:
        assert [i.filename for i in zf.infolist()] == [f"{k}.npy" for k in store_mod.ARRAYS]
        for info in zf.infolist():
            assert info.date_time == (1980, 1, 1, 0, 0, 0)  # no clock in the bytes
            assert info.compress_type == zipfile.ZIP_STORED
            f.seek(info.header_offset + 26)
            nl, el = np.frombuffer(f.read(4), "<u2")
            assert (info.header_offset + 30 + nl + el) % 64 == 0  # mmap-friendly
    assert not list(w.path.rglob(".*.tmp-*"))


def test_plain_numpy_reads_block(tmp_path, rng):
    w = _make(tmp_path)
    rec, vox, _ = _write_random(w.path, rng, (0, 0, (0, 1, 0)), 9)
    with np.load(w.path / rec.path) as z:
        assert sorted(z.files) == sorted(store_mod.ARRAYS)
        np.testing.assert_array_equal(z["voxel"], vox)


def test_docs_reader_snippet(tmp_path, rng):
    """The numpy-only reader in docs/store.md gives what open_store gives."""
    text = (REPO / "docs" / "store.md").read_text()
    code = re.search(r"<!-- reader -->\s*```python\n(.*?)```", text, re.S).group(1)
    assert len(code.strip().splitlines()) <= 20
    ns: dict = {}
    exec(compile(code, "docs/store.md", "exec"), ns)  # noqa: S102 - our own documentation
    w = _make(tmp_path, precision="float16", channels=CH5)
    recs = [
        _write_random(w.path, rng, (0, t, (t, 0, 1)), 20 + t, nch=5, precision="float16")[0] for t in (0, 1)
    ]
    w.commit(recs)
    s = open_store(w.path)
    seen = 0
    for level, tname, block, voxel, dense in ns["read_store"](w.path):
        ids, ref = s.dense_block((level, tname, block))
        np.testing.assert_array_equal(voxel, ids)
        np.testing.assert_array_equal(dense, ref)  # same float32 arithmetic: exact
        seen += 1
    assert seen == 2


# --------------------------------------------------------------------------------
# Robustness: interruption, corruption, missing files, full disks


def test_interrupted_before_rename_leaves_block_absent(tmp_path, rng, monkeypatch):
    w = _make(tmp_path)
    vox, dense, mask = _random_block(rng, 40, 3, 25)
    off, lm, val = pack_coefficients(vox, dense, mask)

    def interrupted(src, dst, **dir_fds):
        raise KeyboardInterrupt  # the process is stopped between fsync and rename

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_block(w.path, 0, 0, (0, 0, 0), vox, off, lm, val)
    monkeypatch.undo()
    assert not (w.path / block_path(0, 0, (0, 0, 0))).exists()
    assert not list(w.path.rglob(".*.tmp-*"))  # the temporary went too
    assert w.done_blocks() == set()


_KILL_CHILD = """
import os, signal, sys, numpy as np
import avrcl.store
from avrcl.store import write_block, pack_coefficients
root, first = sys.argv[1], sys.argv[2] == "1"
vox = np.arange(0, 32**3, 7, dtype=np.uint32)
dense = np.random.default_rng(int(first)).normal(size=(len(vox), 3, 25)).astype(np.float32)
args = (vox, *pack_coefficients(vox, dense, np.ones(dense.shape, bool)))
if first:
    write_block(root, 0, 0, (1, 0, 0), *args)  # a complete block to be rewritten
    sys.exit(0)
real_write = os.write
def write_half_then_die(fd, data):
    real_write(fd, bytes(data[: len(data) // 2]))
    os.kill(os.getpid(), signal.SIGKILL)  # the node dies half way through the write
os.write = write_half_then_die
write_block(root, 0, 0, (1, 0, 0) if sys.argv[3] == "rewrite" else (2, 0, 0), *args)
"""


def test_writer_killed_half_way_leaves_block_absent_or_old(tmp_path):
    """SIGKILL half way through a block's bytes: a new block is absent, a rewritten one intact."""
    w = _make(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(REPO))

    def child(*argv: str) -> int:
        return subprocess.run(
            [sys.executable, "-c", _KILL_CHILD, str(w.path), *argv], env=env, timeout=120
        ).returncode

    assert child("1", "-") == 0
    old = (w.path / block_path(0, 0, (1, 0, 0))).read_bytes()
    assert child("0", "rewrite") == -signal.SIGKILL
    assert child("0", "new") == -signal.SIGKILL
    assert (w.path / block_path(0, 0, (1, 0, 0))).read_bytes() == old
    assert not (w.path / block_path(0, 0, (2, 0, 0))).exists()
    left = sorted(w.path.rglob(".*.tmp-*"))
    assert len(left) == 2  # the half-written temporaries, invisible to readers
    assert sorted(w.clean_temporaries()) == left  # their writers are gone: safe to remove
    assert not list(w.path.rglob(".*.tmp-*"))


def test_clean_temporaries_keeps_what_a_live_or_impossible_pid_left(tmp_path):
    """Only temporaries of this host whose writer is gone go; a pid that runs (ours) or
    that no process can have (too large for the system: a name avrcl did not make)
    stays, and neither stops the sweep (the latter raised OverflowError before)."""
    w = _make(tmp_path)
    host = socket.gethostname()
    folder = w.path / "L0" / "T0"
    folder.mkdir(parents=True, exist_ok=True)
    live = folder / f".b0_0_0.npz.tmp-{host}-{os.getpid()}-0123abcd"
    huge = folder / f".b0_0_0.npz.tmp-{host}-{10**20}-0123abcd"
    gone = w.path / f".manifest.json.tmp-{host}-{_dead_pid()}-0123abcd"
    for p in (live, huge, gone):
        p.write_bytes(b"x")
    assert w.clean_temporaries() == [gone]
    assert live.exists() and huge.exists() and not gone.exists()


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _corrupt_one_byte(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[-200] ^= 0x10  # inside the last arrays' data, not the zip structure
    p.write_bytes(bytes(data))


def test_corrupt_block_detected_reported_and_remade(tmp_path, rng, capsys):
    w = _make(tmp_path)
    recs = [_write_random(w.path, rng, (0, 0, (i, 0, 0)), 50)[0] for i in range(3)]
    w.commit(recs)
    bad = w.path / recs[1].path
    _corrupt_one_byte(bad)
    s = open_store(w.path)
    with pytest.raises(StoreError, match=re.escape(str(bad))):
        s.read_block(recs[1])
    s.read_block(recs[0])  # others are fine
    chk = s.check()
    assert [r.path for r, _ in chk.corrupt] == [recs[1].path] and len(chk.ok) == 2
    assert w.done_blocks() == {recs[0].key, recs[2].key}
    # avrcl info --verify reports it and fails
    args = _info_args(w.path, "--verify", "--json")
    assert info_command(args) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["check"]["corrupt"][0]["path"] == recs[1].path
    # rerunning the job remakes the block
    rec, _, expect = _write_random(w.path, np.random.default_rng(7), recs[1].key, 50)
    w.commit([rec])
    assert w.done_blocks() == {r.key for r in recs}
    np.testing.assert_array_equal(open_store(w.path).dense_block(recs[1])[1], expect)


def test_truncated_or_foreign_block_detected_without_checksum(tmp_path, rng):
    w = StoreWriter.create(tmp_path / "p.avr", [GRID], ["lines"], CH3, 4, "float16")
    rec, _, _ = _write_random(w.path, rng, (0, 0, (1, 0, 0)), 30, precision=None)  # from manifest
    w.commit([rec])
    s = open_store(w.path)
    assert s.read_block(rec).value.dtype == np.float16
    p = w.path / rec.path
    p.write_bytes(p.read_bytes()[: rec.bytes // 2])
    with pytest.raises(StoreError, match=re.escape(str(p))):
        s.read_block(rec, verify=False)  # the zip structure no longer holds
    # A block written with the wrong precision (a misconfigured worker) is refused.
    rec = _write_random(w.path, rng, (0, 0, (1, 0, 0)), 30, precision="float32")[0]
    w.commit([rec])
    with pytest.raises(StoreError, match="values are float32, the store is float16"):
        open_store(w.path).read_block(rec)


def test_missing_block_reported(tmp_path, rng):
    w = _make(tmp_path)
    rec, _, _ = _write_random(w.path, rng, (0, 1, (0, 0, 0)), 5)
    w.commit([rec])
    (w.path / rec.path).unlink()
    s = open_store(w.path)
    with pytest.raises(StoreError, match=r"missing.*rerun"):
        s.read_block(rec)
    assert [r.path for r in s.check().missing] == [rec.path]
    assert w.done_blocks() == set()
    with pytest.raises(StoreError, match="not in the store"):
        s.read_block((0, 0, (0, 0, 0)))  # never written: not in the manifest
    with pytest.raises(StoreError, match="cannot commit"):
        w.commit([rec])  # a record whose file is gone is refused


_DISK_FULL_CHILD = """
import json, os, resource, signal, sys, numpy as np
from avrcl.core.errors import StoreError
from avrcl.store import StoreWriter, write_block, pack_coefficients
root = sys.argv[1]
w = StoreWriter.open(root)
one = np.ones((1, 3, 25), np.float32)
small = [write_block(root, 0, 0, (i, 1, 0), np.array([i], np.uint32),
                     *pack_coefficients([i], one, one > 0)) for i in range(3)]
# Files may not grow past the manifest's size plus a little: writes beyond fail with
# EFBIG (SIGXFSZ ignored), as they would with ENOSPC on a full disk.
limit = os.path.getsize(os.path.join(root, "manifest.json")) + 100
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
out = {}
vox = np.arange(500, dtype=np.uint32)
dense = np.ones((len(vox), 3, 25), np.float32)
try:
    write_block(root, 0, 0, (1, 1, 1), vox, *pack_coefficients(vox, dense, dense > 0))
except StoreError as e:
    out["block"] = str(e)
try:
    w.commit(small)  # three more records: the new manifest outgrows the limit
except StoreError as e:
    out["manifest"] = str(e)
print(json.dumps(out))
"""


def test_disk_full_fails_clearly_and_keeps_store_consistent(tmp_path, rng):
    w = _make(tmp_path)
    rec, _, expect = _write_random(w.path, rng, (0, 1, (0, 0, 0)), 20)
    w.commit([rec])
    before = (w.path / "manifest.json").read_bytes()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run(
        [sys.executable, "-c", _DISK_FULL_CHILD, str(w.path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert "ran out of space" in out["block"] and "b1_1_1.npz" in out["block"]
    assert "ran out of space" in out["manifest"] and "manifest.json" in out["manifest"]
    assert (w.path / "manifest.json").read_bytes() == before  # old manifest intact
    assert not (w.path / block_path(0, 0, (1, 1, 1))).exists()
    assert not list(w.path.rglob(".*.tmp-*"))
    s = open_store(w.path)
    assert [b.key for b in s.blocks(0)] == [rec.key]
    np.testing.assert_array_equal(s.dense_block(rec)[1], expect)


# --------------------------------------------------------------------------------
# Concurrency


def _worker(root: str, wid: int, nblocks: int) -> None:
    rng = np.random.default_rng(100 + wid)
    w = StoreWriter.open(root)
    for i in range(nblocks):
        rec = _write_random(Path(root), rng, (0, wid % 2, (i % 3, wid, i // 3)), 5 + i)[0]
        w.commit([rec])  # every worker its own coordinator: the flock keeps them apart


def test_concurrent_writers_and_committers(tmp_path):
    # GRID's 3x2x2 blocks are too few for 4 workers x 6 blocks; use a bigger grid.
    big = Grid((0, 0, 0), 1.0, (96, 128, 64), 32)
    w = StoreWriter.create(tmp_path / "c.avr", [big], ["a", "b"], CH3, 4)
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(str(w.path), k, 6)) for k in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    s = open_store(w.path)
    keys = {r.key for r in s.blocks(0)}
    assert keys == {(0, k % 2, (i % 3, k, i // 3)) for k in range(4) for i in range(6)}
    assert s.check().clean
    assert json.loads((w.path / "manifest.json").read_text())["format"] == "avrcl-store"


# --------------------------------------------------------------------------------
# Store description, info, errors


def _info_args(path, *flags):
    p = argparse.ArgumentParser()
    configure_info(p)
    return p.parse_args([str(path), *flags])


def test_info_json_fields(tmp_path, rng, capsys):
    w = _make(tmp_path, precision="float16", raw_segment_bytes=[32 * 1000, 32 * 500])
    recs = [_write_random(w.path, rng, (0, t, (t, 1, 0)), 30 + t, precision="float16")[0] for t in (0, 1)]
    w.commit(recs)
    assert info_command(_info_args(w.path, "--json")) == 0
    s = json.loads(capsys.readouterr().out)
    for k in (
        "levels",
        "types",
        "channels",
        "sh_order",
        "precision",
        "blocks",
        "voxels",
        "coeffs",
        "bytes",
        "raw_segment_bytes",
        "bytes_vs_raw_segments",
        "per_level_type",
    ):
        assert k in s
    assert s["levels"][0]["grid"]["shape"] == [70, 40, 33]
    assert s["types"] == ["electric", "magnetic"] and s["precision"] == "float16"
    assert s["blocks"] == 2 and s["voxels"] == 61 and s["coeffs"] == sum(r.coeffs for r in recs)
    total = sum(r.bytes for r in recs) + (w.path / "manifest.json").stat().st_size
    assert s["bytes"] == total and s["raw_segment_bytes"] == 48000
    assert s["bytes_vs_raw_segments"] == pytest.approx(total / 48000, rel=1e-12)  # a plain quotient
    row = s["per_level_type"][1]
    assert row["type"] == "magnetic" and row["voxels"] == 31 and row["blocks_in_grid"] == 12
    assert row["coeffs_per_voxel"] == pytest.approx(recs[1].coeffs / 31, rel=1e-12)
    assert info_command(_info_args(w.path)) == 0  # the text form too
    text = capsys.readouterr().out
    assert "store / raw" in text and "magnetic" in text


def test_not_a_store_and_newer_version(tmp_path):
    with pytest.raises(StoreError, match="not an avrcl store"):
        open_store(tmp_path)
    w = _make(tmp_path)
    man = json.loads((w.path / "manifest.json").read_text())
    man["version"] = 2
    (w.path / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(StoreError, match="version 2"):
        open_store(w.path)


def test_create_existing(tmp_path):
    w = _make(tmp_path)
    with pytest.raises(StoreError, match="exists"):
        _make(tmp_path)
    again = _make(tmp_path, exist_ok=True, raw_segment_bytes=123)
    assert again.path == w.path and open_store(w.path).manifest["raw_segment_bytes"] == 123
    with pytest.raises(StoreError, match="differs in"):
        _make(tmp_path, precision="float16", exist_ok=True)


def test_manifest_is_readable_json(tmp_path, rng):
    w = _make(tmp_path)
    w.commit([_write_random(w.path, rng, (0, 0, (1, 1, 1)), 4)[0]])
    man = json.loads((w.path / "manifest.json").read_text())
    assert man["format"] == "avrcl-store" and man["version"] == 1
    assert man["grid"] == GRID.to_dict() and man["levels"][0]["grid"] == GRID.to_dict()
    assert man["channels"] == CH3 and man["sh"]["order"] == 4 and man["scene"] == {"name": "test"}
    # Fixed words of the format (docs/store.md): a module moving must not change stores.
    assert man["sh"] == {"order": 4, "n_coeffs": 25, "index": "l*l+l+m",
                         "basis": "real orthonormal spherical harmonics (avrcl.sh.real_sh)"}
    ((path, entry),) = man["blocks"].items()
    assert path == "L0/T0/b1_1_1.npz" and set(entry) == {
        "level",
        "type",
        "block",
        "sha256",
        "bytes",
        "voxels",
        "coeffs",
    }


def test_non_durable_writes_are_synced_by_the_commit_before_the_manifest(tmp_path, rng, monkeypatch):
    w = _make(tmp_path)
    events: list[tuple[str, str]] = []
    real_fsync, real_open = os.fsync, os.open

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def open_(path, *args, **kwargs):  # type: ignore[no-untyped-def]
        if os.fspath(path).startswith(f".{store_mod.MANIFEST}.tmp-"):  # the manifest's write begins
            events.append(("manifest", os.fspath(path)))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "open", open_)
    vox, dense, mask = _random_block(rng, 40, 3, 25)
    off, lm, val = pack_coefficients(vox, dense, mask)
    recs = [write_block(w.path, 0, t, (0, 0, 0), vox, off, lm, val, "float32", nch=3, durable=False) for t in (0, 1)]
    assert events == []  # the workers' writes wait on nothing
    w.commit(recs)
    files = [str((w.path / r.path).resolve()) for r in recs]
    kinds = [e[0] for e in events]
    # each block file, then its directory, is synced before the manifest is written
    synced = [p for k, p in events[: kinds.index("manifest")] if k == "fsync"]
    assert set(files) <= set(synced)
    assert {str(Path(f).parent) for f in files} <= set(synced)
    assert "manifest" in kinds


def test_pack_with_a_column_map_equals_packing_the_spread_array(rng):
    vox, dense, mask = _random_block(rng, 23, 3, 9)
    cols = np.array([0, 4, 5, 6, 7, 8, 16, 20, 24])  # some of a 25-column layout
    full_d = np.zeros((23, 3, 25), np.float32)
    full_m = np.zeros((23, 3, 25), bool)
    full_d[:, :, cols], full_m[:, :, cols] = dense, mask
    for a, b in zip(pack_coefficients(vox, full_d, full_m), pack_coefficients(vox, dense, mask, cols), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="increasing"):
        pack_coefficients(vox, dense, mask, cols[::-1])
    with pytest.raises(ValueError, match="increasing"):
        pack_coefficients(vox, dense, mask, cols[:-1])


@pytest.mark.parametrize("precision", ["float32", "float16"])
def test_fast_member_parse_equals_zipfile_and_numpy(tmp_path, rng, precision):
    """The verified read's own parser gives exactly what zipfile + numpy's header parser
    give, for blocks with and without voxels; other .npz layouts fall back to them."""
    import io

    from avrcl.store import npz_arrays, npz_arrays_fast

    w = _make(tmp_path, precision)
    recs = [_write_random(w.path, rng, (0, 0, (i, 0, 0)), n, precision=precision)[0] for i, n in enumerate((0, 1, 37, 600))]
    for rec in recs:
        p = w.path / rec.path
        mapped = np.memmap(p, dtype=np.uint8, mode="r")
        fast = npz_arrays_fast(mapped)
        assert fast is not None
        slow = npz_arrays(p, mmap=False)  # the zipfile path
        assert fast.keys() == slow.keys() == {"voxel", "offsets", "lm", "value", "scale"}
        for k in fast:
            assert fast[k].dtype == slow[k].dtype and fast[k].shape == slow[k].shape
            np.testing.assert_array_equal(fast[k], slow[k])
    # compressed, truncated or foreign bytes: not parsed here (the general path decides)
    buf = io.BytesIO()
    np.savez_compressed(buf, a=np.arange(10))
    assert npz_arrays_fast(np.frombuffer(buf.getvalue(), np.uint8)) is None
    whole = np.fromfile(w.path / recs[-1].path, dtype=np.uint8)
    assert npz_arrays_fast(whole[: len(whole) // 2]) is None
    assert npz_arrays_fast(np.zeros(100, np.uint8)) is None


def npz_bytes_writestr(arrays) -> bytes:
    """The earlier npz writer: each member's .npy bytes made whole and passed to writestr."""
    import io
    import struct
    import zipfile

    from avrcl.store import ALIGN, PAD_EXTRA_ID, ZIP_EPOCH

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            one = io.BytesIO()
            np.lib.format.write_array(one, np.ascontiguousarray(arr), version=(1, 0), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = 3
            info.external_attr = 0o100644 << 16
            buf.seek(0, io.SEEK_END)
            start = buf.tell() + 30 + len(info.filename.encode("ascii"))
            pad = (-(start + 4)) % ALIGN
            info.extra = struct.pack("<HH", PAD_EXTRA_ID, pad) + b"\0" * pad
            zf.writestr(info, one.getvalue())
    return buf.getvalue()


@pytest.mark.parametrize("n", [0, 1, 7, 1000])
def test_npz_streamed_members_are_the_writestr_bytes(rng, n):
    from avrcl.store import npz_bytes
    from avrcl.store.npz import npz_buffer

    arrays = {"voxel": np.sort(rng.choice(1 << 20, n, replace=False)).astype(np.uint32),
              "offsets": np.arange(3 * n + 1, dtype=np.uint32),
              "lm": rng.integers(0, 49, 5 * n).astype(np.uint16),
              "value": rng.normal(size=5 * n).astype(np.float16),
              "scale": np.ones(3 if n else 0, np.float32),
              "grid": rng.normal(size=(n, 3))[:, ::2]}  # not contiguous, 2-D
    want = npz_bytes_writestr(arrays)
    assert npz_bytes(arrays) == want
    assert npz_buffer(arrays).getbuffer() == want


@pytest.mark.parametrize("nch", [1, 3, 5])
def test_quantize_rows_is_quantize(rng, nch):
    from avrcl.store import quantize, row_channel
    from avrcl.store.format import quantize_rows

    rows = 400 * nch
    counts = rng.integers(0, 6, rows)
    counts[rng.random(rows) < 0.3] = 0  # empty rows
    if nch > 1:
        counts[1::nch] = 0  # a channel with nothing stored
    off = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint32)
    k = int(off[-1])
    # Every magnitude float32 has, subnormals included, and exact zeros of both signs.
    v = (rng.choice([-1.0, 1.0], k) * 2.0 ** rng.uniform(-149, 127, k)).astype(np.float32)
    v[rng.random(k) < 0.05] = 0.0
    v[rng.random(k) < 0.05] = -0.0
    ch = row_channel(off, nch)
    if nch > 2:
        v[ch == 2] *= np.float32(2.0**-100)  # a channel of tiny values only: the scale clamps
    for precision in ("float16", "float32"):
        want, want_scale = quantize(v, ch, nch, precision)
        got, got_scale = quantize_rows(v, off, nch, precision)
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
        assert got_scale.dtype == want_scale.dtype and got_scale.tobytes() == want_scale.tobytes()
    got, got_scale = quantize_rows(np.zeros(0, np.float32), np.zeros(1, np.uint32), 0, "float16")
    assert got.shape == (0,) and got_scale.shape == (0,)
    bad = v.copy()
    bad[k // 2] = np.nan
    with pytest.raises(ValueError, match=f"coefficient {k // 2} is not finite"):
        quantize_rows(bad, off, nch, "float16")
