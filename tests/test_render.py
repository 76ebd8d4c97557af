"""The renderer: evaluation and ray casting against numpy references and analytic expectations.

Stores are built here without the voxelizer: segments are clipped exactly to voxels, the
contract's channels (A = 2 r l |V_p|, CA = C(V) A, tau = -log(1 - A / 1.5 h^2)) are sampled
on octahedron directions with :mod:`avrcl.voxelize.lighting` and projected onto SH with
:mod:`avrcl.core.sh`, and written with :mod:`avrcl.store`. Images are small (tens of pixels),
so that the float64 numpy ray caster can check the kernel pixel by pixel.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from avrcl.core.camera import Camera
from avrcl.core.errors import StoreError
from avrcl.core.grid import Grid
from avrcl.core.scene import Light, Material, Scene
from avrcl.core.sh import fit_matrix
from avrcl.core.sphere import octahedron_samples
from avrcl.io.generate import generate
from avrcl.render import (
    OpacityTransfer,
    Renderer,
    RenderSettings,
    TypeStyle,
    channel_sums,
    choose_level,
    corner_bits,
    dilate_cells,
    evaluate_reference,
    evaluation_difference,
    leap_distances,
    load_region,
    occupied_cells,
    raycast_reference,
)
from avrcl.store import StoreWriter, open_store, write_block
from avrcl.voxelize.lighting import (
    MaterialArrays,
    projected_area,
    scene_lights,
    segment_intensity,
    segment_optical_depth,
)

pytestmark = pytest.mark.opencl

ORDER = 8
SUBDIV = 4  # 2048 view samples: quadrature error far below the order-8 truncation error


# ------------------------------------------------------------------ store building helpers


def clip_to_voxels(p0: np.ndarray, p1: np.ndarray, grid: Grid) -> list[tuple[tuple[int, int, int], float]]:
    """Exact pieces of the segment p0-p1 per voxel: [(voxel ijk, length)]."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    ts = [0.0, 1.0]
    for ax in range(3):
        if abs(d[ax]) > 0:
            for i in range(grid.shape[ax] + 1):
                t = (grid.lo[ax] + i * grid.h - p0[ax]) / d[ax]
                if 0 < t < 1:
                    ts.append(t)
    ts = np.unique(ts)
    out: dict[tuple[int, int, int], float] = {}
    length = float(np.linalg.norm(d))
    for a, b in zip(ts[:-1], ts[1:], strict=True):
        mid = p0 + 0.5 * (a + b) * d
        v = grid.voxel_coords(mid)
        if np.any(v < 0) or np.any(v >= grid.shape):
            continue
        key = tuple(int(x) for x in np.floor(v))
        out[key] = out.get(key, 0.0) + (b - a) * length
    return sorted(out.items())


def voxel_channels(pieces: list[tuple[np.ndarray, float, float, int]], scene: Scene, h: float,
                   views: np.ndarray) -> np.ndarray:
    """Contract channels (3, m) [A, CA (grey), tau] of one voxel's pieces (T, l, r, material) at views (m, 3)."""
    mats = MaterialArrays.from_scene(scene)
    dirs, colors, ambient = scene_lights(scene, views)
    out = np.zeros((3, len(views)))
    for T, length, r, mat in pieces:
        a = projected_area(r, length, np.asarray(T)[None, :], views)
        c = segment_intensity(np.asarray(T)[None, :], views, dirs, colors, mats.take(np.array([mat])), ambient)
        out[0] += a
        out[1] += c[:, 0] * a
        out[2] += segment_optical_depth(a, h)
    return out


def build_store(path, grids: list[Grid], segments: dict[str, list[tuple]], scene: Scene,
                order: int = ORDER, subdiv: int = SUBDIV, precision: str = "float32", rgb=None):
    """A store for ``segments`` {type: [(p0, p1, radius), ...]} on every level: grey channels,
    or with ``rgb`` = (r, g, b) three colour channels holding the grey CA times ``rgb``."""
    types = list(segments)
    names = ["area", "colour_area", "optical_depth"]
    if rgb is not None:
        names = ["area", "colour_area", "colour_area_g", "colour_area_b", "optical_depth"]
    w = StoreWriter.create(path, grids, types, names, order, precision)
    samples = octahedron_samples(subdiv)
    fit = fit_matrix(subdiv, order)
    recs = []
    for level, grid in enumerate(grids):
        for ti, name in enumerate(types):
            per_voxel: dict[tuple[int, int, int], list] = {}
            for p0, p1, r in segments[name]:
                T = np.subtract(p1, p0) / np.linalg.norm(np.subtract(p1, p0))
                for key, length in clip_to_voxels(p0, p1, grid):
                    per_voxel.setdefault(key, []).append((T, length, r, 0))
            per_block: dict[tuple[int, int, int], list] = {}
            B = grid.block_size
            for ijk, pieces in per_voxel.items():
                coeffs = voxel_channels(pieces, scene, grid.h, samples.directions) @ fit  # (3, nc)
                if rgb is not None:
                    coeffs = np.concatenate([coeffs[:1], coeffs[1:2] * np.asarray(rgb)[:, None], coeffs[2:]])
                b = tuple(x // B for x in ijk)
                local = ijk[0] % B + B * (ijk[1] % B + B * (ijk[2] % B))
                per_block.setdefault(b, []).append((local, coeffs))
            for b, items in per_block.items():
                items.sort(key=lambda x: x[0])
                vox = np.array([x[0] for x in items], np.uint32)
                dense = np.stack([x[1] for x in items])  # (n, 3, nc)
                keep = np.abs(dense) > 1e-30
                counts = keep.reshape(-1, dense.shape[2]).sum(axis=1)
                offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint32)
                r_, c_ = np.nonzero(keep.reshape(-1, dense.shape[2]))
                recs.append(write_block(path, level, ti, b, vox, offsets, c_.astype(np.uint16),
                                        dense.reshape(-1, dense.shape[2])[r_, c_].astype(np.float32), precision))
    w.commit(recs)
    return open_store(path)


def sun_scene(direction=(0.0, 0.0, 1.0)) -> Scene:
    """Diffuse grey material under one world-fixed light, no ambient: colour = diffuse average."""
    return Scene(materials=(Material(ambient=(0, 0, 0), diffuse=(1, 1, 1)),),
                 lights=(Light.sun(direction),))


def cube_grid(n: int = 16, block: int = 8, h: float = 1.0) -> Grid:
    return Grid((0.0, 0.0, 0.0), h, (n, n, n), block)


def line_x(grid: Grid, y: float, z: float, r: float) -> tuple:
    """A segment along x across the whole grid at (y, z)."""
    return ((grid.lo[0] - 1.0, y, z), (grid.hi[0] + 1.0, y, z), r)


TRANSPARENT = (0.0, 0.0, 0.0, 0.0)


# ------------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def line_store(tmp_path_factory):
    """One thin segment (r = 0.002) along x through voxel centres (y = z = 8.5) of a 16^3 grid, h = 1."""
    grid = cube_grid()
    path = tmp_path_factory.mktemp("line") / "line.avr"
    return build_store(path, [grid], {"lines": [line_x(grid, 8.5, 8.5, 0.002)]}, sun_scene((0.0, -0.6, 0.8)))


def test_empty_store_renders_background_exactly(rt, tmp_path):
    grid = cube_grid(10, 4)
    store = build_store(tmp_path / "empty.avr", [grid], {"lines": []}, sun_scene())
    cam = Camera((5, -30, 5), (5, 5, 5), projection="perspective", width=17, height=13)
    bg = (0.25, 0.5, 0.75, 1.0)
    res = Renderer(store, rt).render(cam, RenderSettings(background=bg))
    assert res.image.shape == (13, 17, 4)
    # Nothing is composited, so the background passes through bit for bit.
    assert np.array_equal(res.image, np.broadcast_to(np.float32(bg), res.image.shape))


