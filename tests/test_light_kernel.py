"""The lighting kernel (kernels/light.cl via avrcl.voxelize.light_kernel) against the float64 reference.

Reference: :func:`avrcl.voxelize.lighting.voxel_shade` with the scene's specular table (linear),
which is the table the kernel reads, so table error is common to both and not counted.
Comparisons are per voxel and per view; all channels are sums of non-negative terms, so
a relative tolerance of the value bounds the relative error of every term as well.
"""

from __future__ import annotations

import numpy as np
import pytest

from avrcl.core.scene import Light, Material, Scene, features
from avrcl.core.sphere import hemisphere, octahedron_samples
from avrcl.ocl import build, build_options, load_source
from avrcl.voxelize.light_kernel import LightKernel
from avrcl.voxelize.lighting import voxel_shade

pytestmark = pytest.mark.opencl

RGB_MATERIALS = (
    Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.5, 0.9), 0.0),
    Material((0.2, 0.1, 0.1), (0.3, 0.9, 0.2), (1.0, 0.7, 0.4), 0.5),
    Material((0.0, 0.1, 0.0), (0.6, 0.6, 0.9), (0.9, 0.9, 0.9), 1.0),
    Material((0.1, 0.1, 0.2), (0.4, 0.2, 0.7), (0.3, 0.8, 0.3), 2.7),
    Material((0.3, 0.3, 0.1), (0.2, 0.3, 0.4), (1.0, 1.0, 1.0), 16.0),
    Material((0.1, 0.0, 0.1), (0.7, 0.1, 0.3), (0.6, 0.9, 1.0), 1000.0),
)
GREY = tuple(Material((a,) * 3, (d,) * 3, (s,) * 3, k) for a, d, s, k in
             [(0.1, 0.8, 0.5, 0.0), (0.2, 0.5, 0.7, 0.5), (0.05, 0.9, 0.3, 16.0), (0.1, 0.4, 1.0, 1000.0)])  # fmt: skip

SCENES = {
    # world light + eye light (not a headlight) + ambient, RGB, all shininess values
    "rgb_world_eye": Scene(
        materials=RGB_MATERIALS,
        lights=(
            Light.ambient_light((0.2, 0.25, 0.3)),
            Light.sun((0.3, -0.5, 0.8), (1.0, 0.9, 0.8)),
            Light("directional", (0.5, 0.6, 0.4), (0.3, 0.2, 0.9), "eye"),
        ),
    ),
    # as above without k = 1000, so that float32 colour meets the tight tolerance
    "rgb_k_upto_16": Scene(
        materials=RGB_MATERIALS[:5],
        lights=(Light.sun((-0.2, 0.7, 0.4), (1.0, 0.9, 0.8)), Light("directional", (0.5, 0.6, 0.4), (-0.4, 0.1, 0.9), "eye")),
    ),
    # two world lights, one along a world axis (tangents along it: light along the axis)
    "rgb_two_suns": Scene(
        materials=RGB_MATERIALS,
        lights=(Light.sun((0.0, 0.0, 1.0), (0.7, 0.7, 1.0)), Light.sun((-0.6, 0.3, -0.2), (0.4, 0.2, 0.1))),
    ),
    # headlights only (two of them, summed in closed form), grey
    "grey_headlights": Scene(
        materials=GREY,
        lights=(Light.ambient_light((0.3,) * 3), Light.headlight((0.6,) * 3), Light.headlight((0.3,) * 3)),
    ),
    # headlight and a sun, RGB
    "rgb_head_sun": Scene(
        materials=RGB_MATERIALS,
        lights=(Light.headlight((0.9, 0.8, 0.7)), Light.sun((0.1, 0.9, -0.3), (0.2, 0.3, 0.4))),
    ),
}

