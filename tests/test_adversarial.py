"""Adversarial scenes through the whole pipeline (partition -> voxelize -> store).

Every scene is checked against the float64 reference built from the *original*
segments (not from the partition), so a segment lost or doubled by the partitioner,
the clipper or the store shows: per block of the grid, ``clip_reference`` cuts the
input segments into voxel pieces and ``funk_hecke_voxel`` gives each voxel's exact SH
coefficients under the headlight scene (the Funk-Hecke path, no sampling error). The
store must hold exactly the voxels the reference has, with the reference's values.

Tolerance (``_assert_matches_reference``), per voxel and channel, the sum of two bounds:
(i) the float32 Funk-Hecke kernel is within (32 + 4 l) ulp of the sum of its terms'
magnitudes (tests/test_fh_kernel.py), 48 ulp = 2.9e-6 at order 4 of a sum that
|Y_lm| / Y_00 <= 3 bounds by 3 x the channel's l = 0 coefficient, plus one float32 store
rounding: 2e-5 of the largest coefficient; (ii) the float32 clipper's piece lengths are
within ``piece_tolerance`` (world units; the bound of tests/test_clip.py, derived there)
of the float64 ones, and every coefficient is at most 3 x (its l = 0 coefficient per unit
length) per unit length: 5 x c_00 x (summed piece-length bound) / (summed length).
Never a missing or extra voxel.
"""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_clip import piece_tolerance

from avrcl import open_store
from avrcl.core.errors import AvrclError, InputError
from avrcl.core.grid import Grid
from avrcl.core.segments import make_segments
from avrcl.jobs.jobfile import JobSpec, job_from_dict
from avrcl.jobs.pipeline import pending_blocks, run_job
from avrcl.voxelize.funk_hecke import funk_hecke_voxel
from avrcl.voxelize.lighting import MAX_SEGMENT_COVERAGE
from avrcl.voxelize.pieces import clip_reference, inside_length

pytestmark = pytest.mark.opencl

ORDER = 4


def _job(tmp: Path, segs: np.ndarray, resolution: int, block: int,
         bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None, name: str = "adv",
         **res: Any) -> JobSpec:
    src = tmp / f"{name}.npy"
    np.save(src, segs)
    d: dict[str, Any] = {
        "job": {"name": name, "output": str(tmp / f"{name}.avr")},
        "inputs": [{"path": str(src), "type": "spirals"}],
        "grid": {"resolution": resolution, "block_size": block},
        # ambient + headlight: the exact Funk-Hecke path; float32 store (the default is float16)
        "scene": {"preset": "spirals", "precision": "float32"},
        "sh": {"order": ORDER, "tolerance": 0.0},
        "resources": {"workers": 1, "memory_cap": "16MiB", **res},
    }
    if bounds is not None:
        d["grid"]["bounds"] = [list(bounds[0]), list(bounds[1])]
    return job_from_dict(d, tmp)


def _reference_block(segs: np.ndarray, grid: Grid, key: tuple[int, int, int], job: JobSpec
                     ) -> dict[int, tuple[np.ndarray, float]]:
    """Per voxel of the block: (float64 coefficients (nch, nc), relative length error bound)."""
    ref = clip_reference(segs, grid, key)
    out = {}
    if not len(ref):
        return out
    err = piece_tolerance(segs, grid, key)[ref.segments]
    for vid in np.unique(ref.piece_voxel):
        sel = ref.piece_voxel == vid
        fv = funk_hecke_voxel(ref.tangents[sel], ref.lengths[sel], ref.radii[sel], ref.materials[sel],
                              job.scene, grid.h, ORDER)
        rel_len = float(err[sel].sum() / ref.lengths[sel].sum())
        out[int(vid)] = (np.concatenate([fv.area[None], fv.colour_area, fv.optical_depth[None]]), rel_len)
    return out


def _assert_matches_reference(job: JobSpec, segs: np.ndarray, max_voxels: int = 400) -> int:
    """Every block of the grid against the float64 reference of the input segments;
    returns the number of voxels compared."""
    store = open_store(job.output)
    grid = store.grid(0)
    recs = {tuple(r.block): r for r in store.blocks(0)}
    checked = 0
    nb = grid.n_blocks
    for key in [(i, j, k) for k in range(nb[2]) for j in range(nb[1]) for i in range(nb[0])]:
        want = _reference_block(segs, grid, key, job)
        if not want:
            assert key not in recs, f"block {key} stored but the reference has no voxel there"
            continue
        assert key in recs, f"block {key} missing from the store"
        ids, dense = store.dense_block(recs[key])
        assert sorted(int(v) for v in ids) == sorted(want), f"block {key}: voxel sets differ"
        for row, vid in enumerate(ids[: max_voxels]):
            w, rel_len = want[int(vid)]
            tol = 2e-5 * np.abs(w).max(axis=1) + 5 * np.abs(w[:, 0]) * rel_len
            err = np.abs(dense[row] - w).max(axis=1)
            assert np.all(err <= tol), f"block {key} voxel {int(vid)}: error {err} > bound {tol}"
            checked += 1
    return checked


