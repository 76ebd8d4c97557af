"""Ground truth for AVR (paper Section 7): the segments as opaque, supersampled cylinders.

The paper validated AVR against polygonal tubes rendered at 10x10 the screen resolution
and averaged down (Figure 4). This module renders the same segments as *exact* cylinders
instead of polygons: every one of the N x N subsample rays of a pixel is intersected
exactly with the segments' outer lateral surfaces, the nearest hit is shaded with OpenGL
Phong evaluated at the hit point, and the subsamples are averaged (linear) over the
background. Nothing here goes through the AVR path's averaged integrals; only materials,
lights (:mod:`avrcl.core.scene`) and cameras (:mod:`avrcl.core.camera`) are shared with it.

Frames and units: world frame and world units for the segments; continuous pixel
coordinates ``(col, row)`` (row 0 at the top) for footprints, as :class:`Camera` defines
them. Subsample ``(i, j)`` of pixel ``(col, row)`` is the point
``(col + (i + 1/2)/N, row + (j + 1/2)/N)``; for ``N = 1`` that is the pixel centre that
``Camera.rays`` and ``avrcl render`` use.

Geometry: a segment is the outer lateral surface of a finite cylinder, no caps (the AVR
model ignores caps, paper Section 4 and ``docs/model-lighting.md``): its orthographic
projected area is exactly AVR's ``2 r l |V_p|``. The view vector at a hit is ``-d`` (the
ray direction reversed): ``normalize(eye - p)`` for perspective, ``-forward`` for
orthographic cameras; eye-frame lights are turned into the world by ``eye_frame(V)`` of
that V, so a headlight is ``L = V``. No shadows. Semantics and measurements:
``docs/reference.md``.

Acceleration: a tiled rasterizer of impostors. On the host (numpy), every segment gets a
conservative screen footprint (a 2D capsule containing the cylinder's projection) and a
lower bound of its depth; segments are sorted by that bound and binned into 8x8-pixel
tiles (exact capsule-vs-tile test), in bands of tile rows so that the tile lists stay
within a memory cap. On the device (``kernels/tubes.cl``), one work-item per pixel walks
its tile's list front to back, tests the pixel and then each subsample against the
footprint before the exact ray-cylinder test, and stops once no later segment can be
nearer than its hits.

:class:`TubeRenderer` is the host wrapper; :func:`render_tubes_numpy` and
:func:`cylinder_hit_numpy` are the float64 brute-force references it is tested against.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..core.camera import DEFAULT_VIEW_DIRECTION, Camera, camera_from_options, frame_box
from ..core.errors import SceneError
from ..core.scene import Light, Material, Scene, light_directions
from ..core.segments import SEGMENT_DTYPE
from ..ocl import OpenclProcessing, Runtime

#: Tile edge in pixels; the kernel's work-group is TILE x TILE work-items.
TILE = 8

#: Largest supersampling factor N (the kernel keeps N*N nearest hits per work-item).
MAX_SUPERSAMPLE = 16

#: Default cap on tile-list entries per band (4 bytes each on the device).
DEFAULT_MAX_ENTRIES = 1 << 23

#: Slack added to every footprint radius (pixels): covers float32 rounding of the
#: footprint's coordinates (~6e-5 px at col 1000) with a wide margin.
FOOTPRINT_SLACK_PX = 1e-3

#: A segment reaching nearer than this fraction of its distance to the eye plane (or
#: behind it) gets a full-screen footprint: its projection is unbounded.
NEAR_FRACTION = 1e-6

# ----------------------------------------------------------------------------- inputs


def load_segments(specs: Iterable[Any], skip_invalid: bool = False,
                  skipped: Counter[str] | None = None, chunk_segments: int | None = None) -> np.ndarray:
    """All valid segments of the inputs (:class:`avrcl.io.inputs.InputSpec`) as one array."""
    from ..io.inputs import DEFAULT_CHUNK_SEGMENTS
    from ..io.readers import read_chunks
    from ..io.validate import validate_cols

    parts = []
    counter = skipped if skipped is not None else Counter()
    for spec in specs:
        for chunk in read_chunks(spec, chunk_segments or DEFAULT_CHUNK_SEGMENTS, skip_invalid, counter):
            segs = validate_cols(chunk, str(spec.path), None, None, skip_invalid, counter)[0]
            if len(segs):
                # A copy: readers may reuse their chunk buffer for the next chunk.
                parts.append(np.array(segs, dtype=SEGMENT_DTYPE, copy=True))
    return np.concatenate(parts) if parts else np.zeros(0, dtype=SEGMENT_DTYPE)


def data_bounds(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World box of the segments' ends, as ``avrcl preprocess`` scans it (radii excluded)."""
    if len(segments) == 0:
        raise SceneError("no segments: cannot frame the data (give --eye and --target)")
    ends = np.concatenate([segments["p0"], segments["p1"]])
    return ends.min(axis=0).astype(np.float64), ends.max(axis=0).astype(np.float64)