# Float32 tolerances, relative to each channel's value (all terms >= 0):
# inputs are rounded to float32 (T, V, w: ~1e-7 each), the home-made maths are within
# ~2 ulp (test_home_made_maths), and the float32 sums of <= 40 terms add ~40 eps worst
# case, so area and optical depth are good to ~1e-5. Colour adds the specular powers:
# |H_p|^k = exp(k log|H_p|) turns an absolute error ~1e-7 of log|H_p| into a relative
# error ~k * 1e-7 = 1e-4 at k = 1000 (and float32 rounding of T and V moves |H_p|^1000
# by as much), so scenes with k = 1000 get 2e-3 on colour_area, the others 2e-5.
RTOL32 = {"area": 1e-5, "tau": 1e-5, "colour": 2e-5, "colour_k1000": 2e-3}
# Float64: the same error sources at eps64 (k = 1000 amplifies 1e-16 to ~1e-13).
RTOL64 = {"area": 1e-13, "tau": 1e-13, "colour": 1e-12, "colour_k1000": 1e-11}


def random_voxels(rng, nvox: int, max_per_voxel: int, nmat: int, views: np.ndarray | None = None):
    """Random CSR voxels; some empty, some tangents exactly along a view or a world axis."""
    counts = rng.integers(0, max_per_voxel + 1, nvox)
    counts[:: max(1, nvox // 7)] = 0  # empty voxels scattered through the batch
    n = int(counts.sum())
    t = rng.standard_normal((n, 3))
    special = rng.random(n) < 0.05
    axes = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]], float)
    t[special] = axes[rng.integers(0, 4, special.sum())]
    if views is not None:  # end-on: a tangent equal (in float32) to a sample direction
        on = rng.random(n) < 0.05
        t[on] = views[rng.integers(0, len(views), on.sum())].astype(np.float32)
    t = (t / np.linalg.norm(t, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)
    return {
        "voxel_offsets": np.concatenate([[0], np.cumsum(counts)]),
        "tangents": t,
        "lengths": rng.uniform(0.002, 0.05, n).astype(np.float32).astype(np.float64),
        "radii": rng.uniform(1e-4, 5e-3, n).astype(np.float32).astype(np.float64),
        "materials": rng.integers(0, nmat, n),
    }


def reference(scene: Scene, data, views: np.ndarray, h: float) -> np.ndarray:
    """voxel_shade per voxel as [nvox, nch, m] in float64 (the contract's channels)."""
    ch = features(scene).channels
    off = data["voxel_offsets"]
    out = np.zeros((len(off) - 1, ch + 2, len(views)))
    for v in range(len(off) - 1):
        sl = slice(off[v], off[v + 1])
        if off[v] == off[v + 1]:
            continue
        r = voxel_shade(data["tangents"][sl], data["lengths"][sl], data["radii"][sl], data["materials"][sl],
                        views, scene, h, table_size=scene.specular_table_size)  # fmt: skip
        out[v, 0] = r.area
        out[v, 1 : 1 + ch] = (r.intensity[:, :ch] * r.area[:, None]).T
        out[v, -1] = r.optical_depth
    return out


DEGENERATE = {"float32": 64 * 2.0**-23, "float64": 64 * 2.0**-52}  # light.cl's AVR_DEGENERATE


def end_on_slack(data, dtype: str, h: float) -> np.ndarray:
    """Absolute slack per voxel for views within the kernel's end-on threshold.

    The kernel calls ``|V_p| <= 64 ulp(1)`` of *its* float type end-on (area 0), as the
    reference does for float64; between the two thresholds a float32 kernel drops an
    area of at most ``w DEGENERATE`` (``w = 2 r l``) per segment that the reference keeps,
    so the slack is ``DEGENERATE sum_i w_i`` (area), times 1 / (1.5 h^2) (depth: log1p of a
    tiny share is the share) and times 10 (colour: no test colour exceeds 10).
    """
    w = 2.0 * np.asarray(data["lengths"], float) * np.asarray(data["radii"], float)
    off = np.asarray(data["voxel_offsets"])
    per = np.add.reduceat(np.append(w, 0.0), off[:-1]) * (np.diff(off) > 0) if len(off) > 1 else np.zeros(0)
    return DEGENERATE[dtype] * per


def assert_channels(got, want, rtol, k_max, what="", slack=None, h=0.05):
    """|got - want| <= rtol |want| + slack (per voxel; the depth's scaled by 1/(1.5 h^2))."""
    assert got.shape == want.shape
    assert np.all(np.isfinite(got)), f"{what}: non-finite values"
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    slack = np.zeros(len(got)) if slack is None else np.asarray(slack)
    colour = rtol["colour_k1000"] if k_max >= 1000 else rtol["colour"]
    checks = [("area", slice(0, 1), rtol["area"], 1.0), ("tau", slice(-1, None), rtol["tau"], 1.0 / (1.5 * h**2)),
              ("colour_area", slice(1, -1), colour, 10.0)]  # fmt: skip
    for name, sl, tol, scale in checks:
        err = np.abs(got[:, sl] - want[:, sl])
        bound = tol * np.abs(want[:, sl]) + 1e-300 + scale * slack[:, None, None]
        worst = np.unravel_index(np.argmax(err / bound), err.shape) if err.size else None
        assert np.all(err <= bound), f"{what} {name}: worst at {worst}: got {got[:, sl][worst]}, want {want[:, sl][worst]}"


# ------------------------------------------------------------------ home-made maths

MATHS_TEST = r"""
__kernel void maths(__global const real *x, __global const real *y, __global real *out, const uint n)
{
    const size_t g = get_global_id(0);
    const realv a = AVR_VLOAD(g, x), b = AVR_VLOAD(g, y);
    AVR_VSTORE(avr_exp(a), g, out);
    AVR_VSTORE(avr_log(b), g, out + n);
    AVR_VSTORE(avr_log1p_neg(-b), g, out + 2 * n);
    AVR_VSTORE(avr_atan2_pos(avr_fabs(a), b - AVR_F(0.5)), g, out + 3 * n);
}
"""


@pytest.mark.parametrize("fp64", [False, True])
def test_home_made_maths(rt, rng, fp64):
    """exp, log, log1p, atan2 of avrmath.cl against long double numpy, in ulp."""
    import pyopencl as cl

    if fp64 and not rt.info.fp64:
        pytest.xfail(f"{rt.info.describe()} has no fp64")
    dt = np.float64 if fp64 else np.float32
    prg = build(rt, load_source("avrmath.cl") + MATHS_TEST, build_options({"AVR_VW": 8}, fp64=fp64)).program
    n = 8 * 20000
    lo = -300 if fp64 else -30
    x = rng.uniform(-80, 80, n).astype(dt)  # exp's range in the kernel: logs of [1e-35, 1e35]
    y = np.concatenate([rng.uniform(0, 1, n // 2), 10 ** rng.uniform(lo, 0, n // 2)]).astype(dt)
    mf = cl.mem_flags
    xb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    yb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=y)
    ob = cl.Buffer(rt.context, mf.WRITE_ONLY, size=4 * n * x.itemsize)
    cl.Kernel(prg, "maths")(rt.queue, (n // 8,), None, xb, yb, ob, np.uint32(n))
    o = np.empty(4 * n, dt)
    cl.enqueue_copy(rt.queue, o, ob)
    X, Y = x.astype(np.longdouble), y.astype(np.longdouble)
    eps = float(np.finfo(dt).eps)
    ok = Y < 1 - 2.0**-24  # log1p(-1) = -inf is never asked for (coverage is clamped)
    err = {
        "exp (relative)": np.max(np.abs(o[:n] - np.exp(X)) / np.exp(X)),
        "log (relative, absolute below |log| = 1)": np.max(np.abs(o[n : 2 * n] - np.log(Y)) / np.maximum(np.abs(np.log(Y)), 1)),
        "log1p(-y) (relative)": np.max(np.abs(o[2 * n : 3 * n][ok] - np.log1p(-Y[ok])) / np.abs(np.log1p(-Y[ok]))),
        "atan2 (absolute)": np.max(np.abs(o[3 * n :] - np.arctan2(np.abs(X), Y - 0.5))),
    }
    # Measured on PoCL 3.0 / x86-64: 0.7, 0.7-1.1, 1.0-1.3, 2.0-2.3 ulp; 3 ulp leaves room
    # for another compiler's FMA contraction without hiding a wrong coefficient (that
    # shows up as >= 1e3 ulp).
    for name, e in err.items():
        assert e <= 3 * eps, f"{name}: {float(e) / eps:.2f} ulp"


# ------------------------------------------------------------------ against the reference


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("name", list(SCENES))
def test_matches_reference(rt, rng, name, dtype):
    """~250 random voxels per scene and type (2500 in all), 32 views, vs voxel_shade."""
    if dtype == "float64" and not rt.info.fp64:
        pytest.xfail(f"{rt.info.describe()} has no fp64")
    scene = SCENES[name]
    views = octahedron_samples(1).directions
    h = 0.05
    data = random_voxels(rng, 251, 12, len(scene.materials), views)
    lk = LightKernel(rt, scene, views, h, dtype=dtype)
    got = lk.run(**data)
    want = reference(scene, data, views, h)
    k_max = max(m.shininess for m in scene.materials)
    assert_channels(got, want, RTOL32 if dtype == "float32" else RTOL64, k_max, name, end_on_slack(data, dtype, h))
    empty = np.diff(data["voxel_offsets"]) == 0
    assert np.all(got[empty] == 0)  # zero segments: exactly zero, not NaN


def test_end_on_and_axis_light_are_exact(rt):
    """Tangents along a view give area exactly 0 there; along a light, that light is dark."""
    scene = SCENES["rgb_two_suns"]  # first sun along +z
    views = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.6, 0.0, 0.8]])
    data = {"voxel_offsets": [0, 1, 2], "tangents": [[0, 0, 1.0], [0, 0, -1.0]], "lengths": [0.01, 0.01],
            "radii": [0.001, 0.001], "materials": [5, 1]}  # fmt: skip
    lk = LightKernel(rt, scene, views, 0.05, vector_width=4)
    got = lk.run(**data)
    assert np.all(got[:, :, :2] == 0)  # end-on: no area, no colour, no depth
    want = reference(scene, {k: np.asarray(v) for k, v in data.items()}, views, 0.05)
    assert_channels(got, want, RTOL32, 1000.0, "end-on")


# ------------------------------------------------------------------ shortcut builds


def _pair_run(rt, a: Scene, b: Scene, data, views, **kw):
    return LightKernel(rt, a, views, 0.05, **kw).run(**data), LightKernel(rt, b, views, 0.05, **kw).run(**data)


def test_no_specular_build_is_bitwise_the_general_one(rt, rng):
    """AVR_SPECULAR=0 drops ``col += S*s`` with S = 0: the general build adds exactly 0
    (s is finite), so both builds must agree bit for bit."""
    used = Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.0, 0.0, 0.0), 16.0)
    lights = (Light.ambient_light((0.2, 0.2, 0.2)), Light.sun((0.3, -0.5, 0.8), (1.0, 0.9, 0.8)),
              Light("directional", (0.5, 0.6, 0.4), (0.3, 0.2, 0.9), "eye"), Light.headlight((0.3, 0.3, 0.3)))  # fmt: skip
    general = Scene(materials=(used, Material(specular=(1.0, 1.0, 1.0))), lights=lights)  # unused specular
    short = Scene(materials=(used, Material()), lights=lights)
    assert features(general).specular and not features(short).specular
    views = octahedron_samples(1).directions
    data = random_voxels(rng, 37, 20, 1, views)
    a, b = _pair_run(rt, general, short, data, views)
    np.testing.assert_array_equal(a, b)


