"""Colouring by direction (DEC) and by a scalar field (docs/colour.md).

The colour rides on the segment's material: a palette of materials per line type. What
is checked: the palettes' quantisation bounds (DEC: 1/32 per channel, 0 on axis-aligned
lines; a colour map: exactly matplotlib's lookup), every reader carrying a scalar, the
errors for a missing field and a non-finite value, the light kernel with a palette
scene against the float64 reference, and the CLI end to end against the tube reference.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
from test_light_kernel import RTOL32, assert_channels, end_on_slack, random_voxels, reference
from test_readers import write_vtk

from avrcl.core.colour import (
    DEC_LEVELS,
    ColourSpec,
    colormap_table,
    colour_scene,
    dec_cells,
    dec_colours,
    dec_index,
    palette_offsets,
    parse_colour,
    scalar_index,
    srgb_to_linear,
)
from avrcl.core.errors import InputError, SceneError
from avrcl.core.scene import Light, Material, Scene
from avrcl.core.segments import SEGMENT_DTYPE, make_segments
from avrcl.io.polylines import write_npz_polylines
from avrcl.io.readers import read_chunks
from avrcl.io.tsf import read_tsf, write_tsf
from avrcl.jobs.jobfile import load_job

# ------------------------------------------------------------------ palettes


def test_dec_bound_and_every_direction_has_a_cell(rng):
    """Unit tangents in every direction (float32, as segments store them): the rounded
    colour is within 1/(2 (17 - 1)) = 1/32 of |t| per channel, and always a palette cell."""
    d = rng.normal(size=(200_000, 3)).astype(np.float32)
    d[:6] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1], [-1e-7, 1, 0]], np.float32)
    p0 = rng.uniform(-5, 5, d.shape).astype(np.float32)
    p1 = p0 + d
    idx = dec_index(p0, p1)
    cells = dec_cells() / (DEC_LEVELS - 1)
    err = np.abs(cells[idx] - dec_colours(p0, p1))
    assert err.max() <= 1 / 32 + 1e-6  # float32 p1 - p0 moves |t| by ~1e-7
    assert 600 < len(cells) < 700  # the unit sphere's cells, not all 17**3


def test_dec_exact_on_axis_aligned_lines():
    p0 = np.zeros((3, 3), np.float32)
    p1 = np.diag([2.0, -3.0, 0.5]).astype(np.float32)
    got = dec_cells()[dec_index(p0, p1)] / (DEC_LEVELS - 1)
    np.testing.assert_array_equal(got, np.eye(3))


def test_colormap_palette_is_matplotlibs_lookup(rng):
    import matplotlib

    v = np.concatenate([rng.uniform(-3, 13, 50_000), [-1, 0, 10, 11, 5]])
    for name in ("viridis", "magma", "coolwarm"):
        got = colormap_table(name)[scalar_index(v, 0.0, 10.0, len(colormap_table(name)))]
        want = matplotlib.colormaps[name]((v - 0.0) / 10.0)[:, :3]
        np.testing.assert_array_equal(got, want)


def test_parse_and_errors():
    assert parse_colour("dec") == ColourSpec("dec")
    s = parse_colour("scalar:fa:magma:0,1")
    assert (s.field, s.cmap, s.lo, s.hi) == ("fa", "magma", 0.0, 1.0)
    assert parse_colour(s.text) == s
    assert parse_colour("scalar:speed").cmap == "viridis"
    for bad in ("rainbow", "scalar", "scalar:x:viridis:1", "scalar:x:viridis:2,1", "scalar:x:viridis:0,nan"):
        with pytest.raises(SceneError):
            parse_colour(bad)
    with pytest.raises(SceneError, match="unknown colour map"):
        colour_scene(Scene(), [parse_colour("scalar:x:no-such-map")])


def test_palette_materials_keep_brightness_and_highlights():
    base = Material((0.2, 0.2, 0.2), (0.8, 0.8, 0.8), (0.3, 0.3, 0.3), 24.0)
    sc = colour_scene(Scene(materials=(base,)), [parse_colour("dec")])
    (off,) = palette_offsets(sc)
    assert off == 1 and len(sc.materials) == 1 + len(dec_cells())
    lin = srgb_to_linear(dec_cells() / 16.0)
    np.testing.assert_allclose([m.diffuse for m in sc.materials[1:]], 0.8 * lin, rtol=1e-12)
    np.testing.assert_allclose([m.ambient for m in sc.materials[1:]], 0.2 * lin, rtol=1e-12)
    assert {m.specular for m in sc.materials[1:]} == {base.specular}


# ------------------------------------------------------------------ readers carry scalars


def _lines(rng, n=4):
    pts = [np.cumsum(rng.normal(size=(k, 3)), axis=0).astype(np.float32) for k in rng.integers(2, 9, n)]
    vals = [rng.uniform(0, 10, len(p)) for p in pts]
    return pts, vals


def _per_segment(vals):
    return np.concatenate([0.5 * (v[:-1] + v[1:]) for v in vals])


def _read(path, field="speed", **kw):
    job = load_job(None, inputs=[{"path": str(path), "radius": 0.1}],
                   settings={"color": f"scalar:{field}:viridis:0,10", **kw})
    (spec,) = job.input_specs()
    chunks = [(c.scalar, c.segments.copy()) for c in read_chunks(spec, chunk_segments=3)]  # buffers reused
    return job, np.concatenate([c[0] for c in chunks]), np.concatenate([c[1] for c in chunks])


def test_readers_carry_scalars(tmp_path, rng):
    pts, vals = _lines(rng)
    want = _per_segment(vals)
    offsets = np.cumsum([0] + [len(p) for p in pts])
    # .npz: per point, then per line
    write_npz_polylines(tmp_path / "a.npz", np.concatenate(pts), offsets, 0.1,
                        scalars={"speed": np.concatenate(vals), "fa": np.arange(len(pts))})
    _, got, segs = _read(tmp_path / "a.npz")
    np.testing.assert_allclose(got, want, rtol=1e-6)  # float32 storage
    _, got, _ = _read(tmp_path / "a.npz", "fa")
    np.testing.assert_array_equal(got, np.repeat(np.arange(len(pts)), [len(p) - 1 for p in pts]))
    # .npy: a structured field per segment
    rec = np.zeros(len(segs), SEGMENT_DTYPE.descr + [("speed", "<f8")])
    for k in ("p0", "p1", "radius"):
        rec[k] = segs[k]
    rec["speed"] = want
    np.save(tmp_path / "a.npy", rec)
    job, got, segs_npy = _read(tmp_path / "a.npy")
    np.testing.assert_array_equal(got, want)
    # materials are the colour map entries of the values, after the line type's material
    (off,) = palette_offsets(job.scene)
    np.testing.assert_array_equal(segs_npy["material"], off + scalar_index(want, 0, 10, 256))
    # .vtp: point data, then cell data
    import vtk
    from vtk.util import numpy_support

    write_vtk(tmp_path / "a.vtp", pts, 0.1)
    r = vtk.vtkXMLPolyDataReader()
    r.SetFileName(str(tmp_path / "a.vtp"))
    r.Update()
    pd = r.GetOutput()
    for name, arr, where in (("speed", np.concatenate(vals), pd.GetPointData()),
                             ("fa", np.arange(len(pts), dtype=float), pd.GetCellData())):
        a = numpy_support.numpy_to_vtk(arr, deep=True)
        a.SetName(name)
        where.AddArray(a)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "b.vtp"))
    w.SetInputData(pd)
    w.Write()
    np.testing.assert_allclose(_read(tmp_path / "b.vtp")[1], want, rtol=1e-12)
    np.testing.assert_array_equal(_read(tmp_path / "b.vtp", "fa")[1],
                                  np.repeat(np.arange(len(pts)), [len(p) - 1 for p in pts]))


def test_tractograms_carry_scalars(tmp_path, rng):
    import nibabel as nib
    from nibabel.streamlines import Tractogram

    pts, vals = _lines(rng)
    want = _per_segment(vals)
    t = Tractogram(pts, data_per_point={"speed": [v[:, None] for v in vals]},
                   data_per_streamline={"fa": np.arange(len(pts), dtype=np.float32)[:, None]},
                   affine_to_rasmm=np.eye(4))
    nib.streamlines.save(t, str(tmp_path / "a.trk"))
    nib.streamlines.save(Tractogram(pts, affine_to_rasmm=np.eye(4)), str(tmp_path / "a.tck"))
    np.testing.assert_allclose(_read(tmp_path / "a.trk")[1], want, rtol=1e-6)
    np.testing.assert_array_equal(_read(tmp_path / "a.trk", "fa")[1],
                                  np.repeat(np.arange(len(pts)), [len(p) - 1 for p in pts]))
    # .tck + .tsf (STEM.FIELD.tsf beside it)
    write_tsf(tmp_path / "a.speed.tsf", vals)
    assert [len(v) for v in read_tsf(str(tmp_path / "a.speed.tsf"))] == [len(v) for v in vals]
    np.testing.assert_allclose(_read(tmp_path / "a.tck")[1], want, rtol=1e-6)
    with pytest.raises(InputError, match=r"a\.tck.*no track scalar file.*a\.fa\.tsf"):
        _read(tmp_path / "a.tck", "fa")
    write_tsf(tmp_path / "short.tsf", vals[:-1] + [vals[-1][:-1]])
    with pytest.raises(InputError, match=f"record {len(pts) - 1}.*points"):
        _read(tmp_path / "a.tck", "short.tsf")


def test_missing_field_and_non_finite_value(tmp_path, rng):
    pts, vals = _lines(rng)
    vals[1][0] = np.nan
    offsets = np.cumsum([0] + [len(p) for p in pts])
    write_npz_polylines(tmp_path / "a.npz", np.concatenate(pts), offsets, 0.1, scalars={"speed": np.concatenate(vals)})
    with pytest.raises(InputError, match=r"a\.npz.*no scalar field 'energy'.*it has: radius, speed"):
        _read(tmp_path / "a.npz", "energy")
    with pytest.raises(InputError, match=r"a\.npz.*record 1.*non_finite: scalar 'speed'"):
        _read(tmp_path / "a.npz")
    job = load_job(None, inputs=[{"path": str(tmp_path / "a.npz"), "radius": 0.1}],
                   settings={"color": "scalar:speed", "skip_invalid": True})
    (spec,) = job.input_specs()  # the range pass skips the NaN too
    skipped: Counter[str] = Counter()
    n = sum(len(c.segments) for c in read_chunks(spec, skip_invalid=True, skipped=skipped))
    assert skipped["non_finite"] == 1 and n == len(_per_segment(vals)) - 1
    lo, hi = spec.colouring.specs[0].lo, spec.colouring.specs[0].hi
    finite = _per_segment(vals)[np.isfinite(_per_segment(vals))]
    assert (lo, hi) == pytest.approx((finite.min(), finite.max()), rel=1e-6)


def test_job_file_colours_per_line_type(tmp_path, rng):
    for name in ("a", "b"):
        np.save(tmp_path / f"{name}.npy", make_segments(rng.normal(size=(5, 3)), rng.normal(size=(5, 3)), 0.01))
    (tmp_path / "job.toml").write_text(
        '[[inputs]]\npath = "a.npy"\ntype = "a"\n[[inputs]]\npath = "b.npy"\ntype = "b"\n'
        '[scene.color]\nb = "dec"\n')
    job = load_job(tmp_path / "job.toml")
    assert job.scene.colours == ("", "dec") and palette_offsets(job.scene) == (-1, 2)
    a, b = job.input_specs()
    assert {int(m) for c in read_chunks(a) for m in c.segments["material"]} == {0}
    assert all(m >= 2 for c in read_chunks(b) for m in c.segments["material"])
    (tmp_path / "bad.toml").write_text('[[inputs]]\npath = "a.npy"\n[scene.color]\nc = "dec"\n')
    with pytest.raises(SceneError, match=r"scene\.color\.c: no line type 'c'"):
        load_job(tmp_path / "bad.toml")
    (tmp_path / "bad2.toml").write_text('[[inputs]]\npath = "a.npy"\n[scene]\ncolor = "rainbow"\n')
    with pytest.raises(SceneError, match=r"scene\.color.*rainbow"):
        load_job(tmp_path / "bad2.toml")


# ------------------------------------------------------------------ the kernel with a palette


@pytest.mark.opencl
def test_light_kernel_with_a_dec_palette_matches_float64(rt, rng):
    """A DEC palette (659 materials) through the lighting kernel against voxel_shade: the
    palette is plain materials, so the kernel's own tolerance holds (tests/test_light_kernel.py)."""
    from avrcl.core.sphere import octahedron_samples
    from avrcl.voxelize.light_kernel import LightKernel

    base = Scene(materials=(Material((0.2,) * 3, (0.8,) * 3, (0.3,) * 3, 16.0),),
                 lights=(Light.ambient_light((0.2,) * 3), Light.sun((0.3, -0.5, 0.8))))
    scene = colour_scene(base, [parse_colour("dec")])
    views = octahedron_samples(1).directions
    data = random_voxels(rng, 61, 12, len(scene.materials), views)
    got = LightKernel(rt, scene, views, 0.05).run(**data)
    want = reference(scene, data, views, 0.05)
    assert_channels(got, want, RTOL32, 16.0, "dec", end_on_slack(data, "float32", 0.05))