def _assert_conserved(job: JobSpec, segs: np.ndarray) -> None:
    """Grid-wide sums of the channels linear in piece length (area, colour x area)
    against the reference's: no piece lost or doubled, wherever a segment within a
    float32 ulp of a face went (either side is right to float32 precision)."""
    store = open_store(job.output)
    grid = store.grid(0)
    got = sum(store.dense_block(r)[1].astype(np.float64).sum(axis=0) for r in store.blocks(0))
    nb = grid.n_blocks
    want, bound = 0.0, 0.0
    for key in [(i, j, k) for k in range(nb[2]) for j in range(nb[1]) for i in range(nb[0])]:
        for w, rel_len in _reference_block(segs, grid, key, job).values():
            want = want + w
            bound = bound + 5 * np.abs(w[:, :1]) * rel_len
    lin = slice(0, -1)  # every channel but the optical depth
    tol = 2e-5 * np.abs(want[lin]).max(axis=1, keepdims=True) + bound[lin]
    assert np.all(np.abs(got[lin] - want[lin]) <= tol), np.abs(got[lin] - want[lin]).max()


def _segments(p0: np.ndarray, p1: np.ndarray, r: float | np.ndarray) -> np.ndarray:
    return make_segments(np.asarray(p0, np.float64), np.asarray(p1, np.float64), r, 0)


UNIT = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))


# --------------------------------------------------------------------------- scenes


def test_every_segment_in_one_block(tmp_path: Path, rng: np.random.Generator) -> None:
    """2 x 2 x 2 blocks, all 3001 segments inside block (1, 0, 1)."""
    grid = Grid.from_bounds(*UNIT, 16, 8)
    lo = grid.lo + np.array([8, 0, 8]) * grid.h + 0.01
    span = 8 * grid.h - 0.02
    p0 = lo + rng.random((3001, 3)) * span
    p1 = np.clip(p0 + rng.normal(0, 0.02, (3001, 3)), lo, lo + span)
    segs = _segments(p0, p1, 0.002)
    job = _job(tmp_path, segs, 16, 8, UNIT)
    report = run_job(job)
    assert report.blocks == 1 and [tuple(r.block) for r in open_store(job.output).blocks(0)] == [(1, 0, 1)]
    assert _assert_matches_reference(job, segs) > 100


@pytest.mark.slow
def test_million_segments_in_one_voxel(tmp_path: Path, rng: np.random.Generator) -> None:
    """1 048 581 segments (2**20 + 5: two voxelizer chunks) all inside voxel (3, 3, 3)."""
    n = (1 << 20) + 5
    grid = Grid.from_bounds(*UNIT, 8, 8)
    lo = grid.lo + 3 * grid.h
    p0 = lo + grid.h * (0.1 + 0.8 * rng.random((n, 3)))
    p1 = lo + grid.h * (0.1 + 0.8 * rng.random((n, 3)))
    segs = _segments(p0, p1, 1e-7)
    job = _job(tmp_path, segs, 8, 8, UNIT)
    run_job(job)
    ids, dense = open_store(job.output).dense_block((0, 0, (0, 0, 0)))
    assert ids.tolist() == [3 + 8 * (3 + 8 * 3)]
    # The reference straight from the input (every segment lies wholly in the voxel).
    p0d, p1d = segs["p0"].astype(np.float64), segs["p1"].astype(np.float64)
    L = np.linalg.norm(p1d - p0d, axis=1)
    fv = funk_hecke_voxel((p1d - p0d) / L[:, None], L, segs["radius"].astype(np.float64),
                          segs["material"].astype(np.int64), job.scene, grid.h, ORDER)
    want = np.concatenate([fv.area[None], fv.colour_area, fv.optical_depth[None]])
    scale = np.abs(want).max(axis=1, keepdims=True)
    # Compensated sums: the error does not grow with the count (test_fh_kernel measures
    # it at 10^6 per voxel); the same 2e-5 bound as every other voxel here.
    np.testing.assert_allclose(dense[0] / scale, want / scale, atol=2e-5, rtol=0)