def test_grey_build_is_bitwise_each_rgb_channel(rt, rng):
    """AVR_CHANNELS=1 runs the per-channel code once: each channel of the RGB build of
    the same grey materials and lights is the grey build's channel bit for bit."""
    lights = (Light.ambient_light((0.2,) * 3), Light.sun((0.3, -0.5, 0.8), (0.9,) * 3), Light.headlight((0.4,) * 3))
    rgb = Scene(materials=GREY + (Material((0.1, 0.2, 0.3)),), lights=lights)  # the RGB material is unused
    grey = Scene(materials=GREY, lights=lights)
    assert features(rgb).channels == 3 and features(grey).channels == 1
    views = octahedron_samples(1).directions
    data = random_voxels(rng, 37, 20, len(GREY), views)
    a, b = _pair_run(rt, rgb, grey, data, views)
    for c in range(3):
        np.testing.assert_array_equal(a[:, 1 + c], b[:, 1])
    np.testing.assert_array_equal(a[:, [0, -1]], b[:, [0, -1]])


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_headlight_closed_form_matches_general_eye_light(rt, rng, dtype):
    """Headlight-only build (closed form, alpha = beta = 0) vs the same lights as general
    eye lights with L = V per sample. Not bitwise: the general path computes L.N =
    (V.V - (V.T)^2)/|V_p| and L.B ~ 0 in rounding; both sides are within RTOL of the
    reference, so they agree within twice that."""
    if dtype == "float64" and not rt.info.fp64:
        pytest.xfail(f"{rt.info.describe()} has no fp64")
    scene = SCENES["grey_headlights"]
    views = octahedron_samples(1).directions
    data = random_voxels(rng, 61, 12, len(scene.materials))
    closed = LightKernel(rt, scene, views, 0.05, dtype=dtype)
    general = LightKernel(rt, scene, views, 0.05, dtype=dtype, headlight_closed_form=False)
    assert closed.defines["AVR_N_HEAD"] == 2 and closed.defines["AVR_HEADLIGHT_ONLY"] == 1
    assert general.defines["AVR_N_EYE"] == 2 and general.defines["AVR_HEADLIGHT_ONLY"] == 0
    a, b = closed.run(**data), general.run(**data)
    rtol = RTOL32 if dtype == "float32" else RTOL64
    assert_channels(a, b, {k: 2 * v for k, v in rtol.items()}, 1000.0, "closed vs general",
                    2 * end_on_slack(data, dtype, 0.05))


