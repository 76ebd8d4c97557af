"""The thin renderer (paper Section 6): AVR voxels -> RGBA voxels for a view -> ray-cast image.

Two stages, timed separately:

1. **Evaluation** (``kernels/evaluate.cl``): every stored voxel's truncated SH series of
   area ``A``, colour x area ``CA`` and optical depth ``tau`` (the store contract,
   ``docs/store.md``) is evaluated at the view vector ``V`` (from the voxel towards the
   eye) and its line types are recombined into one opacity-weighted RGBA voxel. The SH
   basis is evaluated once per block at ``V`` of the block centre (the paper's shortcut,
   ``evaluation="block"``) or at every voxel's own ``V`` (``"voxel"``, exact);
   :func:`evaluation_difference` measures what the shortcut costs.
2. **Ray casting** (``kernels/raycast.cl``): front-to-back compositing of trilinear,
   opacity-weighted samples with step-size opacity correction, early termination and
   empty-space skipping.

Frames and units: world frame and world units; the *region* is the voxel box
``[lo, lo + dims)`` of one level's grid that is loaded (the whole grid or a region of
interest); region voxel ``(i, j, k)`` is stored at ``i + nx*(j + ny*k)``. Semantics,
formulas and every departure from the contract: ``docs/render.md``.

:class:`Renderer` is the host wrapper: it reads the store's blocks for a region once,
uploads their coefficients once, and per frame uploads only the per-block basis and the
style table. :func:`evaluate_reference` and :func:`raycast_reference` are the float64
numpy references the kernels are tested against.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
import types
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from . import __version__
from .camera import DEFAULT_VIEW_DIRECTION, Camera, frame_box
from .errors import SceneError, StoreError
from .grid import Grid
from .hostmem import aligned_empty, huge_empty
from .ocl import OpenclProcessing, Runtime
from .scene import MAX_SH_ORDER
from .sh import real_sh
from .store import blocks_in_box

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
BlockXYZ = tuple[int, int, int]
Evaluation = Literal["block", "voxel"]
OpacityPath = Literal["chord", "edge"]

#: Path length, in voxel edges, for which a voxel's opacity is defined. "edge": the
#: contract's h. "chord": the mean chord of a cube, 4V/S = 2h/3 (Cauchy), the path for
#: which Eq. 7's S_c/4 normalisation makes a thin line's integrated image opacity equal
#: its projected area (docs/render.md, "Opacity path").
OPACITY_PATHS: dict[str, float] = {"edge": 1.0, "chord": 2.0 / 3.0}

#: Highest SH order the per-voxel evaluation kernel accepts (its private basis array):
#: the job bound itself, so every store a job can make renders in every mode.
MAX_PER_VOXEL_ORDER = MAX_SH_ORDER

#: Colour quotient floor, relative to S_c/4 = 1.5 h^2 (contract: "1e-12 * 1.5 h^2").
AREA_FLOOR = 1e-12


# ------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class TypeStyle:
    """Render-time look of one line type: radius (opacity) scale, linear RGB tint, visibility."""

    scale: float = 1.0
    tint: Vec3 = (1.0, 1.0, 1.0)
    visible: bool = True

    def __post_init__(self) -> None:
        s = float(self.scale)
        if not (math.isfinite(s) and s >= 0):
            raise SceneError(f"type scale must be finite and >= 0, got {self.scale!r}")
        tint = tuple(float(x) for x in self.tint)
        if len(tint) != 3 or not all(math.isfinite(x) and x >= 0 for x in tint):
            raise SceneError(f"type tint must be three finite numbers >= 0, got {self.tint!r}")
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "tint", tint)
        object.__setattr__(self, "visible", bool(self.visible))

    @property
    def effective_scale(self) -> float:
        return self.scale if self.visible else 0.0


@dataclass(frozen=True)
class OpacityTransfer:
    """Opacity transfer: ``alpha = curve(1 - exp(-scale * tau))``.

    ``scale`` multiplies the optical depth (a global thickness); ``curve`` is a small
    table of ``(alpha_in, alpha_out)`` nodes, piecewise linear, constant beyond its ends
    (``np.interp``), with ``alpha_in`` ascending in [0, 1].
    """

    scale: float = 1.0
    curve: tuple[tuple[float, float], ...] = ((0.0, 0.0), (1.0, 1.0))

    def __post_init__(self) -> None:
        s = float(self.scale)
        if not (math.isfinite(s) and s >= 0):
            raise SceneError(f"opacity scale must be finite and >= 0, got {self.scale!r}")
        try:
            nodes = tuple((float(x), float(y)) for x, y in self.curve)
        except (TypeError, ValueError) as exc:
            raise SceneError(f"opacity curve must be (alpha_in, alpha_out) pairs, got {self.curve!r}") from exc
        if not nodes:
            raise SceneError("opacity curve needs at least one node")
        xs = [x for x, _ in nodes]
        if any(b < a for a, b in zip(xs, xs[1:], strict=False)) or min(xs) < 0 or max(xs) > 1:
            raise SceneError(f"opacity curve inputs must ascend within [0, 1], got {xs}")
        if not all(0.0 <= y <= 1.0 for _, y in nodes):
            raise SceneError(f"opacity curve outputs must lie in [0, 1], got {[y for _, y in nodes]}")
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "curve", nodes)

    def apply(self, alpha: np.ndarray) -> np.ndarray:
        xs, ys = np.array(self.curve).T
        return np.interp(np.asarray(alpha, dtype=np.float64), xs, ys)

    @property
    def max_slope(self) -> float:
        """Largest |d curve / d alpha| (the curve's Lipschitz constant)."""
        xs, ys = np.array(self.curve).T
        dx = np.diff(xs)
        dy = np.abs(np.diff(ys))
        slopes = np.divide(dy, dx, out=np.where(dy > 0, np.inf, 0.0), where=dx > 0)
        return float(slopes.max()) if len(slopes) else 0.0


@dataclass(frozen=True)
class RenderSettings:
    """Everything besides the camera that decides an image (all of it goes into its metadata).

    ``styles``: per line type name (types not named get :class:`TypeStyle` defaults).
    ``evaluation``: SH basis per "block" (paper) or per "voxel" (exact).
    ``background``: straight RGBA (linear), composited behind the volume.
    ``step``: sample spacing in voxel edges. ``alpha_stop``: early ray termination.
    ``opacity_path``: "chord" (default) or "edge", see :data:`OPACITY_PATHS`.
    ``roi``: world box ``(lo, hi)`` to render, None for the whole grid. ``level``: store
    level, None to choose the finest whose region has at most ``max_voxels`` voxels.
    ``volume_dtype``: precision of the evaluated RGBA volume on the device (float16 by
    default: the ray caster is bound by memory traffic; accumulation is float32).
    ``cell_size``: macro-cell edge (voxels) for empty-space skipping.
    """

    styles: tuple[tuple[str, TypeStyle], ...] = ()
    transfer: OpacityTransfer = field(default_factory=OpacityTransfer)
    evaluation: Evaluation = "block"
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    step: float = 0.5
    alpha_stop: float = 0.995
    opacity_path: OpacityPath = "chord"
    roi: tuple[Vec3, Vec3] | None = None
    level: int | None = None
    max_voxels: int = 1 << 25
    volume_dtype: Literal["float32", "float16"] = "float16"
    cell_size: int = 8

    def __post_init__(self) -> None:
        styles = self.styles.items() if isinstance(self.styles, Mapping) else self.styles
        st = tuple((str(k), v if isinstance(v, TypeStyle) else TypeStyle(**dict(v))) for k, v in styles)
        if len({k for k, _ in st}) != len(st):
            raise SceneError(f"a line type is styled twice: {[k for k, _ in st]}")
        object.__setattr__(self, "styles", st)
        if not isinstance(self.transfer, OpacityTransfer):
            object.__setattr__(self, "transfer", OpacityTransfer(**dict(self.transfer)))
        if self.evaluation not in ("block", "voxel"):
            raise SceneError(f"evaluation must be 'block' or 'voxel', got {self.evaluation!r}")
        bg = tuple(float(x) for x in self.background)
        if len(bg) == 3:
            bg = (*bg, 1.0)
        if len(bg) != 4 or not all(math.isfinite(x) and x >= 0 for x in bg) or bg[3] > 1:
            raise SceneError(f"background must be RGB or RGBA, non-negative, alpha <= 1, got {self.background!r}")
        object.__setattr__(self, "background", bg)
        if not (math.isfinite(float(self.step)) and 0.01 <= float(self.step) <= 4.0):
            raise SceneError(f"step must be in [0.01, 4] voxel edges, got {self.step!r}")
        object.__setattr__(self, "step", float(self.step))
        if not (0.0 < float(self.alpha_stop) <= 1.0):
            raise SceneError(f"alpha_stop must be in (0, 1], got {self.alpha_stop!r}")
        object.__setattr__(self, "alpha_stop", float(self.alpha_stop))
        if self.opacity_path not in OPACITY_PATHS:
            raise SceneError(f"opacity_path must be one of {sorted(OPACITY_PATHS)}, got {self.opacity_path!r}")
        if self.roi is not None:
            lo, hi = (tuple(float(x) for x in b) for b in self.roi)
            if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise SceneError(f"roi must be (lo, hi) with lo < hi on every axis, got {self.roi!r}")
            object.__setattr__(self, "roi", (lo, hi))
        if self.volume_dtype not in ("float32", "float16"):
            raise SceneError(f"volume_dtype must be float32 or float16, got {self.volume_dtype!r}")
        if int(self.cell_size) < 2:
            raise SceneError(f"cell_size must be >= 2, got {self.cell_size!r}")
        object.__setattr__(self, "cell_size", int(self.cell_size))
        object.__setattr__(self, "max_voxels", int(self.max_voxels))

    def style(self, name: str) -> TypeStyle:
        return dict(self.styles).get(name, TypeStyle())

    def with_(self, **changes: Any) -> RenderSettings:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["styles"] = {k: asdict(v) for k, v in self.styles}
        return json.loads(json.dumps(d))  # tuples to lists

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RenderSettings:
        d = dict(d)
        if "styles" in d:
            d["styles"] = tuple((k, TypeStyle(**v)) for k, v in dict(d["styles"]).items())
        if "transfer" in d:
            t = dict(d["transfer"])
            d["transfer"] = OpacityTransfer(t.get("scale", 1.0), tuple(tuple(n) for n in t.get("curve", ((0, 0), (1, 1)))))
        if d.get("roi") is not None:
            d["roi"] = tuple(tuple(b) for b in d["roi"])
        try:
            return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})
        except TypeError as exc:
            raise SceneError(f"not render settings: {exc}") from exc


