"""Grid: voxel size and counts from bounds, point location, manifest round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avrcl.core.errors import SceneError
from avrcl.core.grid import Grid


def test_from_bounds_longest_axis_gets_resolution() -> None:
    g = Grid.from_bounds((0, -1, 2), (4, 1, 3), 256, 32)
    assert g.shape[0] == 256
    # h is 4/256 padded by a relative 1e-6: compare with that tolerance.
    assert math.isclose(g.h, 4 / 256, rel_tol=2e-6)
    assert g.shape == (256, math.ceil(2 / g.h), math.ceil(1 / g.h))
    assert g.n_blocks == (8, 4, 2)
    assert g.origin == (0.0, -1.0, 2.0)


def test_upper_bound_point_is_inside_last_voxel() -> None:
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.3, 0.7])
    g = Grid.from_bounds(lo, hi, 100, 8)
    v = g.voxel_index(hi[None].astype(np.float32))[0]
    assert tuple(v) == tuple(n - 1 for n in g.shape)
    # The half-open grid covers the closed bounds strictly.
    assert np.all(g.hi > hi)


def test_voxel_rule_half_open() -> None:
    g = Grid((0.0, 0.0, 0.0), 0.5, (4, 4, 4), 2)
    pts = np.array([[0.5, 0.49, 1.0], [0.0, 1.5, 1.999]])
    assert g.voxel_index(pts).tolist() == [[1, 0, 2], [0, 3, 3]]
    assert g.block_index(pts).tolist() == [[0, 0, 1], [0, 1, 1]]
    # Outside points clamp (the partitioner validates bounds before binning).
    assert g.voxel_index(np.array([[-1.0, 9.0, 2.0]])).tolist() == [[0, 3, 3]]


def test_block_ids_and_bounds() -> None:
    g = Grid((1.0, 2.0, 3.0), 0.25, (10, 7, 3), 4)
    assert g.n_blocks == (3, 2, 1)
    keys = [(i, j, k) for i in range(3) for j in range(2) for k in range(1)]
    ids = g.block_id(np.array(keys))
    assert ids.tolist() == list(range(6))
    assert [g.block_key(i) for i in ids] == keys
    lo, hi = g.block_bounds((2, 1, 0))
    assert lo.tolist() == [1.0 + 2 * 1.0, 2.0 + 1.0, 3.0]
    assert hi.tolist() == [1.0 + 3 * 1.0, 2.0 + 2.0, 4.0]
    assert g.block_voxels((2, 1, 0)) == ((8, 4, 0), (2, 3, 3))


def test_flat_axis_and_errors() -> None:
    g = Grid.from_bounds((0, 0, 5), (1, 1, 5), 16)
    assert g.shape == (16, 16, 1)
    with pytest.raises(SceneError):
        Grid.from_bounds((0, 0, 0), (0, 0, 0), 16)
    with pytest.raises(SceneError):
        Grid.from_bounds((0, 0, 0), (1, -1, 1), 16)
    with pytest.raises(SceneError):
        Grid.from_bounds((0, 0, 0), (1, np.inf, 1), 16)
    with pytest.raises(SceneError):
        Grid((0, 0, 0), 0.0, (1, 1, 1))
    with pytest.raises(SceneError):
        Grid((0, 0, 0), 1.0, (0, 1, 1))


def test_dict_round_trip_is_exact() -> None:
    g = Grid.from_bounds((-0.1, 0.2, 1 / 3), (0.7, 0.9, 1.0), 97, 13)
    d = g.to_dict()
    assert Grid.from_dict(d) == g
    import json

    assert Grid.from_dict(json.loads(json.dumps(d))) == g
    with pytest.raises(SceneError):
        Grid.from_dict({"h": 1})