def test_evaluation_kernel_matches_numpy(rt, line_store):
    """Both evaluation modes of the kernel against the float64 reference."""
    cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=8, height=8)
    r = Renderer(line_store, rt)
    for mode in ("block", "voxel"):
        s = RenderSettings(evaluation=mode, transfer=OpacityTransfer(3.0, ((0, 0), (0.01, 0.02), (1, 1))),
                           volume_dtype="float32")
        r.prepare(s)
        r.evaluate(cam, s)
        got = r.volume()
        want = evaluate_reference(r.region, cam, s)
        # float32 sums of ~40 terms of size ~1e-2 and a float32 SH recurrence (per voxel):
        # relative 1e-5 of the largest value, far below what either mode differs by.
        assert np.max(np.abs(got - want)) <= 1e-5 * np.abs(want).max(), mode


def test_identity_curve_takes_the_one_step_opacity(rt, line_store, monkeypatch):
    """With the identity curve (the default) the kernel takes 1 - exp(-ratio scale tau) at once,
    which 1 - (1 - alpha)^ratio of alpha = 1 - exp(-scale tau) is exactly: against the float64
    reference as the general path is, and the general path (forced) within a few ulp of it."""
    import avrcl.render.settings as settings_mod

    assert OpacityTransfer().is_identity and OpacityTransfer(2.0, ((0, 0), (0.5, 0.5), (1, 1))).is_identity
    assert not OpacityTransfer(curve=((0, 0), (1, 0.9))).is_identity
    assert not OpacityTransfer(curve=((0.1, 0.1), (1, 1))).is_identity  # constant below 0.1
    cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=8, height=8)
    r = Renderer(line_store, rt)
    got = {}
    for general in (False, True):
        if general:
            monkeypatch.setattr(settings_mod.OpacityTransfer, "is_identity", property(lambda self: False))
        s = RenderSettings(transfer=OpacityTransfer(40.0), step=0.37, volume_dtype="float32")
        r.prepare(s)
        r.evaluate(cam, s)
        got[general] = r.volume()
        want = evaluate_reference(r.region, cam, s)
        assert want[..., 3].max() > 0.05  # real opacities
        # float32 sums of ~40 terms and one or three float32 transcendentals: 1e-5 of the largest
        assert np.max(np.abs(got[general] - want)) <= 1e-5 * np.abs(want).max(), general
        lit = want[..., 3] > 1e-6
        np.testing.assert_allclose(got[general][..., 3][lit], want[..., 3][lit], rtol=1e-5)
    np.testing.assert_allclose(got[False], got[True], rtol=0, atol=4 * np.finfo(np.float32).eps)


ONE_MINUS_EXP_TEST = r"""
__kernel void one_minus_exp_test(__global const float *x, __global float *out, const uint n)
{
    const uint i = get_global_id(0);
    if (i < n)
        out[i] = one_minus_exp(x[i]);
}
"""


def test_one_minus_exp_within_2_ulp_of_float64(rt, rng):
    """evaluate.cl's 1 - e^x (its identity-curve opacity) against float64 -expm1, relative,
    from x = -1e-38 (opacity ~1e-38, relative precision kept) through -87 (opacity 1) and
    beyond, and where the rounding of x / ln2 changes n: measured 0.8 ulp; 2 leaves room for another compiler's contractions, a wrong
    coefficient or a lost low part of ln2 shows as >= 8."""
    import pyopencl as cl

    from avrcl.ocl import build, build_options, load_source

    defines = {"AVR_SH_ORDER": 2, "AVR_NTYPES": 1, "AVR_NCH": 3, "AVR_PER_VOXEL": 0, "AVR_VOLUME_HALF": 1,
               "AVR_VALUE_HALF": 0, "AVR_ROW_VECTORS": 0}
    prg = build(rt, load_source("evaluate.cl") + ONE_MINUS_EXP_TEST, build_options(defines)).program
    x = np.concatenate([-(10.0 ** rng.uniform(-38, 2.1, 100_000)), -rng.uniform(0, 90, 100_000),
                        [0.0, -0.0, -1e-45, -87.0, -87.5, -88.8, -1e30, -np.inf],
                        -np.log(2) * (np.arange(0, 125) + 0.5) + rng.uniform(-1e-5, 1e-5, 125)]).astype(np.float32)
    mf = cl.mem_flags
    xb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    ob = cl.Buffer(rt.context, mf.WRITE_ONLY, size=x.nbytes)
    cl.Kernel(prg, "one_minus_exp_test")(rt.queue, (len(x),), None, xb, ob, np.uint32(len(x)))
    got = np.empty_like(x)
    cl.enqueue_copy(rt.queue, got, ob)
    want = -np.expm1(x.astype(np.float64))
    assert np.all(got >= 0) and not np.signbit(got[x == 0]).any()  # opacities, +0 for x = 0
    tiny = want < np.finfo(np.float32).tiny  # subnormal opacities: absolute instead
    rel = np.abs(got - want)[~tiny] / want[~tiny]
    assert rel.max() <= 2 * np.finfo(np.float32).eps, rel.max() / np.finfo(np.float32).eps
    assert np.abs(got - want)[tiny].max() <= np.finfo(np.float32).tiny


def test_raycast_kernel_matches_numpy(rt, line_store):
    """The kernel (with empty-space skipping) against the reference (without), both projections."""
    r = Renderer(line_store, rt)
    for cam in (Camera((30.0, -20.0, 25.0), (8, 8, 8), fov_deg=40, width=21, height=19),
                Camera((8.3, -30.0, 9.0), (8.3, 8, 9.0), projection="orthographic", ortho_height=6.0,
                       width=23, height=17)):
        s = RenderSettings(background=(0.1, 0.2, 0.3, 1.0), transfer=OpacityTransfer(50.0), step=0.37)
        res = r.render(cam, s)
        want = raycast_reference(r.volume(), r.region.origin, r.region.h, cam, s)
        # float32 positions and compositing over <= 120 samples: 1e-4 absolute on values <= 1.
        np.testing.assert_allclose(res.image, want, rtol=0, atol=1e-4)
        assert np.abs(want - np.float32(s.background)).max() > 0.05  # the line is really there


def _line_profile(store, rt, cam, settings):
    res = Renderer(store, rt).render(cam, settings)
    return res.image


@pytest.mark.parametrize("path, factor", [("chord", 1.0), ("edge", 2.0 / 3.0)])
def test_thin_line_position_and_width(rt, line_store, path, factor):
    """Orthographic view across the line: the band's centroid is the projected axis and its
    integrated opacity is 2r (chord path) or 2/3 of it (the contract's edge path)."""
    r_line, y0, z0 = 0.002, 8.5, 8.5
    # Looking along -z at the line along x: V = +z, |V_p| = 1. 0.25 voxel pixels.
    cam = Camera((8.0, y0, 40.0), (8.0, y0, 0.0), up=(0, 1, 0), projection="orthographic",
                 ortho_height=8.0, width=16, height=32)
    s = RenderSettings(background=TRANSPARENT, step=0.25, opacity_path=path, volume_dtype="float32")
    img = _line_profile(line_store, rt, cam, s)
    alpha = img[..., 3].astype(np.float64)
    rows = np.arange(cam.height) + 0.5
    # Projected position of the axis, from the camera's own projection.
    (col_row, _) = cam.project(np.array([[8.0, y0, z0]]))
    prof = alpha[:, 8]  # one column in the middle of the line
    centroid = np.sum(prof * rows) / np.sum(prof)
    # The band is symmetric about the voxel row through which the axis passes; trilinear
    # sampling in float32 places it within 1e-3 pixels.
    assert abs(centroid - col_row[0, 1]) < 1e-3
    # Integrated opacity across the line (world units): sum of alpha times the pixel edge.
    integrated = prof.sum() * cam.pixel_size()
    # What the store encodes at this V: tau of the voxel under the camera (order-8 series).
    r = Renderer(line_store, rt)
    r.prepare(s)
    sums = channel_sums(r.region, cam, "block")
    tau = sums[np.argmin(np.abs(r.region.voxel_centres()[:, 0] - 8.5)), 0, 2]
    # In the thin (linear) regime the image integrates tau / path over the voxel's cross
    # section: tau * h^2 / (path * h). alpha = 1 - exp(-tau) and compositing overlapping
    # samples both fall short of that by ~tau/2 relative (tau ~ 3e-3 here): 0.4% tolerance.
    path_len = {"chord": 2.0 / 3.0, "edge": 1.0}[path]
    np.testing.assert_allclose(integrated, tau * 1.0 / path_len, rtol=4e-3)
    # And the store's tau is the contract's A / (1.5 h^2) = 2 r h / (1.5 h^2) up to the
    # order-8 truncation of |V_p| at its maximum (measured 0.6%): 2%.
    np.testing.assert_allclose(tau * 1.5, 2 * r_line, rtol=0.02)
    # Hence the headline: integrated opacity = factor * 2r (chord: 2r, the projected width).
    np.testing.assert_allclose(integrated, factor * 2 * r_line, rtol=0.03)


