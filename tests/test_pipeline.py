"""The whole preprocessing pipeline on small jobs: generate -> partition -> voxelize -> store."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from avrcl import open_store
from avrcl.core.errors import SceneError
from avrcl.io.generate import generate
from avrcl.jobs.jobfile import job_from_dict
from avrcl.jobs.pipeline import pending_blocks, run_job
from avrcl.ocl import get_runtime

pytestmark = pytest.mark.opencl


def _job_dict(tmp: Path, lights: list[dict] | None = None, **sh) -> dict:
    src = tmp / "spirals.npy"
    if not src.exists():
        generate("spirals", 6000, 3, src)
    d = {
        "job": {"name": "t", "output": str(tmp / "out.avr")},
        "inputs": [{"path": str(src)}],
        "grid": {"resolution": 24, "block_size": 8},
        "scene": {"preset": "spirals"},
        "sh": {"order": 4, "subdivisions": 2, "tolerance": 0.0, **sh},
        "resources": {"workers": 1, "memory_cap": "64MiB"},
    }
    if lights is not None:
        d["scene"]["lights"] = lights
    return d


def _job(tmp: Path, lights: list[dict] | None = None, **sh) -> object:
    return job_from_dict(_job_dict(tmp, lights, **sh), tmp)


def _digests(store: Path) -> dict[str, str]:
    return {str(p.relative_to(store)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(store.rglob("*.npz"))}


SUN = [{"kind": "ambient", "color": [0.2, 0.2, 0.2]},
       {"kind": "directional", "frame": "world", "direction": [0.3, 0.2, 1.0], "color": [1, 1, 1]}]


def test_sampled_store_matches_float64_reference(tmp_path):
    """Each voxel's coefficients equal the float64 reference lighting projected on SH."""
    from avrcl.core import sh
    from avrcl.core.sphere import octahedron_samples
    from avrcl.partition import open_partition
    from avrcl.voxelize.lighting import voxel_shade
    from avrcl.voxelize.pieces import clip_reference

    job = job_from_dict({**_job_dict(tmp_path, SUN, method="sampled"),
                         "scene": {"preset": "spirals", "lights": SUN, "precision": "float32"}}, tmp_path)
    run_job(job)
    store = open_store(job.output)
    part = open_partition(job.workdir)
    grid = store.grid(0)
    samples = octahedron_samples(2)
    m = sh.fit_matrix(2, 4, job.scene.sh.fit)
    checked = 0
    for rec in store.blocks(0)[:3]:
        key = tuple(rec.block)
        ids, dense = store.dense_block(rec)
        ref = clip_reference(part.read_block(key), grid, key)
        for row, vid in list(enumerate(ids))[:: max(1, len(ids) // 7)]:
            sel = ref.piece_voxel == vid
            shade = voxel_shade(ref.tangents[sel], ref.lengths[sel], ref.radii[sel], ref.materials[sel],
                                samples.directions, job.scene, grid.h)
            vals = np.concatenate([shade.area[None], (shade.intensity * shade.area[:, None]).T,
                                   shade.optical_depth[None]])
            want = vals @ m
            scale = np.abs(want).max(axis=1, keepdims=True) + 1e-30
            # float32 kernel against float64: the kernel tests bound colour at 2e-5 and
            # area/depth at 1e-5 relative; projection sums 128 samples (x10 headroom).
            np.testing.assert_allclose(dense[row] / scale, want / scale, atol=2e-4)
            checked += 1
    assert checked >= 5


def test_rerun_is_byte_identical_and_resumes(tmp_path):
    job = _job(tmp_path, SUN, method="sampled", tolerance=1e-3)
    run_job(job)
    first = _digests(Path(job.output))
    assert first and pending_blocks(job) == []
    # Lose one block file and corrupt another: the rerun remakes exactly those.
    names = sorted(first)
    (Path(job.output) / names[0]).unlink()
    p = Path(job.output) / names[-1]
    b = bytearray(p.read_bytes())
    b[-5] ^= 0xFF
    p.write_bytes(bytes(b))
    assert len(pending_blocks(job)) == 2
    run_job(job)
    assert _digests(Path(job.output)) == first
    assert pending_blocks(job) == []


def test_funk_hecke_needs_headlights(tmp_path):
    job = _job(tmp_path, SUN, method="funk-hecke")
    with pytest.raises(SceneError, match="headlights only"):
        run_job(job)


def test_headlight_funk_hecke_agrees_with_sampled(tmp_path):
    """Under headlights both paths estimate the same series; sampling error only."""
    fh = _job(tmp_path, None, method="funk-hecke", order=4)
    run_job(fh)
    sampled_dir = tmp_path / "s"
    sampled_dir.mkdir()
    sj = job_from_dict({
        "job": {"name": "s", "output": str(sampled_dir / "out.avr")},
        "inputs": [{"path": str(tmp_path / "spirals.npy")}],
        "grid": {"resolution": 24, "block_size": 8},
        "scene": {"preset": "spirals"},
        "sh": {"order": 4, "subdivisions": 4, "tolerance": 0.0, "method": "sampled"},
        "resources": {"workers": 1},
    }, tmp_path)
    run_job(sj)
    a, b = open_store(fh.output), open_store(sj.output)
    assert sorted(r.key for r in a.blocks(0)) == sorted(r.key for r in b.blocks(0))
    for rec in a.blocks(0):
        ia, da = a.dense_block(rec.key)
        ib, db = b.dense_block(rec.key)
        np.testing.assert_array_equal(ia, ib)
        scale = np.abs(da).max(axis=2, keepdims=True) + 1e-30
        # 2048 samples against exact coefficients: the sampled path's quadrature error
        # for order-4 series of these smooth zonal functions is below 1e-3 of the peak.
        np.testing.assert_allclose(db / scale, da / scale, atol=3e-3)


def test_extra_levels_share_bounds_and_fill_the_store(tmp_path):
    from avrcl.jobs.pipeline import partition_dir

    job = job_from_dict({**_job_dict(tmp_path, SUN, method="sampled"), "grid": {"resolution": 16, "block_size": 8, "levels": [32]}},
                        tmp_path)
    run_job(job)
    store = open_store(job.output)
    assert store.levels == 2
    g0, g1 = store.grid(0), store.grid(1)
    np.testing.assert_allclose(g0.origin, g1.origin)
    assert g1.h == pytest.approx(g0.h / 2, rel=1e-9)
    assert store.blocks(1) and partition_dir(job, 1).is_dir()
    # The finer level carries the same total projected area (order-0 area coefficient).
    totals = [sum(float(store.dense_block(r)[1][:, 0, 0].sum()) for r in store.blocks(lv)) for lv in (0, 1)]
    # Same segments, clipped finer: the area series' l=0 term is additive over pieces;
    # float32 accumulation over ~1e4 pieces bounds the difference at 1e-4 relative.
    assert totals[1] == pytest.approx(totals[0], rel=1e-4)


def test_underdetermined_sampling_is_refused(tmp_path):
    job = _job(tmp_path, SUN, method="sampled", order=16, subdivisions=2)
    with pytest.raises(SceneError, match="view samples"):
        run_job(job)


def test_two_types_render_like_one(tmp_path):
    """Two files preprocessed as two line types render as the same data preprocessed as one."""
    import numpy as np

    from avrcl.render import RenderSettings, render

    src = tmp_path / "all.npy"
    generate("spirals", 6000, 5, src)
    segs = np.load(src)
    np.save(tmp_path / "a.npy", segs[::2])
    np.save(tmp_path / "b.npy", segs[1::2])
    mat = {"ambient": [0.1, 0.05, 0.05], "diffuse": [0.8, 0.2, 0.2], "specular": [0.3, 0.3, 0.3],
           "shininess": 12.0}
    common = {
        "grid": {"resolution": 24, "block_size": 8,
                 "bounds": [segs["p0"].min(0).tolist(), segs["p0"].max(0).tolist()]},
        "sh": {"order": 4, "subdivisions": 2, "tolerance": 0.0},
        "resources": {"workers": 1},
    }
    lo = np.minimum(segs["p0"].min(0), segs["p1"].min(0)).tolist()
    hi = np.maximum(segs["p0"].max(0), segs["p1"].max(0)).tolist()
    common["grid"]["bounds"] = [lo, hi]
    two = job_from_dict({**common, "job": {"output": str(tmp_path / "two.avr")},
                         "inputs": [{"path": str(tmp_path / "a.npy"), "type": "a"},
                                    {"path": str(tmp_path / "b.npy"), "type": "b"}],
                         "scene": {"materials": [mat, mat], "lights": SUN}}, tmp_path)
    one = job_from_dict({**common, "job": {"output": str(tmp_path / "one.avr")},
                         "inputs": [{"path": str(src), "type": "all"}],
                         "scene": {"materials": [mat], "lights": SUN}}, tmp_path)
    run_job(two)
    run_job(one)
    s_two, s_one = open_store(two.output), open_store(one.output)
    assert list(s_two.types) == ["a", "b"]
    settings = RenderSettings()
    img_two = render(s_two, None, settings).image
    img_one = render(s_one, None, settings).image
    assert img_one.shape == img_two.shape and img_one[..., 3].max() > 0.05
    # Same segments, additive channels: only float32 rounding of the kernels, the
    # float16 render volume (2e-3 relative, docs/render.md) and the colour ratio differ.
    np.testing.assert_allclose(img_two, img_one, atol=4e-3)
    # and the comparison can tell: hiding one type changes the image far beyond that.
    from avrcl.render import TypeStyle

    half = render(s_two, None, RenderSettings(styles=(("b", TypeStyle(visible=False)),))).image
    assert np.abs(half - img_one).max() > 10 * 4e-3


def test_chunked_voxelization_sums_like_one_pass(tmp_path):
    """Chunks bound memory and change nothing but rounding (channels are sums)."""
    from avrcl.partition import open_partition
    from avrcl.voxelize.block import BlockSums
    from avrcl.voxelize.voxelizer import voxelizer_for

    job = _job(tmp_path, SUN, method="sampled")
    run_job(job)
    part = open_partition(job.workdir)
    vox = voxelizer_for(job.scene, part.grid, get_runtime())
    key = max(part.blocks, key=lambda b: b.segments).key
    segs = part.read_block(key)
    ids, whole = vox.coefficients(segs, key)
    step = max(1, len(segs) // 7)
    sums = BlockSums()  # what voxelize_block adds its chunks into
    for start in range(0, len(segs), step):
        sums.add(*vox.coefficients(segs[start:start + step], key))
    cids, chunked = sums.ids, sums.total
    np.testing.assert_array_equal(cids, ids)
    # float32 kernels: a different summation order moves each sum by a few ulp.
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-6 * np.abs(whole).max())


def test_block_sums_of_float32_chunks_are_float64() -> None:
    """A float32 Funk-Hecke kernel's coefficients come back unwidened; a block of several
    chunks still sums them in float64, as when they came widened (the same bytes)."""
    from avrcl.voxelize.block import BlockSums

    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 2, 4)).astype(np.float32)
    b = rng.normal(size=(4, 2, 4)).astype(np.float32)
    ia, ib = np.array([1, 3, 4, 7, 9], np.uint32), np.array([0, 3, 7, 10], np.uint32)
    sums, wide = BlockSums(), BlockSums()
    sums.add(ia, a)
    sums.add(ib, b)
    wide.add(ia, a.astype(np.float64))
    wide.add(ib, b.astype(np.float64))
    assert sums.total.dtype == np.float64
    np.testing.assert_array_equal(sums.ids, wide.ids)
    np.testing.assert_array_equal(sums.total, wide.total)


