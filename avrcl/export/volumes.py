"""A store's level as dense voxel volumes: density, opacity and colour at a view, and the area SH.

What :func:`export_volumes` computes, per voxel of one level's grid (or of the cover of a world
region of interest), with the renderer's own float64 evaluation (:mod:`avrcl.render.evaluate`,
the numpy reference of ``kernels/evaluate.cl``):

* ``density``: the projected line area in the voxel seen from the view, ``A(V)`` summed over
  the chosen line types (with their render styles' scales), divided by ``h^2``: the share of a
  voxel face the lines would cover (dimensionless; may exceed 1 in dense voxels);
* ``opacity``: the voxel's opacity for the renderer's opacity path (``1 - exp(-tau(V))``
  through the opacity transfer, before the per-step correction; ``docs/render.md``);
* ``color``: straight (not premultiplied) linear RGB, colour x area over area (Eq. 6);
  black where the voxel is empty;
* ``sh``: the area channel's coefficients summed over the chosen types (no style scale), even
  orders only, in MRtrix3's layout (:mod:`.mrtrix_sh`); ``sh_kind="tod"`` deconvolves the
  area kernel so that the peaks lie along the lines, as ``tckmap -tod``'s do.

The view: ``view_dir`` (world, from the data towards the eye; one V for every voxel, as an
orthographic camera) or ``eye`` (world point; V from each voxel centre towards it, as the
renderer's per-voxel evaluation of a perspective camera). Arrays are float32, indexed
``[i, j, k]`` (x, y, z) of the region, as nibabel and MRtrix take them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..core.camera import DEFAULT_VIEW_DIRECTION, Camera
from ..core.errors import SceneError, StoreError
from ..core.grid import Grid
from ..render.evaluate import channel_sums, style_arrays
from ..render.settings import AREA_FLOOR, RenderSettings
from ..render.volume import RegionData, grid_of, load_region, region_voxels
from .mrtrix_sh import area_to_tod, mrtrix_lmax, odd_share, to_mrtrix

log = logging.getLogger(__name__)

#: What can be exported, in the order files and arrays are written.
QUANTITIES = ("density", "opacity", "color", "sh")
#: The SH variants: the stored area channel, or its deconvolution to line orientations.
SH_KINDS = ("area", "tod")

ShKind = Literal["area", "tod"]


@dataclass(eq=False)
class Volumes:
    """Dense per-voxel arrays of one level's region.

    ``grid``: the level's grid (world frame); ``lo``, ``dims``: the region's voxel box
    ``[lo, lo + dims)`` in it; ``arrays``: quantity -> float32 ``(nx, ny, nz)`` or
    ``(nx, ny, nz, k)``; ``info``: what was exported and how (view, types, SH layout and
    what was dropped), the text the files carry.
    """

    grid: Grid
    level: int
    lo: np.ndarray
    dims: np.ndarray
    arrays: dict[str, np.ndarray]
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def h(self) -> float:
        return self.grid.h

    @property
    def origin(self) -> np.ndarray:
        """World position of the region's low corner (voxel (0,0,0)'s low corner)."""
        return self.grid.lo + self.lo * self.grid.h

    def affine(self) -> np.ndarray:
        """4x4 voxel index -> world: index (i, j, k) goes to voxel (i, j, k)'s centre,
        ``origin + (ijk + 1/2) h`` (NIfTI's and MRtrix's convention: indices name voxel centres)."""
        a = np.diag([self.h, self.h, self.h, 1.0])
        a[:3, 3] = self.origin + 0.5 * self.h
        return a


def _view_camera(region: RegionData, view_dir: Sequence[float] | None,
                 eye: Sequence[float] | None) -> tuple[Camera, str, dict[str, Any]]:
    """The camera whose view vectors the evaluation uses, the evaluation mode, and its record."""
    lo, hi = region.bounds
    centre = 0.5 * (lo + hi)
    if eye is not None:
        if view_dir is not None:
            raise SceneError("give a view direction or an eye, not both")
        e = np.asarray(eye, dtype=np.float64)
        if e.shape != (3,) or not np.all(np.isfinite(e)):
            raise SceneError(f"eye must be three finite numbers, got {eye!r}")
        up = (0.0, 0.0, 1.0) if np.linalg.norm(np.cross(e - centre, (0, 0, 1))) > 1e-9 else (0.0, 1.0, 0.0)
        target = centre if np.linalg.norm(e - centre) > 0 else centre + np.array([0.0, 0.0, -1.0])
        cam = Camera(eye=tuple(e), target=tuple(target), up=up)
        return cam, "voxel", {"eye": e.tolist()}
    d = np.asarray(view_dir if view_dir is not None else DEFAULT_VIEW_DIRECTION, dtype=np.float64)
    n = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
    if not (np.isfinite(n) and n > 0):
        raise SceneError(f"view direction must be three finite numbers, not all zero, got {view_dir!r}")
    d = d / n
    up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.999 else (0.0, 1.0, 0.0)
    cam = Camera(eye=tuple(centre + d), target=tuple(centre), up=up, projection="orthographic")
    return cam, "block", {"view_dir": d.tolist()}


def _type_mask(types: tuple[str, ...], chosen: Sequence[str] | None) -> np.ndarray:
    if chosen is None:
        return np.ones(len(types), dtype=bool)
    unknown = sorted(set(chosen) - set(types))
    if unknown:
        raise SceneError(f"line types {unknown} are not in the store; it has {list(types)}")
    return np.array([t in chosen for t in types])


def area_coefficients(region: RegionData, mask: np.ndarray) -> np.ndarray:
    """The area channel's full coefficients per entry, summed over the types ``mask`` keeps:
    (n_entries, (L+1)^2) float64."""
    nc = (region.order + 1) ** 2
    counts = np.diff(region.offsets.astype(np.int64))
    row = np.repeat(np.arange(len(counts)), counts)
    entry, typ = region.slot_owners()
    slot = row // region.nch
    keep = (row % region.nch == 0) & (entry[slot] >= 0)
    keep &= mask[np.maximum(typ[slot], 0)]
    flat = entry[slot[keep]] * nc + region.lm.astype(np.int64)[keep]
    w = region.values_float32().astype(np.float64)[keep]
    return np.bincount(flat, weights=w, minlength=region.n_entries * nc).reshape(region.n_entries, nc)


def _dense(region: RegionData, per_entry: np.ndarray) -> np.ndarray:
    """(n_entries, ...) -> float32 (nx, ny, nz, ...) of the region, zero where empty."""
    nx, ny, nz = (int(x) for x in region.dims)
    out = np.zeros((nx * ny * nz, *per_entry.shape[1:]), dtype=np.float32)
    out[region.entry_voxel.astype(np.int64)] = per_entry
    # The region's linear index is x fastest: reshape as (z, y, x) then put x first.
    return np.ascontiguousarray(np.moveaxis(out.reshape(nz, ny, nx, *per_entry.shape[1:]), (0, 1, 2), (2, 1, 0)))


def export_volumes(store: Any, what: Sequence[str] = QUANTITIES, *, level: int | None = None,
                   view_dir: Sequence[float] | None = None, eye: Sequence[float] | None = None,
                   roi: tuple[Sequence[float], Sequence[float]] | None = None, types: Sequence[str] | None = None,
                   sh_kind: ShKind = "area", lmax: int | None = None, settings: RenderSettings | None = None,
                   verify: bool = True, allow_incomplete: bool = False,
                   progress: Callable[[str], None] | None = None) -> Volumes:
    """Evaluate ``what`` (of :data:`QUANTITIES`) on every voxel of ``store``'s ``level``
    (default 0, the finest) inside ``roi`` (world box, default the whole grid); see the
    module doc. ``types``: line type names to include (default all). ``lmax``: even SH
    order of ``sh`` (default the largest even order the store holds). ``settings``: the
    render styles and opacity transfer (default :class:`~avrcl.render.settings.RenderSettings`).
    An incomplete store is refused unless ``allow_incomplete``. ``progress``: called with a
    line of text as each stage starts (loading, evaluating, the SH)."""
    from ..store import incomplete_text

    what = tuple(dict.fromkeys(what))
    bad = [w for w in what if w not in QUANTITIES]
    if bad or not what:
        raise SceneError(f"unknown quantities {bad} to export; choose from {list(QUANTITIES)}")
    if sh_kind not in SH_KINDS:
        raise SceneError(f"sh kind must be one of {list(SH_KINDS)}, got {sh_kind!r}")
    missing = store.missing_blocks
    if missing and not allow_incomplete:
        raise StoreError(f"{store.path}: the store is incomplete, "
                         f"{incomplete_text(missing, int(store.expected_blocks or 0))}; pass --allow-incomplete "
                         f"to export what is there")
    level = 0 if level is None else int(level)
    if not 0 <= level < int(store.levels):
        raise SceneError(f"{store.path}: no level {level}; the store has levels 0..{int(store.levels) - 1}")
    grid = grid_of(store, level)
    lo, hi = region_voxels(grid, None if roi is None else (tuple(roi[0]), tuple(roi[1])))  # type: ignore[arg-type]
    say = progress or (lambda text: None)
    nx, ny, nz = (int(x) for x in hi - lo)
    say(f"loading level {level}, {nx}x{ny}x{nz} voxels" + (" (checking sha256)" if verify else ""))
    region = load_region(store, level, lo, hi, verify=verify, value_dtype="float32")
    mask = _type_mask(region.types, types)
    settings = settings or RenderSettings()
    info: dict[str, Any] = {"writer": "avrcl export", "store": str(store.path), "level": level,
                            "types": [t for t, k in zip(region.types, mask, strict=True) if k],
                            "grid": grid.to_dict(), "region_lo": lo.tolist(), "region_dims": (hi - lo).tolist()}
    arrays: dict[str, np.ndarray] = {}
    if {"density", "opacity", "color"} & set(what):
        say(f"evaluating {region.n_entries} non-empty voxels at the view")
        cam, evaluation, view = _view_camera(region, view_dir, eye)
        info["view"] = view
        sums = channel_sums(region, cam, evaluation)  # (ne, nt, nch)
        scale, tint = style_arrays(region, settings)
        scale = scale * mask
        area = sums[:, :, 0] @ scale
        if "density" in what:
            arrays["density"] = _dense(region, area / grid.h**2)
        if "opacity" in what:
            tau = sums[:, :, -1] @ scale
            alpha = -np.expm1(-settings.transfer.scale * np.maximum(tau, 0.0))
            arrays["opacity"] = _dense(region, np.clip(settings.transfer.apply(alpha), 0.0, 1.0))
        if "color" in what:
            if region.nch == 5:
                ca = np.einsum("t,tc,etc->ec", scale, tint, sums[:, :, 1:4])
            else:
                ca = np.einsum("t,tc,et->ec", scale, tint, sums[:, :, 1])
            ok = area > AREA_FLOOR * 1.5 * grid.h**2  # as render.evaluate.combine
            colour = np.zeros_like(ca)
            colour[ok] = np.maximum(ca[ok] / area[ok, None], 0.0)
            arrays["color"] = _dense(region, colour)
    if "sh" in what:
        say(f"gathering the area SH of {region.n_entries} non-empty voxels")
        coeffs = area_coefficients(region, mask)
        top = mrtrix_lmax(region.order)
        lmax = top if lmax is None else int(lmax)
        if lmax > top:
            raise SceneError(f"lmax {lmax} is above the store's even SH order {top}")
        vols = to_mrtrix(coeffs, lmax)
        if sh_kind == "tod":
            vols = area_to_tod(vols)
        ell = np.floor(np.sqrt(np.arange(coeffs.shape[1]))).astype(int)
        above = float(np.sum(coeffs[:, (ell > lmax) & (ell % 2 == 0)] ** 2)) / max(float(np.sum(coeffs**2)), 1e-300)
        info["sh"] = {"kind": sh_kind, "lmax": lmax, "layout": "MRtrix3: volume l(l+1)/2+m, even l",
                      "store_order": region.order, "odd_energy_dropped": odd_share(coeffs),
                      "even_energy_above_lmax_dropped": above}
        arrays["sh"] = _dense(region, vols)
    return Volumes(grid, level, lo, hi - lo, {k: arrays[k] for k in QUANTITIES if k in arrays}, info)