def test_off_centre_line_within_half_voxel(rt, tmp_path):
    """A line off the voxel centres still lands within half a voxel of its projection."""
    grid = cube_grid()
    y0 = 8.8
    store = build_store(tmp_path / "off.avr", [grid], {"lines": [line_x(grid, y0, 8.5, 0.01)]}, sun_scene())
    cam = Camera((8.0, 8.0, 40.0), (8.0, 8.0, 0.0), up=(0, 1, 0), projection="orthographic",
                 ortho_height=8.0, width=16, height=32)
    img = _line_profile(store, rt, cam, RenderSettings(background=TRANSPARENT, step=0.25))
    prof = img[:, 8, 3].astype(np.float64)
    centroid = np.sum(prof * (np.arange(cam.height) + 0.5)) / prof.sum()
    (cr, _) = cam.project(np.array([[8.0, y0, 8.5]]))
    assert abs(centroid - cr[0, 1]) * cam.pixel_size() <= 0.5 * grid.h


def test_brightness_follows_diffuse_lighting_as_view_turns(rt, line_store):
    """Rotating the view about the line (|V_p| = 1) changes only the diffuse factor."""
    from avrcl.voxelize.lighting import diffuse_average

    L = np.array([0.0, -0.6, 0.8])
    r = Renderer(line_store, rt)
    got, want = [], []
    for ang in np.radians([0, 40, 80, 120, 160, 200, 250, 300]):
        V = np.array([0.0, -np.sin(ang), np.cos(ang)])
        cam = Camera(tuple(np.array([8.0, 8.5, 8.5]) + 40 * V), (8.0, 8.5, 8.5), up=(1, 0, 0),
                     projection="orthographic", ortho_height=4.0, width=9, height=9)
        img = r.render(cam, RenderSettings(background=TRANSPARENT, step=0.25)).image
        px = img[4, 4].astype(np.float64)  # the line's axis projects to the centre pixel
        assert px[3] > 1e-3
        got.append(px[0] / px[3])  # un-premultiplied colour
        want.append(float(diffuse_average(np.array([1.0, 0, 0]), V, L)))
    got, want = np.array(got), np.array(want)
    # Colour CA/A of an order-8 series against the closed form: the ratio of two truncated
    # series is accurate to ~1% of the peak here (measured 0.3%); the shape must follow.
    np.testing.assert_allclose(got, want, rtol=0, atol=0.02 * want.max())
    assert np.ptp(want) > 0.3  # the views really differ in lighting


def test_per_block_vs_per_voxel_within_bound(rt, line_store):
    r = Renderer(line_store, rt)
    near = Camera((8.0, -6.0, 14.0), (8, 8.5, 8.5), fov_deg=60, width=8, height=8)
    far = Camera((8.0, -600.0, 600.0), (8, 8.5, 8.5), fov_deg=1, width=8, height=8)
    ortho = Camera((8.0, -6.0, 14.0), (8, 8.5, 8.5), projection="orthographic", width=8, height=8)
    s = RenderSettings(transfer=OpacityTransfer(20.0))
    d_near = evaluation_difference(r, near, s)
    d_far = evaluation_difference(r, far, s)
    d_ortho = evaluation_difference(r, ortho, s)
    assert d_near.within_bound and d_far.within_bound
    assert d_near.max_abs_alpha > 0  # the shortcut really differs close up...
    assert d_near.max_angle_deg > 5
    assert d_far.max_abs_alpha < 0.05 * d_near.max_abs_alpha  # ...and far less from afar
    assert d_ortho.max_abs_rgba == 0.0  # one V for all voxels: identical


def test_type_recombination_equals_combined_store(rt, tmp_path):
    """Two types with scale 1 = one store holding both segments (channels are additive);
    hiding a type = a store without it; a tint multiplies that type's colour."""
    grid = cube_grid(16, 8)
    scene = sun_scene((0.3, -0.5, 0.8))
    a = [line_x(grid, 6.5, 8.5, 0.02)]
    b = [((4.5, -1.0, 7.5), (4.5, 17.0, 9.5), 0.03)]
    two = build_store(tmp_path / "two.avr", [grid], {"a": a, "b": b}, scene)
    one = build_store(tmp_path / "one.avr", [grid], {"all": a + b}, scene)
    cam = Camera((30.0, -25.0, 20.0), (8, 8, 8), width=24, height=20)
    s = RenderSettings(background=(0.0, 0.0, 0.0, 1.0), transfer=OpacityTransfer(30.0), volume_dtype="float32")
    img_two = Renderer(two, rt).render(cam, s).image
    img_one = Renderer(one, rt).render(cam, s).image
    # tau of the combined store is the sum of the per-segment depths (additive), exactly what
    # recombination computes; differences are float32 summation order: 1e-5 absolute.
    np.testing.assert_allclose(img_two, img_one, rtol=0, atol=1e-5)
    assert img_one[..., 3].max() > 0.3
    # Hiding a type equals a store without it.
    only_a = build_store(tmp_path / "a.avr", [grid], {"a": a}, scene)
    hidden = Renderer(two, rt).render(cam, s.with_(styles={"b": TypeStyle(visible=False)})).image
    np.testing.assert_allclose(hidden, Renderer(only_a, rt).render(cam, s).image, rtol=0, atol=1e-6)
    # A tint multiplies that type's colour: with b hidden, tint (1, 0.5, 0) scales G and zeroes B.
    tinted = Renderer(two, rt).render(cam, s.with_(styles={"b": TypeStyle(visible=False),
                                                          "a": TypeStyle(tint=(1.0, 0.5, 0.0))})).image
    np.testing.assert_allclose(tinted[..., 1], 0.5 * hidden[..., 1], rtol=1e-5, atol=1e-7)
    assert np.all(tinted[..., 2] == 0.0)


def test_rgb_channels_equal_grey_with_tint(rt, tmp_path):
    """An RGB store (nch = 5) whose colour is grey times c renders as the grey store tinted c."""
    grid = cube_grid(12, 4)
    seg = {"lines": [line_x(grid, 6.5, 6.5, 0.03), ((3.5, -1, 2.5), (8.5, 13, 9.5), 0.02)]}
    c = (0.9, 0.4, 0.1)
    grey = build_store(tmp_path / "grey.avr", [grid], seg, sun_scene())
    rgb = build_store(tmp_path / "rgb.avr", [grid], seg, sun_scene(), rgb=c)
    cam = Camera((20.0, -15.0, 18.0), (6, 6, 6), width=20, height=16)
    s = RenderSettings(transfer=OpacityTransfer(20.0), volume_dtype="float32")
    a = Renderer(rgb, rt).render(cam, s).image
    b = Renderer(grey, rt).render(cam, s.with_(styles={"lines": TypeStyle(tint=c)})).image
    # (c CA) / A vs c (CA / A) in float32: rounding only.
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    assert a[..., 0].max() > 2 * a[..., 1].max() > 0