def test_one_segment_on_the_whole_diagonal(tmp_path: Path) -> None:
    """Corner to corner of a 21^3 grid (blocks of 8: partial last blocks), through
    every block on the diagonal and the voxel corners the diagonal hits exactly."""
    grid = Grid.from_bounds(*UNIT, 21, 8)
    top = grid.lo + np.asarray(grid.shape) * grid.h
    eps = 1e-6 * grid.h  # inside the half-open grid at both ends
    segs = _segments([grid.lo + eps], [top - eps], 0.001)
    job = _job(tmp_path, segs, 21, 8, UNIT)
    run_job(job)
    assert sorted(tuple(r.block) for r in open_store(job.output).blocks(0)) == [(0, 0, 0), (1, 1, 1), (2, 2, 2)]
    assert _assert_matches_reference(job, segs) >= 21
    # And the pieces add up to the segment: inside_length against the l=0 area terms.
    assert math.isclose(float(inside_length(segs, grid)[0]),
                        float(np.linalg.norm(segs["p1"][0].astype(float) - segs["p0"][0])), rel_tol=1e-12)


def test_segments_on_block_faces_edges_and_corners(tmp_path: Path) -> None:
    """Segments lying in block faces, along block edges, through block corners, and
    ending exactly on them (the half-open rule gives each piece to one block)."""
    grid = Grid.from_bounds(*UNIT, 16, 4)  # 4 x 4 x 4 blocks
    h, B = grid.h, 4
    o = grid.lo
    f = lambda *b: o + np.asarray(b, float) * B * h  # block corner in world coordinates  # noqa: E731
    rows = [
        (f(1, 0.5, 0.5), f(1, 2.5, 1.5)),      # in the face x = block 1
        (f(0.5, 2, 0.25), f(3.5, 2, 2.75)),    # in the face y = block 2
        (f(1, 1, 0.2), f(1, 1, 3.8)),          # along the edge x = 1, y = 1
        (f(0.3, 2, 2), f(3.7, 2, 2)),          # along the edge y = 2, z = 2
        (f(0.5, 0.5, 0.5), f(2.5, 2.5, 2.5)),  # through the corners (1,1,1) and (2,2,2)
        (f(1, 1, 1), f(2, 2, 2)),              # corner to corner exactly
        (f(2, 1.5, 1.5), f(3, 1.5, 1.5)),      # starts on a face, ends on the next
        (f(0.5, 3, 3), f(3, 3, 3)),            # ends on an edge
    ]
    p0 = np.array([a for a, _ in rows])
    p1 = np.array([b for _, b in rows])
    segs = _segments(p0, p1, 0.003)
    # from_bounds pads h by 1e-6, so a face is at most half a float32 ulp from its
    # float32 coordinate: the segments lie on the faces as far as float32 can say.
    ulp = np.spacing(np.float32(1.0))
    assert np.abs(segs["p0"].astype(float) - p0).max() <= ulp and np.abs(segs["p1"].astype(float) - p1).max() <= ulp
    job = _job(tmp_path, segs, 16, 4, UNIT)
    run_job(job)
    _assert_conserved(job, segs)


def test_duplicated_segments_add_exactly(tmp_path: Path, rng: np.random.Generator) -> None:
    """One segment 1000 times gives 1000 x the coefficients of one copy."""
    p0 = rng.random((5, 3)) * 0.8 + 0.1
    one = _segments(p0, p0 + 0.07, 1e-4)
    many = np.concatenate([np.repeat(one, 1000)])
    j1 = _job(tmp_path, one, 12, 4, UNIT, name="one")
    jk = _job(tmp_path, many, 12, 4, UNIT, name="many")
    run_job(j1)
    run_job(jk)
    s1, sk = open_store(j1.output), open_store(jk.output)
    assert [r.key for r in s1.blocks(0)] == [r.key for r in sk.blocks(0)]
    for rec in s1.blocks(0):
        i1, d1 = s1.dense_block(rec)
        ik, dk = sk.dense_block(rec)
        assert np.array_equal(i1, ik)
        # float32 sums of 1000 equal terms, compensated in the kernel: well inside 1e-5;
        # tau is -1000 log1p(-a) for a ~ 1e-3, still linear in the count.
        scale = np.abs(d1).max(axis=2, keepdims=True) + 1e-30
        np.testing.assert_allclose(dk / (1000 * scale), d1 / scale, atol=1e-5, rtol=0)
    assert _assert_matches_reference(jk, many) > 5


@pytest.mark.parametrize("ratio", [1.0, 2.0, 50.0])
def test_radius_at_and_above_the_voxel_edge_is_clamped(tmp_path: Path, rng: np.random.Generator,
                                                       ratio: float) -> None:
    """r >= h: the documented clamp (docs/model.md "Clamp rule"): the coverage of one
    segment is clamped to 1 - 2^-24, so tau stays finite (<= 24 ln 2 per segment) and
    the result still equals the reference, which clamps alike."""
    grid = Grid.from_bounds(*UNIT, 8, 4)
    p0 = rng.random((40, 3)) * 0.9 + 0.05
    p1 = np.clip(p0 + rng.normal(0, 0.1, (40, 3)), 0.0, 1.0)
    segs = _segments(p0, p1, ratio * grid.h)
    job = _job(tmp_path, segs, 8, 4, UNIT)
    run_job(job)
    store = open_store(job.output)
    for rec in store.blocks(0):
        _, dense = store.dense_block(rec)
        assert np.isfinite(dense).all()
    _assert_matches_reference(job, segs)
    assert -math.log1p(-MAX_SEGMENT_COVERAGE) == pytest.approx(24 * math.log(2), rel=1e-12)


