"""The clipper's device output fed straight to the lighting kernels (pack.cl, ``run_device``,
``Voxelizer(passthrough=True)``) against the host round trip (``run`` on ``clip`` output).

Tolerance (``_assert_close``): per voxel and channel, ``16 eps`` of the kernel's float
type times that channel's largest coefficient in the voxel. Measured (this PoCL CPU,
200k pieces, benchmarks' style block): with the double packer (every fp64 device, the
default) both paths are bit for bit equal, sampled and Funk-Hecke, float32 and float64
kernels; with the float packer (devices without fp64) Funk-Hecke is still equal (the
clipper's tangents are all within the 4 eps the host keeps as they are) and the sampled
path differs by up to 2 ulp per tangent component, 2.7 eps32 of the largest
coefficient. 16 eps leaves 6x for other devices' float ``sqrt``/division and numpy
builds whose sums round differently; a real packing error (a wrong row, material or
stride) moves coefficients by O(1) of that scale.
"""

from __future__ import annotations

import numpy as np
import pytest

from avrcl.core.errors import KernelBuildError
from avrcl.core.grid import Grid
from avrcl.core.scene import Light, Material, Scene, SHSettings
from avrcl.core.segments import make_segments
from avrcl.ocl import get_runtime
from avrcl.voxelize import voxelizer
from avrcl.voxelize.voxelizer import Voxelizer

pytestmark = pytest.mark.opencl

# Dyadic origin and edge: voxel faces are exact float32 numbers, so segments can lie on them.
H = 0.125
GRID = Grid((0.5, -1.0, 2.0), H, (13, 9, 11), block_size=8)  # partial last blocks
RGB = tuple(Material((0.1, 0.05 * i, 0.2), (0.8, 0.5, 0.1 * i), (0.5, 0.3, 0.9), k)
            for i, k in enumerate((0.0, 0.5, 1.0, 7.3, 100.0)))  # fmt: skip
GREY = tuple(Material((0.1,) * 3, (0.7,) * 3, (0.4,) * 3, k) for k in (0.0, 1.0, 16.0))
HEAD_RGB = (Light.ambient_light((0.2, 0.25, 0.3)), Light.headlight((1.0, 0.9, 0.8)))
HEAD_GREY = (Light.ambient_light((0.2,) * 3), Light.headlight())
SUN_RGB = (Light.ambient_light((0.2, 0.25, 0.3)), Light.sun((0.3, -0.5, 0.8), (1.0, 0.9, 0.8)))
SUN_GREY = (Light.ambient_light((0.2,) * 3), Light.sun((0.3, -0.5, 0.8)))

SCENES = {  # name: (materials, lights, method)
    "fh_rgb": (RGB, HEAD_RGB, "funk-hecke"),
    "fh_grey": (GREY, HEAD_GREY, "funk-hecke"),
    "sampled_rgb": (RGB, SUN_RGB, "sampled"),
    "sampled_grey": (GREY, SUN_GREY, "sampled"),
}


def _scene(name: str, dtype: str = "float32", order: int = 6) -> Scene:
    mats, lights, method = SCENES[name]
    return Scene(materials=mats, lights=lights, kernel_dtype=dtype,  # type: ignore[arg-type]
                 sh=SHSettings(order=order, subdivisions=2, method=method))  # type: ignore[arg-type]


def _block_segments(rng: np.random.Generator, key: tuple[int, int, int], n: int, nmat: int,
                    radius: float = 0.01 * H) -> np.ndarray:
    """``n`` segments around block ``key`` (some leave it, some stay out): 0.1 .. 1.5 h long,
    a quarter lying on a voxel face (axis-aligned or in the face's plane)."""
    lo = np.asarray(GRID.origin) + np.asarray(key) * GRID.block_size * H
    edge = GRID.block_size * H
    p0 = lo + rng.uniform(-0.1, 1.1, (n, 3)) * edge
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on_face = rng.random(n) < 0.25
    axis = rng.integers(0, 3, n)
    rows = np.flatnonzero(on_face)
    p0[rows, axis[rows]] = lo[axis[rows]] + np.round((p0[rows, axis[rows]] - lo[axis[rows]]) / H) * H
    d[rows, axis[rows]] = 0.0
    along = rows[rng.random(len(rows)) < 0.5]  # along a voxel edge: two coordinates on faces
    other = (axis[along] + 1) % 3
    p0[along, other] = lo[other] + np.round((p0[along, other] - lo[other]) / H) * H
    d[along, other] = 0.0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p1 = p0 + d * H * rng.uniform(0.1, 1.5, (n, 1))
    r = radius * 10.0 ** rng.uniform(-2, 0, n)
    return make_segments(p0, p1, r, 0, rng.integers(0, nmat, n))