def test_radius_scale_matches_reference(rt, tmp_path):
    """A type's radius scale s multiplies its optical depth and area (contract formulas)."""
    grid = cube_grid(12, 4)
    store = build_store(tmp_path / "s.avr", [grid], {"a": [line_x(grid, 6.5, 6.5, 0.02)],
                                                     "b": [((6.5, -1, 6.5), (6.5, 13, 6.5), 0.02)]}, sun_scene())
    cam = Camera((20.0, -15.0, 18.0), (6, 6, 6), width=8, height=8)
    s = RenderSettings(styles={"a": TypeStyle(scale=3.0), "b": TypeStyle(scale=0.5)}, volume_dtype="float32")
    r = Renderer(store, rt)
    r.prepare(s)
    r.evaluate(cam, s)
    want = evaluate_reference(r.region, cam, s)
    np.testing.assert_allclose(r.volume(), want, rtol=0, atol=1e-5 * want.max())
    base = RenderSettings(volume_dtype="float32")
    r.evaluate(cam, base)
    # scale 3 on a and 0.5 on b changes the opacity of the voxels (a is thicker now).
    assert not np.allclose(r.volume(), want, atol=1e-3)


def test_roi_and_level_choice(rt, tmp_path):
    """A region of interest picks the finer level where it fits, and renders only that box."""
    coarse = Grid((0.0, 0.0, 0.0), 2.0, (8, 8, 8), 4)
    fine = Grid((0.0, 0.0, 0.0), 1.0, (16, 16, 16), 8)
    seg = {"lines": [line_x(fine, 8.5, 8.5, 0.01)]}
    store = build_store(tmp_path / "lv.avr", [fine, coarse], seg, sun_scene())
    assert choose_level(store, None, 16**3) == 0
    assert choose_level(store, None, 8**3) == 1  # the whole grid only fits coarse
    roi = ((4.0, 4.0, 4.0), (12.0, 12.0, 12.0))
    assert choose_level(store, roi, 8**3) == 0  # the region fits the fine level
    s = RenderSettings(roi=roi, max_voxels=8**3)
    r = Renderer(store, rt)
    res = r.render(None, s)
    assert res.level == 0 and res.region_lo == (4, 4, 4) and res.region_dims == (8, 8, 8)
    lo, hi = r.region.bounds
    np.testing.assert_array_equal(lo, [4, 4, 4])
    np.testing.assert_array_equal(hi, [12, 12, 12])
    # Every entry lies inside the box.
    assert r.region.n_entries == 8  # the line crosses 8 voxels of the box


@pytest.mark.parametrize("dims,cell", [((1, 1, 1), 2), ((5, 9, 3), 2), ((17, 2, 31), 3), ((16, 24, 9), 8)])
def test_occupied_cells_equal_dilated_occupancy(rng, dims, cell):
    """Macro cells from the voxel list equal the dense dilation they replace (exact)."""
    dims = np.array(dims)
    n = int(np.prod(dims))
    cdims = -(-dims // cell)
    for k in (0, 1, 2, n // 7 + 1, n):
        vox = np.sort(rng.choice(n, size=min(k, n), replace=False))
        occ = np.zeros(n, bool)
        occ[vox] = True
        want = dilate_cells(occ.reshape(dims[2], dims[1], dims[0]), cell, cdims)
        np.testing.assert_array_equal(occupied_cells(vox, dims, cell, cdims), want)


def _leaps_by_brute_force(occ: np.ndarray, cap: int) -> np.ndarray:
    """For each empty cell, the largest d <= cap with no occupied cell within Chebyshev d - 1."""
    out = np.zeros(occ.shape, np.uint8)
    where = np.argwhere(occ)
    for c in np.ndindex(occ.shape):
        if occ[c]:
            continue
        near = np.abs(where - np.array(c)).max(axis=1).min() if len(where) else cap
        out[c] = min(near, cap)
    return out


@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 4, 3), (5, 9, 3), (6, 2, 11)])
@pytest.mark.parametrize("cap", [1, 3, 32])
def test_leap_distances_equal_brute_force(rng, shape, cap):
    """Each empty cell's leap is the largest cube around it with no occupied cell (cells
    beyond the grid empty), capped; occupied cells 0."""
    for p in (0.0, 0.02, 0.2, 0.7, 1.0):
        occ = rng.random(shape) < p
        got = leap_distances(occ, cap)
        assert got.dtype == np.uint8 and got.shape == occ.shape
        np.testing.assert_array_equal(got, _leaps_by_brute_force(occ, cap), err_msg=f"p={p}")