def test_headlight_hemisphere_is_the_full_sphere(rt, rng):
    """Under headlights only everything is even in V: the full-sphere run is antipodally
    symmetric bit for bit (V_p(-V) = -V_p(V) exactly), and a hemisphere run gives the
    same numbers at its source samples (lanes are independent)."""
    scene = SCENES["grey_headlights"]
    full = octahedron_samples(2)
    half = hemisphere(full)
    data = random_voxels(rng, 27, 15, len(scene.materials))
    a = LightKernel(rt, scene, full, 0.05).run(**data)
    b = LightKernel(rt, scene, half, 0.05).run(**data)
    np.testing.assert_array_equal(a, a[:, :, full.antipode])
    np.testing.assert_array_equal(b, a[:, :, half.source])


# ------------------------------------------------------------------ sizes and layout


@pytest.mark.parametrize("nvox", [0, 1, 2, 2**5 - 5, 2**5 + 5])
@pytest.mark.parametrize("vw", [1, 4, 8, 16])
def test_awkward_sizes_and_widths(rt, rng, nvox, vw):
    """Voxel counts 0, 1, 2**k +- 5; 7 views (never a multiple of the width): every
    width computes the same per-lane arithmetic as the reference within RTOL32."""
    scene = SCENES["rgb_world_eye"]
    views = rng.standard_normal((7, 3))
    data = random_voxels(rng, nvox, 9, len(scene.materials))
    lk = LightKernel(rt, scene, views, 0.05, vector_width=vw, dtype="float32")
    got = lk.run(**data)
    assert got.shape == (nvox, 5, 7) and got.flags.c_contiguous
    want = reference(scene, data, views / np.linalg.norm(views, axis=1, keepdims=True), 0.05)
    assert_channels(got, want, RTOL32, 1000.0, f"vw={vw}", end_on_slack(data, "float32", 0.05))