def _assert_close(got: np.ndarray, want: np.ndarray, dtype: str) -> None:
    """Within 16 eps of each voxel-channel's largest |coefficient| (see the module docstring)."""
    assert got.shape == want.shape
    scale = np.abs(want).max(axis=2, keepdims=True)
    err = np.abs(got - want)
    tol = 16 * np.finfo(np.dtype(dtype)).eps * scale
    bad = err > tol
    assert not bad.any(), f"{bad.sum()} coefficients off, worst {np.max(err / np.where(scale > 0, scale, 1)):.3g} of scale"


@pytest.fixture(scope="module")
def voxelizers():
    """(host, device) Voxelizers per (scene, dtype, pack_fp64), built once."""
    cache: dict = {}

    def get(name: str, dtype: str, pack_fp64: bool | None = None) -> tuple[Voxelizer, Voxelizer]:
        k = (name, dtype, pack_fp64)
        if k not in cache:
            scene = _scene(name, dtype)
            dev = Voxelizer(scene, GRID, get_runtime(), passthrough=True)
            if pack_fp64 is not None:
                kern = dev.light if dev.method == "sampled" else dev.fh
                kern.pack_fp64 = pack_fp64
            cache[k] = (Voxelizer(scene, GRID, get_runtime(), passthrough=False), dev)
        return cache[k]

    return get


def _compare(host: Voxelizer, dev: Voxelizer, segs: np.ndarray, key, dtype: str) -> int:
    ids_h, c_h = host.coefficients(segs, key)
    ids_d, c_d = dev.coefficients(segs, key)
    np.testing.assert_array_equal(ids_d, ids_h)
    assert ids_d.dtype == ids_h.dtype == np.uint32
    _assert_close(c_d, c_h, dtype)
    return len(ids_h)


@pytest.mark.parametrize("name", sorted(SCENES))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_device_path_matches_host_path(rt, rng, voxelizers, name, dtype):
    """Blocks of 0, 1, 2, 37 and 2000 segments, one or several materials, inner and partial blocks."""
    if dtype == "float64" and not rt.info.fp64:
        # A device without fp64 (the PoCL CPU device has it) must refuse float64 kernels.
        with pytest.raises(KernelBuildError, match="fp64"):
            voxelizers(name, dtype)
        return
    host, dev = voxelizers(name, dtype)
    assert dev.method == SCENES[name][2]
    nmat = len(SCENES[name][0])
    filled = 0
    for key, n, m in [((0, 0, 0), 2000, nmat), ((1, 1, 1), 37, 2), ((1, 0, 1), 2, 1), ((0, 1, 0), 500, nmat),
                      ((0, 0, 0), 0, 1), ((1, 1, 0), 1, 1)]:
        filled += _compare(host, dev, _block_segments(rng, key, n, m), key, dtype) > 0
    assert filled >= 4  # the comparison saw voxels, not only empty blocks
    # segments outside the block: nothing to light on either path
    far = _block_segments(rng, (0, 0, 0), 50, nmat)
    ids, c = dev.coefficients(far, (5, 5, 5))
    # the same columns as a non-empty result (the even orders alone under headlights)
    assert len(ids) == 0 and c.shape == (0, dev.nch, dev.ncols)


def test_one_piece_on_a_voxel_face(rt, voxelizers):
    """A single segment lying in a voxel face belongs to the voxel above it on both paths."""
    host, dev = voxelizers("fh_grey", "float32")
    o = np.asarray(GRID.origin)
    seg = make_segments([o + [0.3 * H, 2 * H, 0.5 * H]], [o + [0.7 * H, 2 * H, 0.5 * H]], 0.01 * H, 0, 1)
    assert _compare(host, dev, seg, (0, 0, 0), "float32") == 1
    ids, _ = dev.coefficients(seg, (0, 0, 0))
    assert ids[0] == 0 + 8 * (2 + 8 * 0)


@pytest.mark.parametrize("name", ["fh_rgb", "sampled_rgb", "fh_grey"])
def test_float_packer_stays_within_tolerance(rt, rng, voxelizers, name):
    """The float packer (devices without fp64) against the host's float64 normalisation."""
    host, dev = voxelizers(name, "float32", pack_fp64=False)
    nmat = len(SCENES[name][0])
    assert _compare(host, dev, _block_segments(rng, (0, 0, 0), 3000, nmat), (0, 0, 0), "float32") > 100