def default_camera(segments: np.ndarray, width: int = 512, height: int = 512,
                   projection: str = "perspective",
                   direction: Sequence[float] = DEFAULT_VIEW_DIRECTION, fov_deg: float = 30.0,
                   resolution: int = 256, bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                   block_size: int = 32) -> Camera:
    """The camera ``avrcl render`` uses by default on a store preprocessed from ``segments``.

    ``avrcl render`` frames the store's grid box; ``avrcl preprocess`` builds the grid
    with ``resolution`` voxels along the longest axis of ``bounds`` (default: the box of
    the segments' ends). Same data, same ``--resolution``/``--bounds`` -> same camera.
    """
    from ..core.grid import Grid

    lo, hi = (np.asarray(b, np.float64) for b in bounds) if bounds is not None else data_bounds(segments)
    g = Grid.from_bounds(lo, hi, resolution, block_size)
    return frame_box(g.lo, g.hi, width=width, height=height, projection=projection,  # type: ignore[arg-type]
                     direction=direction, fov_deg=fov_deg)


# ----------------------------------------------------------------------- scene tables


def material_table(scene: Scene) -> np.ndarray:
    """(n_materials, 4, 4) float32: ambient term ``A_m * sum ambient``, ``D_m``, ``S_m``, shininess."""
    amb = np.zeros(3)
    for lt in scene.lights:
        if lt.kind == "ambient":
            amb += np.asarray(lt.color)
    t = np.zeros((len(scene.materials), 4, 4), np.float32)
    for i, m in enumerate(scene.materials):
        t[i, 0, :3] = np.asarray(m.ambient) * amb
        t[i, 1, :3] = m.diffuse
        t[i, 2, :3] = m.specular
        t[i, 3, 0] = m.shininess
    return t


def light_table(scene: Scene) -> np.ndarray:
    """(n_directional, 2, 4) float32: (direction, 1 if eye frame), (colour, 0)."""
    dirs = [lt for lt in scene.lights if lt.kind == "directional"]
    t = np.zeros((max(len(dirs), 1), 2, 4), np.float32)
    for i, lt in enumerate(dirs):
        t[i, 0, :3] = lt.direction
        t[i, 0, 3] = 1.0 if lt.frame == "eye" else 0.0
        t[i, 1, :3] = lt.color
    return t


def _check_materials(segments: np.ndarray, scene: Scene) -> None:
    if len(segments) and int(segments["material"].max()) >= len(scene.materials):
        raise SceneError(f"a segment uses material {int(segments['material'].max())} but the scene has "
                         f"{len(scene.materials)} material(s)")


# ---------------------------------------------------------------------------- footprints


@dataclass
class Footprints:
    """Per segment: conservative screen footprint and depth bound (float64).

    ``c0``, ``c1``: (n, 2) projected ends (continuous pixel coordinates); ``radius``: (n,)
    pixels, such that the 2D capsule ``(c0, c1, radius)`` contains the cylinder's
    projection (inf: the whole screen); ``zmin``: (n,) lower bound of the depth along
    ``forward`` of every point of the cylinder (a lower bound of any hit's ray ``t`` too);
    ``visible``: (n,) False where the cylinder is wholly behind the eye (plane).
    """

    c0: np.ndarray
    c1: np.ndarray
    radius: np.ndarray
    zmin: np.ndarray
    visible: np.ndarray