def test_buffers_grow_and_work_group_override(rt, rng):
    """Reusing one kernel for batches of growing and shrinking size; a work-group of 1."""
    scene = SCENES["rgb_head_sun"]
    views = octahedron_samples(1).directions
    lk = LightKernel(rt, scene, views, 0.05)
    one = LightKernel(rt, scene, views, 0.05, work_group=1)
    assert one.local_size() == 1
    for nvox in (3, 50, 5, 120):
        data = random_voxels(rng, nvox, 10, len(scene.materials))
        a = lk.run(**data)
        np.testing.assert_array_equal(a, one.run(**data))  # same lanes, same code: bitwise
        assert_channels(a, reference(scene, data, views, 0.05), RTOL32, 1000.0, f"nvox={nvox}",
                        end_on_slack(data, "float32", 0.05))


def test_rejects_bad_input(rt):
    lk = LightKernel(rt, SCENES["rgb_head_sun"], np.eye(3), 0.05, vector_width=1)
    with pytest.raises(ValueError, match="material"):
        lk.run([0, 1], [[1.0, 0, 0]], [1.0], [0.1], [99])
    with pytest.raises(ValueError, match="non-decreasing"):
        lk.run([0, 2, 1], [[1.0, 0, 0]] * 2, [1.0] * 2, [0.1] * 2, [0, 0])
    with pytest.raises(ValueError, match="vector_width"):
        LightKernel(rt, SCENES["rgb_head_sun"], np.eye(3), 0.05, vector_width=3)