def test_double_packer_is_bit_identical(rt, rng, voxelizers):
    """With fp64 the packer repeats the host's arithmetic exactly (measured: equal, see docstring)."""
    if not rt.info.fp64:
        # Without fp64 the double packer must be refused (the float packer is tested above).
        host, dev = voxelizers("fh_rgb", "float32", pack_fp64=True)
        with pytest.raises(KernelBuildError, match="fp64"):
            dev.coefficients(_block_segments(rng, (0, 0, 0), 10, 5), (0, 0, 0))
        return
    for name in ("fh_rgb", "sampled_rgb"):
        host, dev = voxelizers(name, "float32", pack_fp64=True)
        segs = _block_segments(rng, (0, 0, 0), 1500, 5)
        _, c_h = host.coefficients(segs, (0, 0, 0))
        _, c_d = dev.coefficients(segs, (0, 0, 0))
        # same operations in the same order and rounding (numpy here has no FMA in its
        # sums); were that to change on another build, the test above still bounds it
        np.testing.assert_array_equal(c_d, c_h)


def test_packed_rows_equal_the_host_packers(rt, rng, voxelizers):
    """The packed device rows themselves: FH SoA rows, remapped materials and zero padding."""
    import pyopencl as cl

    _, dev = voxelizers("fh_rgb", "float32")
    fh = dev.fh
    segs = _block_segments(rng, (0, 0, 0), 700, 5)
    segs["material"] = np.where(segs["material"] == 3, 4, 1)  # two materials: by-material rows
    dsub = dev.clipper.clip_device(segs, (0, 0, 0))
    h = dsub.get()
    fh.run_device(dsub, np.array([1, 4]))
    n, pad = len(h), len(h) + fh.vector_width
    soa = np.empty((4, pad), fh.real)
    m16 = np.empty(pad, np.uint16)
    cl.enqueue_copy(rt.queue, soa, fh.buffer("segments", soa.nbytes), is_blocking=True)
    cl.enqueue_copy(rt.queue, m16, fh.buffer("materials", m16.nbytes), is_blocking=True)
    np.testing.assert_array_equal(soa[:, n:], 0)
    np.testing.assert_array_equal(m16[n:], 0)
    np.testing.assert_array_equal(m16[:n], np.where(h.materials == 4, 1, 0))
    w = (h.radii * h.lengths) * np.float32(2)  # the host's float32 rounding
    np.testing.assert_array_equal(soa[3, :n], w)
    # tangents: unit to 4 eps (kept) or renormalised; within 1 ulp of float64 unit tangents
    t64 = h.tangents / np.linalg.norm(h.tangents.astype(np.float64), axis=1, keepdims=True)
    np.testing.assert_allclose(soa[:3, :n].T, t64, rtol=0, atol=4 * np.finfo(np.float32).eps)