def test_ambient_only_colour_is_order_zero(tmp_path):
    """With ambient light only, each material's colour CA/A is one constant at every view."""
    from avrcl.core import sh

    amb = [{"kind": "ambient", "color": [0.5, 0.4, 0.3]}]
    d = _job_dict(tmp_path, amb, order=6, tolerance=1e-3)
    d["scene"]["precision"] = "float32"
    job = job_from_dict(d, tmp_path)
    run_job(job)
    store = open_store(job.output)
    m = job.scene.materials[0]
    want = np.array(m.ambient) * np.array([0.5, 0.4, 0.3])
    V = np.random.default_rng(4).normal(size=(200, 3))
    Y = sh.real_sh(V / np.linalg.norm(V, axis=1, keepdims=True), store.sh_order)
    checked = 0
    for rec in store.blocks(0):
        _, dense = store.dense_block(rec)
        area = dense[:, 0] @ Y.T
        ca = np.einsum("vcn,kn->vck", dense[:, 1:4], Y)
        ok = area > 1e-3 * area.max()
        # CA = c * A coefficient by coefficient, so truncation keeps the same terms of both
        # and the ratio is c up to float32 rounding of the kernel's sums.
        for ch in range(3):
            np.testing.assert_allclose(ca[:, ch][ok] / area[ok], want[ch], rtol=1e-4)
        checked += int(ok.sum())
    assert checked > 1000


