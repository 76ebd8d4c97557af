"""Loading one level's region of a coefficient store into host arrays for the renderer.

The *region* is the voxel box ``[lo, lo + dims)`` of one level's grid (voxel frame): the whole
grid or the cover of a world region of interest. :func:`load_region` reads the store's blocks
that overlap it (in worker threads) into one CSR table per line type (:class:`RegionData`) and
marks the occupied macro cells used for empty-space skipping (:func:`dilate_cells`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..core.errors import SceneError, StoreError
from ..core.grid import Grid
from ..core.hostmem import aligned_empty, huge_empty
from ..store import blocks_in_box
from .settings import BlockXYZ, Vec3

# ------------------------------------------------------------------------ region and level


def grid_of(store: Any, level: int) -> Grid:
    """The :class:`~avrcl.core.grid.Grid` of ``store``'s ``level`` (world frame), whatever form the store gives it in."""
    g = store.grid(level)
    return g if isinstance(g, Grid) else Grid.from_dict(g)


def region_voxels(grid: Grid, roi: tuple[Vec3, Vec3] | None) -> tuple[np.ndarray, np.ndarray]:
    """Voxel box ``[lo, hi)`` (voxel frame, int64) of the grid covering the world ``roi``."""
    shape = np.asarray(grid.shape, dtype=np.int64)
    if roi is None:
        return np.zeros(3, np.int64), shape
    lo = np.floor((np.asarray(roi[0]) - grid.lo) / grid.h).astype(np.int64)
    hi = np.ceil((np.asarray(roi[1]) - grid.lo) / grid.h).astype(np.int64)
    lo, hi = np.clip(lo, 0, shape), np.clip(hi, 0, shape)
    if np.any(hi <= lo):
        raise SceneError(f"region of interest {roi} does not overlap the grid {grid.lo.tolist()}..{grid.hi.tolist()}")
    return lo, hi


def choose_level(store: Any, roi: tuple[Vec3, Vec3] | None, max_voxels: int) -> int:
    """The finest level whose region holds at most ``max_voxels`` voxels, else the coarsest."""
    n = int(store.levels)
    if n < 1:
        raise StoreError("the store has no levels")
    by_h = sorted(range(n), key=lambda lv: grid_of(store, lv).h)
    for lv in by_h:
        lo, hi = region_voxels(grid_of(store, lv), roi)
        if int(np.prod(hi - lo)) <= max_voxels:
            return lv
    return by_h[-1]


# --------------------------------------------------------------------------- loaded region