@pytest.mark.parametrize("dims", [(1, 1, 1), (5, 7, 3), (9, 4, 6), (2, 13, 1)])
def test_corner_bits_equal_brute_force(rng, dims):
    """A padded voxel's bit is set where a stored voxel is one of the 8 corners of the
    trilinear cube from it (the padded voxels c and c + 1 on each axis: region voxels c - 1
    and c), none elsewhere; bit i & 7 of byte i >> 3, x fastest over dims + 2."""
    nx, ny, nz = dims
    px, py, pz = nx + 2, ny + 2, nz + 2
    for p in (0.0, 0.05, 0.3, 1.0):
        vox = np.flatnonzero(rng.random(nx * ny * nz) < p)
        want = np.zeros((pz, py, px), bool)
        for c in np.ndindex(pz, py, px):
            z, y, x = c
            cube = [(x + dx - 1, y + dy - 1, z + dz - 1) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
            want[c] = any(0 <= i < nx and 0 <= j < ny and 0 <= k < nz and (i + nx * (j + ny * k)) in set(vox)
                          for i, j, k in cube)
        got = corner_bits(vox.astype(np.uint32), np.array(dims))
        assert got.dtype == np.uint8 and len(got) == -(-px * py * pz // 8)
        np.testing.assert_array_equal(np.unpackbits(got, bitorder="little")[: px * py * pz], want.reshape(-1),
                                      err_msg=f"p={p}")


@pytest.fixture(scope="module")
def sparse_store(tmp_path_factory):
    """Three short segments far apart in a 32^3 grid: macro cells of 2 voxels leap up to 8."""
    grid = cube_grid(32, 8)
    lines = [((2.2, 3.1, 2.7), (5.9, 4.4, 3.3), 0.05), ((20.5, 27.0, 16.2), (24.1, 25.3, 18.8), 0.05),
             ((29.0, 6.2, 28.4), (29.7, 9.9, 25.1), 0.05)]
    return build_store(tmp_path_factory.mktemp("sparse") / "sparse.avr", [grid], {"lines": lines},
                       sun_scene((0.0, -0.6, 0.8)))


def test_space_leaping_draws_the_same_image_for_every_cell_size(rt, sparse_store):
    """Skipping and leaping change no sample that could be non-zero: macro cells of 2, 3, 5
    and 8 voxels (leaps of up to 8 cells, cubes cut by the grid's faces) give the same bytes,
    within float32 of the reference without skipping."""
    cams = (Camera((40.0, -25.0, 30.0), (16, 16, 16), fov_deg=45, width=48, height=40),
            Camera((16.3, -60.0, 16.1), (16.3, 16.0, 16.1), projection="orthographic", ortho_height=34.0,
                   width=37, height=41))
    for cam in cams:
        images = {}
        for cs in (2, 3, 5, 8):
            s = RenderSettings(background=(0.1, 0.2, 0.3, 1.0), transfer=OpacityTransfer(50.0), cell_size=cs)
            r = Renderer(sparse_store, rt)
            images[cs] = r.render(cam, s).image
            if cs == 2:
                assert leap_distances(r.region.cells.any(axis=0)).max() >= 4  # real leaps
                want = raycast_reference(r.volume(), r.region.origin, r.region.h, cam, s)
                np.testing.assert_allclose(images[cs], want, rtol=0, atol=1e-4)
                assert np.abs(want - np.float32(s.background)).max() > 0.05  # the lines are really there
        for cs, img in images.items():
            assert np.array_equal(img, images[2]), cs


@pytest.mark.parametrize("store_name", ["sparse_store", "line_store", "two_type_store"])
def test_ray_packets_draw_the_scalar_kernels_image(rt, request, store_name):
    """avr_raycast_x8 (8 rays a work-item, explicit vectors) against avr_raycast, bit for bit:
    widths that leave lanes past the edge, both projections, early ray termination within
    a packet, cell sizes from 2 (long leaps) to 8, float16 and float32 volumes; the packets
    read empty corner cubes (corner_bits) from an empty voxel instead, of the visible line
    types only (a type hidden, then shown again: the renderer's bits follow)."""
    store = request.getfixturevalue(store_name)
    cams = (Camera((40.0, -25.0, 30.0), (16, 16, 16), fov_deg=50, width=37, height=29),
            Camera((16.3, -60.0, 16.1), (16.3, 16.0, 16.1), projection="orthographic", ortho_height=34.0,
                   width=21, height=9),
            Camera((8.0, -30.0, 8.5), (8.0, 8.5, 8.5), fov_deg=30, width=64, height=17))
    settings = [RenderSettings(background=(0.1, 0.2, 0.3, 1.0), transfer=OpacityTransfer(50.0), cell_size=2),
                RenderSettings(transfer=OpacityTransfer(400.0), alpha_stop=0.3, step=0.37, cell_size=3),
                RenderSettings(background=(0.0, 0.0, 0.0, 0.0), volume_dtype="float32", cell_size=8)]
    if store_name == "two_type_store":
        hide_b = {"b": TypeStyle(visible=False)}
        settings = [settings[0].with_(styles=hide_b), settings[0], settings[1].with_(styles=hide_b)]
    r = Renderer(store, rt, explicit_vectors=True, compile_behind=False)
    lit = 0
    for s in settings:
        r.prepare(s)
        for cam in cams:
            r.evaluate(cam, s)  # one volume, both ray casters
            a = r.raycast(cam, s)[0]
            assert r.last_raycast_kernel == "avr_raycast_x8"
            r.explicit_vectors = False
            b = r.raycast(cam, s)[0]
            assert r.last_raycast_kernel == "avr_raycast"
            r.explicit_vectors = True
            assert np.array_equal(a, b), (cam, s)
            lit += int((np.abs(a - np.float32(s.background)).max(axis=-1) > 1e-3).sum())
    assert lit > 50  # the lines are really in the pictures


@pytest.fixture(scope="module")
def two_type_store(tmp_path_factory):
    """Two line types crossing in a 32^3 grid, each with voxels the other lacks."""
    grid = cube_grid(32, 8)
    segs = {"a": [((3.2, 4.1, 5.7), (28.9, 26.4, 20.3), 0.05)], "b": [((25.5, 3.0, 12.2), (6.1, 29.3, 14.8), 0.05),
                                                                    ((16.0, 16.5, 2.5), (16.5, 15.0, 29.0), 0.04)]}
    return build_store(tmp_path_factory.mktemp("two") / "two.avr", [grid], segs, sun_scene((0.0, -0.6, 0.8)))


@pytest.mark.parametrize("vectors", [True, False])
def test_a_renderer_s_later_frames_are_a_fresh_renderer_s(rt, sparse_store, vectors):
    """The device image is kept between frames of one size (a new buffer's page faults cost
    3 ms of a 512x512 frame): every pixel of every frame is drawn anew, by either ray caster,
    whatever the frame before it showed, and a new size takes a new buffer."""
    cams = [Camera((40.0, -25.0, 30.0), (16, 16, 16), fov_deg=45, width=40, height=24),
            Camera((-30.0, 35.0, 10.0), (16, 16, 16), fov_deg=30, width=40, height=24),
            Camera((16.3, -60.0, 16.1), (16.3, 16.0, 16.1), projection="orthographic", ortho_height=34.0,
                   width=21, height=9)]
    s = RenderSettings(background=(0.1, 0.2, 0.3, 1.0), transfer=OpacityTransfer(50.0))
    kept = Renderer(sparse_store, rt, explicit_vectors=vectors, compile_behind=False)
    for cam in cams:
        got = kept.render(cam, s).image
        want = Renderer(sparse_store, rt, explicit_vectors=vectors, compile_behind=False).render(cam, s).image
        assert np.array_equal(got, want)
    assert not np.array_equal(*(Renderer(sparse_store, rt).render(c, s).image for c in cams[:2]))


def test_ray_packets_where_their_offsets_reach(rt, line_store):
    """The packets' brick offsets are 32-bit: a padded volume of 2^31 voxels or more (a region
    of 1290^3) takes the scalar kernel; ``explicit_vectors`` overrides the device's default."""
    from types import SimpleNamespace

    small, big = SimpleNamespace(dims=np.array([89, 89, 256])), SimpleNamespace(dims=np.array([1290, 1290, 1290]))
    assert Renderer(line_store, rt, explicit_vectors=True).raycast_kernel_name(small) == "avr_raycast_x8"
    assert Renderer(line_store, rt, explicit_vectors=True).raycast_kernel_name(big) == "avr_raycast"
    assert Renderer(line_store, rt, explicit_vectors=False).raycast_kernel_name(small) == "avr_raycast"
    default = "avr_raycast_x8" if rt.info.is_cpu else "avr_raycast"
    assert Renderer(line_store, rt).raycast_kernel_name(small) == default


@pytest.fixture(scope="module")
def half_store(tmp_path_factory):
    """Two line types, float16, on a 13^3 grid of 4^3 blocks (border blocks on three sides)."""
    grid = Grid((0.0, 0.0, 0.0), 1.0, (13, 13, 13), 4)
    segs = {"a": [line_x(grid, 6.5, 6.3, 0.01)], "b": [((0.2, 0.3, 0.4), (12.5, 12.1, 11.7), 0.02)]}
    path = tmp_path_factory.mktemp("half") / "half.avr"
    return build_store(path, [grid], segs, sun_scene((0.0, -0.6, 0.8)), precision="float16")


def test_half_values_on_device_equal_widened_values(rt, half_store):
    """float16 values scaled in the kernel give the volume of host-widened ones, and the reference's."""
    cam = Camera((30.0, -20.0, 25.0), (6, 6, 6), width=8, height=8)
    roi = ((1.5, 0.0, 2.0), (11.0, 13.0, 12.5))  # cuts blocks on every axis
    for settings in (RenderSettings(volume_dtype="float32"), RenderSettings(volume_dtype="float32", roi=roi)):
        vols, regions = [], []
        for vdt in ("stored", "float32"):
            r = Renderer(half_store, rt, value_dtype=vdt)
            r.prepare(settings)
            r.evaluate(cam, settings)
            vols.append(r.volume())
            regions.append(r.region)
            want = evaluate_reference(r.region, cam, settings)
            # float32 sums of ~40 terms as in test_evaluation_kernel_matches_numpy: 1e-5 relative.
            assert np.max(np.abs(vols[-1] - want)) <= 1e-5 * np.abs(want).max(), vdt
        assert regions[0].value.dtype == np.float16 and regions[1].value.dtype == np.float32
        assert len(regions[0].types) == 2 and regions[0].n_entries > 0
        np.testing.assert_array_equal(regions[0].values_float32(), regions[1].values_float32())
        # The same float32 products (a power-of-two scale multiplies exactly), added in
        # another order on a CPU (evaluate.cl's 8-lane row sums): 1e-6 relative.
        assert np.max(np.abs(vols[0] - vols[1])) <= 1e-6 * np.abs(vols[1]).max()


@pytest.mark.parametrize("order", [1, 2, 3, 4, 6, 8])
def test_row_sums_of_every_length_equal_the_scalar_sums(rt, tmp_path, order):
    """The vector row sums of float16 values (``explicit_vectors``, a CPU's default: a slot's
    rows as one run, 16 lanes whose basis values AVX-512's permute picks, where the device
    compiles for AVX-512, else 8 lanes a row; and 8 lanes asked for) against the scalar sums and the same values as float32, all
    against the float64 reference, on rows shorter than a vector, of one vector and a tail, of
    more than 16 (order 4 on), with basis indices past 32 (order 6: the permute's second
    table) and past 64 (order 8: 8 lanes whatever was asked), and a buffer whose first rows
    end before its eighth coefficient; with the basis per voxel and per block."""
    grid = Grid((0.0, 0.0, 0.0), 1.0, (9, 9, 9), 4)
    segs = {"a": [line_x(grid, 4.5, 4.3, 0.01), ((0.2, 0.3, 0.4), (8.5, 8.1, 7.7), 0.02)]}
    store = build_store(tmp_path / "rows.avr", [grid], segs, sun_scene((0.0, -0.6, 0.8)), order=order,
                        precision="float16")
    cam = Camera((30.0, -20.0, 25.0), (4, 4, 4), width=8, height=8)
    for mode in ("voxel", "block"):  # the basis per voxel (a private row) or per block (global rows)
        s = RenderSettings(volume_dtype="float32", transfer=OpacityTransfer(20.0), evaluation=mode)
        vols = {}
        for vdt in ("stored", "float32"):
            for lanes in (16, 8, 0):
                r = Renderer(store, rt, value_dtype=vdt, explicit_vectors=lanes > 0)
                r.kernels.row_lanes = lanes or 16
                r.prepare(s)
                r.evaluate(cam, s)
                vols[vdt, lanes] = r.volume()
                want = evaluate_reference(r.region, cam, s)
                assert np.max(np.abs(vols[vdt, lanes] - want)) <= 1e-5 * np.abs(want).max(), (mode, vdt, lanes)
    lengths = np.diff(r.region.offsets.astype(np.int64))
    assert lengths.max() == (order + 1) ** 2 and 0 < np.count_nonzero(lengths) and lengths.min() < 8
    assert lengths.max() > 16 or order < 4
    assert r.region.offsets[2] < 8 or order > 1  # order 1: rows of 4 from the buffer's start
    top = np.abs(vols["float32", 0]).max()
    assert top > 1e-3
    for key, vol in vols.items():  # the same products, added in another order: a few ulp
        assert np.max(np.abs(vol - vols["float32", 0])) <= 1e-6 * top, key
    assert not np.array_equal(vols["stored", 16], vols["stored", 0]) or order < 2  # the vectors ran


def test_threaded_load_equals_serial_load(half_store):
    """The thread pool changes nothing: every array of the region is identical."""
    lo, hi = np.array([1, 0, 2]), np.array([11, 13, 13])
    a = load_region(half_store, 0, lo, hi, 4, threads=1)
    b = load_region(half_store, 0, lo, hi, 4, threads=4)
    for name in ("entry_voxel", "entry_block", "entry_slot", "offsets", "lm", "value", "coef_scale", "cells",
                 "block_centres"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_renderer_refuses_corrupt_block_before_using_it(rt, tmp_path):
    """A flipped byte in one block's values stops the render with the file's name (threaded load)."""
    grid = Grid((0.0, 0.0, 0.0), 1.0, (12, 12, 12), 4)
    store = build_store(tmp_path / "c.avr", [grid], {"lines": [line_x(grid, 6.5, 6.5, 0.01)]}, sun_scene())
    rec = max(store.blocks(0), key=lambda r: r.bytes)
    p = store.path / rec.path
    data = bytearray(p.read_bytes())
    data[-200] ^= 0x10  # inside the last arrays' data, not the zip structure
    p.write_bytes(bytes(data))
    with pytest.raises(StoreError, match=re.escape(str(p))):
        Renderer(open_store(store.path), rt).render(None, RenderSettings())


def test_float16_volume_close_to_float32(rt, line_store):
    cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=16, height=16)
    s = RenderSettings(transfer=OpacityTransfer(50.0), volume_dtype="float32")
    a = Renderer(line_store, rt).render(cam, s).image
    b = Renderer(line_store, rt).render(cam, s.with_(volume_dtype="float16")).image
    # half precision: relative 2**-11 per voxel component, compounded over a few samples.
    np.testing.assert_allclose(b, a, rtol=0, atol=2e-3)


def test_result_metadata_reproduces_settings(rt, line_store):
    cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=8, height=6)
    s = RenderSettings(styles={"lines": TypeStyle(2.0, (1, 0.5, 0.25))}, transfer=OpacityTransfer(2.0, ((0, 0), (1, 0.5))))
    res = Renderer(line_store, rt).render(cam, s)
    meta = json.loads(json.dumps(res.metadata()))
    assert Camera.from_dict(meta["camera"]) == cam
    assert RenderSettings.from_dict(meta["settings"]) == s
    assert set(res.timings) >= {"evaluate_ms", "raycast_ms", "load_ms"}


def test_perspective_render_puts_a_voxel_where_the_camera_projects_it(rt, tmp_path):
    """A short segment inside one voxel shows up at the camera's projection of that voxel's centre."""
    grid = cube_grid(12, 4)
    store = build_store(tmp_path / "dot.avr", [grid], {"lines": [((5.2, 7.5, 3.5), (5.8, 7.5, 3.5), 0.05)]},
                        sun_scene())
    cam = Camera((20.0, -14.0, 16.0), (6, 6, 6), fov_deg=35, width=64, height=48)
    img = Renderer(store, rt).render(cam, RenderSettings(background=TRANSPARENT, transfer=OpacityTransfer(100.0))).image
    a = img[..., 3].astype(np.float64)
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width] + 0.5
    centroid = np.array([np.sum(a * cols), np.sum(a * rows)]) / a.sum()
    (want, _) = cam.project(np.array([[5.5, 7.5, 3.5]]))
    # The voxel's footprint is symmetric about its centre only to first order under
    # perspective (a few pixels wide here): a tenth of a pixel.
    np.testing.assert_allclose(centroid, want[0], rtol=0, atol=0.1)