# ------------------------------------------------------------------ quantisation in the image


def _delta_e(a, b):
    """CIE76 Delta E per pixel of two linear RGB images (over black), through sRGB and Lab."""
    from skimage.color import deltaE_cie76, rgb2lab

    from avrcl.io.imageio import srgb_encode

    return deltaE_cie76(*(rgb2lab(np.clip(srgb_encode(np.clip(x, 0, 1)), 0, 1)) for x in (a, b)))


@pytest.mark.opencl
def test_palette_against_exact_colours_in_the_tube_reference(rt, rng):
    """The tube reference of 400 random segments, each coloured by its exact DEC colour (a
    material of its own), against the palette's: every pixel's sRGB value within the
    palette's bound, 1/32 (a lit pixel is lighting x colour, then encoded: a factor
    below 1 shrinks the difference; coverage blends are convex), plus the 8-bit step."""
    from avrcl.analysis.reference import default_camera, render_tubes
    from avrcl.io.imageio import srgb_encode

    n = 400
    p0 = rng.uniform(-1, 1, (n, 3))
    segs = make_segments(p0, p0 + 0.3 * rng.normal(size=(n, 3)), 0.02)
    base = Scene(materials=(Material((0.2,) * 3, (0.8,) * 3),),
                 lights=(Light.ambient_light((0.2,) * 3), Light.headlight()))
    pal = colour_scene(base, [parse_colour("dec")])
    q = segs.copy()
    q["material"] = palette_offsets(pal)[0] + dec_index(segs["p0"], segs["p1"])
    exact = base.with_(materials=(base.materials[0],) + tuple(
        Material(tuple(0.2 * c), tuple(0.8 * c)) for c in srgb_to_linear(dec_colours(segs["p0"], segs["p1"]))))
    e = segs.copy()
    e["material"] = 1 + np.arange(n)
    cam = default_camera(segs, 96, 96)
    a = render_tubes(e, exact, cam, 3, rt=rt).image[..., :3]
    b = render_tubes(q, pal, cam, 3, rt=rt).image[..., :3]
    assert np.abs(srgb_encode(np.clip(a, 0, 1)) - srgb_encode(np.clip(b, 0, 1))).max() <= 1 / 32 + 1e-6
    de = _delta_e(a, b)
    assert np.mean(de) < 1.0 and np.percentile(de, 99) < 5.0, (np.mean(de), np.percentile(de, 99))


