"""The region loader (issue 8): per-type CSR tables joined by ``entry_slot``, against the
previous host interleave.

Until issue 8, :func:`avrcl.render.load_region` interleaved the line types on the host
into one table with rows ``(entry, type, channel)``, entries the sorted union of every
type's voxels. The loader now only concatenates each block file's table and lets
``evaluate.cl`` find a type's rows through ``entry_slot``. ``old_interleave`` below is a
float64 numpy reference of that previous merge, built from the block files themselves, so
that the new tables, the kernel's volume and the image can be checked against it.

Stores are random (seeded): awkward grid sizes with partial blocks, a type with an empty
block file, a type absent from most blocks, rows without coefficients, float32 and float16.
"""

from __future__ import annotations

import mmap

import numpy as np
import pytest

from avrcl.core.camera import Camera
from avrcl.core.errors import StoreError
from avrcl.core.grid import Grid
from avrcl.core.hostmem import huge_empty
from avrcl.core.sh import real_sh
from avrcl.render import (
    Renderer,
    RenderSettings,
    TypeStyle,
    combine,
    correct_for_step,
    load_region,
    raycast_reference,
    step_ratio,
)
from avrcl.store import StoreWriter, npz_bytes, open_store, write_block

pytestmark = pytest.mark.opencl

ORDER = 3
NC = (ORDER + 1) ** 2
CHANNELS = ["area", "colour_area", "colour_area_g", "colour_area_b", "optical_depth"]
NCH = len(CHANNELS)


def random_block(rng: np.random.Generator, n_vox: int, B: int, shape_left: np.ndarray):
    """Random CSR arrays for ``n_vox`` voxels of a block whose in-grid part is ``shape_left``
    (voxels per axis, <= B): some rows empty, lm increasing within a row; channels
    positive where the renderer expects it (area, tau) so that images are not empty."""
    local = np.stack(np.meshgrid(*(np.arange(int(n)) for n in shape_left), indexing="ij"), -1).reshape(-1, 3)
    pick = np.sort(rng.choice(len(local), size=min(n_vox, len(local)), replace=False))
    ijk = local[pick]
    vox = np.sort((ijk[:, 0] + B * (ijk[:, 1] + B * ijk[:, 2])).astype(np.uint32))
    n = len(vox)
    counts = rng.integers(0, 5, size=n * NCH)
    counts[rng.random(n * NCH) < 0.15] = 0  # empty rows
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint32)
    lm = np.concatenate([np.sort(rng.choice(NC, size=c, replace=False)) for c in counts]).astype(np.uint16) \
        if counts.sum() else np.zeros(0, np.uint16)
    val = rng.normal(0.0, 0.02, size=int(counts.sum()))
    chan = np.repeat(np.arange(n * NCH) % NCH, counts)
    # the l = 0 term of area and tau: a positive mean so that A and tau are mostly > 0
    lead = (lm == 0) & ((chan == 0) | (chan == NCH - 1))
    val[lead] = np.abs(val[lead]) * 10 + 0.05
    return vox, offsets, lm, val.astype(np.float32)


def make_store(path, rng: np.random.Generator, precision: str):
    """Three types on a 13x11x9 grid of 4^3 blocks (4x3x3 blocks, partial on every axis):
    "a" in most blocks; "b" in every block, one of its block files empty; "c" in three."""
    grid = Grid((0.5, -1.0, 2.0), 0.25, (13, 11, 9), 4)
    types = ["a", "b", "c"]
    w = StoreWriter.create(path, [grid], types, CHANNELS, ORDER, precision)
    blocks = [(x, y, z) for z in range(3) for y in range(3) for x in range(4)]
    recs = []
    for ti, name in enumerate(types):
        if name == "a":
            mine = [b for b in blocks if rng.random() < 0.8]
        elif name == "b":
            mine = blocks
        else:
            mine = [blocks[1], blocks[17], blocks[-1]]
        for bi, b in enumerate(mine):
            left = np.minimum(np.asarray(grid.shape) - np.asarray(b) * 4, 4)
            n = 0 if (name == "b" and bi == 5) else int(rng.integers(1, int(np.prod(left)) + 1))
            vox, off, lm, val = random_block(rng, n, 4, left)
            recs.append(write_block(path, 0, ti, b, vox, off, lm, val, precision, nch=NCH))
    w.commit(recs)
    return open_store(path)