# ------------------------------------------------------------------ a million segments


@pytest.mark.slow
def test_million_segments_in_one_voxel(rt, rng):
    """10^6 tiny segments in one voxel: tau is summed (not a product of 1 - a_i), in two
    levels, so float32 keeps it within 1e-4 (measured ~1e-6; a single running float32
    sum would drift by up to n eps / 2 ~ 0.06), and nothing is NaN."""
    scene = Scene(materials=(Material((0.1,) * 3, (0.8,) * 3, (0.4,) * 3, 8.0),),
                  lights=(Light.ambient_light((0.2,) * 3), Light.sun((0.2, 0.4, 0.9))))  # fmt: skip
    views = octahedron_samples(0).directions
    n = 10**6
    t = rng.standard_normal((n, 3))
    data = {"voxel_offsets": [0, n], "tangents": t, "lengths": rng.uniform(1e-4, 1e-3, n),
            "radii": rng.uniform(1e-5, 1e-4, n), "materials": np.zeros(n, int)}  # fmt: skip
    got = LightKernel(rt, scene, views, 0.01).run(**data)
    ref = voxel_shade(t, data["lengths"], data["radii"], 0, views, scene, 0.01, table_size=scene.specular_table_size)
    assert np.all(np.isfinite(got))
    # per-segment share ~1e-6: the sum of depths is ~O(1), where 1 - prod(1 - a) in
    # float32 would have lost most digits
    assert 0.1 < ref.optical_depth.min()
    np.testing.assert_allclose(got[0, -1], ref.optical_depth, rtol=1e-4)
    np.testing.assert_allclose(got[0, 0], ref.area, rtol=1e-4)
    np.testing.assert_allclose(got[0, 1], ref.intensity[:, 0] * ref.area, rtol=1e-4)


# ------------------------------------------------------ many identical segments (sums)

# A world light with diffuse and specular, RGB; and the grey headlight build.
IDENTICAL_SCENES = {
    "rgb_sun_specular": Scene(materials=(Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.5, 0.9), 2.0),),
                              lights=(Light.ambient_light((0.2,) * 3), Light.sun((0.2, 0.4, 0.9), (1.0, 0.9, 0.8)))),
    "grey_headlight": Scene(materials=(Material((0.1,) * 3, (0.8,) * 3, (0.4,) * 3, 8.0),),
                            lights=(Light.ambient_light((0.2,) * 3), Light.headlight())),
}  # fmt: skip


def identical_segments(lk: LightKernel, n: int, tangent, length: float, radius: float) -> np.ndarray:
    """``n`` copies of one segment in one voxel through :meth:`LightKernel.enqueue`: the
    kernel's packed input built on the host in its own float type (a 10^7-segment
    :meth:`LightKernel.run` would first pack in float64, 0.3 GB more)."""
    import pyopencl as cl

    ctx, q = lk.rt.context, lk.rt.queue
    mf = cl.mem_flags
    seg = np.ascontiguousarray(np.broadcast_to(lk.pack([tangent], [length], [radius]), (n, 4)))
    b_off = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.array([0, n], np.uint32))
    b_seg = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=seg)
    del seg
    b_mat = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.zeros(n, np.uint16))
    out = np.empty((1, lk.nch, lk.nsp), lk.real)
    b_out = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    ev = lk.enqueue(1, b_off, b_seg, b_mat, b_out)
    cl.enqueue_copy(q, out, b_out, wait_for=[ev], is_blocking=True)
    return out[:, :, : lk.nsamples].astype(np.float64)