# ------------------------------------------------------------------ CLI against the tube reference


def _cli(*args, cwd):
    r = subprocess.run([sys.executable, "-m", "avrcl", *map(str, args)], cwd=cwd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.mark.slow
@pytest.mark.opencl
def test_cli_dec_and_scalar_against_the_tube_reference(tmp_path):
    """generate --scalars, preprocess --color, render, reference --color, compare (--json).

    Bound: blurred (at the projected voxel footprint) PSNR >= 50 dB and mean CIE76
    Delta E < 1.5 (below the just-noticeable 2.3) against the tube reference. The palette
    only picks each segment's material and the tubes shade with the same materials per
    segment, so colouring adds no error of its own beyond what the AVR averaging of lines
    in a voxel gives; measured on PoCL for this scene at 32^3 voxels, each colouring alone
    for both line types: 58.0 dB / 0.66 (DEC),
    56.8 dB / 0.57 (scalar); the bounds leave room for another device's rounding and for
    the SH truncation, which is what the AVR error is made of (docs/colour.md)."""
    _cli("generate", "streamlines", "-n", "6000", "--scalars", "-o", "f.npy", cwd=tmp_path)
    # one job, both colourings: velocity lines by direction, vorticity lines by |curl u|
    (tmp_path / "job.toml").write_text('[[inputs]]\npath = "f.npy"\n[scene]\npreset = "streamlines"\n'
                                       '[scene.color]\nvelocity = "dec"\nvorticity = "scalar:speed:plasma"\n'
                                       '[grid]\nresolution = 32\n[sh]\norder = 4\n')
    _cli("preprocess", "--job", "job.toml", "-o", "f.avr", cwd=tmp_path)
    _cli("render", "f.avr", "--size", "96x96", "-o", "f.exr", cwd=tmp_path)
    # the store's scene, palettes and colour settings come with --like (no --job, no --color)
    _cli("reference", "f.npy", "--like", "f.exr", "-N", "3", "-o", "ref.exr", cwd=tmp_path)
    out = json.loads(_cli("compare", "ref.exr", "f.exr", "--json", cwd=tmp_path))
    assert out["blurred"]["psnr"] >= 50.0, out
    from avrcl.analysis.compare import blur
    from avrcl.io.imageio import read_exr

    a, b = (read_exr(tmp_path / f)[0][..., :3] for f in ("ref.exr", "f.exr"))
    de = _delta_e(blur(a, out["sigma_px"]), blur(b, out["sigma_px"]))
    assert np.mean(de) < 1.5, np.mean(de)
    man = json.loads((tmp_path / "f.avr" / "manifest.json").read_text())
    assert man["scene"]["colours"] == ["dec", "scalar:speed:plasma"]
    assert len(man["scene"]["materials"]) == 2 + len(dec_cells()) + 256
    # a coloured image: both hues of the palettes show (red-green-blue DEC, plasma's yellow)
    assert (a[..., 0] > 2 * a[..., 2] + 0.02).any() and (a[..., 2] > 2 * a[..., 0] + 0.02).any()


def test_generate_scalars_are_the_same_segments_with_a_field():
    from avrcl.io.generate import SCALAR_FIELDS, SCENES, iter_segments

    for name in SCENES:
        plain = np.concatenate(list(iter_segments(name, 3000, 2)))
        with_f = np.concatenate(list(iter_segments(name, 3000, 2, scalars=True)))
        for k in SEGMENT_DTYPE.names:
            np.testing.assert_array_equal(with_f[k], plain[k])
        v = with_f[SCALAR_FIELDS[name]]
        assert np.all(np.isfinite(v)) and v.min() >= 0 and v.max() > v.min(), name