@pytest.fixture(scope="module", params=["float32", "float16"])
def store(request, tmp_path_factory):
    rng = np.random.default_rng(8 if request.param == "float32" else 80)
    return make_store(tmp_path_factory.mktemp("load") / "s.avr", rng, request.param)


class ReorderedStore:
    """A store whose blocks of type 1 come in reverse order (the real one sorts them all
    alike): entries are then grouped in an order that type 1 does not follow."""

    def __init__(self, inner) -> None:
        self._s = inner

    def __getattr__(self, name):
        return getattr(self._s, name)

    def blocks(self, level=0, type=None):  # noqa: A002
        recs = self._s.blocks(level, type)
        return recs[::-1] if type == 1 else recs


# --------------------------------------------------------------- the previous merge


def old_interleave(store, lo, hi):
    """The previous loader's tables, float64: (entry_voxel sorted, entry_block_xyz (ne, 3),
    rows {(entry, type, channel): (lm, value)}) from the block files (values scaled)."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    nx, ny, _ = (int(x) for x in hi - lo)
    rows: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
    block_of: dict[int, tuple[int, int, int]] = {}
    for t in range(len(store.types)):
        for rec in store.blocks(0, t):
            bd = store.read_block(rec)
            if bd.n == 0:
                continue
            xyz = bd.voxel_xyz()
            val = bd.values_float32().astype(np.float64)
            off = bd.offsets.astype(np.int64)
            for v in range(bd.n):
                if np.any(xyz[v] < lo) or np.any(xyz[v] >= hi):
                    continue
                rel = xyz[v] - lo
                d = int(rel[0] + nx * (rel[1] + ny * rel[2]))
                block_of.setdefault(d, tuple(int(x) for x in rec.block))
                for c in range(NCH):
                    a, b = off[v * NCH + c], off[v * NCH + c + 1]
                    rows[(d, t, c)] = (bd.lm[a:b].astype(np.int64), val[a:b])
    entry_voxel = np.array(sorted(block_of), dtype=np.int64)
    return entry_voxel, [block_of[int(d)] for d in entry_voxel], rows


def old_volume(store, lo, hi, camera: Camera, settings: RenderSettings) -> np.ndarray:
    """The region volume (nz, ny, nx, 4), float64, evaluated from the previous merge with the
    per-block basis (contract formulas, as evaluate_reference)."""
    entry_voxel, blocks, rows = old_interleave(store, lo, hi)
    nt = len(store.types)
    grid = store.grid(0)
    centres = np.array([0.5 * (a + b) for a, b in (grid.block_bounds(x) for x in blocks)]).reshape(-1, 3)
    Y = real_sh(camera.view_vectors(centres), ORDER) if len(centres) else np.zeros((0, NC))
    index = {int(d): e for e, d in enumerate(entry_voxel)}
    sums = np.zeros((len(entry_voxel), nt, NCH))
    for (d, t, c), (lm, val) in rows.items():
        e = index[d]
        sums[e, t, c] = np.sum(val * Y[e, lm])

    class _Region:  # what combine() reads
        types = tuple(store.types)
        nch = NCH
        h = grid.h

    rgba = correct_for_step(combine(sums, _Region, settings), step_ratio(settings))
    nx, ny, nz = (int(x) for x in np.asarray(hi) - np.asarray(lo))
    out = np.zeros((nx * ny * nz, 4))
    out[entry_voxel] = rgba
    return out.reshape(nz, ny, nx, 4)


# ------------------------------------------------------------------------------- tests


REGIONS = [((0, 0, 0), (13, 11, 9)), ((1, 2, 3), (10, 11, 8)), ((5, 4, 4), (6, 5, 5))]


@pytest.mark.parametrize("lo, hi", REGIONS)
@pytest.mark.parametrize("reorder", [False, True])
def test_tables_hold_exactly_the_old_rows(store, lo, hi, reorder):
    """Every (voxel, type, channel) series of the new tables is the previous merge's row,
    coefficient for coefficient and in the same order (exact: the same float32 values
    scaled by the same powers of two), and types a voxel lacks point at the empty slot."""
    s = ReorderedStore(store) if reorder else store
    reg = load_region(s, 0, np.array(lo), np.array(hi), cell_size=3, threads=2)
    entry_voxel, _, rows = old_interleave(store, lo, hi)
    np.testing.assert_array_equal(np.sort(reg.entry_voxel.astype(np.int64)), entry_voxel)
    assert len(np.unique(reg.entry_voxel)) == reg.n_entries
    assert reg.entry_slot.shape == (reg.n_entries, 3) and reg.entry_slot.dtype == np.uint32
    off = reg.offsets.astype(np.int64)
    vals = reg.values_float32()
    n_slots = reg.n_slots
    assert off[-1] == len(reg.lm) and np.all(off[n_slots * NCH :] == off[-1])  # empty slot
    real = reg.entry_slot[reg.entry_slot < n_slots]
    assert len(np.unique(real)) == len(real) == n_slots  # every slot used exactly once
    for e, d in enumerate(reg.entry_voxel.astype(np.int64)):
        for t in range(3):
            slot = int(reg.entry_slot[e, t])
            for c in range(NCH):
                a, b = off[slot * NCH + c], off[slot * NCH + c + 1]
                want = rows.get((int(d), t, c))
                if want is None:
                    assert a == b, (d, t, c)
                    continue
                np.testing.assert_array_equal(reg.lm[a:b], want[0], err_msg=str((d, t, c)))
                np.testing.assert_array_equal(vals[a:b], want[1].astype(np.float32), err_msg=str((d, t, c)))
    # Entries are grouped by block: entry_block is non-decreasing and names the voxel's block.
    assert np.all(np.diff(reg.entry_block.astype(np.int64)) >= 0)


STYLED = RenderSettings(volume_dtype="float32", styles={"a": TypeStyle(scale=2.5, tint=(1.0, 0.3, 0.2)),
                                                         "b": TypeStyle(scale=0.5),
                                                         "c": TypeStyle(visible=False)})


@pytest.mark.parametrize("settings", [RenderSettings(volume_dtype="float32"), STYLED])
@pytest.mark.parametrize("lo, hi", REGIONS[:2])
def test_kernel_volume_and_image_match_the_old_merge(rt, store, settings, lo, hi):
    grid = store.grid(0)
    roi = (tuple(grid.lo + np.array(lo) * grid.h + 1e-9), tuple(grid.lo + np.array(hi) * grid.h - 1e-9))
    s = settings.with_(roi=roi, step=0.4)
    r = Renderer(store, rt)
    r.prepare(s)
    assert tuple(r.region.lo) == lo and tuple(r.region.lo + r.region.dims) == hi
    cam = Camera(tuple(grid.lo + np.array([-2.0, -3.0, 4.0])), tuple(0.5 * (grid.lo + grid.hi)), fov_deg=40,
                 width=23, height=19)
    r.evaluate(cam, s)
    got = r.volume()
    want = old_volume(store, lo, hi, cam, s)
    assert np.abs(want[..., 3]).max() > 0.05  # something to see
    # float32 sums of <= 5 terms per row and <= 3 types, on values <= ~1: relative 1e-5
    # of the largest component covers float32 rounding and the kernel's expm1/log1p.
    assert np.max(np.abs(got - want)) <= 1e-5 * np.abs(want).max()
    img = r.render(cam, s).image
    ref = raycast_reference(want, r.region.origin, r.region.h, cam, s)
    # float32 positions and compositing over <= 60 samples on values <= 1: 1e-4 absolute
    # (as test_raycast_kernel_matches_numpy), plus the volume's 1e-5 per sample.
    np.testing.assert_allclose(img, ref, rtol=0, atol=2e-4)


def test_threaded_load_equals_serial_load(store):
    """The thread pool changes nothing, the entry_slot table included (exact)."""
    lo, hi = np.array([1, 0, 2]), np.array([12, 11, 9])
    a = load_region(store, 0, lo, hi, 4, threads=1)
    b = load_region(store, 0, lo, hi, 4, threads=3)
    for name in ("entry_voxel", "entry_block", "entry_slot", "offsets", "lm", "value", "coef_scale", "cells",
                 "block_centres"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_region_without_voxels(rt, store):
    """A region whose blocks hold nothing inside it: no entries, one empty slot, and the
    image is the background."""
    full = load_region(store, 0, np.zeros(3, int), np.array(store.grid(0).shape), 2)
    occupied = set(full.entry_voxel.tolist())
    nx, ny, _ = store.grid(0).shape
    empty = next((i, j, k) for k in range(9) for j in range(11) for i in range(13)
                 if i + nx * (j + ny * k) not in occupied)
    reg = load_region(store, 0, np.array(empty), np.array(empty) + 1, 2)
    assert reg.n_entries == 0 and reg.n_slots == 0 and len(reg.offsets) == NCH + 1
    assert not reg.cells.any()


def test_offsets_leaving_the_block_are_refused_without_checksum(tmp_path):
    """verify=False skips sha256, yet a block whose offsets point past its coefficients is
    refused (the kernel reads there without bounds tests); verify=True names the checksum."""
    rng = np.random.default_rng(3)
    s = make_store(tmp_path / "bad.avr", rng, "float32")
    rec = max(s.blocks(0, "b"), key=lambda r: r.coeffs)
    p = s.path / rec.path
    with np.load(p) as z:
        arrays = {k.removesuffix(".npy"): z[k] for k in z.files}
    arrays["offsets"] = arrays["offsets"].copy()
    arrays["offsets"][len(arrays["offsets"]) // 2] = rec.coeffs + 1000
    data = npz_bytes(arrays)
    assert len(data) == rec.bytes  # same size: only the checksum can tell
    p.write_bytes(data)
    shape = np.array(s.grid(0).shape)
    with pytest.raises(StoreError, match="offsets leave the block"):
        load_region(open_store(s.path), 0, np.zeros(3, int), shape, verify=False)
    with pytest.raises(StoreError, match="sha256"):
        load_region(open_store(s.path), 0, np.zeros(3, int), shape, verify=True)


@pytest.mark.parametrize("n, dtype", [(0, np.uint32), (1, np.uint16), (1000, np.float32),
                                      ((4 << 20) // 2 + 5, np.uint16), ((6 << 20) // 4 - 3, np.float32)])
def test_huge_empty(n, dtype):
    """Zero-filled, the requested size and type, page aligned (huge-page aligned when big)."""
    a = huge_empty(n, dtype)
    assert a.shape == (n,) and a.dtype == np.dtype(dtype) and a.flags.writeable and a.flags.c_contiguous
    assert not a.any()
    assert n == 0 or a.ctypes.data % mmap.PAGESIZE == 0  # (an empty view keeps its base's address)
    if a.nbytes >= 4 << 20:
        assert a.ctypes.data % (2 << 20) == 0
    a[:] = 1  # writable to the end
    assert a.sum() == n


HALF_TEST_KERNEL = """
__kernel void half_bits_test(__global const ushort *bits, __global float *out, const uint n)
{
    const uint i = get_global_id(0);
    if (i < n)
        out[i] = half_bits_to_float(bits[i]);
}
"""


def test_half_bits_to_float_is_exact_for_every_finite_half(rt):
    """evaluate.cl's integer float16 conversion (AVR_VALUE_HALF=2, the CPU path) against
    numpy's widening, bit for bit, over all 63488 finite float16 values (both zeros,
    subnormals, normals up to 65504)."""
    import pyopencl as cl

    from avrcl.ocl.program import build, build_options, load_source

    defines = {"AVR_SH_ORDER": 1, "AVR_NTYPES": 1, "AVR_NCH": 3, "AVR_PER_VOXEL": 0, "AVR_VOLUME_HALF": 0,
               "AVR_VALUE_HALF": 2}
    prg = build(rt, load_source("evaluate.cl") + HALF_TEST_KERNEL, build_options(defines)).program
    bits = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
    bits = bits[(bits & 0x7C00) != 0x7C00]  # finite: the store holds nothing else
    mf = cl.mem_flags
    src = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=bits)
    dst = cl.Buffer(rt.context, mf.WRITE_ONLY, size=4 * len(bits))
    prg.half_bits_test(rt.queue, (len(bits),), None, src, dst, np.uint32(len(bits)))
    got = np.empty(len(bits), np.float32)
    cl.enqueue_copy(rt.queue, got, dst)
    want = bits.view(np.float16).astype(np.float32)
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def test_renderer_keeps_float16_values_by_default(rt, store):
    """"auto" uploads values as stored (no host widening) on every device."""
    r = Renderer(store, rt)
    r.prepare(RenderSettings())
    assert r.region.value.dtype == np.dtype(store.precision)