def identical_reference(lk: LightKernel, n: int, tangent, length: float, radius: float) -> np.ndarray:
    """n times the float64 reference of the segment *as the kernel reads it* (tangent,
    2 r l and the views rounded to its float type), so that only the kernel's
    arithmetic and its sums are measured, not the rounding of its inputs; n * x in
    float64 is exact to 1e-16."""
    seg = lk.pack([tangent], [length], [radius]).astype(np.float64)
    views = lk.directions.astype(lk.real).astype(np.float64)
    data = {"voxel_offsets": [0, 1], "tangents": seg[:, :3], "lengths": seg[:, 3] / 2, "radii": [1.0],
            "materials": [0]}  # fmt: skip
    return n * reference(lk.scene, data, views, lk.h)


# Segment and voxel edge: the segment's share of the voxel's coverage is ~2e-10, so
# 10^7 of them make an optical depth of ~2e-3 (away from the coverage clamp).
IDENTICAL = {"tangent": (0.36, -0.48, 0.8), "length": 1e-4, "radius": 2e-5}
IDENTICAL_H = 0.01


@pytest.mark.parametrize("name", sorted(IDENTICAL_SCENES))
@pytest.mark.parametrize("n", [10**6, 10**7])
def test_identical_segments_in_one_voxel_stay_within_1e6(rt, name, n):
    """n identical segments in one voxel, float32: every channel within 1e-6 relative of
    the float64 reference for every view (a plain float32 sum drifted by 1.2e-4 at
    10^6 and 8.3e-4 at 4 x 10^6), and within a few ulp of n times the kernel's own
    one-segment result (the sums alone: Kahan at both levels, their error does not grow
    with n). This also proves the build keeps IEEE order: reassociation (fast-math)
    would cancel the corrections and the plain-sum drift would return.

    Budget of the 1e-6: one segment's own float32 arithmetic is <= 7e-7 here (k = 2
    specular powers; k = 4 reached 9e-7), the sums add ~1 ulp (6e-8)."""
    lk = LightKernel(rt, IDENTICAL_SCENES[name], octahedron_samples(1).directions, IDENTICAL_H, dtype="float32")
    got = identical_segments(lk, n, **IDENTICAL)
    want = identical_reference(lk, n, **IDENTICAL)
    assert np.all(want > 0), "the test segment must light every view"
    rel = np.abs(got - want) / want
    assert rel.max() <= 1e-6, f"worst relative error {rel.max():.3g} at {np.unravel_index(rel.argmax(), rel.shape)}"
    one = identical_segments(lk, 1, **IDENTICAL)
    # Kahan within blocks and over blocks: 2 ulp + O(n u^2) of the sum, plus the final rounding
    np.testing.assert_allclose(got, n * one, rtol=4 * 2.0**-24, atol=0)


def test_build_keeps_ieee_order(rt):
    """The compensated sums (and avrmath.cl's rounding tricks) need IEEE evaluation
    order: no fast-math family option may reach the lighting kernel's build."""
    lk = LightKernel(rt, IDENTICAL_SCENES["grey_headlight"], octahedron_samples(0).directions, 0.01)
    banned = ("-cl-fast-relaxed-math", "-cl-unsafe-math-optimizations", "-cl-finite-math-only",
              "-cl-mad-enable", "-cl-no-signed-zeros", "-ffast-math")  # fmt: skip
    assert lk.build_options and not [o for o in lk.build_options if o in banned]