def test_radius_above_the_voxel_edge_is_warned(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    grid = Grid.from_bounds(*UNIT, 8, 4)
    segs = _segments([[0.2, 0.2, 0.2]], [[0.6, 0.5, 0.4]], 1.5 * grid.h)
    job = _job(tmp_path, segs, 8, 4, UNIT)
    with caplog.at_level(logging.WARNING, logger="avrcl"):
        run_job(job)
    assert any("radius" in r.getMessage() and "voxel" in r.getMessage() for r in caplog.records)


def test_empty_input(tmp_path: Path) -> None:
    """No segments: without bounds a clear InputError; with bounds an empty, valid store."""
    from avrcl.core.segments import SEGMENT_DTYPE

    empty = np.zeros(0, SEGMENT_DTYPE)
    job = _job(tmp_path, empty, 8, 4, name="nobounds")
    with pytest.raises(InputError, match="no valid segments"):
        run_job(job)
    job = _job(tmp_path, empty, 8, 4, UNIT, name="bounds")
    report = run_job(job)
    assert report.blocks == 0 and report.segments == 0
    store = open_store(job.output)
    assert store.blocks(0) == [] and store.check().clean and pending_blocks(job) == []


F32_MAX = float(np.finfo(np.float32).max)
F32_TINY = float(np.finfo(np.float32).tiny)

#: (p0 rows, p1 rows, radius) of each extreme scene.
EXTREMES = {
    "float32 max": ([[-F32_MAX] * 3, [-1e38, 0.0, 1e38]], [[F32_MAX] * 3, [1e38, 1e37, -1e38]], 1e36),
    "near float32 max": ([[1e38] * 3, [1.5e38, 2e38, 2.5e38]], [[3e38] * 3, [2.5e38, 2.9e38, 1.1e38]], 1e35),
    "huge extent, thin lines": ([[-1e30] * 3, [1e29, 0.0, 0.0]], [[1e30] * 3, [0.0, 1e29, 3e29]], 1e20),
    "tiny extent far out": ([[1e7] * 3, [1e7 + 8, 1e7 + 16, 1e7 + 32]],  # float32 ulp 1 at 1e7
                            [[1e7 + 64] * 3, [1e7 + 40, 1e7 + 8, 1e7 + 60]], 0.05),
    "subnormal extent": ([[0.0] * 3, [8 * F32_TINY, 16 * F32_TINY, 32 * F32_TINY]],
                         [[64 * F32_TINY] * 3, [40 * F32_TINY, 8 * F32_TINY, 60 * F32_TINY]], F32_TINY),
}
_HUGE = ("fh_kernel.FunkHeckeKernel.run raises ValueError('lengths and radii must be finite') when 2 r l "
         "overflows float32: a grid this large is neither refused with an avrcl error nor computed")
_TINY = ("silently wrong: with h ~ 1e-37 the float32 kernel's 1/(1.5 h^2) overflows and r l underflows, "
         "the store holds zeros (area) and tau 0 where the reference has tau 0.92; the grid should be refused")
EXTREME_BUGS: dict[str, str] = {}  # fixed: pipeline.check_grid refuses such grids (was _HUGE, _TINY)


@pytest.mark.parametrize("case", [
    pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=EXTREME_BUGS[c])) if c in EXTREME_BUGS else c
    for c in EXTREMES])
def test_coordinates_at_float32_extremes(tmp_path: Path, case: str) -> None:
    """Either a correct store (the float64 reference agrees) or a clear avrcl error;
    never NaN, another exception, or a silently wrong result."""
    p0, p1, r = EXTREMES[case]
    segs = _segments(p0, p1, r)
    job = _job(tmp_path, segs, 8, 4)
    with warnings.catch_warnings():
        # numpy's overflow warnings are not the contract; the outcome is (see the reason
        # of each xfail for what the warnings lead to).
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            run_job(job)
        except AvrclError as exc:  # refused: the message must say what and where
            assert str(exc)
            return
        store = open_store(job.output)
        for rec in store.blocks(0):
            _, dense = store.dense_block(rec)
            assert np.isfinite(dense).all(), case
        _assert_matches_reference(job, segs)