@dataclass(eq=False)
class RegionData:
    """A region's stored voxels of every line type, as one CSR table per type (host arrays).

    *Slots* are the stored (voxel, type) series: the region's part of every block file,
    concatenated in the order the blocks were read (type by type, then block), so loading
    copies each file once and interleaves nothing. Rows are ``(slot, channel)``: row
    ``s*nch + c`` holds ``lm[offsets[row]:offsets[row+1]]`` and ``value[...]`` (as stored:
    float32, or float16 before its scale). One extra slot at the end, ``n_slots``, has
    empty rows.

    *Entries* are the region's voxels that are non-empty in some type, each once, grouped
    by block (in :attr:`block_centres` order), increasing within a block
    (``entry_voxel``: region linear index). ``entry_slot`` (n_entries, ntypes) uint32 is
    the slot of entry e's type-t series, or ``n_slots`` (the empty slot) where type t has
    nothing there; the evaluation kernel sums types through it. A coefficient is
    ``value * coef_scale[entry_block, t, c]`` (``coef_scale`` (nb, ntypes, nch) float32,
    the blocks' power-of-two scales; :meth:`values_float32`). ``entry_block`` indexes
    ``block_centres`` (world, (nb, 3)). ``cells`` (ntypes, cz, cy, cx) uint8: macro cells
    whose trilinear footprint holds a voxel of that type.
    """

    level: int
    grid: Grid
    lo: np.ndarray
    dims: np.ndarray
    types: tuple[str, ...]
    nch: int
    order: int
    entry_voxel: np.ndarray
    entry_block: np.ndarray
    entry_slot: np.ndarray
    block_centres: np.ndarray
    offsets: np.ndarray
    lm: np.ndarray
    value: np.ndarray
    cells: np.ndarray
    cell_size: int
    coef_scale: np.ndarray

    @property
    def n_entries(self) -> int:
        return len(self.entry_voxel)

    @property
    def n_slots(self) -> int:
        """Stored (voxel, type) series, not counting the empty slot at the end."""
        return (len(self.offsets) - 1) // self.nch - 1

    @property
    def h(self) -> float:
        return self.grid.h

    @property
    def origin(self) -> np.ndarray:
        """World position of the region's low corner."""
        return self.grid.lo + self.lo * self.grid.h

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.origin, self.origin + self.dims * self.grid.h

    def voxel_centres(self) -> np.ndarray:
        """World centres (n_entries, 3) of the entries' voxels."""
        nx, ny, _ = (int(x) for x in self.dims)
        v = self.entry_voxel.astype(np.int64)
        ijk = np.stack([v % nx, (v // nx) % ny, v // (nx * ny)], axis=1)
        return self.origin + (ijk + 0.5) * self.grid.h

    def slot_owners(self) -> tuple[np.ndarray, np.ndarray]:
        """Entry and type (n_slots + 1,) int64 of every slot; -1 for the empty slot."""
        ne, nt = self.entry_slot.shape
        entry = np.full(self.n_slots + 1, -1, dtype=np.int64)
        typ = np.full(self.n_slots + 1, -1, dtype=np.int64)
        slots = self.entry_slot.astype(np.int64)
        real = slots < self.n_slots
        entry[slots[real]] = np.broadcast_to(np.arange(ne)[:, None], (ne, nt))[real]
        typ[slots[real]] = np.broadcast_to(np.arange(nt)[None, :], (ne, nt))[real]
        return entry, typ

    def row_sums_to_entries(self, per_row: np.ndarray) -> np.ndarray:
        """(n_entries, ntypes, nch, ...) from a per-row array ((n_slots + 1) * nch, ...); zero where
        a type has nothing."""
        per_slot = per_row.reshape(self.n_slots + 1, self.nch, *per_row.shape[1:])
        out = per_slot[self.entry_slot.astype(np.int64)]
        out[self.entry_slot == self.n_slots] = 0
        return out

    def values_float32(self) -> np.ndarray:
        """Every coefficient (ncoef,) float32 with its block's scale applied."""
        nt, nch = len(self.types), self.nch
        counts = np.diff(self.offsets.astype(np.int64))
        entry, typ = self.slot_owners()
        block = np.where(entry >= 0, self.entry_block.astype(np.int64)[np.maximum(entry, 0)], 0)
        srow = ((block * nt + np.maximum(typ, 0))[:, None] * nch + np.arange(nch)).ravel()
        return self.value.astype(np.float32) * np.repeat(self.coef_scale.ravel()[srow], counts)

    def key(self) -> tuple[Any, ...]:
        return (self.level, tuple(self.lo.tolist()), tuple(self.dims.tolist()), self.cell_size)


def _check_channels(store: Any) -> int:
    ch = list(store.channels)
    if len(ch) not in (3, 5) or ch[0] != "area" or ch[-1] != "optical_depth":
        raise StoreError(f"unexpected channels {ch}; need [area, colour_area (1 or 3), optical_depth]")
    return len(ch)


def dilate_cells(occ: np.ndarray, cell_size: int, cdims: np.ndarray) -> np.ndarray:
    """Macro cells (cz, cy, cx) whose voxels plus a one-voxel apron hold an occupied voxel.

    ``occ`` is (nz, ny, nx) bool. The apron covers the trilinear footprint of every
    sample point inside the cell (voxels floor(p - 1/2) and floor(p - 1/2) + 1).
    """
    d = occ.copy()
    for ax in range(3):  # separable max filter of width 3
        a = np.moveaxis(d, ax, 0)
        b = a.copy()
        b[1:] |= a[:-1]
        b[:-1] |= a[1:]
        d = np.moveaxis(b, 0, ax)
    pad = [(0, int(c) * cell_size - n) for c, n in zip(cdims[::-1], d.shape, strict=True)]
    d = np.pad(d, pad)
    cz, cy, cx = (int(c) for c in cdims[::-1])
    return d.reshape(cz, cell_size, cy, cell_size, cx, cell_size).any(axis=(1, 3, 5)).astype(np.uint8)


#: Largest leap :func:`leap_distances` stores (a uint8 per cell; a cube of 2 * 32 - 1 cells
#: an edge is as far as a ray through a sparse store gains from).
MAX_LEAP = 32


def leap_distances(occupied: np.ndarray, cap: int = MAX_LEAP) -> np.ndarray:
    """Per macro cell (cz, cy, cx) uint8: 0 where ``occupied``, else the largest ``d <= cap``
    such that every cell within Chebyshev distance ``d - 1`` of it is empty (cells beyond
    the grid count as empty: the volume is zero there).

    ``raycast.cl`` leaves the cube of ``2 d - 1`` cells an edge around an empty cell in one
    step (space leaping) instead of one cell at a time; the cube holds no sample that could
    be non-zero, so the image is the same. ``d`` is found by erosion: the empty cells with
    ``d >= k + 1`` are those whose cube of half-width ``k`` is empty, one separable
    3-wide minimum filter per ``k``.
    """
    empty = ~np.asarray(occupied, dtype=bool)
    out = empty.astype(np.uint8)
    e = np.ones(tuple(n + 2 for n in empty.shape), dtype=bool)  # a border of empty cells
    inner = (slice(1, -1),) * 3
    e[inner] = empty
    for _ in range(1, int(cap)):  # cube of half-width k from half-width k - 1
        x = e[:, :, :-2] & e[:, :, 1:-1] & e[:, :, 2:]
        y = x[:, :-2] & x[:, 1:-1] & x[:, 2:]
        z = y[:-2] & y[1:-1] & y[2:]
        if not z.any():
            break
        e[inner] = z
        out += z
    return out


def corner_bits(voxels: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """A bit per padded voxel (``dims + 2`` a side, x fastest; bit ``i & 7`` of byte ``i >> 3``):
    1 where the cube of corners from it to its ``+1`` neighbours holds one of ``voxels``
    (region linear indices), the 8 voxels a trilinear sample with that low corner reads.

    ``raycast.cl``'s packets read an empty cube's corners from padded voxel 0 (empty) instead
    of the volume: the same zero sample without the volume's cache misses. Region voxel
    ``r`` is padded voxel ``r + 1``, a corner of the cubes whose low corner is ``r`` or
    ``r + 1`` on each axis.
    """
    nx, ny, nz = (int(x) for x in dims)
    px, py, pz = nx + 2, ny + 2, nz + 2
    marks = np.zeros((pz, py, px), dtype=bool)
    # padded (x+1) + px (y+1) + px py (z+1) from v = x + nx y + nx ny z, with q = v // nx and
    # z = q // ny: v + 2 q + (2 nx + 4) z + 1 + px + px py, every term >= 0; in 32 bits
    # where the padded volume allows (a first image pays for these arrays' page faults)
    it = np.uint32 if px * py * pz < 1 << 32 else np.uint64
    v = np.asarray(voxels).astype(it, copy=False)
    q = v // it(nx)
    z = q // it(ny)
    padded = v + it(2) * q
    padded += it(2 * nx + 4) * z
    padded += it(1 + px + px * py)
    marks.reshape(-1)[padded] = True  # the voxels, padded
    # a cube is marked where any of its corners is: or-ed with its +1 neighbour, axis by
    # axis (in place: element i reads i + 1 before the loop reaches it)
    marks[:, :, :-1] |= marks[:, :, 1:]
    marks[:, :-1] |= marks[:, 1:]
    marks[:-1] |= marks[1:]
    return np.packbits(marks.reshape(-1), bitorder="little")


@dataclass(eq=False)
class _BlockPart:
    """One block file's voxels inside the region, as :func:`_read_part` leaves them."""

    block: BlockXYZ
    dense: np.ndarray  # (n,) int64 region linear index, in the file's order
    row_offsets: np.ndarray  # (n*nch + 1,) uint32 CSR row starts within the block
    lm: np.ndarray  # (ncoef,) uint16
    value: np.ndarray  # (ncoef,) stored dtype
    scale: np.ndarray  # (nch,) float32
    cells: np.ndarray  # flat indices (int64, unique) of the macro cells its voxels mark


def _read_part(store: Any, rec: Any, verify: bool, lo: np.ndarray, hi: np.ndarray, nch: int,
               cell_size: int, cdims: np.ndarray) -> _BlockPart | None:
    """Read (and verify) one block, keep its voxels in ``[lo, hi)`` and mark their macro cells;
    None if none are inside.

    Runs in a worker thread: the file read, sha256 and numpy work release the GIL.
    """
    bd = store.read_block(rec, verify)
    if bd.n == 0:
        return None
    off = np.asarray(bd.offsets)
    # Every row must lie inside the block's coefficients, checksum or not: the kernel
    # reads lm/value at these offsets (shifted by the block's start) without bounds tests.
    if int(off[0]) != 0 or int(off.max()) != int(off[-1]):
        raise StoreError(f"{getattr(store, 'path', '')}/{rec.path}: corrupt block file: offsets leave the block")
    B = int(bd.block_size)
    v = np.asarray(bd.voxel).astype(np.int64)
    ijk = [v % B, (v // B) % B, v // (B * B)]  # block frame
    b0 = np.asarray(rec.block, dtype=np.int64) * B - lo  # block origin, region frame
    dims = hi - lo
    ijk = [a + int(o) for a, o in zip(ijk, b0, strict=True)]  # region frame
    lm_b, val_b = bd.lm, bd.value
    if np.any(b0 < 0) or np.any(b0 + B > dims):  # a block on the region's border: drop the voxels outside
        inside = np.ones(bd.n, dtype=bool)
        for a, n in zip(ijk, dims, strict=True):
            inside &= (a >= 0) & (a < n)
        if not inside.any():
            return None
        if not inside.all():
            counts = np.diff(off.astype(np.int64)).reshape(bd.n, nch)
            keep = np.repeat(np.repeat(inside, nch), counts.ravel())
            ijk, lm_b, val_b = [a[inside] for a in ijk], lm_b[keep], val_b[keep]
            off64 = np.zeros(len(ijk[0]) * nch + 1, dtype=np.int64)
            np.cumsum(counts[inside].ravel(), out=off64[1:])
            off = off64.astype(np.uint32)
    nx, ny = int(dims[0]), int(dims[1])
    dense = ijk[0] + nx * (ijk[1] + ny * ijk[2])
    cells = np.flatnonzero(_cell_marks(ijk, dims, cell_size, cdims))
    scale = np.asarray(bd.scale, dtype=np.float32)
    return _BlockPart(tuple(int(x) for x in rec.block), dense, off, lm_b, val_b,  # type: ignore[arg-type]
                      scale if len(scale) == nch else np.ones(nch, np.float32), cells)


#: Threads reading, verifying and cutting blocks in :func:`load_region` (None: the CPU count, at most 8).
LOAD_THREADS: int | None = None


def load_region(store: Any, level: int, lo: np.ndarray, hi: np.ndarray, cell_size: int = 8,
                verify: bool = True, threads: int | None = None,
                value_dtype: Literal["stored", "float32"] = "stored") -> RegionData:
    """Read every block of every type overlapping the voxel box ``[lo, hi)`` of ``level``.

    Blocks are read, checked and cut to the region by a pool of ``threads`` (default
    :data:`LOAD_THREADS`), then copied once each into the region's per-type tables
    (:class:`RegionData`). With ``verify`` every file's size and sha256 are checked against
    the manifest (:meth:`avrcl.store.Store.read_block`); without it only its structure
    is (array sizes, index ranges, offsets within the block: enough for the kernel never
    to read out of bounds, not to notice flipped values). A corrupt or missing block
    raises StoreError and nothing is returned. ``value_dtype``: "stored" keeps float16
    values as float16 (half the upload; on a GPU the kernel's half loads are free),
    "float32" widens them while copying (a CPU device converts half slowly, every frame);
    either way the blocks' scales stay apart, in :attr:`RegionData.coef_scale`.
    """
    import os
    from concurrent.futures import ThreadPoolExecutor

    grid = grid_of(store, level)
    nch = _check_channels(store)
    types = tuple(store.types)
    lo = np.asarray(lo, dtype=np.int64)
    hi = np.asarray(hi, dtype=np.int64)
    nx, ny, nz = (int(x) for x in hi - lo)
    if nx * ny * nz >= 1 << 32:
        raise SceneError(f"region of {nx}x{ny}x{nz} voxels exceeds the renderer's 2**32 voxel index")
    recs = [(t, rec) for t in range(len(types)) for rec in blocks_in_box(store.blocks(level, t), grid.block_size, lo, hi)]
    nthreads = threads or LOAD_THREADS or min(8, os.cpu_count() or 1)
    pool = ThreadPoolExecutor(nthreads, thread_name_prefix="avrcl-load") if nthreads > 1 and len(recs) > 1 else None
    try:
        return _assemble(store, grid, level, lo, hi, nch, types, recs, verify, value_dtype, cell_size, pool)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)


def _assemble(store: Any, grid: Grid, level: int, lo: np.ndarray, hi: np.ndarray, nch: int,
              types: tuple[str, ...], recs: list[tuple[int, Any]], verify: bool, value_dtype: str,
              cell_size: int, pool: Any) -> RegionData:
    """:func:`load_region`'s work, its per-block steps mapped over ``pool`` (None: in this thread)."""
    nt = len(types)
    dims = hi - lo
    cdims = -(-dims // cell_size)
    pmap = pool.map if pool is not None else map
    read = list(pmap(lambda tr: _read_part(store, tr[1], verify, lo, hi, nch, cell_size, cdims), recs))
    parts = [(t, p) for (t, _), p in zip(recs, read, strict=True) if p is not None]
    del read
    vdtype = np.dtype(str(getattr(store, "precision", "float32")) if value_dtype == "stored" else "float32")
    block_index: dict[BlockXYZ, int] = {}
    members: list[list[int]] = []  # per block: its parts (in type order)
    for i, (_, p) in enumerate(parts):
        bi = block_index.setdefault(p.block, len(block_index))
        if bi == len(members):
            members.append([])
        members[bi].append(i)
    nb = len(block_index)
    coef_scale = np.ones((max(1, nb), nt, nch), dtype=np.float32)
    cells = np.zeros((nt, *(int(c) for c in cdims[::-1])), dtype=np.uint8)
    for t, p in parts:
        coef_scale[block_index[p.block], t] = p.scale
        cells[t].reshape(-1)[p.cells] = 1
    s0s = np.concatenate([[0], np.cumsum([len(p.dense) for _, p in parts], dtype=np.int64)]).astype(np.int64)
    c0s = np.concatenate([[0], np.cumsum([len(p.lm) for _, p in parts], dtype=np.int64)]).astype(np.int64)
    n_slots, n_coef = int(s0s[-1]), int(c0s[-1])
    if n_coef >= 1 << 32 or (n_slots + 1) * nch + 1 >= 1 << 32:
        raise SceneError(f"{n_coef} coefficients in {n_slots} voxel series exceed the renderer's uint32 "
                         f"offsets; use a smaller roi")
    # Allocated once and written once, each block file's slice by one task: no
    # interleaving of types on the host (evaluate.cl sums them through entry_slot).
    offsets = huge_empty((n_slots + 1) * nch + 1, np.uint32)
    lm = huge_empty(n_coef, np.uint16)
    value = huge_empty(n_coef, vdtype)
    offsets[n_slots * nch :] = n_coef  # the empty slot

    def copy(i: int) -> None:
        p, s0, s1, c0, c1 = parts[i][1], int(s0s[i]), int(s0s[i + 1]), int(c0s[i]), int(c0s[i + 1])
        np.add(p.row_offsets[:-1], np.uint32(c0), out=offsets[s0 * nch : s1 * nch])
        lm[c0:c1] = p.lm
        value[c0:c1] = p.value

    def union(b: int) -> tuple[np.ndarray, np.ndarray]:
        """Block b's entries: the union of its types' voxels, and their slots (n, nt)."""
        own = members[b]
        if len(own) == 1:
            voxel, inverse = parts[own[0]][1].dense, None
        else:
            voxel, inverse = np.unique(np.concatenate([parts[i][1].dense for i in own]), return_inverse=True)
        slots = np.full((len(voxel), nt), n_slots, dtype=np.uint32)
        at = 0
        for i in own:
            t, n = parts[i][0], len(parts[i][1].dense)
            where = slice(None) if inverse is None else inverse[at : at + n]
            slots[where, t] = np.arange(s0s[i], s0s[i + 1], dtype=np.uint32)
            at += n
        return voxel, slots

    tasks = [(copy, i) for i in range(len(parts))] + [(union, b) for b in range(nb)]
    done = list(pmap(lambda task: task[0](task[1]), tasks))
    unions: list[tuple[np.ndarray, np.ndarray]] = done[len(parts) :]
    sizes = np.array([len(v) for v, _ in unions], dtype=np.int64)
    ne = int(sizes.sum())
    entry_voxel = aligned_empty(ne, np.uint32)
    entry_slot = aligned_empty(ne * nt, np.uint32).reshape(ne, nt)
    entry_block = aligned_empty(ne, np.uint32)
    if nb:
        np.concatenate([v for v, _ in unions], out=entry_voxel, casting="unsafe")
        np.concatenate([s for _, s in unions], out=entry_slot)
        entry_block[:] = np.repeat(np.arange(nb, dtype=np.uint32), sizes)
    centres = np.zeros((nb, 3))
    for xyz, bi in block_index.items():
        b_lo, b_hi = grid.block_bounds(xyz)
        centres[bi] = 0.5 * (b_lo + b_hi)
    return RegionData(level, grid, lo, dims, types, nch, int(store.sh_order), entry_voxel, entry_block, entry_slot,
                      centres, offsets, lm, value, cells, cell_size, coef_scale)


def _cell_marks(ijk: Sequence[np.ndarray], dims: np.ndarray, cell_size: int, cdims: np.ndarray) -> np.ndarray:
    """Flat (cx*cy*cz,) uint8 macro-cell marks (x fastest) of the region voxels ``ijk`` (see
    :func:`occupied_cells`)."""
    cx, cy, cz = (int(c) for c in cdims)
    flat = np.zeros(cx * cy * cz, dtype=np.uint8)
    if not len(ijk[0]):
        return flat
    # Per axis the first and last cell of the voxels' aprons, already weighted by the
    # axis' stride in the flat index, so that the 8 corners are sums of three.
    ends = []
    for a, n, stride in zip(ijk, dims, (1, cx, cx * cy), strict=True):
        first = np.maximum(a - 1, 0)
        first //= cell_size
        last = np.minimum(a + 1, int(n) - 1)
        last //= cell_size
        if stride != 1:
            first *= stride
            last *= stride
        ends.append((first, last))
    for ci in ends[0]:
        for cjk in (ends[1][0] + ends[2][0], ends[1][0] + ends[2][1], ends[1][1] + ends[2][0], ends[1][1] + ends[2][1]):
            flat[ci + cjk] = 1
    return flat


def occupied_cells(voxels: np.ndarray, dims: np.ndarray, cell_size: int, cdims: np.ndarray) -> np.ndarray:
    """Macro cells (cz, cy, cx) uint8 whose voxels plus a one-voxel apron hold one of ``voxels``.

    ``voxels``: region linear indices. The same cells as :func:`dilate_cells` of their
    occupancy, from the voxels alone: a voxel's apron (its 3x3x3 neighbours inside the
    region) spans on each axis the cells ``max(i-1, 0) // cs`` to ``min(i+1, n-1) // cs``,
    at most two since ``cell_size >= 2``, so marking the 8 corner combinations marks them all.
    """
    nx, ny, _ = (int(x) for x in dims)
    v = np.asarray(voxels, dtype=np.int64)
    cx, cy, cz = (int(c) for c in cdims)
    return _cell_marks((v % nx, (v // nx) % ny, v // (nx * ny)), dims, cell_size, cdims).reshape(cz, cy, cx)
