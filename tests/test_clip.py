"""Clipping segments to voxels: OpenCL (float32) against the float64 reference,
hand-worked lattice cases, and conservation of length within blocks and grids."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from avrcl.core.segments import SEGMENT_DTYPE, make_segments
from avrcl.voxelize.clip import SLOT_EMPTY, Clipper
from avrcl.voxelize.pieces import Subsegments, block_frame, clip_reference, grid_params, inside_length

pytestmark = pytest.mark.opencl

EPS32 = float(np.finfo(np.float32).eps)  # 2**-23

# Random grids: an awkward origin and h, partial last blocks, and one far from the
# world origin where float32 world coordinates are coarse (1000 / h = 1e5 voxels).
GRID_A = {"origin": (-1.3, 2.7, 0.1), "voxel_size": 0.05, "dims": (40, 37, 40), "block_size": 16}
GRID_B = {"origin": (1000.25, -512.0, 77.7), "voxel_size": 0.01, "dims": (64, 64, 70), "block_size": 32}
# Lattice grid: origin and h exact in float32, so lattice points are exact in every
# frame and ties between crossings are exact ties in float32 and float64 alike.
LATTICE = {"origin": (-2.0, 1.0, 0.5), "voxel_size": 0.25, "dims": (20, 13, 9), "block_size": 8}

_clippers: dict[tuple[int, int], Clipper] = {}


def clipper(rt, grid) -> Clipper:
    """One clipper per grid for the whole module (compiles once, reuses buffers)."""
    key = (id(grid), grid_params(grid)[3])
    if key not in _clippers:
        _clippers[key] = Clipper(rt, grid)
    return _clippers[key]


def world(grid, v) -> np.ndarray:
    """World point of voxel-frame (grid) coordinates v."""
    o, h, _, _ = grid_params(grid)
    return o + np.asarray(v, dtype=np.float64) * h


def piece_tolerance(seg: np.ndarray, grid, block) -> np.ndarray:
    """Per-segment bound on a float32 piece length's error (world units).

    A piece ends where the segment crosses a plane: t = (k - u0) / du in float32 with
    block-relative u, each within a few roundings of its magnitude, umax * EPS32. Along
    the segment that moves a crossing by du_err / cos_a voxels (cos_a = |du_a| / |du|,
    the cosine with the plane's normal), plus the float32 quantum of t itself
    (EPS32 * |du| voxels), plus a few ulps of L in the scaling. Factor 8 covers the
    two ends of a piece and the roundings of u0, du and the division.
    """
    fr = block_frame(grid, block)
    p0 = seg["p0"].astype(np.float64)
    p1 = seg["p1"].astype(np.float64)
    u0, u1 = (p0 - fr.origin) / fr.h, (p1 - fr.origin) / fr.h
    du = u1 - u0
    norm = np.linalg.norm(du, axis=1)
    cos = np.abs(du) / np.maximum(norm, 1e-300)[:, None]
    cos_min = np.min(np.where(cos > 0, cos, 1.0), axis=1)
    umax = np.maximum(np.abs(u0).max(axis=1), np.abs(u1).max(axis=1)) + 1.0
    return 8 * EPS32 * fr.h * (umax / cos_min + norm) + 8 * EPS32 * norm * fr.h


def general_position(seg: np.ndarray, grid, block, margin: float = 1e-3, min_cos: float = 0.05) -> np.ndarray:
    """Segments whose voxel set cannot change under float32 rounding.

    Keeps a segment when no endpoint lies within ``margin`` voxels of a voxel plane, no
    two plane crossings (or a crossing and an endpoint) lie within ``margin`` voxels of
    each other along it (it passes no voxel edge or corner closely), and it is not
    nearly parallel to a face (direction cosines >= ``min_cos``), which would stretch a
    crossing's float32 error along it by 1 / cos. ``margin`` is 250x the worst float32
    error of a crossing here (umax * EPS32 / min_cos = 4e-6 voxels for umax = 2B).
    """
    fr = block_frame(grid, block)
    keep = np.ones(len(seg), dtype=bool)
    for s in range(len(seg)):
        u0 = (seg["p0"][s].astype(np.float64) - fr.origin) / fr.h
        u1 = (seg["p1"][s].astype(np.float64) - fr.origin) / fr.h
        du = u1 - u0
        norm = np.linalg.norm(du)
        frac = np.concatenate([u0, u1]) % 1.0
        if norm == 0 or np.any(np.minimum(frac, 1 - frac) < margin) or np.any(np.abs(du) / norm < min_cos):
            keep[s] = False
            continue
        ts = [0.0, 1.0]
        for a in range(3):
            lo, hi = sorted((u0[a], u1[a]))
            ts.extend((k - u0[a]) / du[a] for k in range(math.ceil(lo), math.floor(hi) + 1))
        ts = np.sort(ts)
        if np.any(np.diff(ts) * norm < margin):
            keep[s] = False
    return keep


def random_segments(rng, grid, block, n: int, spill: float = 0.2, max_len_vox: float = 4.0) -> np.ndarray:
    """n random segments around block ``block``'s clip box (some partly or wholly outside)."""
    fr = block_frame(grid, block)
    B = fr.block_size
    size = fr.top - fr.origin  # the clip box: smaller than a block for partial blocks
    p0 = fr.origin - spill * size + rng.uniform(0, 1, (n, 3)) * (1 + 2 * spill) * size
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    # mostly short (the data sets are dense, thin lines), a few up to a block long
    ln = np.where(rng.uniform(size=n) < 0.9, rng.uniform(0.05, max_len_vox, n), rng.uniform(1, B, n)) * fr.h
    return make_segments(p0, p0 + d * ln[:, None], rng.uniform(1e-3, 1e-2, n),
                         rng.integers(0, 4, n), rng.integers(0, 7, n))


def general_random_segments(rng, grid, block, n: int) -> np.ndarray:
    out = np.zeros(0, SEGMENT_DTYPE)
    while len(out) < n:
        cand = random_segments(rng, grid, block, 2 * n + 8)
        out = np.concatenate([out, cand[general_position(cand, grid, block)]])
    return out[:n]


def assert_same(got: Subsegments, want: Subsegments, seg: np.ndarray, grid, block) -> None:
    """Exact equality of everything discrete; lengths and tangents within tolerance."""
    assert len(got) == len(want)
    np.testing.assert_array_equal(got.piece_voxel, want.piece_voxel)
    np.testing.assert_array_equal(got.segments, want.segments)
    np.testing.assert_array_equal(got.voxel_ids, want.voxel_ids)
    np.testing.assert_array_equal(got.voxel_offsets, want.voxel_offsets)
    np.testing.assert_array_equal(got.radii, want.radii)
    np.testing.assert_array_equal(got.types, want.types)
    np.testing.assert_array_equal(got.materials, want.materials)
    if len(want):
        tol = piece_tolerance(seg, grid, block)[want.segments]
        err = np.abs(got.lengths.astype(np.float64) - want.lengths)
        assert np.all(err <= tol), f"worst piece error {np.max(err / tol):.3g} x tolerance"
        # T = d / |d| in float32: d exact or rounded once, |d| within a few ulps.
        np.testing.assert_allclose(got.tangents, want.tangents, rtol=0, atol=4 * EPS32)


def check_grouping(sub: Subsegments) -> None:
    """The CSR structure is what it says: ascending ids, one row per unique voxel."""
    assert np.all(np.diff(sub.piece_voxel.astype(np.int64)) >= 0)
    assert sub.voxel_offsets[0] == 0 and sub.voxel_offsets[-1] == len(sub)
    assert np.all(np.diff(sub.voxel_ids.astype(np.int64)) > 0)
    rows = np.repeat(sub.voxel_ids, np.diff(sub.voxel_offsets.astype(np.int64)))
    np.testing.assert_array_equal(rows, sub.piece_voxel)
    assert np.all(sub.lengths > 0)


# -- random segments: OpenCL against the reference -------------------------------------


@pytest.mark.parametrize("n", [0, 1, 2, 2**10 - 5, 2**10 + 5, 3000])
@pytest.mark.parametrize("grid,block", [(GRID_A, (1, 1, 1)), (GRID_A, (2, 2, 2)), (GRID_B, (1, 0, 1))])
def test_random_segments_match_reference(rt, rng, grid, block, n):
    seg = general_random_segments(rng, grid, block, n)
    got = clipper(rt, grid).clip(seg, block)
    want = clip_reference(seg, grid, block)
    if n >= 1000:
        assert len(want) > n  # the test exercises multi-voxel segments
    check_grouping(got)
    assert_same(got, want, seg, grid, block)


# -- lattice cases: faces, edges, corners, by hand --------------------------------------


def lattice_segments(grid, pairs) -> np.ndarray:
    p = np.array([[world(grid, a), world(grid, b)] for a, b in pairs])
    return make_segments(p[:, 0], p[:, 1], 0.01, 1, 2)


def pieces_of(sub: Subsegments, s: int, B: int) -> list[tuple[tuple[int, int, int], float]]:
    """(ijk, length) of segment s's pieces, in voxel order."""
    m = sub.segments == s
    v = sub.piece_voxel[m].astype(np.int64)
    return [((int(x % B), int(x // B % B), int(x // (B * B))), float(ln)) for x, ln in zip(v, sub.lengths[m], strict=True)]


HAND_CASES = [
    # (from, to) in grid voxel coordinates; expected (ijk, length / h) in block (0,0,0), B = 8
    (((0.5, 2, 1.5), (3.5, 2, 1.5)), [((0, 2, 1), 0.5), ((1, 2, 1), 1), ((2, 2, 1), 1), ((3, 2, 1), 0.5)]),  # on a face
    (((3.5, 2, 1), (0.5, 2, 1)), [((0, 2, 1), 0.5), ((1, 2, 1), 1), ((2, 2, 1), 1), ((3, 2, 1), 0.5)]),  # on an edge, backwards
    (((0, 0, 0), (8, 8, 8)), [((i, i, i), math.sqrt(3)) for i in range(8)]),  # the block diagonal
    (((8, 8, 8), (0, 0, 0)), [((i, i, i), math.sqrt(3)) for i in range(8)]),
    (((0, 2, 0.5), (2, 0, 0.5)), [((0, 1, 0), math.sqrt(2)), ((1, 0, 0), math.sqrt(2))]),  # through a corner
    (((1, 1, 1), (1, 1, 4)), [((1, 1, k), 1) for k in (1, 2, 3)]),  # on an edge shared by 4 voxels
    (((2, 0, 0), (2, 0, 8)), [((2, 0, k), 1) for k in range(8)]),  # on the block's low edge: kept
    (((0, 8, 3.5), (5, 8, 3.5)), []),  # on the block's top face: the next block's
    (((1, 2, 3), (1, 2, 3)), []),  # degenerate
    (((-3, 1, 1), (-0.5, 7, 2)), []),  # outside
    (((-1, 0, 0), (0, 0, 0)), []),  # touches the block at a corner only
    # direction (1, 2, 3): crossings at t = 1/6, 1/4, 1/3, 1/2 (x, y and z at once), 2/3, 3/4, 5/6
    (((0, 0, 0), (2, 4, 6)), [(ijk, f * math.sqrt(56)) for ijk, f in [
        ((0, 0, 0), 1 / 6), ((0, 0, 1), 1 / 12), ((0, 1, 1), 1 / 12), ((0, 1, 2), 1 / 6),
        ((1, 2, 3), 1 / 6), ((1, 2, 4), 1 / 12), ((1, 3, 4), 1 / 12), ((1, 3, 5), 1 / 6)]]),
]


def test_lattice_cases_by_hand(rt):
    grid = LATTICE
    seg = lattice_segments(grid, [c for c, _ in HAND_CASES])
    got = clipper(rt, grid).clip(seg, (0, 0, 0))
    want = clip_reference(seg, grid, (0, 0, 0))
    assert_same(got, want, seg, grid, (0, 0, 0))
    check_grouping(got)
    h = grid["voxel_size"]
    for s, (_, expected) in enumerate(HAND_CASES):
        for name, sub in (("opencl", got), ("reference", want)):
            pieces = pieces_of(sub, s, 8)
            assert sorted(p[0] for p in pieces) == sorted(e[0] for e in expected), (name, s)
            lengths = dict(pieces)
            for ijk, ln in expected:
                # length of a lattice case: (t1 - t0) L with t exact, L = |d| to a few ulps
                assert lengths[ijk] == pytest.approx(ln * h, rel=8 * EPS32), (name, s, ijk)


def test_top_face_segment_belongs_to_next_block(rt):
    """A segment on the face between two blocks is counted once, in the upper block."""
    grid = LATTICE
    seg = lattice_segments(grid, [((0, 8, 3.5), (5, 8, 3.5)), ((8, 1.5, 2), (8, 1.5, 7))])
    c = clipper(rt, grid)
    assert len(c.clip(seg, (0, 0, 0))) == 0
    up = c.clip(seg, (0, 1, 0))
    assert pieces_of(up, 0, 8) == [((i, 0, 3), pytest.approx(0.25, rel=8 * EPS32)) for i in range(5)]
    right = c.clip(seg, (1, 0, 0))
    assert [p[0] for p in pieces_of(right, 1, 8)] == [(0, 1, k) for k in range(2, 7)]


# -- conservation ---------------------------------------------------------------------------


def conservation_segments(rng, grid, n: int) -> np.ndarray:
    """Random segments over the whole grid, with many in special position.

    A quarter general, a quarter axis-aligned on voxel faces and edges (lattice
    coordinates in halves of voxels), a quarter lattice point to lattice point (through
    edges and corners), a quarter long ones partly outside the grid; plus the grid's
    corner-to-corner diagonal and block-face-hugging segments.
    """
    _, h, shape, _ = grid_params(grid)
    shape_a = np.asarray(shape, dtype=np.float64)
    q = n // 4
    g0 = rng.uniform(-1, shape_a + 1, (q, 3))
    a = np.round(rng.uniform(0, shape_a, (q, 3)) * 2) / 2
    axis = rng.integers(0, 3, q)
    b = a.copy()
    b[np.arange(q), axis] = np.round(rng.uniform(-1, shape_a.max() + 1, q) * 2) / 2
    c0 = rng.integers(-1, np.asarray(shape) + 2, (q, 3)).astype(np.float64)
    c1 = c0 + rng.integers(-4, 5, (q, 3))
    l0 = rng.uniform(-3, shape_a + 3, (n - 3 * q, 3))
    l1 = rng.uniform(-3, shape_a + 3, (n - 3 * q, 3))
    p0 = np.concatenate([g0, a, c0, l0, [[0, 0, 0], [0, 8, 0], [8, 0, 4]]])
    d = rng.standard_normal((q, 3)) * rng.uniform(0.1, 5, (q, 1))
    p1 = np.concatenate([g0 + d, b, c1, l1, [shape_a, [12, 8, 0], [8, 12, 4]]])
    return make_segments(world(grid, p0), world(grid, p1), 0.01, rng.integers(0, 3, len(p0)))


def conservation_tolerance(seg, grid, block, npieces: np.ndarray) -> np.ndarray:
    """Sum of a segment's pieces against its float64 inside length: interior crossing
    errors cancel between neighbouring pieces, but allow each piece its own bound."""
    return piece_tolerance(seg, grid, block) * np.maximum(npieces, 1)


def test_conservation_within_blocks_and_grid(rt, rng):
    grid = LATTICE
    seg = conservation_segments(rng, grid, 1200)
    c = clipper(rt, grid)
    nb = block_frame(grid, (0, 0, 0)).block_size
    _, _, shape, _ = grid_params(grid)
    blocks = list(itertools.product(*(range(-(-s // nb)) for s in shape)))
    assert len(blocks) == 3 * 2 * 2  # partial blocks along every axis
    total = np.zeros(len(seg))
    total_tol = np.zeros(len(seg))
    for block in blocks:
        got = c.clip(seg, block)
        check_grouping(got)
        sums = np.bincount(got.segments, weights=got.lengths.astype(np.float64), minlength=len(seg))
        counts = np.bincount(got.segments, minlength=len(seg))
        want = inside_length(seg, grid, block)
        tol = conservation_tolerance(seg, grid, block, counts)
        bad = np.abs(sums - want) > tol
        assert not np.any(bad), f"block {block}: segments {np.flatnonzero(bad)[:5]}"
        total += sums
        total_tol += tol
        # the reference conserves too (to float64 rounding, relative 1e-12)
        ref = clip_reference(seg, grid, block)
        rsums = np.bincount(ref.segments, weights=ref.lengths, minlength=len(seg))
        np.testing.assert_allclose(rsums, want, rtol=1e-12, atol=1e-12 * grid["voxel_size"])
        # lattice segments are exact in float32 too: same voxels as the reference
        lattice = np.arange(len(seg)) >= len(seg) // 4
        lattice[3 * (len(seg) // 4):-3] = False  # the long random ones are general
        m_got, m_ref = lattice[got.segments], lattice[ref.segments]
        np.testing.assert_array_equal(got.piece_voxel[m_got], ref.piece_voxel[m_ref])
        np.testing.assert_array_equal(got.segments[m_got], ref.segments[m_ref])
    in_grid = inside_length(seg, grid)
    assert np.all(np.abs(total - in_grid) <= total_tol)
    # the grid diagonal (third from last) lies wholly in the grid, corner to corner
    _, h, shape, _ = grid_params(grid)
    assert total[-3] == pytest.approx(h * math.hypot(*shape), rel=1e-6)
    assert in_grid[-3] == pytest.approx(h * math.hypot(*shape), rel=1e-12)


def test_grid_corner_to_corner_diagonal(rt):
    """Corner to corner of a cubic grid of 2x2x2 blocks: 8 voxels of sqrt(3) h per block."""
    grid = {"origin": (3.0, -4.0, 0.0), "voxel_size": 0.5, "dims": (16, 16, 16), "block_size": 8}
    seg = make_segments(world(grid, [0, 0, 0]), world(grid, [16, 16, 16]), 0.1)
    c = Clipper(rt, grid)
    for block in itertools.product((0, 1), repeat=3):
        got = c.clip(seg, block)
        if block in ((0, 0, 0), (1, 1, 1)):
            assert got.voxel_ids.tolist() == [i * (1 + 8 + 64) for i in range(8)]
            np.testing.assert_allclose(got.lengths, math.sqrt(3) * 0.5, rtol=8 * EPS32)
        else:
            assert len(got) == 0  # the diagonal only touches their corners


# -- nothing to emit ----------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2**10 - 5, 2**10 + 5])
def test_degenerate_and_outside_emit_nothing(rt, rng, n):
    grid, block = GRID_A, (1, 1, 1)
    fr = block_frame(grid, block)
    edge = fr.block_size * fr.h
    p = fr.origin + rng.uniform(0, edge, (n, 3))
    degenerate = make_segments(p, p, 0.01)
    shift = np.zeros(3)
    shift[rng.integers(0, 3)] = edge * rng.choice([-1.0, 1.0])
    seg = random_segments(rng, grid, block, n, spill=0.0, max_len_vox=0.9)
    seg["p0"] += shift.astype(np.float32)
    seg["p1"] += shift.astype(np.float32)
    # keep the shifted copies that lie strictly outside (a shift by one edge leaves
    # segments near the face touching it only if they cross back)
    outside = seg[inside_length(seg, grid, block) == 0]
    c = clipper(rt, grid)
    for s in (degenerate, outside, np.zeros(0, SEGMENT_DTYPE)):
        got = c.clip(s, block)
        assert len(got) == 0 and got.voxel_offsets.tolist() == [0] and len(got.voxel_ids) == 0
        assert len(clip_reference(s, grid, block)) == 0


def test_block_outside_grid_emits_nothing(rt, rng):
    seg = random_segments(rng, GRID_A, (2, 2, 2), 100)
    assert len(clipper(rt, GRID_A).clip(seg, (3, 0, 0))) == 0  # 40 voxels = 2.5 blocks


# -- the host wrapper --------------------------------------------------------------------


def test_device_variant_and_buffer_reuse(rt, rng):
    """clip_device keeps results on the device; reusing buffers across blocks changes
    nothing (results in any call order are identical)."""
    grid = GRID_A
    blocks = [(1, 1, 1), (0, 1, 2), (1, 1, 1)]
    seg = {b: general_random_segments(rng, grid, b, 500) for b in blocks[:2]}
    c = Clipper(rt, grid)
    first = c.clip(seg[blocks[0]], blocks[0])
    big = c.clip(np.concatenate([seg[blocks[1]]] * 5), blocks[1])  # grows the buffers
    dev = c.clip_device(seg[blocks[0]], blocks[0])
    import pyopencl.array as cla

    assert isinstance(dev.piece_voxel, cla.Array) and dev.tangents.shape == (len(dev), 3)
    again = dev.get()
    for f in Subsegments.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(again, f), getattr(first, f))
    assert len(big) == 5 * len(c.clip(seg[blocks[1]], blocks[1]))
    # a device-side segment array (as a partitioner on the device would hand over)
    words = c.upload(seg[blocks[0]])
    np.testing.assert_array_equal(c.clip_device(words, blocks[0]).get().piece_voxel, first.piece_voxel)


def test_grid_object_and_dict_agree(rt, rng):
    from avrcl.core.grid import Grid

    g = Grid(origin=GRID_A["origin"], h=GRID_A["voxel_size"], shape=GRID_A["dims"], block_size=16)
    seg = general_random_segments(rng, GRID_A, (1, 1, 1), 200)
    a = Clipper(rt, g).clip(seg, (1, 1, 1))
    b = clipper(rt, GRID_A).clip(seg, (1, 1, 1))
    np.testing.assert_array_equal(a.piece_voxel, b.piece_voxel)
    np.testing.assert_array_equal(a.lengths, b.lengths)
    np.testing.assert_array_equal(block_frame(g, (1, 2, 0)).origin, block_frame(GRID_A, (1, 2, 0)).origin)


def test_pool_memory_held_for_reuse_is_bounded(rt, rng, monkeypatch):
    """Blocks of many sizes used to add pool size classes without end: past the limit
    the unused buffers are released, and the results do not change."""
    import avrcl.voxelize.clip as clip_mod

    grid = GRID_A
    seg = general_random_segments(rng, grid, (1, 1, 1), 400)
    want = Clipper(rt, grid).clip(seg, (1, 1, 1))
    held = {}
    for limit in (1 << 16, 1 << 40):
        monkeypatch.setattr(clip_mod, "POOL_HELD_BYTES", limit)
        c = Clipper(rt, grid)
        for k in range(1, 12):  # ever larger inputs: new size classes each time
            c.clip(np.concatenate([seg] * k), (1, 1, 1))
        held[limit] = c.pool.managed_bytes - c.pool.active_bytes
        got = c.clip(seg, (1, 1, 1))
        for f in Subsegments.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f))
    # bounded: about the last call's temporaries (0.97 MB here) against all eleven (4.9 MB)
    assert held[1 << 16] < 0.4 * held[1 << 40]
    assert c.pool.held_blocks > 0
    c.trim(0)
    assert c.pool.held_blocks == 0  # (managed - active is the size classes' rounding of live buffers)


@pytest.mark.parametrize("grid", [GRID_A, GRID_B, LATTICE], ids=["A", "B", "lattice"])
def test_host_and_device_grouping_agree_byte_for_byte(rt, rng, grid):
    """The chains give the same pieces in the same order, byte for byte: grouped by voxel
    ascending, within a voxel in input segment order (many segments share voxels here:
    stability counts). The device's list builder and radix sort (GPUs' chain); the list
    builder and the host's stable argsort; one walk into bounded slots, 8 segments a
    work-item as vectors (CPU devices' default) or one, each grouped by the one-work-item
    kernel (the default) or the host's argsort."""
    device = Clipper(rt, grid, host_sort=False)
    others = [Clipper(rt, grid, host_sort=True, single_walk=False), Clipper(rt, grid, host_sort=True),
              Clipper(rt, grid, host_sort=True, vector_walk=False),
              Clipper(rt, grid, host_sort=True, serial_group=False),
              Clipper(rt, grid, host_sort=True, single_walk=False, serial_group=False)]
    assert not device.host_sort and all(c.host_sort for c in others)
    for block in [(0, 0, 0), (1, 1, 1), (2, 2, 2)]:
        seg = random_segments(rng, grid, block, 3000)
        if block == (1, 1, 1):  # crowd a few voxels: long runs of equal voxel ids
            seg = np.concatenate([seg, seg[::-1], seg[:50]])
        want = device.clip(seg, block)
        for c in others:
            got = c.clip(seg, block)
            check_grouping(got)
            for f in Subsegments.__dataclass_fields__:
                a, b = getattr(got, f), getattr(want, f)
                assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), f


#: B = 40: the largest block whose voxel ids fit 16 bits (40^3 - 1 = 63999), the ids
#: nearest the empty-slot marker 0xFFFF.
GRID_40 = {"origin": (0.5, -0.25, 3.0), "voxel_size": 0.125, "dims": (80, 40, 44), "block_size": 40}


def _chains(rt, grid):
    device = Clipper(rt, grid, host_sort=False)
    return device, [Clipper(rt, grid, host_sort=True, single_walk=False), Clipper(rt, grid, host_sort=True),
                    Clipper(rt, grid, host_sort=True, vector_walk=False),
                    Clipper(rt, grid, host_sort=True, serial_group=False)]


def _same(got, want):
    for f in Subsegments.__dataclass_fields__:
        a, b = getattr(got, f), getattr(want, f)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), f


def test_chains_agree_at_the_largest_host_block(rt, rng):
    """B = 40 (voxel ids up to 63999 beside the empty-slot id), a whole and a partial
    block (the grid's last along z is 4 voxels deep)."""
    device, others = _chains(rt, GRID_40)
    assert all(c.host_sort for c in others) and not device.host_sort
    for block in [(0, 0, 0), (1, 0, 1)]:
        seg = random_segments(rng, GRID_40, block, 4000, max_len_vox=12.0)
        want = device.clip(seg, block)
        assert len(want) > 0
        if block == (0, 0, 0):
            assert int(want.piece_voxel.max()) > 60000  # the top ids are exercised
        for c in others:
            got = c.clip(seg, block)
            check_grouping(got)
            _same(got, want)


def test_chains_agree_on_a_block_with_segments_but_no_pieces(rt, rng):
    """Segments that all miss the block, or have zero length: every chain gives nothing."""
    device, others = _chains(rt, GRID_A)
    fr = block_frame(GRID_A, (1, 1, 1))
    far = fr.top + 5 * (fr.top - fr.origin)
    seg = np.concatenate([
        make_segments(np.repeat([far], 50, 0), np.repeat([far + 0.3], 50, 0), 0.01),
        make_segments(np.repeat([fr.origin + 0.3 * (fr.top - fr.origin)], 20, 0),
                      np.repeat([fr.origin + 0.3 * (fr.top - fr.origin)], 20, 0), 0.01),
    ])
    for c in [device, *others]:
        got = c.clip(seg, (1, 1, 1))
        assert len(got) == 0 and len(got.voxel_ids) == 0 and list(got.voxel_offsets) == [0]


def test_chains_agree_on_device_input_after_an_event(rt, rng):
    """Segments already on the device (clip_device with n_segments and wait_for, as the
    voxelizer hands them): the same pieces as from host arrays."""
    import pyopencl.array as cla

    device, others = _chains(rt, GRID_B)
    seg = random_segments(rng, GRID_B, (1, 0, 1), 2500)
    want = device.clip(seg, (1, 0, 1))
    for c in others:
        words = cla.empty(rt.queue, len(seg) * 8, np.float32)
        words.set(seg.view(np.float32).reshape(-1), async_=True)
        evt = words.events[-1]  # the upload's event: the clip must wait for it
        got = c.clip_device(words, (1, 0, 1), n_segments=len(seg), wait_for=[evt]).get()
        _same(got, want)


@pytest.mark.parametrize("vector_walk", [True, False])
def test_single_walk_falls_back_when_slots_run_out(rt, rng, vector_walk):
    """A segment with more pieces than its slots sets the overflow flag (in either walk);
    the clipper then builds the lists instead, and the result does not change."""
    import dataclasses

    import pyopencl as cl

    grid = GRID_A
    seg = random_segments(rng, grid, (1, 1, 1), 2000)
    want = Clipper(rt, grid, host_sort=False).clip(seg, (1, 1, 1))
    c = Clipper(rt, grid, host_sort=True, vector_walk=vector_walk)
    which = "bound8" if vector_walk else "bound"  # the walk's bound kernel, 8 lanes or one
    real = getattr(c.kernels, which)

    def one_slot_each(queue, gsize, lsize, *args, **kw):  # the bound kernel, then 1 slot a segment
        real(queue, gsize, lsize, *args, **kw)
        return cl.enqueue_fill_buffer(queue, args[-2], np.uint32(1), 0, 4 * int(args[-1]))

    c.kernels = dataclasses.replace(c.kernels, **{which: one_slot_each})  # this clipper's copy only
    got = c.clip(seg, (1, 1, 1))
    assert c.last_walk_overflowed and len(got) > len(seg)  # slots did run out
    for f in Subsegments.__dataclass_fields__:
        assert getattr(got, f).tobytes() == getattr(want, f).tobytes(), f


@pytest.mark.parametrize("grid", [GRID_A, GRID_40], ids=["A", "40"])
def test_the_serial_grouping_kernel_is_the_host_grouping(rt, rng, grid):
    """clip_group_serial (one work-item) against numpy's grouping, its reference, on slots
    made up to reach the edges: empty slots anywhere (first, last, all, none), voxel ids 0
    and B^3 - 1, one voxel for every slot, long runs, a single slot; every output array
    byte for byte, and None where no slot holds a piece."""
    import pyopencl.array as cla

    kernel, host = Clipper(rt, grid, host_sort=True), Clipper(rt, grid, host_sort=True, serial_group=False)
    nvox = kernel.block_size**3
    q = rt.queue
    cases = [rng.integers(0, nvox, 5000), np.full(300, SLOT_EMPTY), np.full(400, 7), np.array([nvox - 1]),
             np.array([SLOT_EMPTY]), np.repeat(rng.integers(0, nvox, 40), rng.integers(1, 90, 40))]
    mixed = rng.integers(0, nvox, 20000)
    mixed[rng.random(len(mixed)) < 0.3] = SLOT_EMPTY
    mixed[[0, -1]] = SLOT_EMPTY
    edges = mixed.copy()
    edges[5:9] = [0, nvox - 1, 0, nvox - 1]
    cases += [mixed, edges]
    for voxel in cases:
        n = len(voxel)
        args = [cla.to_device(q, a) for a in (voxel.astype(np.uint32), rng.permutation(n).astype(np.uint32),
                                               rng.random(n).astype(np.float32))]
        got, want = kernel.group_pieces(*args), host.group_pieces(*args)
        if want is None:
            assert got is None and not np.any(voxel != SLOT_EMPTY)
            continue
        assert got is not None
        for a, b in zip(got, want, strict=True):
            a, b = a.get(), b.get()
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    # the kernel's scratch is reused block after block: a second call on the first case is the same
    args = [cla.to_device(q, a) for a in (cases[0].astype(np.uint32), np.arange(5000, dtype=np.uint32),
                                           np.ones(5000, np.float32))]
    first = [a.get() for a in kernel.group_pieces(*args)]
    kernel.group_pieces(*[cla.to_device(q, a) for a in (cases[2].astype(np.uint32), np.arange(400, dtype=np.uint32),
                                                        np.ones(400, np.float32))])
    again = [a.get() for a in kernel.group_pieces(*args)]
    assert all(x.tobytes() == y.tobytes() for x, y in zip(first, again, strict=True))


@pytest.mark.parametrize("n", [1, 7, 8, 9, 3001])
def test_the_vector_bound_is_the_scalar_bound(rt, rng, n):
    """clip_bound_x8's slots per segment are clip_bound's, exactly (a wrong bound would
    not show in the pieces: too many slots stay empty, too few overflow into the list
    builder): segments through corners, along faces, of zero length, outside the block,
    within 1e-3 voxel of a plane, long ones, in counts that leave lanes empty."""
    import pyopencl.array as cla

    grid = GRID_A
    c = Clipper(rt, grid, host_sort=True)
    fr = block_frame(grid, (1, 1, 1))
    h = float(fr.h)
    o = np.asarray(fr.origin, float)
    nb = np.asarray(fr.n, float)

    def near_planes(u: np.ndarray) -> np.ndarray:  # some coordinates snapped to a plane +- ~1e-3 voxel
        snap = rng.random(u.shape) < 0.5
        k = rng.integers(-1, int(nb.max()) + 2, size=u.shape).astype(float)
        off = rng.choice([-1.4e-3, -0.6e-3, 0.0, 0.6e-3, 1.4e-3], size=u.shape)
        return np.where(snap, k + off, u)

    u0 = near_planes(rng.uniform(-1.0, nb + 1.0, size=(n, 3)))  # voxel units of the block
    step = rng.normal(size=(n, 3)) * rng.choice([0.0, 0.3, 2.0, 20.0], size=(n, 1))
    u1 = np.where(rng.random((n, 1)) < 0.3, near_planes(u0 + step), u0 + step)
    seg = make_segments(o + h * u0, o + h * u1, 0.01 * h)
    words = c.upload(seg)
    origin = np.asarray(fr.origin, np.float64)  # as the clipper passes the block's corner: float32 hi + lo
    hi = origin.astype(np.float32)
    lo = (origin - hi.astype(np.float64)).astype(np.float32)
    frame = (*hi, *lo, np.float32(fr.h), *(np.int32(x) for x in fr.n))
    q = rt.queue
    got = {}
    for name, items in (("bound", n), ("bound8", -(-n // 8))):
        out = cla.empty(q, n, np.uint32)
        getattr(c.kernels, name)(q, (items,), None, words.data, *frame, out.data, np.uint32(n))
        got[name] = out.get()
    np.testing.assert_array_equal(got["bound8"], got["bound"])
    if n > 1000:  # the draw reaches long segments, and ones outside or empty
        assert got["bound"].max() > 3 and (got["bound"] == 0).any() and len(np.unique(got["bound"])) > 5


def test_host_grouping_needs_16_bit_voxel_ids(rt):
    big = {"origin": (0.0, 0.0, 0.0), "voxel_size": 1.0, "dims": (64, 64, 64), "block_size": 64}
    assert not Clipper(rt, big).host_sort  # 2^18 ids: the device's radix sort
    with pytest.raises(ValueError, match="16 bits"):
        Clipper(rt, big, host_sort=True)
    assert Clipper(rt, GRID_B).host_sort == bool(rt.info.is_cpu)


@pytest.mark.parametrize("n", [1, 5, 8, 9, 17, 64])
def test_the_vector_walk_is_the_scalar_walk_on_edges_corners_and_faces(rt, rng, n):
    """Segments through voxel edges and corners, lying in voxel and block faces, along
    one axis, of zero length, long ones crossing the block, in counts that leave lanes of
    the last work-item empty: the 8-lane walk's pieces are the one-lane walk's and the
    device chain's, byte for byte."""
    grid = GRID_A
    fr = block_frame(grid, (1, 1, 1))
    h = float(fr.h)
    o = np.asarray(fr.origin, float)
    a = o + h * rng.integers(0, 4, size=(n, 3)).astype(float)  # lattice points: corners
    kinds = rng.integers(0, 5, size=n)
    d = np.where(kinds[:, None] == 0, h * rng.integers(-3, 4, size=(n, 3)),  # corner to corner: edges, corners
        np.where(kinds[:, None] == 1, h * np.array([2.5, 0.0, 0.0]),  # along x, in faces of y and z
        np.where(kinds[:, None] == 2, 0.0,  # zero length
        np.where(kinds[:, None] == 3, rng.normal(size=(n, 3)) * 4 * h,  # general
                 rng.normal(size=(n, 3)) * 40 * h))))  # long: across and out of the block
    seg = make_segments(a, a + d, 0.01 * h)
    seg = np.concatenate([seg, random_segments(rng, grid, (1, 1, 1), n)])
    want = Clipper(rt, grid, host_sort=False).clip(seg, (1, 1, 1))
    for c in (Clipper(rt, grid, host_sort=True), Clipper(rt, grid, host_sort=True, vector_walk=False)):
        got = c.clip(seg, (1, 1, 1))
        assert not c.last_walk_overflowed
        _same(got, want)