def footprints(p0: np.ndarray, p1: np.ndarray, r: np.ndarray, camera: Camera) -> Footprints:
    """Footprints (see :class:`Footprints`) of cylinders ``p0 -> p1`` of radius ``r``.

    Perspective: the cylinder lies in the capsule of its ends' spheres; each sphere lies
    in its camera-frame cube, whose 8 projected corners bound the sphere's projection
    (projection keeps convexity in front of the eye), so the disc around the projected
    centre through the farthest projected corner contains it, and the capsule of the two
    discs (larger radius) contains the cylinder's projection. Orthographic: exact, ``r``
    over the pixel pitch.
    """
    rgt, up, fwd = camera.frame()
    eye = np.asarray(camera.eye, np.float64)
    n = len(r)
    pitch = camera.pixel_pitch
    rr = np.asarray(r, np.float64)
    cams = []
    for p in (p0, p1):
        q = np.asarray(p, np.float64) - eye
        cams.append((q @ rgt, q @ up, q @ fwd))
    z0, z1 = cams[0][2], cams[1][2]
    zmin = np.minimum(z0, z1) - rr
    visible = np.maximum(z0, z1) + rr > 0
    hw, hh = camera.width / 2.0, camera.height / 2.0
    if camera.orthographic:
        c = [np.stack([x / pitch + hw, hh - y / pitch], -1) for x, y, _ in cams]
        rad = rr / pitch + FOOTPRINT_SLACK_PX
        return Footprints(c[0], c[1], rad, zmin, visible)
    scale = max(float(np.max(np.abs(np.concatenate([z0, z1])))) if n else 1.0, 1e-300)
    near = np.minimum(z0, z1) - rr <= NEAR_FRACTION * scale
    cs, rads = [], []
    signs = np.array([-1.0, 1.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        for x, y, z in cams:
            cc = np.stack([x / z / pitch + hw, hh - y / z / pitch], -1)
            rad = np.zeros(n)
            for sx in signs:
                for sy in signs:
                    for sz in signs:
                        zz = z + sz * rr
                        col = (x + sx * rr) / zz / pitch + hw
                        row = hh - (y + sy * rr) / zz / pitch
                        rad = np.maximum(rad, np.hypot(col - cc[:, 0], row - cc[:, 1]))
            cs.append(cc)
            rads.append(rad)
    rad = np.maximum(rads[0], rads[1]) * (1.0 + 1e-6) + FOOTPRINT_SLACK_PX
    c0, c1 = cs
    # Near or across the eye plane the projection is unbounded: cover the whole screen.
    rad = np.where(near, np.inf, rad)
    c0 = np.where(near[:, None], 0.0, c0)
    c1 = np.where(near[:, None], 0.0, c1)
    return Footprints(c0, c1, rad, zmin, visible)


def segment_distance2(px: np.ndarray, py: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """Squared distance of points (px, py) to the 2D segments c0 -> c1 (broadcast)."""
    ex, ey = c1[..., 0] - c0[..., 0], c1[..., 1] - c0[..., 1]
    qx, qy = px - c0[..., 0], py - c0[..., 1]
    ee = ex * ex + ey * ey
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ee > 0, np.clip((qx * ex + qy * ey) / ee, 0.0, 1.0), 0.0)
    dx, dy = qx - s * ex, qy - s * ey
    return dx * dx + dy * dy


@dataclass
class TileLists:
    """Tile lists of one band of tile rows ``[ty0, ty1)``: CSR ``start`` (n_tiles + 1) and ``seg``."""

    ty0: int
    ty1: int
    start: np.ndarray
    seg: np.ndarray


def tile_ranges(fp: Footprints, width: int, height: int, tile: int = TILE) -> tuple[np.ndarray, ...]:
    """Per segment: inclusive tile ranges (tx0, tx1, ty0, ty1) and an on-screen mask."""
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    lo = np.minimum(fp.c0, fp.c1) - fp.radius[:, None]
    hi = np.maximum(fp.c0, fp.c1) + fp.radius[:, None]
    on = fp.visible & (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= width) & (lo[:, 1] <= height)
    with np.errstate(invalid="ignore"):
        tx0 = np.clip(np.floor(lo[:, 0] / tile), 0, tiles_x - 1)
        tx1 = np.clip(np.floor(hi[:, 0] / tile), 0, tiles_x - 1)
        ty0 = np.clip(np.floor(lo[:, 1] / tile), 0, tiles_y - 1)
        ty1 = np.clip(np.floor(hi[:, 1] / tile), 0, tiles_y - 1)
    conv = [np.where(on, a, 0).astype(np.int64) for a in (tx0, tx1, ty0, ty1)]
    return (*conv, on)


def plan_bands(ranges: tuple[np.ndarray, ...], tiles_y: int, max_entries: int) -> list[tuple[int, int]]:
    """Split tile rows into bands ``[ty0, ty1)`` whose candidate entries stay near ``max_entries``.

    A candidate is a (segment, tile) pair of the footprint's bounding box; a single tile
    row above the cap forms a band of its own.
    """
    tx0, tx1, ty0, ty1, on = ranges
    nx = np.where(on, tx1 - tx0 + 1, 0).astype(np.float64)
    diff = np.bincount(ty0, nx, minlength=tiles_y + 1) - np.bincount(ty1 + 1, nx, minlength=tiles_y + 1)
    per_row = np.cumsum(diff)[:tiles_y]
    bands, start, acc = [], 0, 0.0
    for y in range(tiles_y):
        if y > start and acc + per_row[y] > max_entries:
            bands.append((start, y))
            start, acc = y, 0.0
        acc += per_row[y]
    bands.append((start, tiles_y))
    return bands


def bin_band(fp: Footprints, ranges: tuple[np.ndarray, ...], tiles_x: int, band: tuple[int, int],
             tile: int = TILE) -> TileLists:
    """Tile lists of one band; segments must already be in ``zmin`` order (index order kept)."""
    tx0, tx1, ty0, ty1, on = ranges
    b0, b1 = band
    sel = np.flatnonzero(on & (ty1 >= b0) & (ty0 < b1))
    y0 = np.maximum(ty0[sel], b0)
    y1 = np.minimum(ty1[sel], b1 - 1)
    nx = tx1[sel] - tx0[sel] + 1
    counts = nx * (y1 - y0 + 1)
    n_tiles = tiles_x * (b1 - b0)
    total = int(counts.sum())
    if total == 0:
        return TileLists(b0, b1, np.zeros(n_tiles + 1, np.int32), np.zeros(1, np.int32))
    seg = np.repeat(sel, counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    k = np.arange(total, dtype=np.int64) - first
    nxr = np.repeat(nx, counts)
    tx = np.repeat(tx0[sel], counts) + k % nxr
    ty = np.repeat(y0, counts) + k // nxr
    del first, k, nxr
    # Exact cull: the capsule must reach the tile, i.e. come within R + half diagonal of its centre.
    cx, cy = (tx + 0.5) * tile, (ty + 0.5) * tile
    reach = fp.radius[seg] + tile * math.sqrt(0.5)
    keep = segment_distance2(cx, cy, fp.c0[seg], fp.c1[seg]) <= reach * reach
    seg = seg[keep]
    tid = (ty[keep] - b0) * tiles_x + tx[keep]
    order = np.argsort(tid, kind="stable")  # stable: zmin order within a tile
    seg = seg[order].astype(np.int32)
    start = np.zeros(n_tiles + 1, np.int64)
    np.cumsum(np.bincount(tid, minlength=n_tiles), out=start[1:])
    return TileLists(b0, b1, start.astype(np.int32), seg if len(seg) else np.zeros(1, np.int32))


# ------------------------------------------------------------------------------ result


@dataclass
class ReferenceResult:
    """One reference image: premultiplied linear RGBA (h, w, 4) float32 and coverage (h, w)."""

    image: np.ndarray
    coverage: np.ndarray
    camera: Camera
    supersample: int
    background: tuple[float, float, float, float]
    scene: Scene
    n_segments: int
    entries: int
    bands: int
    timings: dict[str, float] = field(default_factory=dict)
    device: str = ""
    inputs: list[str] = field(default_factory=list)

    def metadata(self) -> dict[str, Any]:
        """JSON-ready description; ``avrcl render --like`` and ``avrcl reference --like`` read
        its camera and background."""
        from dataclasses import asdict

        return {
            "avrcl_version": __version__,
            "kind": "reference",
            "inputs": self.inputs,
            "camera": self.camera.to_dict(),
            "settings": {"background": list(self.background)},
            "reference": {
                "supersample": self.supersample,
                "geometry": "cylinder lateral surface, no caps",
                "segments": self.n_segments,
                "tile_entries": self.entries,
                "bands": self.bands,
                "materials": [asdict(m) for m in self.scene.materials],
                "lights": [asdict(lt) for lt in self.scene.lights],
            },
            "timings_ms": {k: round(v, 3) for k, v in self.timings.items()},
            "device": self.device,
        }


def _background(bg: Sequence[float]) -> tuple[float, float, float, float]:
    b = tuple(float(x) for x in bg)
    if len(b) == 3:
        b = (*b, 1.0)
    if len(b) != 4 or not all(math.isfinite(x) and x >= 0 for x in b) or b[3] > 1:
        raise SceneError(f"background must be RGB or RGBA, non-negative, alpha <= 1, got {bg!r}")
    return b  # type: ignore[return-value]


def _premultiplied(bg: tuple[float, float, float, float]) -> np.ndarray:
    return np.array([bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3]], np.float64)


# ------------------------------------------------------------------------ host wrapper


class TubeRenderer(OpenclProcessing):
    """Host wrapper of ``kernels/tubes.cl`` for one supersampling factor.

    Compiles once per ``supersample`` (the kernel's per-work-item hit arrays are sized at
    compile time). :meth:`render` uploads the segments, tables and tile lists of one frame.
    """

    kernel_files = ("tubes.cl",)

    def __init__(self, rt: Runtime, supersample: int = 10, max_entries: int = DEFAULT_MAX_ENTRIES) -> None:
        s = int(supersample)
        if not 1 <= s <= MAX_SUPERSAMPLE:
            raise SceneError(f"supersample must be in 1..{MAX_SUPERSAMPLE}, got {supersample!r}")
        super().__init__(rt)
        self.supersample = s
        self.max_entries = int(max_entries)
        t0 = time.perf_counter()
        defines = {"TUBE_SS": s, "TUBE_TILE": TILE}
        self.built = self.compile(defines)
        self.kernel = self.get_kernel("tubes", defines)
        self.build_ms = (time.perf_counter() - t0) * 1e3

    def render(self, segments: np.ndarray, scene: Scene, camera: Camera,
               background: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> ReferenceResult:
        """Render ``segments`` (``SEGMENT_DTYPE``) with ``scene``'s materials and lights."""
        import pyopencl as cl
        import pyopencl.cltypes as cltypes

        bg = _background(background)
        _check_materials(segments, scene)
        timings: dict[str, float] = {"build_ms": self.build_ms}
        t0 = time.perf_counter()
        W, H = camera.width, camera.height
        tiles_x, tiles_y = -(-W // TILE), -(-H // TILE)
        p0 = segments["p0"].astype(np.float64)
        p1 = segments["p1"].astype(np.float64)
        rad = segments["radius"].astype(np.float64)
        fp = footprints(p0, p1, rad, camera)
        order = np.argsort(fp.zmin, kind="stable")
        fp = Footprints(fp.c0[order], fp.c1[order], fp.radius[order], fp.zmin[order], fp.visible[order])
        p0, p1, rad = p0[order], p1[order], rad[order]
        eye = np.asarray(camera.eye, np.float64)
        axis = p1 - p0
        length = np.linalg.norm(axis, axis=1)
        seg_c = np.empty((len(rad), 4), np.float32)
        seg_c[:, :3] = 0.5 * (p0 + p1) - eye  # relative to the eye in float64: small rounding
        seg_c[:, 3] = 0.5 * length
        seg_t = np.empty((len(rad), 4), np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            seg_t[:, :3] = axis / length[:, None]
        seg_t[:, 3] = rad
        box = np.concatenate([fp.c0, fp.c1], axis=1).astype(np.float32)
        rz = np.stack([np.minimum(fp.radius, np.float32(3e38)), fp.zmin], axis=1).astype(np.float32)
        mats = segments["material"][order].astype(np.int32)
        ranges = tile_ranges(fp, W, H)
        bands = plan_bands(ranges, tiles_y, self.max_entries)
        timings["footprint_ms"] = (time.perf_counter() - t0) * 1e3

        ctx, q = self.rt.context, self.rt.queue
        dev = {name: self.constant(a) for name, a in (("box", box), ("rz", rz), ("c", seg_c), ("t", seg_t),
                                                   ("mat", mats), ("mats", material_table(scene)),
                                                   ("lights", light_table(scene)))}
        n_lights = sum(1 for lt in scene.lights if lt.kind == "directional")
        image_buf = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, size=W * H * 16)
        cov_buf = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, size=W * H * 4)
        rgt, up, fwd = camera.frame()
        pitch = camera.pixel_pitch

        def f4(v: Sequence[float] | np.ndarray, w: float = 0.0) -> Any:
            a = [float(x) for x in v]
            return cltypes.make_float4(a[0], a[1], a[2], w)

        cam_args = (f4(rgt * pitch), f4(up * pitch), f4(fwd, 1.0 if camera.orthographic else 0.0))
        bin_ms = kernel_ms = 0.0
        entries = 0
        t_run = time.perf_counter()
        for band in bands:
            tb = time.perf_counter()
            lists = bin_band(fp, ranges, tiles_x, band)
            entries += int(lists.start[-1])
            start_buf, seg_buf = self.constant(lists.start), self.constant(lists.seg)
            bin_ms += (time.perf_counter() - tb) * 1e3
            rows = (band[1] - band[0]) * TILE
            ev = self.kernel(q, (tiles_x * TILE, rows), (TILE, TILE),
                             dev["box"], dev["rz"], dev["c"], dev["t"], dev["mat"], start_buf, seg_buf,
                             dev["mats"], dev["lights"], np.int32(n_lights), *cam_args,
                             np.int32(W), np.int32(H), np.int32(band[0] * TILE), np.int32(tiles_x),
                             f4(_premultiplied(bg)[:3], bg[3]), image_buf, cov_buf)
            self.profile(ev).wait()
            kernel_ms += (ev.profile.end - ev.profile.start) * 1e-6
        img = np.empty((H, W, 4), np.float32)
        cov = np.empty((H, W), np.float32)
        cl.enqueue_copy(q, img, image_buf)
        cl.enqueue_copy(q, cov, cov_buf).wait()
        timings.update(bin_ms=bin_ms, kernel_ms=kernel_ms,
                       render_ms=(time.perf_counter() - t_run) * 1e3,
                       total_ms=(time.perf_counter() - t0) * 1e3)
        return ReferenceResult(img, cov, camera, self.supersample, bg, scene, len(segments), entries,
                               len(bands), timings, self.rt.info.describe())


def render_tubes(segments: np.ndarray, scene: Scene, camera: Camera, supersample: int = 10,
                 background: Sequence[float] = (0.0, 0.0, 0.0, 1.0), rt: Runtime | None = None) -> ReferenceResult:
    """One reference frame (see :class:`TubeRenderer`) on ``rt``; an entry point, so None
    resolves the default device (:func:`avrcl.ocl.get_runtime`)."""
    from ..ocl import get_runtime

    return TubeRenderer(rt if rt is not None else get_runtime(), supersample).render(segments, scene, camera,
                                                                                     background)


# -------------------------------------------------------------------- float64 references


def cylinder_hit_numpy(o: np.ndarray, d: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                       r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entering hits of rays ``o + t d`` (unit ``d``) with cylinders' outer lateral surfaces.

    Broadcasts over leading axes; float64, the textbook quadratic (fine in float64 for the
    sizes tested). Returns ``t`` (inf: miss; hits need ``t > 0`` and the axial coordinate
    within the segment) and the outward unit normal (nan for misses).
    """
    o, d, p0, p1 = (np.asarray(x, np.float64) for x in (o, d, p0, p1))
    r = np.asarray(r, np.float64)
    axis = p1 - p0
    ln = np.linalg.norm(axis, axis=-1)
    T = axis / ln[..., None]
    w = o - p0
    dp = d - np.sum(d * T, -1)[..., None] * T
    wp = w - np.sum(w * T, -1)[..., None] * T
    a = np.sum(dp * dp, -1)
    b = np.sum(wp * dp, -1)
    c = np.sum(wp * wp, -1) - r * r
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / a
        s = np.sum((w + t[..., None] * d) * T, -1)
        ok = (a > 1e-24) & (disc > 0) & (t > 0) & (s >= 0) & (s <= ln)
        t = np.where(ok, t, np.inf)
        nvec = (w + t[..., None] * d) - s[..., None] * T
        nvec = nvec / np.linalg.norm(nvec, axis=-1, keepdims=True)
    return t, np.where(ok[..., None], nvec, np.nan)


def phong_numpy(n: np.ndarray, v: np.ndarray, material: Material, lights: Sequence[Light]) -> np.ndarray:
    """OpenGL Phong (..., 3) at normals ``n`` seen from ``v`` (both unit, (..., 3)), float64."""
    n, v = np.asarray(n, np.float64), np.asarray(v, np.float64)
    amb = sum((np.asarray(lt.color) for lt in lights if lt.kind == "ambient"), np.zeros(3))
    out = np.broadcast_to(np.asarray(material.ambient) * amb, n.shape).copy()
    for lt in lights:
        if lt.kind != "directional":
            continue
        L = light_directions(lt, v)
        ndl = np.sum(L * n, -1)
        lit = ndl > 0
        h = L + v
        h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
        hn = np.maximum(np.sum(h * n, -1), 0.0)
        spec = np.where(lit, hn ** material.shininess, 0.0)
        out += np.asarray(lt.color) * (np.asarray(material.diffuse) * np.maximum(ndl, 0.0)[..., None]
                                       + np.asarray(material.specular) * spec[..., None])
    return out


def subsample_rays(camera: Camera, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions (H, W, N*N, 3) of every subsample ray, float64."""
    s = int(supersample)
    rows, cols = np.mgrid[0:camera.height, 0:camera.width]
    j, i = np.divmod(np.arange(s * s), s)
    px = cols[..., None] + (i + 0.5) / s
    py = rows[..., None] + (j + 0.5) / s
    u = px - camera.width / 2.0
    v = camera.height / 2.0 - py
    rgt, up, fwd = camera.frame()
    off = (u[..., None] * rgt + v[..., None] * up) * camera.pixel_pitch
    eye = np.asarray(camera.eye, np.float64)
    if camera.orthographic:
        return eye + off, np.broadcast_to(fwd, off.shape).copy()
    d = fwd + off
    return np.broadcast_to(eye, off.shape).copy(), d / np.linalg.norm(d, axis=-1, keepdims=True)


def render_tubes_numpy(segments: np.ndarray, scene: Scene, camera: Camera, supersample: int = 1,
                       background: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force float64 reference of :meth:`TubeRenderer.render`: (image, coverage).

    Every subsample against every segment; for small images and few segments only.
    """
    bg = _premultiplied(_background(background))
    o, d = subsample_rays(camera, supersample)
    H, W, S2 = o.shape[:3]
    best = np.full((H, W, S2), np.inf)
    col = np.zeros((H, W, S2, 3))
    for sgm in segments:
        t, n = cylinder_hit_numpy(o, d, sgm["p0"], sgm["p1"], sgm["radius"])
        nearer = t < best
        if not nearer.any():
            continue
        best = np.where(nearer, t, best)
        shade = phong_numpy(n[nearer], -d[nearer], scene.materials[int(sgm["material"])], scene.lights)
        col[nearer] = shade
    hit = np.isfinite(best)
    cov = hit.mean(axis=2)
    rgb = np.where(hit[..., None], col, 0.0).mean(axis=2)
    img = np.concatenate([rgb, cov[..., None]], axis=-1) + (1.0 - cov[..., None]) * bg
    return img, cov


# ------------------------------------------------------------------------ framing


def scene_from_store(path: str) -> Scene | None:
    """Materials, lights and colour settings recorded in a store's manifest (None if unreadable)."""
    try:
        man = json.loads((Path(path) / "manifest.json").read_text())
        s = man["scene"]
        return Scene(materials=tuple(Material(**m) for m in s["materials"]),
                     lights=tuple(Light(**lt) for lt in s["lights"]),
                     line_types=tuple(s["line_types"]),
                     colours=tuple(s.get("colours") or ()))  # palettes by line type (docs/colour.md)
    except (OSError, KeyError, TypeError, ValueError, SceneError):
        return None


def reference_camera(segments: np.ndarray, recorded: dict[str, Any] | None = None, *,
                     size: str | Sequence[int] | None = None, resolution: int = 256, bounds: Any = None,
                     **options: Any) -> Camera:
    """The camera ``avrcl render`` would build from the same options on a default store of the
    data (``resolution`` voxels along the longest axis, world ``bounds`` or the data's).

    ``recorded``: a camera (:meth:`Camera.to_dict`, e.g. of a ``--like`` image);
    ``size`` and ``options``: as :func:`avrcl.core.camera.camera_from_options`.
    """

    def frame(w: int, h: int, projection: str, direction: Any, fov: float) -> Camera:
        if len(segments) == 0 and (options.get("eye") is None or options.get("target") is None):
            return Camera((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), projection=projection, fov_deg=fov, width=w, height=h)
        return default_camera(segments, w, h, projection, direction, fov, resolution, bounds)

    return camera_from_options(size, recorded, frame, **options)
