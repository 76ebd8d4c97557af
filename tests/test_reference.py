"""The ground-truth tube renderer (avrcl/analysis/reference.py, kernels/tubes.cl) against analytic
results and float64 brute force."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from avrcl.analysis.reference import (
    TubeRenderer,
    cylinder_hit_numpy,
    default_camera,
    footprints,
    phong_numpy,
    render_tubes_numpy,
)
from avrcl.cli.analysis import configure_reference, reference_command
from avrcl.core.camera import Camera
from avrcl.core.scene import Light, Material, Scene
from avrcl.core.segments import make_segments

pytestmark = pytest.mark.opencl

RED = Material(ambient=(0.2, 0.03, 0.02), diffuse=(0.85, 0.12, 0.1), specular=(0.35, 0.35, 0.35), shininess=24.0)
GREEN = Material(ambient=(0.02, 0.2, 0.03), diffuse=(0.1, 0.8, 0.15), specular=(0.5, 0.5, 0.5), shininess=0.0)
HEADLIT = Scene(materials=(RED, GREEN), lights=(Light.ambient_light((0.3, 0.3, 0.3)), Light.headlight()),
                line_types=("a", "b"))
MIXED = Scene(materials=(RED, GREEN),
              lights=(Light.ambient_light((0.2, 0.25, 0.3)), Light.headlight((0.6, 0.6, 0.6)),
                      Light.sun((0.3, -0.8, 0.5), (0.7, 0.6, 0.5)),
                      Light("directional", (0.4, 0.5, 0.6), (0.6, 0.3, 0.74), "eye")),
              line_types=("a", "b"))
CLEAR = (0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def renderers(rt):
    cache: dict[int, TubeRenderer] = {}

    def get(n: int) -> TubeRenderer:
        if n not in cache:
            cache[n] = TubeRenderer(rt, n)
        return cache[n]

    return get


def ortho_side_camera(w: int, h: int, pitch: float = 1.0) -> Camera:
    """Looking along +y at the origin, screen right = +x, screen up = +z, ``pitch`` world/pixel."""
    return Camera((0.0, -50.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), "orthographic",
                  ortho_height=h * pitch, width=w, height=h)


# ---------------------------------------------------------------------- intersection


@pytest.mark.parametrize("n", [1, 2, 2**10 - 5, 2**12 + 5])
def test_ray_cylinder_kernel_matches_float64(rt, rng, n):
    import pyopencl as cl

    # Cylinders around the origin region, rays from a few units away aimed near them: about
    # half hit, with every angle between ray and axis, some from inside the infinite cylinder.
    c = rng.uniform(-1, 1, (n, 3))
    T = rng.standard_normal((n, 3))
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    hl = rng.uniform(0.05, 1.0, n)
    r = 10 ** rng.uniform(-3, -0.5, n)
    o = c + rng.standard_normal((n, 3)) * 3.0
    aim = c + T * rng.uniform(-1.3, 1.3, (n, 1)) * hl[:, None] + rng.standard_normal((n, 3)) * r[:, None]
    d = aim - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p0, p1 = c - T * hl[:, None], c + T * hl[:, None]
    t64, n64 = cylinder_hit_numpy(o, d, p0, p1, r)

    f4 = lambda a, w: np.concatenate([a, np.broadcast_to(w, (len(a),))[:, None]], 1).astype(np.float32)  # noqa: E731
    mf = cl.mem_flags
    bufs = [cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
            for x in (f4(o, 0), f4(d, 0), f4(c, hl), f4(T, r))]
    out = np.empty((n, 4), np.float32)
    ob = cl.Buffer(rt.context, mf.WRITE_ONLY, out.nbytes)
    prg = TubeRenderer(rt, 1).built.program
    cl.Kernel(prg, "tube_hit")(rt.queue, (n,), None, *bufs, ob, np.int32(n))
    cl.enqueue_copy(rt.queue, out, ob)
    t32, n32 = out[:, 3].astype(np.float64), out[:, :3].astype(np.float64)

    # Cases within float32 reach of a decision boundary (grazing the radius, an end of the
    # segment, or t = 0) may go either way: margins of 1e-4 relative are ~400 float32 ulp of
    # the inputs' rounding, far beyond it.
    w = o - c
    dp = d - np.sum(d * T, 1)[:, None] * T
    wp = w - np.sum(w * T, 1)[:, None] * T
    a = np.sum(dp * dp, 1)
    h = np.linalg.norm(wp - (np.sum(wp * dp, 1) / a)[:, None] * dp, axis=1)
    t_in = np.where(np.isfinite(t64), t64, 0.0)
    s = np.abs(np.sum((w + t_in[:, None] * d) * T, 1))
    ambiguous = (np.abs(h - r) < 1e-4 * r + 1e-6) | ((np.abs(s - hl) < 1e-4 * hl + 1e-6) & np.isfinite(t64))
    sure = ~ambiguous
    assert np.array_equal(np.isfinite(t32[sure]), np.isfinite(t64[sure]))
    assert sure.mean() > 0.95
    hit = sure & np.isfinite(t64)
    if n > 100:
        assert 0.2 < hit.mean() < 0.8
    # t ~ 3 world units from O(1) float32 inputs: relative 1e-4 leaves a wide margin over the
    # ~1e-6 of the nearest-approach formulation (grazing hits excluded by sqrt's slope).
    graze = np.abs(h - r) < 1e-2 * r
    ok = hit & ~graze
    np.testing.assert_allclose(t32[ok], t64[ok], rtol=1e-4, atol=1e-5)
    # Normals: float32 of unit vectors built from a difference of size ~r; 1e-3 absolute.
    np.testing.assert_allclose(n32[ok], n64[ok], atol=1e-3)


def test_footprints_contain_the_projected_cylinder(rng):
    cam = Camera((3.0, -4.0, 2.5), (0.0, 0.0, 0.0), width=61, height=43, fov_deg=40.0)
    n = 300
    p0 = rng.uniform(-1, 1, (n, 3))
    p1 = p0 + rng.standard_normal((n, 3)) * 0.3
    r = 10 ** rng.uniform(-3, -0.7, n)
    fp = footprints(p0, p1, r, cam)
    # Points on each cylinder's surface: u along the axis, angle phi around it.
    axis = p1 - p0
    T = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    e1 = np.cross(T, rng.standard_normal((n, 3)))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(T, e1)
    u = rng.random((n, 200, 1))
    phi = rng.uniform(0, 2 * np.pi, (n, 200, 1))
    pts = (p0[:, None] + u * axis[:, None]
           + r[:, None, None] * (np.cos(phi) * e1[:, None] + np.sin(phi) * e2[:, None]))
    xy, depth = cam.project(pts)
    from avrcl.analysis.reference import segment_distance2

    d2 = segment_distance2(xy[..., 0], xy[..., 1], fp.c0[:, None], fp.c1[:, None])
    assert np.all(np.sqrt(d2) <= fp.radius[:, None])
    assert np.all(depth >= fp.zmin[:, None])
    # Not grossly loose either: under 4x the radius projected at the nearest depth, plus slack.
    assert np.all(fp.radius < 4 * r / (cam.pixel_pitch * np.minimum(depth.min(1), 1e9)) + 0.01)


# ------------------------------------------------------------------------ analytic images


@pytest.mark.parametrize("n_ss", [1, 4, 7])
def test_side_on_coverage_equals_projected_area(renderers, n_ss):
    # Axis along x through (0.3, 0, 0.17) (pixel units), ln = 23.4, r = 2.35: off the pixel
    # grid. The covered subsample count of an axis-aligned rectangle is within one
    # subsample row and column of its area: |err| <= (ln + 2r) N + 1 subsamples.
    W, H = 41, 27
    cam = ortho_side_camera(W, H)
    ln, r = 23.4, 2.35
    seg = make_segments([[0.3 - ln / 2, 0.0, 0.17]], [[0.3 + ln / 2, 0.0, 0.17]], r, 0)
    res = renderers(n_ss).render(seg, HEADLIT, cam, CLEAR)
    area = float(res.coverage.sum())  # pixel areas (pitch 1)
    bound = ((ln + 2 * r) * n_ss + 1) / n_ss**2
    assert abs(area - 2 * r * ln) <= bound
    np.testing.assert_array_equal(res.image[..., 3], res.coverage)  # alpha = coverage over a clear background


def test_oblique_coverage_equals_two_r_l_sin(renderers):
    # Tilted towards the viewer by 50 deg and turned 30 deg in the screen: AVR's area
    # 2 r ln |V_p| = 2 r ln sin(angle to V). Lattice points of a convex region differ from its
    # area by at most about its perimeter in lattice units (+1).
    W, H, N = 48, 40, 10
    cam = ortho_side_camera(W, H)
    ln, r = 30.0, 1.7
    tilt, turn = math.radians(50), math.radians(30)
    T = np.array([math.cos(tilt) * math.cos(turn), math.sin(tilt), math.cos(tilt) * math.sin(turn)])
    c = np.array([0.4, 0.0, -0.3])
    seg = make_segments([c - T * ln / 2], [c + T * ln / 2], r, 0)
    res = renderers(N).render(seg, HEADLIT, cam, CLEAR)
    sin_v = math.sqrt(1 - T[1] ** 2)
    want = 2 * r * ln * sin_v
    perimeter = 2 * (ln * sin_v + 2 * r)
    assert abs(float(res.coverage.sum()) - want) <= (perimeter * N + 1) / N**2


def test_headlight_shading_on_the_centre_line(renderers):
    # N = 1: the ray through a pixel centre on the axis meets the surface where n = V, so
    # I = A_m sum(ambient) + D_m + S_m exactly (H = V). float32: 1e-5.
    W, H = 33, 21
    want = np.asarray(RED.ambient) * 0.3 + np.asarray(RED.diffuse) + np.asarray(RED.specular)
    cam = ortho_side_camera(W, H)
    seg = make_segments([[-10.0, 0.0, 0.0]], [[10.0, 0.0, 0.0]], 3.0, 0)
    img = renderers(1).render(seg, HEADLIT, cam, CLEAR).image
    np.testing.assert_allclose(img[H // 2, W // 2, :3], want, atol=1e-5)
    # Perspective, eye on the perpendicular through the axis' middle, odd size: the centre
    # pixel's ray is that perpendicular, again n = V.
    pcam = Camera((0.0, -8.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), width=W, height=H, fov_deg=35.0)
    seg = make_segments([[-1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.3, 0)
    img = renderers(1).render(seg, HEADLIT, pcam, CLEAR).image
    np.testing.assert_allclose(img[H // 2, W // 2, :3], want, atol=1e-5)
    # Off the centre line the headlight falls off as cos: darker, never brighter.
    assert np.all(img[H // 2 - 1, W // 2, :3] < want)


def test_nearer_cylinder_wins_at_the_crossing(renderers):
    W, H = 31, 31
    cam = ortho_side_camera(W, H)
    for near_mat in (0, 1):
        for flip in (False, True):
            far_mat = 1 - near_mat
            # An X in the screen: one along x at depth y = -1, one along z at y = +1 (or swapped).
            ya, yb = (-1.0, 1.0) if near_mat == 0 else (1.0, -1.0)
            segs = make_segments([[-12, ya, 0], [0, yb, -12]], [[12, ya, 0], [0, yb, 12]], 2.0, [0, 1])
            if flip:
                segs = segs[::-1].copy()
            img = renderers(3).render(segs, HEADLIT, cam, CLEAR).image
            centre = img[H // 2, W // 2, :3]
            mats = HEADLIT.materials
            near_rgb = np.asarray(mats[near_mat].diffuse)
            far_rgb = np.asarray(mats[far_mat].diffuse)
            # The crossing pixel is (nearly) n = V: its colour is dominated by the near diffuse.
            assert np.argmax(centre) == np.argmax(near_rgb)
            assert np.argmax(centre) != np.argmax(far_rgb)


def test_perspective_shrinks_with_depth_orthographic_does_not(renderers):
    # Side-on cylinders at depths D and 2D: perspective coverage ~ 2 r ln / (pixel size at D)^2
    # and a quarter of it at 2D; orthographic coverage the same at both.
    W, H, N = 64, 48, 8
    ln, r = 1.0, 0.05

    def cov(cam: Camera, y: float) -> float:
        seg = make_segments([[-ln / 2, y, 0.0]], [[ln / 2, y, 0.0]], r, 0)
        return float(renderers(N).render(seg, HEADLIT, cam, CLEAR).coverage.sum())

    def lattice(px: float) -> float:
        # Covered subsamples of a (near-)rectangle of ln x 2r differ from its area by at most
        # about its perimeter in subsample units, + 1.
        return (2 * (ln + 2 * r) / px * N + 1) / N**2

    pcam = Camera((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), width=W, height=H, fov_deg=30.0)
    # Side-on at the eye's perpendicular the silhouette is a slightly bulging rectangle (the
    # tube's width is r / sqrt(D^2 - r^2) per unit depth, the ends subtend atan): 1e-3 relative.
    for depth, y in ((4.0, 0.0), (8.0, 4.0)):
        px = pcam.pixel_size(depth)
        assert abs(cov(pcam, y) - 2 * r * ln / px**2) <= lattice(px) + 2e-3 * 2 * r * ln / px**2
    ocam = ortho_side_camera(W, H, pitch=2.0 / H)
    assert cov(ocam, 0.0) == cov(ocam, 4.0)
    assert abs(cov(ocam, 0.0) - 2 * r * ln / (2.0 / H) ** 2) <= lattice(2.0 / H)


def test_empty_input_renders_the_background(renderers):
    cam = Camera((1.0, 2.0, 3.0), (0.0, 0.0, 0.0), width=19, height=11)
    bg = (0.2, 0.4, 0.6, 0.5)
    res = renderers(2).render(make_segments(np.zeros((0, 3)), np.zeros((0, 3)), 1.0), HEADLIT, cam, bg)
    assert res.image.shape == (11, 19, 4)
    np.testing.assert_array_equal(res.image, np.broadcast_to(np.float32([0.1, 0.2, 0.3, 0.5]), res.image.shape))
    assert not res.coverage.any()


def test_edge_aligned_n1_and_n4_agree_in_coverage_and_average(renderers):
    # Silhouette and ends on pixel boundaries: every pixel is wholly in or out, so N = 1 and
    # N = 4 have the same coverage exactly; N = 4 averages 16 normals per pixel, which the
    # float64 brute force reproduces (float32: 1e-5).
    W, H = 40, 32
    cam = ortho_side_camera(W, H)
    seg = make_segments([[-9.0, 0.0, 0.0]], [[7.0, 0.0, 0.0]], 3.0, 0)
    one = renderers(1).render(seg, HEADLIT, cam, CLEAR)
    four = renderers(4).render(seg, HEADLIT, cam, CLEAR)
    np.testing.assert_array_equal(one.coverage, four.coverage)
    assert set(np.unique(one.coverage)) == {0.0, 1.0}
    assert one.coverage.sum() == 16 * 6
    img4, _ = render_tubes_numpy(seg, HEADLIT, cam, 4, CLEAR)
    np.testing.assert_allclose(four.image, img4, atol=1e-5)
    assert not np.allclose(one.image, four.image, atol=1e-3)  # averaging changed the shading
    # Half a pixel further out, the silhouette splits pixel rows: N = 4 gives exactly 1/2.
    seg = make_segments([[-9.0, 0.0, 0.0]], [[7.0, 0.0, 0.0]], 3.5, 0)
    half = renderers(4).render(seg, HEADLIT, cam, CLEAR).coverage
    np.testing.assert_array_equal(half[12, 11:27], 0.5)
    np.testing.assert_array_equal(half[19, 11:27], 0.5)
    np.testing.assert_array_equal(half[13:19, 11:27], 1.0)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_kernel_image_matches_float64_brute_force(renderers, rng, projection):
    # Crossing, overlapping segments of both materials under four kinds of light. Pixels
    # agree to float32 precision except where a subsample lies within rounding of a
    # silhouette or of a depth tie: at most one subsample of 9, rarely.
    W, H, N = 37, 29, 3
    n = 40
    c = rng.uniform(-0.8, 0.8, (n, 3))
    T = rng.standard_normal((n, 3))
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    hl = rng.uniform(0.1, 0.6, (n, 1))
    r = rng.uniform(0.01, 0.06, n)
    segs = make_segments(c - T * hl, c + T * hl, r, rng.integers(0, 2, n))
    if projection == "perspective":
        cam = Camera((2.0, -3.0, 1.5), (0.0, 0.0, 0.0), width=W, height=H, fov_deg=40.0)
    else:
        cam = Camera((2.0, -3.0, 1.5), (0.0, 0.0, 0.0), projection="orthographic", ortho_height=2.2,
                     width=W, height=H)
    bg = (0.05, 0.1, 0.15, 1.0)
    got = renderers(N).render(segs, MIXED, cam, bg)
    want, cov = render_tubes_numpy(segs, MIXED, cam, N, bg)
    assert 0.1 < cov.mean() < 0.9
    diff = np.abs(got.image - want).max(axis=2)
    assert np.mean(diff <= 1e-4) > 0.98
    # One subsample flipped changes a pixel by at most (brightest shade + background)/N^2.
    assert diff.max() <= 3.0 / N**2
    np.testing.assert_allclose(got.coverage, cov, atol=1.01 / N**2)


def test_bands_give_the_same_image(rt, rng):
    W, H = 45, 70
    n = 200
    c = rng.uniform(-1, 1, (n, 3))
    d = rng.standard_normal((n, 3)) * 0.2
    segs = make_segments(c - d, c + d, 0.01, 0)
    cam = Camera((3.0, -3.0, 2.0), (0.0, 0.0, 0.0), width=W, height=H)
    one = TubeRenderer(rt, 2).render(segs, HEADLIT, cam)
    many = TubeRenderer(rt, 2, max_entries=30).render(segs, HEADLIT, cam)
    assert one.bands == 1 and many.bands > 3
    np.testing.assert_array_equal(one.image, many.image)
    assert one.entries == many.entries


def test_phong_numpy_k0_and_unlit():
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    v = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    out = phong_numpy(n, v, GREEN, (Light.headlight(),))
    # k = 0: constant specular S on the lit side; the unlit side gets ambient only (none here).
    np.testing.assert_allclose(out[0], np.asarray(GREEN.diffuse) + np.asarray(GREEN.specular))
    np.testing.assert_allclose(out[1], 0.0)


def test_missing_material_is_an_error(renderers):
    from avrcl.core.errors import SceneError

    cam = ortho_side_camera(8, 8)
    seg = make_segments([[-1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 1.0, 0, material=5)
    with pytest.raises(SceneError, match="material 5"):
        renderers(1).render(seg, HEADLIT, cam)


# ---------------------------------------------------------------------------------- CLI


def test_load_segments_keeps_every_chunk(rng, tmp_path):
    from avrcl.analysis.reference import load_segments
    from avrcl.io.inputs import InputSpec

    n = 1000 + 37
    segs = make_segments(rng.standard_normal((n, 3)), rng.standard_normal((n, 3)), 0.01, 0)
    np.save(tmp_path / "a.npy", segs)
    got = load_segments([InputSpec(tmp_path / "a.npy"), InputSpec(tmp_path / "a.npy", material=1)],
                        chunk_segments=64)
    assert len(got) == 2 * n
    np.testing.assert_array_equal(got["p0"][:n], segs["p0"])
    np.testing.assert_array_equal(got["p1"][n:], segs["p1"])
    assert set(got["material"][n:]) == {1}


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    configure_reference(p)
    return p.parse_args(argv)


def test_cli_default_framing_like_and_metadata(rt, rng, tmp_path):
    from avrcl.io.imageio import read_image

    n = 300
    c = rng.uniform(-1, 1, (n, 3)) * [1.0, 0.5, 0.8]
    d = rng.standard_normal((n, 3)) * 0.05
    np.save(tmp_path / "l.npy", make_segments(c - d, c + d, 0.01, 0))
    out = tmp_path / "ref.exr"
    assert reference_command(_args([str(tmp_path / "l.npy"), "-o", str(out), "--scene", "spirals",
                                    "--size", "40x30", "-N", "2"])) == 0
    img, meta = read_image(out)
    assert img.shape == (30, 40, 4)
    segs = np.load(tmp_path / "l.npy")
    assert Camera.from_dict(meta["camera"]) == default_camera(segs, 40, 30)
    assert meta["reference"]["supersample"] == 2 and meta["reference"]["segments"] == n
    assert 0 < img[..., 3].mean() <= 1
    # --like reuses the camera and the background exactly; PNG through the shared writer.
    png = tmp_path / "again.png"
    assert reference_command(_args([str(tmp_path / "l.npy"), "-o", str(png), "--like", str(out),
                                    "--scene", "spirals", "-N", "2"])) == 0
    img2, meta2 = read_image(png)
    assert meta2["camera"] == meta["camera"] and meta2["settings"] == meta["settings"]
    assert np.abs(img2 - img).max() < 0.02  # 8-bit sRGB quantisation of the same pixels


@pytest.mark.slow
def test_default_camera_is_avr_renders_default(rt, rng, tmp_path):
    """A store preprocessed from the same file at the same resolution frames identically."""
    from avrcl.cli import main
    from avrcl.io.imageio import read_metadata

    n = 400
    c = rng.uniform(-1, 1, (n, 3)) * [1.0, 0.6, 0.8]
    d = rng.standard_normal((n, 3)) * 0.05
    np.save(tmp_path / "l.npy", make_segments(c - d, c + d, 0.01, 0))
    assert main(["preprocess", str(tmp_path / "l.npy"), "--scene", "spirals", "--resolution", "16",
                 "--block-size", "8", "-o", str(tmp_path / "l.avr"), "--workers", "1"]) == 0
    assert main(["render", str(tmp_path / "l.avr"), "-o", str(tmp_path / "avr.png"), "--size", "48x32"]) == 0
    args = _args([str(tmp_path / "l.npy"), "-o", str(tmp_path / "ref.png"), "--scene", "spirals",
                  "--resolution", "16", "--size", "48x32", "-N", "1"])
    assert reference_command(args) == 0
    assert read_metadata(tmp_path / "ref.png")["camera"] == read_metadata(tmp_path / "avr.png")["camera"]