# ---------------------------------------------------------------------------- image files


def _test_image(rng, h=13, w=21):
    a = rng.uniform(0, 1, (h, w, 1))
    a[0, :4] = 0.0
    a[1, :4] = 1.0
    rgb = rng.uniform(0, 1, (h, w, 3)) * a  # premultiplied
    return np.concatenate([rgb, a], axis=2).astype(np.float32)


META = {"camera": {"eye": [1.0, 2.0, 3.0]}, "settings": {"step": 0.5, "name": "ünïcode"}, "store": "/x/y.avr"}


def test_png_round_trip_with_metadata(rng, tmp_path):
    from PIL import Image

    from avrcl.io.imageio import from_srgb8, read_image, read_png, to_srgb8, write_png

    img = _test_image(rng)
    p = tmp_path / "a.png"
    write_png(p, img, META)
    px, meta = read_png(p)
    assert meta == META
    np.testing.assert_array_equal(px, to_srgb8(img))
    # An independent decoder agrees on pixels and sees the text chunk.
    with Image.open(p) as im:
        assert im.mode == "RGBA"
        np.testing.assert_array_equal(np.asarray(im), px)
        assert json.loads(im.text["avrcl"]) == META
    # Back to linear premultiplied: rounding is half a step (0.5/255) in encoded units; the
    # sRGB decoder's slope is at most 2.4/1.055 = 2.28, so straight colour is off by at most
    # 1.14/255, and premultiplying by an alpha itself off by 0.5/255 adds that much: 1.7/255.
    lin, _ = read_image(p)
    np.testing.assert_allclose(lin, img, rtol=0, atol=1.7 / 255)
    np.testing.assert_array_equal(to_srgb8(from_srgb8(px)), px)  # the 8-bit values are fixed points


