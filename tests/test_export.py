"""``avrcl export``: the MRtrix SH layout by brute force, the files read back with nibabel and
VTK, ``sh2amp`` and ``tckmap -tod`` against the export (where MRtrix3 is installed), and the
command's refusals.

One small store (two crossing bundles of straight lines, one line type each, written as
``.tck`` files and preprocessed once through the CLI, float32, no truncation) is shared by
the module.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from avrcl.core.sh import n_coeffs, real_sh, sh_lm
from avrcl.export.mrtrix_sh import (
    area_kernel,
    area_to_tod,
    from_mrtrix,
    mrtrix_n_volumes,
    mrtrix_volume,
    odd_share,
    to_mrtrix,
)

RADIUS = 0.02
ORDER = 6
BOUNDS = (0.0, 0.0, 0.0, 8.0, 8.0, 8.0)
RESOLUTION = 16  # h = 0.5


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "avrcl", *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd)


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``avrcl ARGS`` in this process (the console script's own ``main``): exit status and
    stderr. The subprocess runs (:func:`_run`) show the same from outside."""
    from avrcl.cli import main

    capsys.readouterr()
    rc = main(list(args))
    return rc, capsys.readouterr().err


def _directions(n: int, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def mrtrix_basis(dirs: np.ndarray, lmax: int) -> np.ndarray:
    """MRtrix3's SH basis as its documentation writes it (concepts/spherical_harmonics):
    volume l(l+1)/2 + m of even l holds sqrt(2) Im Y_l^{-m} (m < 0), Y_l^0, sqrt(2) Re Y_l^m
    (m > 0), with scipy's complex Y_l^m (Condon-Shortley phase included, as MRtrix's
    Legendre functions have it). Written apart from avrcl.core.sh on purpose."""
    from scipy.special import sph_harm_y

    theta = np.arccos(np.clip(dirs[:, 2], -1, 1))
    phi = np.arctan2(dirs[:, 1], dirs[:, 0])
    out = np.zeros((len(dirs), mrtrix_n_volumes(lmax)))
    for ell in range(0, lmax + 1, 2):
        for m in range(-ell, ell + 1):
            y = sph_harm_y(ell, abs(m), theta, phi)
            out[:, ell * (ell + 1) // 2 + m] = (np.sqrt(2) * y.imag if m < 0 else y.real if m == 0
                                                else np.sqrt(2) * y.real)
    return out


# ------------------------------------------------------------------ the layout, brute force


def test_mrtrix_layout_is_avrcls_even_series_by_brute_force():
    """The converted coefficients in MRtrix's basis give avrcl's series' even part, everywhere
    (float64, 2000 directions; 1e-12: a few ulps of sums of ~50 unit-sized terms)."""
    rng = np.random.default_rng(7)
    order, lmax = 7, 6
    c = rng.normal(size=(3, n_coeffs(order)))
    d = _directions(2000, 8)
    ell, _ = sh_lm(n_coeffs(order))
    even = np.where((ell % 2 == 0) & (ell <= lmax), c, 0.0)
    want = even @ real_sh(d, order).T
    got = to_mrtrix(c, lmax) @ mrtrix_basis(d, lmax).T
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # The odd part is what is dropped: the full series minus the even one.
    full = c @ real_sh(d, order).T
    assert np.max(np.abs(full - got)) > 0.1
    assert odd_share(np.where(ell <= lmax, c, 0)) == pytest.approx(
        np.sum(c[:, (ell % 2 == 1) & (ell <= lmax)] ** 2) / np.sum(c[:, ell <= lmax] ** 2))
    # Round trip, the volume index formula, and a store order below the asked lmax (zero-padded).
    np.testing.assert_array_equal(to_mrtrix(from_mrtrix(to_mrtrix(c, 6)), 6), to_mrtrix(c, 6))
    assert [mrtrix_volume(2, m) for m in (-2, 0, 2)] == [1, 3, 5] and mrtrix_volume(6, 6) == 27
    assert to_mrtrix(c[:, :9], 4).shape == (3, 15) and not to_mrtrix(c[:, :9], 4)[:, 6:].any()


def test_area_kernel_is_the_funk_hecke_eigenvalue_by_quadrature():
    """2 pi g_l Y_lm(T) are the SH coefficients of sqrt(1 - (V.T)^2), projected by a product
    quadrature (Gauss-Legendre in cos theta x uniform phi). The kernel's kink at V = +-T
    limits the quadrature's accuracy: about 1.5e-6 at 120 x 240 nodes; 1e-5 is the bound."""
    T = _directions(3, 11)
    x, w = np.polynomial.legendre.leggauss(120)
    phi = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    V = np.stack([st * np.cos(ph), st * np.sin(ph), ct], axis=-1).reshape(-1, 3)
    W = (w[:, None] * np.full(len(phi), 2 * np.pi / len(phi))).ravel()
    Y = mrtrix_basis(V, ORDER)
    for t in T:
        f = np.sqrt(np.maximum(0.0, 1 - (V @ t) ** 2))
        coeffs = (f * W) @ Y
        np.testing.assert_allclose(coeffs, area_kernel(ORDER) * mrtrix_basis(t[None], ORDER)[0], atol=1e-5)
        # Deconvolved: 1/|2 pi g_6| ~ 25 amplifies the quadrature's error.
        np.testing.assert_allclose(area_to_tod(coeffs), mrtrix_basis(t[None], ORDER)[0], atol=5e-4)


# ------------------------------------------------------------------------- one shared store


def _bundles() -> list[np.ndarray]:
    """Two crossing bundles of straight lines: along x, and along (0, 1, 0.7)."""
    rng = np.random.default_rng(3)
    lines = []
    t = np.linspace(0.0, 8.0, 33)
    for o in rng.uniform(2.0, 6.0, size=(12, 2)):
        lines.append(np.stack([t, np.full_like(t, o[0]), np.full_like(t, o[1])], axis=1))
        s = np.linspace(0.0, 1.0, 33)
        lines.append(np.stack([np.full_like(s, o[0]), 8.0 * s, 1.0 + 5.6 * s + 0.1 * o[1]], axis=1))
    return [ln.astype(np.float32) for ln in lines]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import nibabel as nib

    d = tmp_path_factory.mktemp("export")
    lines = _bundles()
    for name, part in (("lines", lines), ("along_x", lines[0::2]), ("oblique", lines[1::2])):
        nib.streamlines.save(nib.streamlines.Tractogram(part, affine_to_rasmm=np.eye(4)), str(d / f"{name}.tck"))
    out = d / "lines.avr"
    r = _run("preprocess", f"along_x={d / 'along_x.tck'}", f"oblique={d / 'oblique.tck'}", "--radius", str(RADIUS), "--resolution", str(RESOLUTION), "--bounds",
             *map(str, BOUNDS), "--order", str(ORDER), "--precision", "float32", "--tolerance", "0",
             "--workers", "1", "-o", str(out))
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.opencl
def test_nifti_reads_back_with_the_grids_affine(store: Path, tmp_path: Path):
    """Every quantity's file: nibabel reads it back, the affine maps voxel indices to the
    centres avrcl's grid gives, sform and qform agree, and the data are the export's."""
    import nibabel as nib

    from avrcl.export import export_volumes
    from avrcl.store import open_store

    r = _run("export", str(store), "-o", str(tmp_path / "x.nii.gz"), "--view-dir", "0.3,-0.2,0.9")
    assert r.returncode == 0, r.stderr
    s = open_store(store)
    grid = s.grid(0)
    vols = export_volumes(s, view_dir=(0.3, -0.2, 0.9))
    ijk = np.array([[0, 0, 0], [3, 5, 7], [15, 15, 15]])
    for q, k in (("density", None), ("opacity", None), ("color", 3), ("sh", 28)):
        img = nib.load(str(tmp_path / f"x_{q}.nii.gz"))
        assert img.shape == (*grid.shape, k) if k else img.shape == tuple(grid.shape)
        world = nib.affines.apply_affine(img.affine, ijk)
        np.testing.assert_allclose(world, np.asarray(grid.origin) + (ijk + 0.5) * grid.h, atol=1e-6)
        np.testing.assert_allclose(img.get_qform(), img.get_sform(), atol=1e-6)
        assert int(img.header["sform_code"]) == 1 and int(img.header["qform_code"]) == 1
        np.testing.assert_array_equal(np.asarray(img.dataobj), vols.arrays[q])
        assert bytes(img.header["descrip"]).startswith(b"avrcl export " + q.encode())
    dens = vols.arrays["density"]
    assert dens.max() > 0.01 and (dens > 0).sum() > 100
    op = vols.arrays["opacity"]
    assert 0 <= op.min() and op.max() <= 1 and np.array_equal(op > 0, dens > 0)
    # Colour where there are lines; the renderer's own combination gives the same (premultiplied) RGBA.
    from avrcl.core.camera import Camera
    from avrcl.render.evaluate import channel_sums, combine
    from avrcl.render.settings import RenderSettings
    from avrcl.render.volume import load_region

    region = load_region(s, 0, np.zeros(3, int), np.asarray(grid.shape), value_dtype="float32")
    c = 0.5 * (grid.lo + grid.hi)
    v = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    cam = Camera(eye=tuple(c + v), target=tuple(c), projection="orthographic")
    rgba = combine(channel_sums(region, cam, "block"), region, RenderSettings())
    v_ijk = np.stack(np.unravel_index(region.entry_voxel.astype(int), tuple(grid.shape[::-1])), 1)[:, ::-1]
    got_c = vols.arrays["color"][tuple(v_ijk.T)] * vols.arrays["opacity"][tuple(v_ijk.T)][:, None]
    np.testing.assert_allclose(got_c, rgba[:, :3], rtol=1e-5, atol=1e-7)  # float32 storage of the export


@pytest.mark.opencl
def test_vti_reads_back_as_cell_data(store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """The .vti: origin the grid's low corner, spacing h, one cell per voxel, and each cell
    array equal to the NIfTI export's voxel for voxel (VTK's x-fastest cell order)."""
    import nibabel as nib

    pytest.importorskip("vtkmodules", reason="vtk is an optional extra")
    from vtkmodules.util import numpy_support
    from vtkmodules.vtkIOXML import vtkXMLImageDataReader

    from avrcl.store import open_store

    for name in ("x.vti", "x.nii.gz"):
        rc, err = _cli(capsys, "export", str(store), "-o", str(tmp_path / name), "--eye", "4,-30,12")
        assert rc == 0, err
    reader = vtkXMLImageDataReader()
    reader.SetFileName(str(tmp_path / "x.vti"))
    reader.Update()
    img = reader.GetOutput()
    grid = open_store(store).grid(0)
    assert img.GetDimensions() == tuple(n + 1 for n in grid.shape)
    np.testing.assert_allclose(img.GetOrigin(), grid.origin)
    np.testing.assert_allclose(img.GetSpacing(), [grid.h] * 3)
    cd = img.GetCellData()
    assert img.GetPointData().GetNumberOfArrays() == 0
    # Cell (3, 5, 7)'s centre is voxel (3, 5, 7)'s.
    cid = img.ComputeCellId([3, 5, 7])
    bounds = np.array(img.GetCell(cid).GetBounds()).reshape(3, 2).mean(axis=1)
    np.testing.assert_allclose(bounds, np.asarray(grid.origin) + (np.array([3, 5, 7]) + 0.5) * grid.h)
    nx, ny, nz = grid.shape
    for q in ("density", "opacity", "color", "sh"):
        arr = numpy_support.vtk_to_numpy(cd.GetArray(q))
        want = np.asarray(nib.load(str(tmp_path / f"x_{q}.nii.gz")).dataobj)
        k = 1 if want.ndim == 3 else want.shape[3]
        np.testing.assert_array_equal(arr.reshape(nx * ny * nz, k), want.reshape(nx * ny * nz, k, order="F"))
    record = json.loads(img.GetFieldData().GetAbstractArray("avrcl_export").GetValue(0))
    assert record["view"] == {"eye": [4.0, -30.0, 12.0]} and record["sh"]["lmax"] == ORDER


@pytest.mark.opencl
def test_types_and_roi(store: Path):
    """Per-type exports add up to the all-types export (every quantity but colour is a sum
    over types; colour is their area-weighted mean), and a region of interest is the
    whole export's sub-box, its affine moved to the box's first voxel."""
    from avrcl.export import export_volumes
    from avrcl.store import open_store

    s = open_store(store)
    assert list(s.types) == ["along_x", "oblique"]
    v = (0.2, 0.9, 0.1)
    whole = export_volumes(s, ("density", "color", "sh"), view_dir=v)
    parts = [export_volumes(s, ("density", "color", "sh"), view_dir=v, types=[t]) for t in s.types]
    for q in ("density", "sh"):
        np.testing.assert_allclose(parts[0].arrays[q] + parts[1].arrays[q], whole.arrays[q], rtol=1e-5,
                                   atol=1e-6 * np.abs(whole.arrays[q]).max())
        assert np.abs(parts[0].arrays[q]).max() > 0 and np.abs(parts[1].arrays[q]).max() > 0
    dens = [p.arrays["density"][..., None] for p in parts]
    mean = (dens[0] * parts[0].arrays["color"] + dens[1] * parts[1].arrays["color"]) / np.maximum(dens[0] + dens[1],
                                                                                                   1e-30)
    np.testing.assert_allclose(mean, whole.arrays["color"], atol=1e-5)
    box = export_volumes(s, ("density", "sh"), view_dir=v, roi=((1.2, 2.0, 2.6), (5.0, 7.0, 6.1)))
    lo = box.lo
    # The voxels covering the box (h is 0.5 widened by a few ulps: 2.0 / h is just below 4).
    assert lo.tolist() == [2, 3, 5] and box.dims.tolist() == [8, 11, 8]
    sl = tuple(slice(int(a), int(a + n)) for a, n in zip(lo, box.dims, strict=True))
    for q in ("density", "sh"):
        np.testing.assert_array_equal(box.arrays[q], whole.arrays[q][sl])
    np.testing.assert_allclose(box.affine()[:3, 3], whole.affine()[:3, 3] + lo * whole.h)


@pytest.mark.opencl
def test_far_eye_is_the_view_direction(store: Path):
    """Per-voxel view vectors towards a far eye tend to the one view direction: the two
    densities agree to the eye's angular spread (~1e-5 rad at 1e6 away)."""
    from avrcl.export import export_volumes
    from avrcl.store import open_store

    s = open_store(store)
    d = np.array([0.5, 0.6, -0.3])
    a = export_volumes(s, ("density",), view_dir=d).arrays["density"]
    b = export_volumes(s, ("density",), eye=4 + 1e6 * d / np.linalg.norm(d)).arrays["density"]
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 * a.max())


@pytest.mark.opencl
@pytest.mark.skipif(shutil.which("sh2amp") is None, reason="MRtrix3's sh2amp not installed (apt-get install mrtrix3)")
def test_sh2amp_evaluates_the_exported_sh_as_avrcl_does(store: Path, tmp_path: Path):
    """MRtrix's own evaluation of the exported SH image at a direction V gives avrcl's area
    series at V (nothing is dropped: order 6, odd orders zero), i.e. density x h^2; float32
    files, so 1e-5 relative to the largest value."""
    import nibabel as nib

    from avrcl.export import export_volumes
    from avrcl.store import open_store

    assert _run("export", str(store), "-o", str(tmp_path / "sh.nii.gz"), "--what", "sh").returncode == 0
    dirs = _directions(4, 5)
    np.savetxt(tmp_path / "dirs.txt", dirs)
    r = subprocess.run(["sh2amp", "-quiet", str(tmp_path / "sh.nii.gz"), str(tmp_path / "dirs.txt"),
                        str(tmp_path / "amp.nii")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    amp = np.asarray(nib.load(str(tmp_path / "amp.nii")).dataobj)
    s = open_store(store)
    h = s.grid(0).h
    for i, v in enumerate(dirs):
        dens = export_volumes(s, ("density",), view_dir=v).arrays["density"] * h**2
        np.testing.assert_allclose(amp[..., i], dens, rtol=0, atol=1e-5 * dens.max())


def exact_lengths(lines: list[np.ndarray], origin: np.ndarray, h: float, shape: tuple[int, int, int]) -> np.ndarray:
    """Each voxel's length of the polylines, float64: every segment cut at the voxel planes
    it crosses, each piece given to the voxel of its midpoint."""
    out = np.zeros(shape)
    for ln in lines:
        pts = ln.astype(np.float64) - origin
        for p, q in zip(pts[:-1], pts[1:], strict=True):
            d = q - p
            cuts = [0.0, 1.0]
            for ax in range(3):
                if d[ax]:
                    k = np.arange(np.ceil(min(p[ax], q[ax]) / h), np.floor(max(p[ax], q[ax]) / h) + 1)
                    cuts += list((k * h - p[ax]) / d[ax])
            u = np.unique(np.clip(cuts, 0.0, 1.0))
            mid = p + 0.5 * (u[:-1] + u[1:])[:, None] * d
            ijk = np.floor(mid / h).astype(int)
            ok = np.all((ijk >= 0) & (ijk < np.array(shape)), axis=1)
            np.add.at(out, tuple(ijk[ok].T), (np.diff(u) * np.linalg.norm(d))[ok])
    return out


@pytest.mark.opencl
@pytest.mark.skipif(shutil.which("tckmap") is None, reason="MRtrix3's tckmap not installed (apt-get install mrtrix3)")
def test_tod_matches_tckmap_tod_voxel_by_voxel(store: Path, tmp_path: Path):
    """``tckmap -tod 6 -precise`` on the same tractogram, with avrcl's exported density as
    its template (so the grids are the same voxel for voxel), against ``--sh tod``.

    Expected relation: both are sums over the line pieces in a voxel of len_i Y_lm(T_i), in
    band l times tckmap's apodised-PSF weight a_l (a_0 = 1) and times 2r for avrcl
    (``docs/export.md``). Asserted, where both have lines: (1) avrcl's l = 0 is the exact
    clipped length (float64 here) to 1e-4; (2) tckmap's is within 5% of it everywhere and
    1% in 90% of the voxels: its ``-precise`` lengths are approximations (up to 3.2% here);
    (3) past that per-voxel length ratio, every band is one scale a_l for the whole image
    (to 1e-4 in the median voxel, 1e-2 in the worst, a crossing), and a_l falls with l; (4) the whole SH vectors' angular correlation >= 0.9999."""
    import nibabel as nib

    tck = store.parent / "lines.tck"
    assert _run("export", str(store), "-o", str(tmp_path / "a.nii.gz"), "--what", "density,sh", "--sh", "tod",
                "--json").returncode == 0
    r = subprocess.run(["tckmap", "-quiet", "-precise", "-tod", str(ORDER), "-template",
                        str(tmp_path / "a_density.nii.gz"), str(tck), str(tmp_path / "tod.nii.gz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ti = nib.load(str(tmp_path / "tod.nii.gz"))
    ai = nib.load(str(tmp_path / "a_sh.nii.gz"))
    np.testing.assert_allclose(ti.affine, ai.affine, atol=1e-6)
    t = np.asarray(ti.dataobj, dtype=np.float64)
    a = np.asarray(ai.dataobj, dtype=np.float64) / (2 * RADIUS)
    assert t.shape == a.shape == (16, 16, 16, 28)
    lines = (a[..., 0] > 0.02 * a[..., 0].max()) & (t[..., 0] > 0.02 * t[..., 0].max())
    assert lines.sum() > 100
    only = (a[..., 0] > 0.02 * a[..., 0].max()) ^ (t[..., 0] > 0.02 * t[..., 0].max())
    assert only.sum() <= 0.05 * lines.sum()  # voxels with lines on one side only: slivers at the threshold
    y00 = 0.5 / np.sqrt(np.pi)
    from avrcl.store import open_store

    grid = open_store(store).grid(0)  # h is 0.5 widened by a few ulps: the grid's exact values
    length = exact_lengths(_bundles(), np.asarray(grid.origin), grid.h, tuple(grid.shape))[lines]
    A, T = a[lines], t[lines]
    np.testing.assert_allclose(A[:, 0] / y00, length, rtol=1e-4)
    rho = T[:, 0] / A[:, 0]
    assert np.max(np.abs(rho - 1)) < 0.05 and np.percentile(np.abs(rho - 1), 90) < 0.01
    ell, _ = sh_lm(n_coeffs(ORDER))
    band = ell[ell % 2 == 0]
    scale = np.zeros(28)
    Ar = A * rho[:, None]
    for lv in range(0, ORDER + 1, 2):
        sel = band == lv
        k = np.sum(Ar[:, sel] * T[:, sel]) / np.sum(Ar[:, sel] ** 2)  # least-squares scale of the band
        scale[sel] = k
        resid = np.linalg.norm(T[:, sel] - k * Ar[:, sel], axis=1) / np.linalg.norm(T[:, sel], axis=1)
        # Typically 1e-5; crossing voxels, where tckmap's length errors differ between the
        # two bundles' streamlines so that one ratio per voxel cannot absorb them, up to ~5e-3.
        assert np.median(resid) < 1e-4 and resid.max() < 1e-2, (lv, k, np.median(resid), resid.max())
    assert scale[0] == pytest.approx(1.0, abs=1e-6)
    assert np.all(np.diff(scale[[0, 1, 6, 15]]) < 0)  # the apodisation lowers higher bands
    As = A * scale
    cos = np.sum(As * T, axis=1) / (np.linalg.norm(As, axis=1) * np.linalg.norm(T, axis=1))
    assert cos.min() >= 0.9999


# -------------------------------------------------------------------------- the command's refusals


@pytest.mark.opencl
def test_refusals(store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """Unknown suffix, missing store, existing output (without --force), another program's
    file (even with --force), a missing folder: exit 1, one line naming the file, nothing
    written or changed; --force replaces the command's own file."""
    r = _run("export", str(store), "-o", str(tmp_path / "x.png"))  # once as a separate process
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip() == (f"avrcl export: error: {tmp_path / 'x.png'}: unknown output type; the name must "
                                f"end with .nii.gz or .nii (NIfTI) or .vti (VTK image data)")
    cases = [
        (["export", str(tmp_path / "none.avr"), "-o", str(tmp_path / "y.nii.gz")], "none.avr: not a coefficient store"),
        (["export", str(store), "-o", str(tmp_path / "no" / "y.nii.gz")], "does not exist"),
        (["export", str(store), "-o", str(tmp_path / "y.nii.gz"), "--level", "3"], "no level 3"),
        (["export", str(store), "-o", str(tmp_path / "y.nii.gz"), "--type", "nope"], "not in the store"),
        (["export", str(store), "-o", str(tmp_path / "y.nii.gz"), "--lmax", "8"], "above the store's even SH order 6"),
    ]
    for args, why in cases:
        rc, err = _cli(capsys, *args)
        assert rc == 1 and why in err, (args, err)
    assert not list(tmp_path.glob("y*")) and not list(tmp_path.glob(".*tmp*"))
    d = tmp_path / "d.nii.gz"
    assert _cli(capsys, "export", str(store), "-o", str(d), "--what", "density")[0] == 0
    before = d.read_bytes()
    rc, err = _cli(capsys, "export", str(store), "-o", str(d), "--what", "density", "--view-dir", "0,0,1")
    assert rc == 1 and f"{d}: already exists; pass --force" in err
    assert d.read_bytes() == before
    rc, err = _cli(capsys, "export", str(store), "-o", str(d), "--what", "density", "--view-dir", "0,0,1", "--force")
    assert rc == 0, err
    assert d.read_bytes() != before
    # Several quantities: each file is checked before any is written.
    (tmp_path / "m_sh.nii.gz").write_bytes(b"someone else's file")
    rc, err = _cli(capsys, "export", str(store), "-o", str(tmp_path / "m.nii.gz"), "--force")
    assert rc == 1 and "m_sh.nii.gz: exists and was not written by avrcl export" in err
    assert not (tmp_path / "m_density.nii.gz").exists()
    import importlib.util

    has_vtk = importlib.util.find_spec("vtkmodules") is not None  # .vti needs the optional vtk extra
    for name in ("other.nii.gz", "other.vti")[: 2 if has_vtk else 1]:
        (tmp_path / name).write_bytes(b"someone else's file")
        rc, err = _cli(capsys, "export", str(store), "-o", str(tmp_path / name), "--what", "density", "--force")
        assert rc == 1 and "not written by avrcl export" in err, err
        assert (tmp_path / name).read_bytes() == b"someone else's file"
    (tmp_path / "dir.nii.gz").mkdir()
    rc, err = _cli(capsys, "export", str(store), "-o", str(tmp_path / "dir.nii.gz"), "--what", "sh", "--force")
    assert rc == 1 and "not written by avrcl export" in err
