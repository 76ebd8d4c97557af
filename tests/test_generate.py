"""Scene generators: exact counts, determinism, bounds, line types, bounded chunks,
the optical-depth target behind the radii, and the suggested scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avrcl.core.errors import SceneError
from avrcl.core.segments import SEGMENT_DTYPE
from avrcl.io.generate import BOUNDS, SCENES, generate, iter_segments, radius_for, suggested_scene
from avrcl.io.inputs import InputSpec
from avrcl.io.readers import read_chunks
from avrcl.io.validate import validate


@pytest.mark.parametrize("name", SCENES)
def test_exact_count_bounds_types_and_readable(tmp_path: Path, name: str) -> None:
    n = 30_011  # not a multiple of any line or group length
    path = generate(name, n, 3, tmp_path / "s.npy")
    a = np.load(path)
    assert a.dtype == SEGMENT_DTYPE and len(a) == n
    lo, hi = (np.asarray(b, dtype=np.float32) for b in BOUNDS[name])
    for p in (a["p0"], a["p1"]):
        assert np.all(p >= lo) and np.all(p <= hi)
    # Every record passes the strict reader with the scene's bounds.
    got = sum(len(validate(c, str(path), lo, hi)) for c in read_chunks(InputSpec(path), 4096))
    assert got == n
    assert np.all(a["radius"] == np.float32(radius_for(name, n)))
    assert np.array_equal(a["type"], a["material"])
    types = np.bincount(a["type"])
    if name == "vortex-spirals":
        assert len(types) == 1
    elif name == "dark-current":
        assert len(types) == 2 and types[1] > 3 * types[0] > 0  # secondaries outnumber primaries
    else:
        assert len(types) == 2 and min(types) > 0.3 * n
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


@pytest.mark.parametrize("name", SCENES)
def test_deterministic_and_prefix(tmp_path: Path, name: str) -> None:
    a = np.load(generate(name, 5000, 11, tmp_path / "a.npy"))
    b = np.load(generate(name, 5000, 11, tmp_path / "b.npy"))
    c = np.load(generate(name, 5000, 12, tmp_path / "c.npy"))
    big = np.load(generate(name, 9001, 11, tmp_path / "d.npy"))
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()
    # Geometry does not depend on the size: a smaller file is a prefix (radius aside).
    assert np.array_equal(big["p0"][:5000], a["p0"]) and np.array_equal(big["p1"][:5000], a["p1"])


def test_chunks_are_bounded_and_lines_are_smooth() -> None:
    sizes = [len(c) for c in iter_segments("vortex-spirals", 200_000, 0)]
    assert sum(sizes) == 200_000 and max(sizes) <= 64 * 1000
    chunk = next(iter_segments("abc-flow", 10_000, 0))
    seg_len = np.linalg.norm(chunk["p1"] - chunk["p0"], axis=1)
    # Arc-length RK4 steps of 0.015: lengths equal to float32 rounding (1e-5 of 2 pi).
    np.testing.assert_allclose(seg_len, 0.015, rtol=1e-3)
    assert np.all(seg_len < 2 * np.pi / 256)  # shorter than a 256^3 voxel edge


def _column_optical_depth(a: np.ndarray, name: str, m: int = 128) -> np.ndarray:
    """Optical depth along x of each non-empty column of an m x m (y, z) grid:
    projected area 2 r l_yz of the segments in the column over its area."""
    lo, hi = (np.asarray(b) for b in BOUNDS[name])
    hc = (hi - lo)[1:].max() / m
    mid = 0.5 * (a["p0"] + a["p1"])[:, 1:]
    l_yz = np.linalg.norm((a["p1"] - a["p0"])[:, 1:], axis=1)
    ij = np.clip(np.floor((mid - lo[1:]) / hc).astype(int), 0, m - 1)
    tau = np.zeros((m, m))
    np.add.at(tau, (ij[:, 0], ij[:, 1]), 2 * a["radius"] * l_yz / hc**2)
    return tau[tau > 0]


@pytest.mark.parametrize("name", ["vortex-spirals", "dark-current"])
@pytest.mark.parametrize("n", [30_000, 120_000])
def test_dense_bundles_are_semi_transparent_at_any_size(name: str, n: int) -> None:
    a = np.concatenate(list(iter_segments(name, n, 5)))
    tau = _column_optical_depth(a, name)
    # The radius scales as 1/n to keep the image's opacity: the median column of a
    # bundle has optical depth of order one (0.2..3: see through, yet visible).
    assert 0.2 < np.median(tau) < 3.0, np.median(tau)


def test_radius_clamped_to_a_fraction_of_a_voxel() -> None:
    h = 2.0 / 256
    assert radius_for("vortex-spirals", 10) == pytest.approx(0.25 * h)
    assert radius_for("vortex-spirals", 10**12) == pytest.approx(1e-3 * h)
    assert radius_for("vortex-spirals", 10**6) == pytest.approx(2e-4)


def test_suggested_scenes() -> None:
    s = suggested_scene("vortex-spirals")
    assert s.line_types == ("spirals",) and len(s.materials) == 1
    red = s.materials[0].diffuse
    assert red[0] > 3 * max(red[1:])
    d = suggested_scene("dark-current")
    assert d.line_types == ("primaries", "secondaries")
    assert d.materials[0].diffuse[0] > d.materials[0].diffuse[1]  # red primaries
    assert d.materials[1].diffuse[1] > d.materials[1].diffuse[0]  # green secondaries
    f = suggested_scene("abc-flow")
    assert f.line_types == ("velocity", "vorticity")
    assert f.materials[0].diffuse[2] > f.materials[0].diffuse[0]  # blue velocity
    assert f.materials[1].diffuse[0] > f.materials[1].diffuse[2]  # orange vorticity
    with pytest.raises(SceneError):
        suggested_scene("teapot")
    with pytest.raises(SceneError):
        next(iter_segments("teapot", 10, 0))