# ------------------------------------------------------------------------ region and level


def _grid_of(store: Any, level: int) -> Grid:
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
    by_h = sorted(range(n), key=lambda lv: _grid_of(store, lv).h)
    for lv in by_h:
        lo, hi = region_voxels(_grid_of(store, lv), roi)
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

    grid = _grid_of(store, level)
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


# ---------------------------------------------------------------------- numpy references


def _style_arrays(region: RegionData, settings: RenderSettings) -> tuple[np.ndarray, np.ndarray]:
    unknown = sorted(set(dict(settings.styles)) - set(region.types))
    if unknown:
        raise SceneError(f"styles name line types {unknown} that the store lacks; it has {list(region.types)}")
    styles = [settings.style(t) for t in region.types]
    return (np.array([s.effective_scale for s in styles], dtype=np.float64),
            np.array([s.tint for s in styles], dtype=np.float64).reshape(-1, 3))


def block_view_vectors(region: RegionData, camera: Camera) -> np.ndarray:
    """V (nb, 3) at every loaded block's centre (world frame, towards the eye)."""
    return camera.view_vectors(region.block_centres) if len(region.block_centres) else np.zeros((0, 3))


def channel_sums(region: RegionData, camera: Camera, evaluation: Evaluation) -> np.ndarray:
    """Every (entry, type, channel) series at the view, float64 (n_entries, ntypes, nch) (numpy reference)."""
    ne, nt, nch = region.n_entries, len(region.types), region.nch
    nrows = (region.n_slots + 1) * nch
    if ne == 0:
        return np.zeros((0, nt, nch))
    counts = np.diff(region.offsets.astype(np.int64))
    row = np.repeat(np.arange(nrows), counts)
    entry = region.slot_owners()[0][row // nch]  # >= 0: the empty slot holds no coefficient
    lm = region.lm.astype(np.int64)
    if evaluation == "voxel" and not camera.orthographic:
        Y = real_sh(camera.view_vectors(region.voxel_centres()), region.order)  # (ne, nc)
        y = Y[entry, lm]
    else:
        Y = real_sh(block_view_vectors(region, camera), region.order)  # (nb, nc)
        y = Y[region.entry_block.astype(np.int64)[entry], lm]
    sums = np.bincount(row, weights=region.values_float32().astype(np.float64) * y, minlength=nrows)
    return region.row_sums_to_entries(sums)


def combine(sums: np.ndarray, region: RegionData, settings: RenderSettings) -> np.ndarray:
    """Recombine line types into premultiplied RGBA (n_entries, 4), float64 (contract formulas)."""
    scale, tint = _style_arrays(region, settings)
    area = sums[:, :, 0] @ scale
    if region.nch == 5:
        ca = np.einsum("t,tc,etc->ec", scale, tint, sums[:, :, 1:4])
    else:
        ca = np.einsum("t,tc,et->ec", scale, tint, sums[:, :, 1])
    tau = sums[:, :, -1] @ scale
    floor = AREA_FLOOR * 1.5 * region.h**2
    ok = area > floor
    colour = np.zeros_like(ca)
    colour[ok] = np.maximum(ca[ok] / area[ok, None], 0.0)
    alpha = -np.expm1(-settings.transfer.scale * np.maximum(tau, 0.0))
    alpha = np.clip(settings.transfer.apply(alpha), 0.0, 1.0)
    return np.concatenate([colour * alpha[:, None], alpha[:, None]], axis=1)


def step_ratio(settings: RenderSettings) -> float:
    """Ray step over the path for which voxel opacity is defined (both in voxel edges)."""
    return settings.step / OPACITY_PATHS[settings.opacity_path]


def correct_for_step(rgba: np.ndarray, ratio: float) -> np.ndarray:
    """Premultiplied RGBA (..., 4) with alpha -> 1 - (1 - alpha)^ratio, colour scaled alike."""
    a = np.asarray(rgba, dtype=np.float64)
    alpha = a[..., 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = np.where(alpha < 1.0, -np.expm1(ratio * np.log1p(-np.minimum(alpha, 1.0))), 1.0)
        k = np.where(alpha > 0, corr / alpha, 0.0)
    return a * k[..., None]


def evaluate_reference(region: RegionData, camera: Camera, settings: RenderSettings) -> np.ndarray:
    """Dense region volume (nz, ny, nx, 4) float64 as the evaluation kernel leaves it:
    premultiplied RGBA with opacity corrected for one ray step (:func:`step_ratio`)."""
    nx, ny, nz = (int(x) for x in region.dims)
    out = np.zeros((nx * ny * nz, 4))
    rgba = combine(channel_sums(region, camera, settings.evaluation), region, settings)
    out[region.entry_voxel.astype(np.int64)] = correct_for_step(rgba, step_ratio(settings))
    return out.reshape(nz, ny, nx, 4)


def premultiplied_background(settings: RenderSettings) -> np.ndarray:
    bg = np.asarray(settings.background, dtype=np.float64)
    return np.concatenate([bg[:3] * bg[3], bg[3:]])


def raycast_reference(volume: np.ndarray, origin: np.ndarray, h: float, camera: Camera,
                      settings: RenderSettings) -> np.ndarray:
    """Image (H, W, 4) float64 ray-cast from a region volume (nz, ny, nx, 4): the kernel's reference.

    ``volume``: premultiplied RGBA already corrected for the step, as
    :func:`evaluate_reference` and :meth:`Renderer.volume` give it. No empty-space
    skipping (the kernel's skipping must not change anything).
    """
    vol = np.asarray(volume, dtype=np.float64)
    nz, ny, nx = vol.shape[:3]
    n = np.array([nx, ny, nz], dtype=np.float64)
    padded = np.pad(vol, ((1, 2), (1, 2), (1, 2), (0, 0)))
    o, d = camera.rays()
    o = ((o - np.asarray(origin)) / h).reshape(-1, 3)
    d = d.reshape(-1, 3)
    dsafe = np.where(np.abs(d) > 1e-30, d, 1e-30)
    inv = 1.0 / dsafe
    ta, tb = (-0.5 - o) * inv, (n + 0.5 - o) * inv
    t_near = np.maximum(np.minimum(ta, tb).max(axis=1), 0.0)
    t_far = np.maximum(ta, tb).min(axis=1)
    step = settings.step
    acc = np.zeros((len(o), 4))
    live = t_far > t_near
    k = 0
    while live.any():
        t = t_near + (k + 0.5) * step
        live &= t <= t_far
        idx = np.flatnonzero(live)
        if not len(idx):
            break
        p = o[idx] + t[idx, None] * d[idx]
        q = p - 0.5 + 1.0  # +1: the padding
        i0 = np.floor(q).astype(np.int64)
        f = q - i0
        i0 = np.clip(i0, 0, np.array([nx, ny, nz]) + 1)
        s = np.zeros((len(idx), 4))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                         * (f[:, 2] if dz else 1 - f[:, 2]))
                    s += w[:, None] * padded[i0[:, 2] + dz, i0[:, 1] + dy, i0[:, 0] + dx]
        acc[idx] += (1.0 - acc[idx, 3:4]) * s
        live[idx[acc[idx, 3] > settings.alpha_stop]] = False
        k += 1
    bg = premultiplied_background(settings)
    img = acc + (1.0 - acc[:, 3:4]) * bg
    return img.reshape(camera.height, camera.width, 4)


# ------------------------------------------------------------------------------ result


@dataclass(eq=False)
class RenderResult:
    """An image (H, W, 4) float32, linear premultiplied RGBA, row 0 at the top, and how it was made.

    ``timings`` (milliseconds): ``load_ms`` (reading and uploading the region; 0 when
    reused), ``evaluate_ms`` (basis, uploads and evaluation kernel, wall), ``raycast_ms``
    (ray casting and image download, wall), and the kernels' own device times
    ``evaluate_kernel_ms``, ``raycast_kernel_ms``.
    """

    image: np.ndarray
    camera: Camera
    settings: RenderSettings
    level: int
    region_lo: tuple[int, int, int]
    region_dims: tuple[int, int, int]
    timings: dict[str, float]
    store_path: str | None = None
    device: str = ""

    def metadata(self) -> dict[str, Any]:
        """JSON-ready description that reproduces this image (``avrcl render --like``)."""
        return {
            "avrcl_version": __version__,
            "store": self.store_path,
            "camera": self.camera.to_dict(),
            "settings": self.settings.to_dict(),
            "level": self.level,
            "region_voxels": {"lo": list(self.region_lo), "dims": list(self.region_dims)},
            "timings_ms": {k: (round(v, 3) if math.isfinite(v) else None) for k, v in self.timings.items()},
            "device": self.device,
        }


# --------------------------------------------------------------------------- host wrapper


#: Edge of the bricks the device volume is stored in (evaluate.cl, raycast.cl).
BRICK = 4


def _bricks(dims: np.ndarray) -> np.ndarray:
    """Bricks per axis (x, y, z) of a region padded by one voxel on every side."""
    return -(-(np.asarray(dims, dtype=np.int64) + 2) // BRICK)


def _f4(v: Sequence[float] | np.ndarray, w: float = 0.0) -> np.ndarray:
    import pyopencl.cltypes as cltypes

    a = [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]
    return cltypes.make_float4(a[0], a[1], a[2], a[3] if len(a) > 3 else w)


def _i4(v: Sequence[int]) -> np.ndarray:
    import pyopencl.cltypes as cltypes

    return cltypes.make_int4(int(v[0]), int(v[1]), int(v[2]), 0)


def _event_ms(ev: Any) -> float:
    try:
        return (ev.profile.end - ev.profile.start) * 1e-6
    except Exception:  # profiling info unavailable (no PROFILING queue)
        return float("nan")


class Renderer(OpenclProcessing):
    """Host wrapper of both stages for one store: load a region once, render many frames.

    ``store``: an opened store (:func:`avrcl.store.open_store`). ``rt``: the OpenCL
    runtime, resolved by the caller's entry point. The loaded region, its device
    buffers and the RGBA volume are kept until a frame asks for another level or region.
    ``value_dtype``: coefficient values on the device, see :func:`load_region` ("auto":
    as stored). The kernel reads float16 values with ``vload_half``, or on a CPU device
    (where that is a library call per value) converts their bits with integer operations
    (``evaluate.cl``); either gives the exact value, so both equal widening on the host,
    which costs a first image more (54M coefficients: ~0.15 s of copying and 108 MB on
    the 2-core VM) than the conversion costs a frame (~12% of the evaluation).
    """

    def __init__(self, store: Any, rt: Runtime, *, verify: bool = True,
                 work_group: int | None = None,
                 value_dtype: Literal["auto", "stored", "float32"] = "auto") -> None:
        super().__init__(rt)
        self.store = store
        self.verify = verify
        self.work_group = work_group
        self.value_dtype = value_dtype
        self.region: RegionData | None = None
        self._dev: dict[str, Any] = {}
        self._volume_dtype: str | None = None
        self._sh_tables: dict[int, Any] = {}

    @property
    def _is_cpu(self) -> bool:
        return bool(getattr(getattr(self.rt, "info", None), "is_cpu", False))

    # -- programs -------------------------------------------------------------------

    def _kernel(self, name: str, defines: dict[str, int]) -> Any:
        src = "evaluate.cl" if name == "avr_evaluate" else "raycast.cl"
        return self.get_kernel(name, defines, files=(src,))

    def _sh_constants(self, order: int) -> Any:
        """Device copy of the SH recurrence constants evaluate.cl's real_sh reads (once per order)."""
        from .sh import legendre_constants

        if order not in self._sh_tables:
            ra, rb, qmm = legendre_constants(order)
            self._sh_tables[order] = self._buffer(np.concatenate([ra.ravel(), rb.ravel(), qmm]).astype(np.float32))
        return self._sh_tables[order]

    def _buffer(self, arr: np.ndarray, in_place: bool = False) -> Any:
        """A read-only device copy of ``arr``.

        ``in_place``: on a CPU device, let the buffer use ``arr``'s memory (no copy; the
        caller keeps ``arr`` unchanged and alive, as :class:`RegionData` does).
        """
        import pyopencl as cl

        mf = cl.mem_flags
        a = np.ascontiguousarray(arr)
        if a.nbytes == 0:  # OpenCL has no empty buffers
            a = np.zeros(1, dtype=a.dtype)
        if in_place and self._is_cpu:
            # pyopencl keeps a reference to hostbuf for the buffer's lifetime
            return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=a)
        return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)

    # -- region ---------------------------------------------------------------------

    def level_and_region(self, settings: RenderSettings) -> tuple[int, np.ndarray, np.ndarray]:
        level = settings.level if settings.level is not None else choose_level(
            self.store, settings.roi, settings.max_voxels)
        if not 0 <= level < int(self.store.levels):
            raise SceneError(f"level {level} not in the store's 0..{int(self.store.levels) - 1}")
        lo, hi = region_voxels(_grid_of(self.store, level), settings.roi)
        return level, lo, hi

    def prepare(self, settings: RenderSettings) -> float:
        """Load and upload the region ``settings`` asks for, unless loaded; returns ms spent."""
        import pyopencl as cl

        level, lo, hi = self.level_and_region(settings)
        key = (level, tuple(lo.tolist()), tuple((hi - lo).tolist()), settings.cell_size)
        if self.region is not None and self.region.key() == key and self._volume_dtype == settings.volume_dtype:
            return 0.0
        t0 = time.perf_counter()
        if self.region is None or self.region.key() != key:
            self.region = None
            self._dev = {}
            vdt = self.value_dtype
            if vdt == "auto":
                vdt = "stored"
            region = load_region(self.store, level, lo, hi, settings.cell_size, self.verify, value_dtype=vdt)
            self._dev = {
                "entry_voxel": self._buffer(region.entry_voxel, in_place=True),
                "entry_block": self._buffer(region.entry_block, in_place=True),
                "entry_slot": self._buffer(region.entry_slot, in_place=True),
                "offsets": self._buffer(region.offsets, in_place=True),
                "lm": self._buffer(region.lm, in_place=True),
                "value": self._buffer(region.value, in_place=True),
                "coef_scale": self._buffer(region.coef_scale),
            }
            self.region = region
        region = self.region
        nvox = int(np.prod(_bricks(region.dims))) * BRICK**3  # padded, bricked (evaluate.cl)
        itemsize = 2 if settings.volume_dtype == "float16" else 4
        vol = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, size=max(1, nvox * 4 * itemsize))
        # Zero once: every frame rewrites exactly the entries, all other voxels stay empty.
        cl.enqueue_fill_buffer(self.rt.queue, vol, np.uint8(0), 0, max(1, nvox * 4 * itemsize)).wait()
        self._dev["volume"] = vol
        self._volume_dtype = settings.volume_dtype
        return (time.perf_counter() - t0) * 1e3

    def default_camera(self, settings: RenderSettings, width: int = 512, height: int = 512,
                       projection: str = "perspective", direction: Sequence[float] = DEFAULT_VIEW_DIRECTION,
                       fov_deg: float = 30.0) -> Camera:
        """A camera framing the region ``settings`` selects (its grid bounding box)."""
        level, lo, hi = self.level_and_region(settings)
        g = _grid_of(self.store, level)
        return frame_box(g.lo + lo * g.h, g.lo + hi * g.h, width=width, height=height,
                         projection=projection, direction=direction, fov_deg=fov_deg)  # type: ignore[arg-type]

    # -- stages ---------------------------------------------------------------------

    def evaluate(self, camera: Camera, settings: RenderSettings) -> tuple[float, float]:
        """Stage 1 into the device volume; returns (wall ms, kernel ms)."""

        region = self.region
        assert region is not None, "prepare() first"
        t0 = time.perf_counter()
        if region.n_entries == 0:
            return (time.perf_counter() - t0) * 1e3, 0.0
        scale, tint = _style_arrays(region, settings)
        per_voxel = settings.evaluation == "voxel" and not camera.orthographic
        if camera.orthographic:
            basis = real_sh(camera.view_vectors(np.zeros((1, 3))), region.order)
        elif per_voxel:
            basis = np.zeros((1, (region.order + 1) ** 2))
        else:
            basis = real_sh(block_view_vectors(region, camera), region.order)
        tints = np.zeros((len(region.types), 4), np.float32)
        tints[:, :3] = tint
        curve = np.array(settings.transfer.curve, dtype=np.float32)
        if per_voxel and region.order > MAX_PER_VOXEL_ORDER:
            raise SceneError(f"per-voxel evaluation supports SH order <= {MAX_PER_VOXEL_ORDER} (a private "
                             f"array of (L+1)^2 floats per work-item); the store has order {region.order}")
        defines = {"AVR_SH_ORDER": region.order, "AVR_NTYPES": len(region.types), "AVR_NCH": region.nch,
                   "AVR_PER_VOXEL": int(per_voxel), "AVR_VOLUME_HALF": int(settings.volume_dtype == "float16"),
                   "AVR_VALUE_HALF": 0 if region.value.dtype != np.float16 else 2 if self._is_cpu else 1}
        k = self._kernel("avr_evaluate", defines)
        d = self._dev
        n = region.n_entries
        wg = min(self.work_group_size(k, self.work_group), 256)
        gsize = -(-n // wg) * wg
        ev = k(self.rt.queue, (gsize,), (wg,),
               d["entry_voxel"], d["entry_block"], d["entry_slot"], d["offsets"], d["lm"], d["value"], d["coef_scale"],
               self._buffer(basis.astype(np.float32)), np.int32(not camera.orthographic),
               self._sh_constants(region.order),
               _f4(camera.eye), _f4(region.origin), np.float32(region.h),
               np.uint32(region.dims[0]), np.uint32(region.dims[1]),
               self._buffer(scale.astype(np.float32)), self._buffer(tints),
               np.float32(settings.transfer.scale), self._buffer(curve), np.int32(len(curve)),
               np.float32(AREA_FLOOR * 1.5 * region.h**2), np.float32(step_ratio(settings)), np.uint32(n),
               d["volume"])
        self.profile(ev).wait()
        return (time.perf_counter() - t0) * 1e3, _event_ms(ev)

    def raycast(self, camera: Camera, settings: RenderSettings) -> tuple[np.ndarray, float, float]:
        """Stage 2: the image (H, W, 4) float32 from the device volume; (image, wall ms, kernel ms)."""
        import pyopencl as cl

        region = self.region
        assert region is not None, "prepare() first"
        t0 = time.perf_counter()
        scale, _ = _style_arrays(region, settings)
        visible = scale > 0
        cells = region.cells[visible].any(axis=0) if visible.any() else np.zeros(region.cells.shape[1:], bool)
        cells = np.ascontiguousarray(cells.astype(np.uint8))
        right, up, fwd = camera.frame()
        pitch = camera.pixel_pitch
        W, H = camera.width, camera.height
        img_buf = cl.Buffer(self.rt.context, cl.mem_flags.WRITE_ONLY, size=W * H * 16)
        k = self._kernel("avr_raycast", {"AVR_VOLUME_HALF": int(settings.volume_dtype == "float16")})
        local = (8, 8) if self.work_group_size(k) >= 64 else None
        gsize = (-(-W // 8) * 8, -(-H // 8) * 8) if local else (W, H)
        cz, cy, cx = cells.shape
        ev = k(self.rt.queue, gsize, local,
               self._dev["volume"], _i4(region.dims), _f4(region.origin), np.float32(region.h),
               self._buffer(cells), _i4((cx, cy, cz)), np.int32(region.cell_size),
               _f4(camera.eye), _f4(right * pitch), _f4(up * pitch), _f4(fwd), np.int32(camera.orthographic),
               np.int32(W), np.int32(H), np.float32(settings.step), np.float32(settings.alpha_stop),
               _f4(premultiplied_background(settings)), img_buf)
        self.profile(ev)
        img = np.empty((H, W, 4), dtype=np.float32)
        cl.enqueue_copy(self.rt.queue, img, img_buf, wait_for=[ev])
        return img, (time.perf_counter() - t0) * 1e3, _event_ms(ev)

    def volume(self) -> np.ndarray:
        """The device RGBA volume as float32 (nz, ny, nx, 4), without its padding.

        Premultiplied, opacity corrected for the step of the last :meth:`evaluate`.
        """
        import pyopencl as cl

        region = self.region
        assert region is not None, "prepare() first"
        nx, ny, nz = (int(x) for x in region.dims)
        dt = np.float16 if self._volume_dtype == "float16" else np.float32
        bx, by, bz = (int(b) for b in _bricks(region.dims))
        B = BRICK
        raw = np.empty((bz, by, bx, B, B, B, 4), dtype=dt)
        cl.enqueue_copy(self.rt.queue, raw, self._dev["volume"])
        full = raw.transpose(0, 3, 1, 4, 2, 5, 6).reshape(bz * B, by * B, bx * B, 4)
        return full[1 : nz + 1, 1 : ny + 1, 1 : nx + 1].astype(np.float32)

    def render(self, camera: Camera | None = None, settings: RenderSettings | None = None) -> RenderResult:
        """Both stages for one frame; ``camera`` None frames the region from the default direction."""
        settings = settings or RenderSettings()
        load_ms = self.prepare(settings)
        camera = camera or self.default_camera(settings)
        ev_ms, ev_k = self.evaluate(camera, settings)
        img, rc_ms, rc_k = self.raycast(camera, settings)
        region = self.region
        assert region is not None
        path = getattr(self.store, "path", None)
        return RenderResult(
            image=img, camera=camera, settings=settings, level=region.level,
            region_lo=tuple(int(x) for x in region.lo), region_dims=tuple(int(x) for x in region.dims),
            timings={"load_ms": load_ms, "evaluate_ms": ev_ms, "raycast_ms": rc_ms,
                     "evaluate_kernel_ms": ev_k, "raycast_kernel_ms": rc_k},
            store_path=str(path) if path is not None else None, device=self.rt.info.describe())


def render(store: Any, camera: Camera | None = None, settings: RenderSettings | None = None,
           rt: Runtime | None = None) -> RenderResult:
    """One frame of ``store`` (an opened store or a path) on ``rt``; an entry point, so
    None resolves the default device (:func:`avrcl.ocl.get_runtime`)."""
    from .ocl import get_runtime

    if isinstance(store, str | Path):
        from .store import open_store

        store = open_store(store)
    return Renderer(store, rt if rt is not None else get_runtime()).render(camera, settings)


# ------------------------------------------------------------- per-block vs per-voxel


@dataclass(frozen=True)
class EvaluationDifference:
    """How far the per-block basis shortcut is from exact per-voxel evaluation, for one view.

    ``max_abs_rgba`` / ``rms_rgba``: over the region's non-empty voxels and the four
    premultiplied RGBA components. ``max_abs_alpha``: opacity alone. ``max_angle_deg``:
    largest angle between a voxel's own V and its block's. ``alpha_bound``: the largest
    per-voxel a-priori bound on the opacity difference (:func:`alpha_difference_bound`,
    from the series' gradient); ``within_bound``: every voxel's difference is within its own
    bound (plus float32 rounding).
    """

    max_abs_rgba: float
    rms_rgba: float
    max_abs_alpha: float
    max_angle_deg: float
    alpha_bound: float
    within_bound: bool
    n_voxels: int


def alpha_difference_bound(region: RegionData, camera: Camera, settings: RenderSettings) -> np.ndarray:
    """Per-entry bound (n_entries,) on |alpha_block - alpha_voxel|.

    For a series f = sum_l f_l, the degree-l part has tangential gradient at most
    ``||c_l||_2 sqrt(l (l+1) (2l+1) / (4 pi))`` everywhere (Cauchy-Schwarz and the
    identity sum_m |grad Y_lm|^2 = l (l+1) (2l+1) / (4 pi), the Laplacian of the addition
    theorem), so f changes by at most ``theta`` times the sum of these between directions
    ``theta`` apart. alpha = curve(1 - exp(-s tau)) is Lipschitz in tau with constant
    ``max_slope * s``; types add with their scales.
    """
    ne, nch = region.n_entries, region.nch
    if ne == 0:
        return np.zeros(0)
    scale, _ = _style_arrays(region, settings)
    L = region.order
    nrows = (region.n_slots + 1) * nch
    counts = np.diff(region.offsets.astype(np.int64))
    row = np.repeat(np.arange(nrows), counts)
    lm = region.lm.astype(np.int64)
    l_of = np.floor(np.sqrt(lm + 0.5)).astype(np.int64)
    energy = region.row_sums_to_entries(np.bincount(
        row * (L + 1) + l_of, weights=region.values_float32().astype(np.float64) ** 2,
        minlength=nrows * (L + 1)).reshape(nrows, L + 1))  # (ne, nt, nch, L + 1)
    ll = np.arange(L + 1, dtype=np.float64)
    grad_l = np.sqrt(ll * (ll + 1) * (2 * ll + 1) / (4 * np.pi))
    lipschitz_tau = (np.sqrt(energy[:, :, -1, :]) @ grad_l) @ scale  # (ne,) per radian
    v_vox = camera.view_vectors(region.voxel_centres())
    v_blk = block_view_vectors(region, camera)[region.entry_block.astype(np.int64)]
    theta = np.arccos(np.clip(np.sum(v_vox * v_blk, axis=1), -1.0, 1.0))
    return settings.transfer.max_slope * settings.transfer.scale * theta * lipschitz_tau


def evaluation_difference(renderer: Renderer, camera: Camera, settings: RenderSettings | None = None) -> EvaluationDifference:
    """Evaluate the view per block and per voxel on the device and compare (see the class)."""
    settings = settings or RenderSettings()
    # A step equal to the opacity path leaves each voxel's own opacity in the volume; float32
    # so that half-precision rounding does not hide (or fake) small differences.
    settings = settings.with_(step=OPACITY_PATHS[settings.opacity_path], volume_dtype="float32")
    renderer.prepare(settings)
    region = renderer.region
    assert region is not None
    renderer.evaluate(camera, settings.with_(evaluation="block"))
    blk = renderer.volume().reshape(-1, 4)
    renderer.evaluate(camera, settings.with_(evaluation="voxel"))
    vox = renderer.volume().reshape(-1, 4)
    idx = region.entry_voxel.astype(np.int64)
    diff = np.abs(blk[idx].astype(np.float64) - vox[idx])
    bound = alpha_difference_bound(region, camera, settings)
    v_vox = camera.view_vectors(region.voxel_centres()) if len(idx) else np.zeros((0, 3))
    v_blk = block_view_vectors(region, camera)[region.entry_block.astype(np.int64)] if len(idx) else v_vox
    angle = np.degrees(np.arccos(np.clip(np.sum(v_vox * v_blk, axis=1), -1, 1))) if len(idx) else np.zeros(0)
    # float32 evaluation of both sides: a few ulp of 1 on top of the analytic bound.
    slop = 1e-5
    return EvaluationDifference(
        max_abs_rgba=float(diff.max()) if len(idx) else 0.0,
        rms_rgba=float(np.sqrt(np.mean(diff**2))) if len(idx) else 0.0,
        max_abs_alpha=float(diff[:, 3].max()) if len(idx) else 0.0,
        max_angle_deg=float(angle.max()) if len(idx) else 0.0,
        alpha_bound=float(bound.max()) if len(idx) else 0.0,
        within_bound=bool(np.all(diff[:, 3] <= bound + slop)),
        n_voxels=len(idx),
    )


class _CallableModule(types.ModuleType):
    """This module, callable: ``avrcl.render(store, size=...)`` is :func:`avrcl.api.render`.

    The public function and this module share the name ``avrcl.render``; importing the
    module rebinds the package's attribute to it, so the module itself answers the call
    (the data model's "Customizing module attribute access": a ModuleType subclass).
    """

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from .api import render as api_render  # the API is above this floor: imported when called

        return api_render(*args, **kwargs)

    @property
    def __signature__(self) -> Any:  # what help() and notebooks show for the call
        import inspect

        from .api import render as api_render

        return inspect.signature(api_render)


sys.modules[__name__].__class__ = _CallableModule