def test_partition_reuse_needs_the_same_input_bytes_for_old_and_new_digests(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import hashlib
    import os
    from types import SimpleNamespace

    from avrcl.io import checksums
    from avrcl.jobs.pipeline import inputs_unchanged

    f = tmp_path / "in.npy"
    f.write_bytes(b"\x93NUMPY" + bytes(range(200)))
    from avrcl.core.scene import Scene
    from avrcl.io.inputs import InputSpec

    job = SimpleNamespace(inputs=[SimpleNamespace(path=str(f))], scene=Scene(),  # uncoloured (docs/colour.md)
                          input_specs=lambda: [InputSpec(str(f))])
    path, size = os.path.abspath(f), f.stat().st_size
    opts = {"format": "segments", "line_type": None, "radius": None, "material": None}
    new = {"path": path, "bytes": size, "digest": checksums.file_checksum(str(f), checksums.INPUT_KIND)[0], **opts}
    old = {"path": path, "bytes": size, "blake2b": hashlib.blake2b(f.read_bytes()).hexdigest(), **opts}
    for rec in (new, old):
        assert inputs_unchanged(SimpleNamespace(inputs=[rec]), job)
    # the same bytes read with another radius, line type or material make other block files
    for other in ({"radius": 0.5}, {"line_type": 1}, {"material": 2}):
        assert not inputs_unchanged(SimpleNamespace(inputs=[{**new, **other}]), job)
    # same size, one byte changed: neither kind of digest lets the partition be reused
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    for rec in (new, old):
        assert not inputs_unchanged(SimpleNamespace(inputs=[rec]), job)
    assert not inputs_unchanged(SimpleNamespace(inputs=[{"path": path, "bytes": size, **opts}]), job)


def test_block_read_in_chunks_gives_the_same_store_up_to_rounding(tmp_path, monkeypatch):
    """voxelize_block reads each block file in VOXELIZE_CHUNK pieces and voxelizes the
    types of each piece: with chunks of 1/7 of the busiest block and two interleaved
    line types, every stored coefficient equals the one-chunk store's to float32 rounding."""
    import numpy as np

    from avrcl.partition import open_partition
    from avrcl.voxelize import block

    src = tmp_path / "all.npy"
    generate("spirals", 6000, 5, src)
    segs = np.load(src)
    np.save(tmp_path / "a.npy", segs[::2])
    np.save(tmp_path / "b.npy", segs[1::2])
    lo = np.minimum(segs["p0"].min(0), segs["p1"].min(0)).tolist()
    hi = np.maximum(segs["p0"].max(0), segs["p1"].max(0)).tolist()
    mat = {"ambient": [0.1, 0.05, 0.05], "diffuse": [0.8, 0.2, 0.2], "specular": [0.3, 0.3, 0.3], "shininess": 12.0}

    def job(name: str):  # type: ignore[no-untyped-def]
        return job_from_dict({
            "job": {"output": str(tmp_path / f"{name}.avr")},
            "inputs": [{"path": str(tmp_path / "a.npy"), "type": "a"}, {"path": str(tmp_path / "b.npy"), "type": "b"}],
            "grid": {"resolution": 24, "block_size": 8, "bounds": [lo, hi]},
            "scene": {"materials": [mat, mat], "lights": SUN, "precision": "float32"},
            "sh": {"order": 4, "subdivisions": 2, "tolerance": 0.0, "method": "sampled"},
            "resources": {"workers": 1},
        }, tmp_path / name)

    whole = job("whole")
    run_job(whole)
    busiest = max(open_partition(whole.workdir).blocks, key=lambda b: b.segments)
    monkeypatch.setattr(block, "VOXELIZE_CHUNK", max(1, busiest.segments // 7))
    chunked = job("chunked")
    run_job(chunked)
    a, b = open_store(whole.output), open_store(chunked.output)
    recs = a.blocks()
    assert sorted(r.path for r in recs) == sorted(r.path for r in b.blocks()) and len(recs) > 2
    assert {r.type for r in recs} == {0, 1}
    for rec in recs:
        x, y = a.read_block(rec.path), b.read_block(rec.path)
        np.testing.assert_array_equal(x.voxel, y.voxel)
        # tolerance 0: the same coefficients are kept; float32 sums in another grouping
        # move each by a few ulp of the largest in its block
        np.testing.assert_array_equal(x.offsets, y.offsets)
        np.testing.assert_allclose(y.values_float32(), x.values_float32(), rtol=1e-5,
                                   atol=1e-6 * np.abs(x.values_float32()).max())


@pytest.mark.parametrize("order", [0, 1, 2, 5, 8])
def test_order_runs_cover_the_even_and_odd_columns(order):
    import numpy as np

    from avrcl.core import sh
    from avrcl.voxelize.voxelizer import order_runs

    nc = sh.n_coeffs(order)
    for even, want in ((True, sh.even_indices(order)), (False, np.setdiff1d(np.arange(nc), sh.even_indices(order)))):
        runs = order_runs(nc, even)
        assert [c for a, b, _ in runs for c in range(a, b)] == list(want)
        # sources are the runs' positions among those columns alone, in order
        assert [s for _, _, s in runs] == list(np.cumsum([0] + [b - a for a, b, _ in runs])[:-1])


@pytest.mark.parametrize("lights", [None, SUN])
def test_projection_layout_and_its_columns(tmp_path, lights):
    """Voxelizer.project: under headlights the even orders alone, in coeff_cols order;
    otherwise the full layout with the odd orders of area and optical depth exactly 0.
    Packed through coeff_cols, both give the same store rows as the full layout."""
    import numpy as np

    from avrcl.core import sh
    from avrcl.partition import open_partition
    from avrcl.store import pack_coefficients
    from avrcl.voxelize.block import truncate_block
    from avrcl.voxelize.voxelizer import voxelizer_for

    job = _job(tmp_path, lights, method="sampled")
    run_job(job)
    vox = voxelizer_for(job.scene, open_partition(job.workdir).grid, get_runtime())
    rng = np.random.default_rng(8)
    samples = rng.normal(size=(37, vox.nch, vox.fit.shape[0])).astype(vox.fit.dtype)
    prod = samples.reshape(37 * vox.nch, -1) @ vox.fit
    got = vox.project(samples)
    full = np.zeros((37, vox.nch, vox.nc), dtype=prod.dtype)
    if vox.even_samples:
        assert vox.coeff_cols is not None and np.array_equal(vox.coeff_cols, sh.even_indices(job.scene.sh.order))
        assert np.array_equal(got, prod.reshape(37, vox.nch, -1))
        full[:, :, vox.coeff_cols] = got
    else:
        assert vox.coeff_cols is None
        full = prod.reshape(37, vox.nch, vox.nc).copy()
        full[:, 0, vox.odd_cols] = 0
        full[:, -1, vox.odd_cols] = 0
        assert np.array_equal(got, full)
    ids = np.arange(37)
    want = pack_coefficients(ids, full, truncate_block(full, job.scene))
    mine = pack_coefficients(ids, got, truncate_block(got, job.scene), vox.coeff_cols)
    for a, b in zip(want, mine, strict=True):
        assert np.array_equal(a, b)


DIFFUSE_SUN = {"materials": [{"ambient": [0.1, 0.05, 0.05], "diffuse": [0.8, 0.3, 0.2], "specular": [0, 0, 0]}],
               "lights": [{"kind": "ambient", "color": [0.2, 0.2, 0.2]},
                          {"kind": "directional", "frame": "world", "direction": [0.3, 0.2, 1.0], "color": [1, 0.9, 0.8]},
                          {"kind": "directional", "frame": "eye", "direction": [0, 0, 1], "color": [0.3, 0.3, 0.3]}]}


@pytest.mark.parametrize("fit", ["lstsq", "project"])
def test_the_odd_part_in_closed_form_against_the_whole_sphere(tmp_path, monkeypatch, fit):
    """Diffuse under a sun and a headlight: the voxelizer samples the even part on the
    hemisphere and takes colour's odd part (order 1) in closed form; against the whole
    sphere's samples fitted at every order (``ODD_CLOSED_FORM = False``), block by block,
    voxel by voxel. The even orders are the same sums (the antipodal samples' odd parts
    cancel): equal to float32 rounding. With the least-squares fit the odd orders are too
    (on antipodal samples the fit of an order-1 function is exact and leaves l = 3, 5 at
    rounding); with the default quadrature projection the whole sphere's odd orders are the
    quadrature's Gram matrix applied to the closed form's l = 1: the same l = 1 (the
    octahedron integrates order 2 exactly) and an aliasing into l = 3 (0.9% of l = 1 at 2
    subdivisions; into l = 5, 4.8%) which the closed form has not."""
    from avrcl.core import sh
    from avrcl.core.sphere import octahedron_samples
    from avrcl.partition import open_partition
    from avrcl.voxelize import voxelizer as vz

    d = _job_dict(tmp_path, order=4, fit=fit)
    d["scene"].update(DIFFUSE_SUN)
    job = job_from_dict(d, tmp_path)
    run_job(job)
    man = open_partition(job.workdir)
    got = {}
    for closed in (True, False):
        monkeypatch.setattr(vz, "ODD_CLOSED_FORM", closed)
        vz.forget_voxelizers()
        vox = vz.voxelizer_for(job.scene, man.grid, get_runtime())
        assert vox.odd_linear is closed and vox.method == "sampled"
        got[closed] = [(key, *vox.coefficients(next(man.iter_block(man.block(key), 1 << 20)), key))
                       for key in [b.key for b in man.blocks]]
        if closed:
            cols = vox.coeff_cols
        else:
            assert vox.coeff_cols is None
    vz.forget_voxelizers()
    samples = octahedron_samples(job.scene.sh.subdivisions)
    basis = sh.real_sh(samples.directions, 4)
    assert list(cols) == [0, 1, 2, 3, *[c for c in sh.even_indices(4) if c > 3]]
    even, l1, odd_high = sh.even_indices(4), np.arange(1, 4), np.array([9, 10, 11, 12, 13, 14, 15])
    for (key, ids_a, a), (_, ids_b, b) in zip(got[True], got[False], strict=True):
        assert np.array_equal(ids_a, ids_b) and a.shape[2] == len(cols) and b.shape[2] == sh.n_coeffs(4)
        full = np.zeros_like(b)
        full[:, :, cols] = a
        scale = np.abs(b).max()
        np.testing.assert_allclose(full[:, :, even], b[:, :, even], rtol=0, atol=2e-6 * scale, err_msg=str(key))
        assert np.all(full[:, [0, -1]][:, :, l1] == 0) and np.all(full[:, :, odd_high] == 0)
        colour = b[:, 1:-1]
        if fit == "lstsq":
            np.testing.assert_allclose(full[:, 1:-1][:, :, l1], colour[:, :, l1], rtol=0, atol=2e-6 * scale)
            assert np.abs(colour[:, :, odd_high]).max() <= 2e-6 * scale
        else:  # the quadrature of an order-1 function: its Gram matrix times the closed form
            gram = (basis * samples.weights[:, None]).T @ basis
            odd_cols = np.concatenate([l1, odd_high])
            want = full[:, 1:-1][:, :, l1] @ gram[np.ix_(l1, odd_cols)]
            np.testing.assert_allclose(colour[:, :, odd_cols], want, rtol=0, atol=2e-6 * scale)
            assert np.abs(gram[np.ix_(l1, odd_high)]).max() > 1e-3  # aliasing the closed form has not


@pytest.mark.parametrize("layout", ["compact", "full", "float32", "empty", "sun", "sun-grey", "sun-one-voxel"])
def test_truncate_pack_is_truncate_block_then_pack(layout):
    """The chunked, fused truncation and packing gives the arrays of the two calls: the
    compact layouts, and the full layout under a world light (colour keeps its odd
    orders, area and optical depth are even: each truncated on its own columns)."""
    from avrcl.core import sh
    from avrcl.core.scene import Light, Scene, SHSettings, features
    from avrcl.store import pack_coefficients
    from avrcl.voxelize.block import truncate_block, truncate_pack

    rng = np.random.default_rng(7)
    order = 6
    even = sh.even_indices(order)
    odd = np.setdiff1d(np.arange(sh.n_coeffs(order)), even)
    sun = layout.startswith("sun")
    lights = (Light.ambient_light((0.2,) * 3), Light.sun((0.3, -0.5, 0.8)))
    scene = Scene(sh=SHSettings(order=order, tolerance=1e-3), **({"lights": lights} if sun else {}))
    assert features(scene).colour_even is not sun
    n = {"empty": 0, "sun-one-voxel": 1}.get(layout, 3000)  # more rows than one chunk
    nch = 3 if layout == "sun-grey" else 5
    cols = None if layout == "full" or sun else even
    nc = sh.n_coeffs(order) if cols is None else len(even)
    c = rng.normal(size=(n, nch, nc)) * np.exp(-0.2 * np.arange(nc))
    if n > 40:
        c[:40] = rng.choice([0.0, 0.5, 1.0], size=(40, nch, nc))  # ties at the thresholds
    if layout == "full":  # odd orders zero under headlights: the even-column shortcut
        c[..., odd] = 0.0
    if sun:  # area and optical depth are even in V whatever the light
        c[:, [0, -1]] = np.where(np.isin(np.arange(nc), odd), 0.0, c[:, [0, -1]])
    if layout == "float32":
        c = c.astype(np.float32)
    ids = np.arange(n, dtype=np.uint32)
    want = pack_coefficients(ids, c, truncate_block(c, scene), cols)
    got = truncate_pack(ids, c, scene, cols)
    for w, g in zip(want, got, strict=True):
        assert w.dtype == g.dtype and np.array_equal(w, g)
    if sun and n:  # an odd coefficient of the area is refused as truncate_block refuses it
        c[n // 2, 0, odd[3]] = 1e-3
        for call in (lambda: truncate_block(c, scene), lambda: truncate_pack(ids, c, scene, cols)):
            with pytest.raises(ValueError, match="outside `columns` must be zero"):
                call()


@pytest.mark.slow
def test_pool_workers_start_while_the_partition_runs(tmp_path):
    """run_job starts its local pool's workers before partitioning, on a thread (their
    start overlaps it and does not delay it): at the partition's first progress report
    they are starting or running, and the store is the one a serial run makes. A rerun
    with nothing left to do closes the pool unused: no worker outlives run_job."""
    import multiprocessing as mp
    import threading

    job = _job(tmp_path)
    serial = _job(tmp_path / "serial")
    run_job(serial, executor="serial")
    seen: list[tuple[int, bool]] = []

    def progress(event: dict) -> None:
        if event.get("stage") == "partitioning" and not seen:
            starting = any(t.name == "avrcl-pool-start" for t in threading.enumerate())
            seen.append((len(mp.active_children()), starting))

    run_job(job, workers=2, progress=progress)
    assert seen and (seen[0][0] >= 2 or seen[0][1])
    assert _digests(Path(job.output)) == _digests(Path(serial.output))
    before = {p.pid for p in mp.active_children()}
    run_job(job, workers=2)  # complete: no block to do, the pool closed unused
    # Its workers exit on the pool's shutdown (under load a worker still starting may
    # take a while): none may be left running.
    left = [p for p in mp.active_children() if p.pid not in before and p.name.startswith("SpawnProcess")]
    for p in left:
        p.join(60)
    assert not [p for p in left if p.is_alive()]


def test_a_kept_partition_read_with_another_radius_is_not_reused(tmp_path):
    """The same input bytes with another radius option make other block files: a kept
    partition of the first run is not reused by a --force rerun with the second radius,
    whose store is the one a clean run with that radius makes."""
    def job(out: str, radius: float) -> object:
        d = _job_dict(tmp_path)
        d["inputs"] = [{"path": str(tmp_path / "spirals.npy"), "radius": radius}]
        d["job"] = {"name": "t", "output": str(tmp_path / out)}
        return job_from_dict(d, tmp_path)

    run_job(job("a.avr", 0.002), executor="serial", keep_parts=True)
    first = _digests(tmp_path / "a.avr")
    run_job(job("a.avr", 0.004), executor="serial", keep_parts=True, force=True)
    run_job(job("clean.avr", 0.004), executor="serial")
    assert _digests(tmp_path / "a.avr") != first
    assert _digests(tmp_path / "a.avr") == _digests(tmp_path / "clean.avr")


def _blas_threads() -> int:
    from threadpoolctl import threadpool_info

    return max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")


@pytest.mark.slow
def test_blocks_run_with_one_blas_thread(tmp_path):
    """A pool worker's BLAS runs one thread (its idle pool spun on the other workers'
    cores after each projection: a sun job's voxelize took as long on 2 workers as on 1);
    blocks run in this process limit it while they run, and give it back."""
    from threadpoolctl import threadpool_limits

    from avrcl.jobs import pipeline

    pool = pipeline.local_pool(2, get_runtime())
    try:  # fresh workers: their BLAS starts with a thread per core
        assert [f.result(timeout=120) for f in [pool.submit(_blas_threads) for _ in range(2)]] == [1, 1]
    finally:
        pool.close()
    seen = []

    def progress(event: dict) -> None:  # called here as each block finishes
        if event.get("stage") == "voxelizing" and event.get("blocks_done"):
            seen.append(_blas_threads())

    # this process's BLAS may be limited already (an in-process Dask worker of another
    # test limits it for good): two threads for the test, to see them limited and back
    with threadpool_limits(limits=2, user_api="blas"):
        if _blas_threads() < 2:
            pytest.skip("this machine's BLAS cannot run two threads (one core): nothing to limit; "
                        "the test runs wherever there are two cores or more")
        run_job(_job(tmp_path, method="sampled"), executor="serial", progress=progress)
        assert _blas_threads() == 2
    assert seen and set(seen) == {1}


def test_a_jobs_partition_is_unsynced_and_checked_only_after_a_reboot(tmp_path, monkeypatch, caplog):
    """A job writes its partition's block files without fsync (its manifest with), recording
    this boot: a rerun in the same boot reuses the partition without reading its blocks; a
    rerun after a reboot (another boot id) reuses it when every block's checksum still
    matches, and partitions again, with a warning, when one block file changed; the store
    is the same bytes every time."""
    import json
    import logging

    from avrcl.io.durable import boot_id
    from avrcl.jobs.pipeline import partition_dir
    from avrcl.partition import manifest as manifest_mod
    from avrcl.partition import open_partition

    job = _job(tmp_path)
    run_job(job, executor="serial", keep_parts=True)
    want = _digests(tmp_path / "out.avr")
    part = partition_dir(job, 0)
    recorded = json.loads((part / "manifest.json").read_text())
    assert recorded["blocks_synced"] is False
    assert recorded["boot_id"] == boot_id() and recorded["boot_id"]  # Linux: the kernel's boot id
    created = recorded["created_unix"]

    def rerun() -> float:
        run_job(job, executor="serial", keep_parts=True, force=True)
        assert _digests(tmp_path / "out.avr") == want
        return json.loads((part / "manifest.json").read_text())["created_unix"]

    # the same boot: reused, and no block read for it (the checksum pass would raise here)
    def no_read(*a, **k):  # noqa: ANN002, ANN003
        raise AssertionError("read a block file to decide a same-boot reuse")

    with monkeypatch.context() as m:
        m.setattr(manifest_mod.PartitionManifest, "read_block", no_read)
        assert open_partition(part).blocks_intact()
    assert rerun() == created

    # after a reboot, intact: reused
    monkeypatch.setattr(manifest_mod, "boot_id", lambda: "another-boot")
    assert rerun() == created
    # after a reboot, one block file zeroed at the same size (what a power loss may leave)
    man = open_partition(part)
    victim = part / max(man.blocks, key=lambda b: b.segments).file
    victim.write_bytes(bytes(victim.stat().st_size))
    assert not man.blocks_intact()
    with caplog.at_level(logging.WARNING, logger="avrcl"):
        assert rerun() != created
    assert any("partitioning again" in r.getMessage() for r in caplog.records)
    assert open_partition(part).blocks_intact()  # the new partition's files, checked: whole


def test_partition_syncs_its_blocks_unless_asked_not_to(tmp_path):
    """partition()'s default fsyncs the block files (blocks_synced, no boot id: trusted after
    any reboot, as partitions written before the key); sync_blocks=False records the boot;
    a manifest without the keys reads as synced."""
    import json

    from avrcl.io.durable import boot_id
    from avrcl.partition import open_partition, partition

    src = tmp_path / "l.npy"
    generate("spirals", 500, 3, src)
    for sync, want_boot in ((None, None), (False, boot_id())):
        out = tmp_path / f"p-{sync}"
        man = partition([str(src)], out, 16, block_size=8, **({} if sync is None else {"sync_blocks": sync}))
        d = json.loads((out / "manifest.json").read_text())
        assert (d["blocks_synced"], d["boot_id"]) == (sync is None, want_boot)
        assert (man.blocks_synced, man.boot_id) == (sync is None, want_boot)
        for k in ("blocks_synced", "boot_id"):
            del d[k]
        (out / "manifest.json").write_text(json.dumps(d))
        old = open_partition(out)
        assert old.blocks_synced and old.boot_id is None and old.blocks_intact()


@pytest.mark.parametrize("binning", ["device", "host"])
def test_partition_calls_on_grid_once_with_its_grid_after_its_own_kernel(tmp_path, monkeypatch, binning):
    """``partition(on_grid=...)`` hands over the grid once, before the main pass (no
    partition yet), and with device binning only after the block test's kernel is made
    (both take the build lock); a hook that raises is logged, and the partition is the
    same bytes as without a hook."""
    import logging

    from avrcl.partition import device as device_mod
    from avrcl.partition import partition

    src = tmp_path / "l.npy"
    generate("spirals", 3000, 3, src)
    order: list[str] = []
    made = device_mod.make_bin_kernel

    def kernel(*a, **k):  # noqa: ANN002, ANN003
        order.append("kernel")
        return made(*a, **k)

    monkeypatch.setattr(device_mod, "make_bin_kernel", kernel)
    out = tmp_path / "p"
    grids = []

    def hook(grid):  # noqa: ANN001, ANN202
        order.append("grid")
        assert not out.exists()
        grids.append(grid)

    rt = get_runtime()
    man = partition([str(src)], out, 24, 8, binning=binning, rt=rt, on_grid=hook)
    assert grids == [man.grid]
    assert order == (["kernel", "grid"] if binning == "device" else ["grid"])

    def broken(grid):  # noqa: ANN001, ANN202
        raise RuntimeError("hook broke")

    # A handler on the partition's own logger: what it says, whatever the suite's logging.
    said: list[logging.LogRecord] = []
    catch = logging.Handler(logging.ERROR)
    catch.emit = said.append  # type: ignore[method-assign]
    logger = logging.getLogger("avrcl.partition")
    logger.addHandler(catch)
    try:
        other = partition([str(src)], tmp_path / "q", 24, 8, binning=binning, rt=rt, on_grid=broken)
    finally:
        logger.removeHandler(catch)
    assert [r.getMessage() for r in said] == ["partition: the work started once the grid was known failed"]
    assert said[0].exc_info is not None and "hook broke" in str(said[0].exc_info[1])
    assert [(b.key, b.checksum) for b in other.blocks] == [(b.key, b.checksum) for b in man.blocks]


def test_early_warm_builds_here_first_then_one_task_per_free_slot(tmp_path, monkeypatch):
    """EarlyWarm: this process's voxelizer on its thread first, then one worker warm-up per
    free slot of the pool with the scene and grid; none once joined, none when the warm-up
    here failed (the error is left to warm_kernels); a serial job's own warm-ups: the
    early thread's first, for level 0's grid."""
    import concurrent.futures as cf
    import threading

    from avrcl.jobs import pipeline, warmup

    calls: list[tuple[str, object]] = []

    def record(scene, grid, rt):  # noqa: ANN001, ANN202
        calls.append((threading.current_thread().name, grid))

    for mod in (pipeline, warmup):
        monkeypatch.setattr(mod, "warm_voxelizer", record)

    class Pool:
        def __init__(self, slots: int) -> None:
            self.slots, self.tasks = slots, []

        def free_slots(self) -> int:
            return self.slots - len(self.tasks)

        def submit(self, fn, *args):  # noqa: ANN001, ANN002, ANN201
            self.tasks.append((fn, args))
            f: cf.Future = cf.Future()
            f.set_result(None)
            return f

    rt = get_runtime()
    job = _job(tmp_path)
    grid = object()
    pool = Pool(2)
    early = warmup.EarlyWarm(job.scene, rt, pool, pipeline.warm_worker)
    early(grid)
    early(grid)  # a second call starts nothing more
    early.wait_workers()
    assert calls == [("avrcl-early-warm", grid)]
    assert pool.tasks == [(pipeline.warm_worker, (job.scene, grid))] * 2

    late = warmup.EarlyWarm(job.scene, rt, Pool(2), pipeline.warm_worker)
    late.join()  # joined before the grid came: nothing is submitted after
    late(grid)
    late._thread.join()
    assert late.pool.tasks == []

    def fail(scene, grid, rt):  # noqa: ANN001, ANN202
        raise RuntimeError("no device today")

    monkeypatch.setattr(warmup, "warm_voxelizer", fail)
    bad = warmup.EarlyWarm(job.scene, rt, Pool(2), pipeline.warm_worker)
    bad(grid)
    bad.wait_workers()
    assert bad.pool.tasks == []

    calls.clear()
    monkeypatch.setattr(warmup, "warm_voxelizer", record)
    run_job(job, executor="serial")
    assert calls[0][0] == "avrcl-early-warm"
    assert calls[0][1] == open_store(job.output).grid(0)
    assert [name for name, _ in calls[1:]] == ["MainThread"]  # warm_kernels, after the partition


def test_a_workers_partition_read_is_kept_while_its_manifest_is_the_same_file(tmp_path, monkeypatch):
    """voxelize_block reads a partition's manifest once per process while it is the same
    file; a partition whose manifest was replaced (another file) is read again, and a
    missing one is open_partition's StoreError."""
    import os
    import shutil

    from avrcl.core.errors import StoreError
    from avrcl.jobs import pipeline

    job = _job(tmp_path)
    run_job(job, executor="serial", keep_parts=True)
    part = pipeline.partition_dir(job, 0)
    real = pipeline.open_partition
    keys = real(part).keys[:3]
    reads = []

    def counted(folder):  # noqa: ANN001, ANN202
        reads.append(folder)
        return real(folder)

    monkeypatch.setattr(pipeline, "open_partition", counted)
    rt = get_runtime()
    for k in keys:
        pipeline.voxelize_block(job, k, rt)
    assert len(reads) <= 1  # none when an earlier block of this process read it
    reads.clear()
    shutil.copy(part / "manifest.json", tmp_path / "m.json")
    os.replace(tmp_path / "m.json", part / "manifest.json")  # the same bytes in another file
    for k in keys:
        pipeline.voxelize_block(job, k, rt)
    assert reads == [part]
    shutil.rmtree(part)
    with pytest.raises(StoreError, match="manifest"):
        pipeline.voxelize_block(job, keys[0], rt)