def test_png_reader_handles_every_filter(rng, tmp_path):
    """Pillow's writer picks filters adaptively; the reader must undo all five."""
    from PIL import Image

    from avrcl.io.imageio import read_png

    px = rng.integers(0, 256, (17, 23, 4), dtype=np.uint8)
    px[:, :10] = np.linspace(0, 255, 10, dtype=np.uint8)[None, :, None]  # smooth part: Sub/Paeth
    p = tmp_path / "pil.png"
    Image.fromarray(px, "RGBA").save(p, optimize=True)
    got, meta = read_png(p)
    assert meta == {}
    np.testing.assert_array_equal(got, px)
    Image.fromarray(px[..., :3], "RGB").save(tmp_path / "rgb.png")
    got3, _ = read_png(tmp_path / "rgb.png")
    np.testing.assert_array_equal(got3[..., :3], px[..., :3])
    assert np.all(got3[..., 3] == 255)


def test_exr_round_trip_with_metadata(rng, tmp_path):
    from avrcl.io.imageio import read_exr, read_image, write_exr

    img = _test_image(rng) * np.float32(3.5)  # linear float: values above 1 survive
    p = tmp_path / "a.exr"
    write_exr(p, img, META)
    got, meta = read_exr(p)
    assert meta == META
    np.testing.assert_array_equal(got, img)  # float32, lossless ZIP
    assert np.array_equal(read_image(p)[0], img)


def test_bad_image_paths(tmp_path):
    from avrcl.io.imageio import ImageFormatError, read_png, write_image

    with pytest.raises(ImageFormatError, match="extension"):
        write_image(tmp_path / "x.jpg", np.zeros((2, 2, 4), np.float32))
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(ImageFormatError, match="not a PNG"):
        read_png(tmp_path / "bad.png")


# ---------------------------------------------------------------------------------- CLI


def _cli(argv):
    import argparse

    from avrcl.cli.render import configure_render, render_command

    p = argparse.ArgumentParser()
    p.add_argument("--device", default=None)
    configure_render(p)
    return render_command(p.parse_args(argv))


def test_cli_renders_and_reproduces_from_metadata(rt, line_store, tmp_path, capsys):
    from avrcl.io.imageio import read_exr, read_png

    out = tmp_path / "a.png"
    assert _cli([str(line_store.path), "-o", str(out), "--size", "24x16", "--type", "lines:scale=2,tint=1:0.5:0.2",
                 "--opacity-scale", "40", "--background", "0.1,0.1,0.1", "--timings"]) == 0
    timings = json.loads(capsys.readouterr().out)
    assert timings["evaluate_ms"] >= 0 and timings["raycast_ms"] > 0
    px, meta = read_png(out)
    assert px.shape == (16, 24, 4)
    assert meta["settings"]["styles"]["lines"]["scale"] == 2.0
    assert meta["settings"]["transfer"]["scale"] == 40.0
    assert meta["store"] == str(line_store.path.resolve())
    # --like IMAGE renders the same image again (to EXR this time).
    out2 = tmp_path / "b.exr"
    assert _cli([str(line_store.path), "-o", str(out2), "--like", str(out)]) == 0
    again, meta2 = read_exr(out2)
    assert meta2["camera"] == meta["camera"] and meta2["settings"] == meta["settings"]
    cam = Camera.from_dict(meta["camera"])
    direct = Renderer(line_store, rt).render(cam, RenderSettings.from_dict(meta["settings"])).image
    np.testing.assert_array_equal(again, direct)  # same computation, same bits
    assert np.abs(direct - np.float32([0.1, 0.1, 0.1, 1.0])).max() > 0.05