def test_constant_inputs_are_the_uploaded_ones(rt):
    """LightKernel.constant_inputs (what benchmarks/bench_light.py hands the C loop): the
    padded views in the kernel's type, 1 / (1.5 h^2), one row per material; copies."""
    scene = SCENES["rgb_head_sun"]
    views = octahedron_samples(1).directions
    lk = LightKernel(rt, scene, views, 0.05, vector_width=16, dtype="float32")
    k = lk.constant_inputs()
    assert k["views"].dtype == np.float32 and k["views"].shape == (3, lk.nsp)
    np.testing.assert_array_equal(k["views"][:, : lk.nsamples], lk.directions.T.astype(np.float32))
    assert k["inv_coverage"] == np.float32(1.0 / (1.5 * 0.05**2))
    assert k["materials"].shape[0] == len(scene.materials) and k["world"].shape == (1, 4)
    k["views"][:] = 0
    assert lk.constant_inputs()["views"].any()


# ------------------------------------------------------------------ the odd part in closed form

DIFFUSE_WORLD = Scene(
    materials=tuple(Material(m.ambient, m.diffuse, (0.0, 0.0, 0.0), m.shininess) for m in RGB_MATERIALS[:3]),
    lights=(Light.ambient_light((0.2, 0.25, 0.3)), Light.sun((0.3, -0.5, 0.8), (1.0, 0.9, 0.8)),
            Light.sun((0.0, 0.0, 1.0), (0.4, 0.2, 0.1)), Light.headlight((0.3, 0.3, 0.3))),
)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_even_part_build_is_the_reference_even_part_and_its_odd_vector(rt, rng, dtype):
    """``LightKernel(even_part=True)`` (diffuse under two suns, one along a world axis, a
    headlight and ambient, RGB): the samples are the even part in V of the reference's
    channels, (ref(V) + ref(-V)) / 2, within the build's tolerances; the 3 extra columns of
    each colour row give the odd part, (pi/8) col . V = (ref(V) - ref(-V)) / 2, to the same
    tolerance of the voxel's colour; area and depth rows hold zeros there."""
    if dtype == "float64" and not rt.info.fp64:
        pytest.xfail(f"{rt.info.describe()} has no fp64")
    assert features(DIFFUSE_WORLD).colour_odd_linear
    hemi = hemisphere(octahedron_samples(1))
    views, h = hemi.directions, 0.05
    data = random_voxels(rng, 251, 12, len(DIFFUSE_WORLD.materials), np.concatenate([views, -views]))
    lk = LightKernel(rt, DIFFUSE_WORLD, hemi, h, dtype=dtype, even_part=True)
    got = lk.run(**data)
    ns = len(views)
    assert got.shape == (251, 5, ns + 3)
    plus, minus = reference(DIFFUSE_WORLD, data, views, h), reference(DIFFUSE_WORLD, data, -views, h)
    rtol = RTOL32 if dtype == "float32" else RTOL64
    slack = end_on_slack(data, dtype, h)
    assert_channels(got[:, :, :ns], (plus + minus) / 2, rtol, 16.0, "even part", slack)
    assert np.all(got[:, [0, -1], ns:] == 0)
    odd = np.pi / 8 * np.einsum("vcx,sx->vcs", got[:, 1:-1, ns:].astype(np.float64), views)
    want = (plus - minus)[:, 1:-1] / 2
    scale = np.abs(plus[:, 1:-1]).max(axis=(1, 2)) + np.abs(minus[:, 1:-1]).max(axis=(1, 2))
    bound = rtol["colour"] * scale[:, None, None] + 10.0 * slack[:, None, None] + 1e-300
    assert np.all(np.abs(odd - want) <= bound), np.max(np.abs(odd - want) / bound)
    empty = np.diff(data["voxel_offsets"]) == 0
    assert np.all(got[empty] == 0)  # zero segments: exactly zero in every column


def test_even_part_needs_a_scene_whose_odd_part_is_linear(rt):
    """Specular, or an eye-fixed light that is not the headlight, has an odd part of every order."""
    hemi = hemisphere(octahedron_samples(1))
    for scene in (SCENES["rgb_two_suns"], SCENES["rgb_world_eye"]):
        assert not features(scene).colour_odd_linear
        with pytest.raises(ValueError, match="even_part needs"):
            LightKernel(rt, scene, hemi, 0.05, even_part=True)