def test_an_absent_material_row_changes_nothing(rt, rng, voxelizers):
    """The row mode from the segments' materials (a superset of the pieces'): an extra
    material with no pieces gives exactly the host's result while the mode stays by
    material, and within the kernel's rounding when it tips the mode to by-channel."""
    host, dev = voxelizers("fh_rgb", "float32")
    fh = dev.fh
    segs = _block_segments(rng, (0, 0, 0), 900, 2)  # materials 0, 1
    key = (0, 0, 0)
    dsub = dev.clipper.clip_device(segs, key)
    _, want = host.coefficients(segs, key)
    for extra in ([0, 1], [0, 1, 3], [0, 1, 2, 4], [0, 1, 2, 3, 4], None):
        got = fh.run_device(dsub, None if extra is None else np.array(extra))
        by_material = extra is not None and len(extra) <= fh.channels + 1
        if by_material:  # the extra rows sum exact zeros and add +0 to each coefficient
            np.testing.assert_array_equal(got, want)
        else:
            _assert_close(got, want, "float32")
    # and a material missing from the given set is refused, not silently dropped
    with pytest.raises(ValueError, match="missing"):
        fh.run_device(dsub, np.array([0]))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_thick_pieces_get_the_host_optical_depth(rt, rng, voxelizers, monkeypatch, dtype):
    """Pieces with coverage a = 2 r l / (1.5 h^2) > KERNEL_MAX_COVERAGE: the packer flags
    them, the host adds their optical depth from the read-back rows, as on the host path."""
    from avrcl.voxelize.fh_kernel import KERNEL_MAX_COVERAGE, FunkHeckeKernel

    if dtype == "float64" and not rt.info.fp64:
        with pytest.raises(KernelBuildError, match="fp64"):  # refused, as on the host path
            voxelizers("fh_rgb", dtype)
        return
    host, dev = voxelizers("fh_rgb", dtype)
    calls: list[int] = []
    orig = FunkHeckeKernel.add_thick

    def spy(self, out, off, lo, hi, soa, radii, lengths):
        calls.append(int(np.sum(soa[3, lo:hi] * self.inv_cov > self.a_max)))
        return orig(self, out, off, lo, hi, soa, radii, lengths)

    monkeypatch.setattr(FunkHeckeKernel, "add_thick", spy)
    key = (0, 0, 0)
    thin = _block_segments(rng, key, 800, 5)
    _compare(host, dev, thin, key, dtype)
    assert calls == [0]  # the host path looked and found none; the device path did not look
    thick = thin.copy()
    thick["radius"][::5] = 0.9 * H  # a = 2 * 0.9 h * l / 1.5 h^2 > 0.75 for pieces l > 0.625 h
    calls.clear()
    _compare(host, dev, thick, key, dtype)
    assert len(calls) == 2 and calls[0] == calls[1] > 10  # both paths, the same thick pieces
    assert KERNEL_MAX_COVERAGE == 0.75  # the rule the radii above were chosen for
    # The kernel's values come back in its type; the host's float64 terms are added to a
    # float64 copy, never rounded into the kernel's float32.
    assert dev.coefficients(thin, key)[1].dtype == np.dtype(dtype)
    assert dev.coefficients(thick, key)[1].dtype == np.float64


@pytest.mark.parametrize("name", ["fh_rgb", "sampled_rgb"])
def test_bad_inputs_fail_as_on_the_host_path(rt, rng, voxelizers, name):
    """What the clipper copies unchecked (material, radius) reaches the host path's checks."""
    host, dev = voxelizers(name, "float32")
    key = (0, 0, 0)
    segs = _block_segments(rng, key, 300, 5)
    bad_mat = segs.copy()
    bad_mat["material"][5] = 17
    for v in (host, dev):
        with pytest.raises(ValueError, match="material"):
            v.coefficients(bad_mat, key)
    if name.startswith("fh"):  # the sampled host path does not check radii
        nan_r = segs.copy()
        nan_r["radius"][:] = np.nan
        for v in (host, dev):
            with pytest.raises(ValueError, match="finite"):
                v.coefficients(nan_r, key)
    _compare(host, dev, segs, key, "float32")  # and the voxelizers still work after it


def test_preprocess_stores_agree(tmp_path, monkeypatch):
    """``avrcl preprocess`` with and without the round trip: the stores decode alike."""
    from avrcl import open_store
    from avrcl.cli import main
    from avrcl.io.generate import generate

    src = tmp_path / "spirals.npy"
    generate("spirals", 5000, 3, src)
    calls: list[int] = []
    orig = Voxelizer.coefficients_device

    def spy(self, segments, key):
        calls.append(len(segments))
        return orig(self, segments, key)

    monkeypatch.setattr(Voxelizer, "coefficients_device", spy)
    dense = {}
    for passthrough in (False, True):
        calls.clear()
        monkeypatch.setattr(voxelizer, "PASSTHROUGH", passthrough)
        voxelizer.forget_voxelizers()  # the process's cached Voxelizer was made with the other
        out = tmp_path / f"out-{passthrough}.avr"
        # --workers 1: voxelized in this process, where the patched constant holds
        assert main(["preprocess", str(src), "-o", str(out), "--scene", "spirals", "--resolution", "20",
                     "--block-size", "8", "--order", "4", "--tolerance", "0", "--precision", "float32",
                     "--workers", "1"]) == 0
        assert bool(calls) is passthrough  # the path under test was the one taken
        store = open_store(out)
        dense[passthrough] = {tuple(r.block) + (r.type,): store.dense_block(r) for r in store.blocks(0)}
    voxelizer.forget_voxelizers()
    assert dense[True].keys() == dense[False].keys() and len(dense[True]) > 3
    for k, (ids, c) in dense[True].items():
        ids_h, c_h = dense[False][k]
        np.testing.assert_array_equal(ids, ids_h)
        _assert_close(c, c_h, "float32")  # float32 stored values of float32 kernels' sums