def test_first_image_keeps_its_programs_binaries_and_they_draw_it_again(rt, line_store, tmp_path):
    """The stages keep their programs' binaries when the process exits (issue 18: not on
    the first image's path); a later process makes its programs from them and draws the
    same bytes as this one."""
    import os
    import subprocess
    import sys

    from avrcl.ocl.program import BINARY_CACHE

    # avrcl keeps binaries on PoCL only (other drivers cache their own builds): there,
    # none may appear, and the images must still agree.
    kept = 1 if rt.info.is_pocl else 0  # the render program: both stages' kernels
    cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=19, height=17)
    want = Renderer(line_store, rt).render(cam, RenderSettings()).image
    code = ("import sys, numpy as np\n"
            "from avrcl.core.camera import Camera\n"
            "from avrcl.ocl import get_runtime\n"
            "from avrcl.render import Renderer, RenderSettings\n"
            "from avrcl.store import open_store\n"
            "cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=19, height=17)\n"
            "img = Renderer(open_store(sys.argv[1]), get_runtime()).render(cam, RenderSettings()).image\n"
            "np.save(sys.argv[2], img)\n")
    env = {**os.environ, "POCL_CACHE_DIR": str(tmp_path / "pocl")}
    for i in range(2):  # from source (binaries kept at exit), then from the binaries
        out = subprocess.run([sys.executable, "-c", code, str(line_store.path), str(tmp_path / f"{i}.npy")],
                             env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert len(list((tmp_path / "pocl" / BINARY_CACHE).glob("*.bin"))) == kept
        assert np.array_equal(np.load(tmp_path / f"{i}.npy"), want)


def test_binaries_kept_later_are_kept_by_keep_binaries(rt, tmp_path, monkeypatch):
    """A build inside ``binaries_kept_later`` leaves its binary to ``keep_binaries``."""
    from avrcl.ocl.program import BINARY_CACHE, binaries_kept_later, build, keep_binaries

    kept = 1 if rt.info.is_pocl else 0  # PoCL only: other drivers cache their own builds
    monkeypatch.setenv("POCL_CACHE_DIR", str(tmp_path))
    source = f"__kernel void k(__global float *x) {{ x[0] = {np.random.default_rng().integers(1 << 30)}.0f; }}"
    with binaries_kept_later() as pending:
        build(rt, source, [])
    assert len(pending) == kept and not list(tmp_path.glob(f"{BINARY_CACHE}/*.bin"))
    keep_binaries(pending)
    assert not pending and len(list(tmp_path.glob(f"{BINARY_CACHE}/*.bin"))) == kept


_RENDER_BUILDS = """
import json, sys
from avrcl import open_store
from avrcl.core import progress
from avrcl.ocl import get_runtime
from avrcl.render.renderer import Renderer

rt = get_runtime(None)
events = []
progress.BUILD_LISTENERS.append(lambda event, detail: events.append([event, detail.get("how")]))
Renderer(open_store(sys.argv[1]), rt).render()
print(json.dumps([how for event, how in events if event == "done"]))
"""


_WARM_THEN_RENDER = """
import json, sys
from pathlib import Path
import numpy as np
import avrcl.render.renderer as renderer
from avrcl import open_store
from avrcl.ocl import get_runtime

rt = get_runtime(None)
store = open_store(sys.argv[1])
renderer.Renderer(store, rt).warm()
warmed = sorted(str(p) for p in Path(sys.argv[2]).rglob("*.so"))
images = []
for items in (renderer.launch_items, lambda n, wg: max(-(-2**16 // wg), -(-n // wg) + 1) * wg):
    renderer.launch_items = items  # the second as a store of 2^16 entries or more launches it
    images.append(renderer.Renderer(store, rt).render().image)
print(json.dumps({"new": sorted(set(str(p) for p in Path(sys.argv[2]).rglob("*.so")) - set(warmed)),
                  "same": bool(np.array_equal(*images))}))
"""


def test_warm_compiles_the_evaluation_for_grids_of_every_width(line_store, tmp_path):
    """PoCL compiles a kernel anew for grids of 2^16 work-items or more: :meth:`Renderer.warm`
    launches the evaluation both ways, so that neither a small store's first render nor a
    large one's compiles anything (a large store's launch imitated by launching the line
    store's evaluation over more work-items, which return at once)."""
    import json
    import os
    import subprocess
    import sys

    cache = tmp_path / "cache"
    out = subprocess.run([sys.executable, "-c", _WARM_THEN_RENDER, str(line_store.path), str(cache)], check=True,
                         env={**os.environ, "POCL_CACHE_DIR": str(cache)}, capture_output=True, text=True).stdout
    got = json.loads(out)
    assert got == {"new": [], "same": True}


_AHEAD_THEN_RENDER = """
import json, sys
from pathlib import Path
from avrcl import open_store
from avrcl.ocl import get_runtime
from avrcl.render import Renderer, RenderSettings

def evaluation_kernels():
    # compiled for a work-group size (PoCL also writes a 0-0-0 one at the build)
    return sorted(str(p) for p in Path(sys.argv[2]).rglob("*.so")
                  if "avr_evaluate" in str(p) and "/0-0-0" not in str(p))

rt = get_runtime(None)
r = Renderer(open_store(sys.argv[1]), rt, compile_behind=False)
s = RenderSettings()
estimate = r._entries_estimate(s)
r.kernels.compile_ahead(r._manifest_defines(s), r.raycast_kernel_name(None), False, estimate).join()
ahead = evaluation_kernels()
r.render(None, s)
print(json.dumps({"estimate": estimate, "entries": int(r.region.n_entries), "ahead": ahead,
                  "after": evaluation_kernels(), "roi": r._entries_estimate(RenderSettings(roi=((0, 0, 0), (1, 1, 1))))}))
"""


def test_the_first_frame_s_evaluation_compiles_while_the_region_loads(line_store, tmp_path):
    """``compile_ahead`` compiles the evaluation for the grid the region's entry count needs
    (from the manifest's voxel counts, a lower bound of the entries), before the ray caster:
    the first render then compiles no evaluation kernel of its own. A region of interest
    gives no estimate."""
    import json
    import os
    import subprocess
    import sys

    cache = tmp_path / "cache"
    out = subprocess.run([sys.executable, "-c", _AHEAD_THEN_RENDER, str(line_store.path), str(cache)], check=True,
                         env={**os.environ, "POCL_CACHE_DIR": str(cache)}, capture_output=True, text=True).stdout
    got = json.loads(out)
    assert 0 < got["estimate"] <= got["entries"] < 2**16
    assert got["ahead"] and got["after"] == got["ahead"]
    assert got["roi"] is None


def test_the_entries_estimate_names_a_grid_class_only_where_the_bounds_agree(rt, line_store, monkeypatch):
    """A block holds at least its largest line type's voxel count and at most their sum: the
    estimate is the lower bound where both bounds are on one side of 2^16 and not within a
    work-group (256) under it, where a launch's rounding could carry them over; else None."""
    from types import SimpleNamespace

    r = Renderer(line_store, rt)

    def with_blocks(*blocks: tuple[tuple[int, int, int], list[int]]) -> int | None:
        recs = [SimpleNamespace(block=b, voxels=v) for b, counts in blocks for v in counts]
        monkeypatch.setattr(r.store, "blocks", lambda level=0, type=None: recs)
        return r._entries_estimate(RenderSettings())

    assert with_blocks(((0, 0, 0), [100, 50]), ((1, 0, 0), [7])) == 107
    assert with_blocks(((0, 0, 0), [40000, 30000])) is None  # straddles 2^16
    assert with_blocks(((0, 0, 0), [65400]), ((1, 0, 0), [10])) is None  # just under it
    assert with_blocks(((0, 0, 0), [70000, 20000]), ((0, 1, 0), [5])) == 70005
    monkeypatch.undo()
    assert r._entries_estimate(RenderSettings()) > 0  # the real manifest


_TIERS = """
import json, sys
import numpy as np
from avrcl import open_store
from avrcl.core.camera import Camera
from avrcl.ocl import get_runtime
from avrcl.render import Renderer, RenderSettings

rt = get_runtime(None)
cam = Camera((30.0, -20.0, 25.0), (8, 8, 8), width=37, height=29)
r = Renderer(open_store(sys.argv[1]), rt, explicit_vectors=True)
kernels, images = [], []
for i in range(int(sys.argv[2])):
    images.append(r.render(cam, RenderSettings()).image)
    kernels.append(r.last_raycast_kernel)
    if i + 1 < int(sys.argv[2]):
        r.finish_compiling()
np.save(sys.argv[3], np.stack(images))
print(json.dumps(kernels))
"""


def test_a_freshly_compiled_program_draws_first_with_the_scalar_kernel_then_the_packets(rt, line_store, tmp_path):
    """``compile_behind``: on a cold kernel cache the first frame is drawn by the scalar ray
    caster while a thread compiles the packets; the next frame takes them, the same bytes.
    A process that ends after its first frame still leaves the packets compiled: the next
    one takes them at once and compiles nothing."""
    import json
    import os
    import subprocess
    import sys

    def run(cache: Path, frames: int) -> tuple[list[str], np.ndarray]:
        out = subprocess.run([sys.executable, "-c", _TIERS, str(line_store.path), str(frames),
                              str(tmp_path / "img.npy")], check=True,
                             env={**os.environ, "POCL_CACHE_DIR": str(cache)}, capture_output=True, text=True)
        return json.loads(out.stdout), np.load(tmp_path / "img.npy")

    # PoCL only says that it compiled a program from source; elsewhere the packets go first
    fresh = "avr_raycast" if rt.info.is_pocl else "avr_raycast_x8"
    kernels, images = run(tmp_path / "one", 2)
    assert kernels == [fresh, "avr_raycast_x8"] and np.array_equal(images[0], images[1])
    cache = tmp_path / "two"
    kernels, first = run(cache, 1)  # like `avrcl render`: one image, then exit
    assert kernels == [fresh]
    compiled = set(cache.rglob("*.so"))  # PoCL's kernels compiled for a work-group size
    kernels, again = run(cache, 1)
    assert kernels == ["avr_raycast_x8"] and np.array_equal(again, first)
    assert set(cache.rglob("*.so")) == compiled


def test_threads_compiling_behind_are_joined_at_exit(tmp_path):
    """A process whose last frame started the packets' compile waits for it at exit, rather
    than ending with a thread inside the compiler (a daemon thread is not waited for)."""
    import subprocess
    import sys

    done = tmp_path / "done"
    code = ("import sys, threading, time\n"
            "from avrcl.render import programs\n"
            "def work():\n"
            "    time.sleep(0.5)\n"
            "    open(sys.argv[1], 'w').close()\n"
            "t = threading.Thread(target=work, daemon=True)\n"
            "t.start()\n"
            "programs.join_at_exit(t)\n")
    subprocess.run([sys.executable, "-c", code, str(done)], check=True)
    assert done.exists()


@pytest.mark.slow
def test_preprocess_builds_the_render_kernels_ahead(tmp_path):
    """``avrcl preprocess`` leaves the kernels of a default render of its store built, and
    compiled for the work-group sizes the render launches them with: a first render in a
    fresh process with the same (new) PoCL cache compiles nothing, where one with another
    empty cache compiles both."""
    import json
    import os
    import subprocess
    import sys

    src = tmp_path / "s.npy"
    generate("spirals", 3000, 1, src)
    env = {**os.environ, "POCL_CACHE_DIR": str(tmp_path / "cache")}
    subprocess.run([sys.executable, "-m", "avrcl", "preprocess", str(src), "--scene", "spirals", "--resolution",
                    "24", "--block-size", "8", "--workers", "1", "-o", str(tmp_path / "s.avr")],
                   check=True, env=env, capture_output=True)

    def render_builds(cache: str) -> list[str]:
        out = subprocess.run([sys.executable, "-c", _RENDER_BUILDS, str(tmp_path / "s.avr")], check=True,
                             env={**env, "POCL_CACHE_DIR": cache}, capture_output=True, text=True).stdout
        return json.loads(out)

    def compiled(cache: str) -> set[str]:  # PoCL's kernels compiled for a work-group size
        return {str(p) for p in Path(cache).rglob("*.so")}

    before = compiled(str(tmp_path / "cache"))
    assert "pocl compile" not in render_builds(str(tmp_path / "cache"))
    # nor a kernel for its work-group size (PoCL does that at a kernel's first launch)
    assert before and compiled(str(tmp_path / "cache")) == before
    assert render_builds(str(tmp_path / "empty")).count("pocl compile") == 1  # one program, both stages
    assert len(compiled(str(tmp_path / "empty"))) >= 2
