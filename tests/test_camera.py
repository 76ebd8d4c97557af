"""Cameras: projection of known points, rays through pixel centres, framing, serialisation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from avrcl.core.camera import Camera, frame_box
from avrcl.core.errors import SceneError


def test_perspective_projects_known_points():
    # 90 degrees vertical: at depth 10 the image spans 20 world units, 0.2 per pixel.
    cam = Camera((0.0, -10.0, 0.0), (0.0, 0.0, 0.0), up=(0, 0, 1), fov_deg=90.0, width=100, height=100)
    pts = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 5.0], [-10.0, 0.0, 0.0], [2.0, 10.0, -4.0]])
    px, depth = cam.project(pts)
    # The last point is at depth 20: half the angular size of the same offset at depth 10.
    want = np.array([[50.0, 50.0], [75.0, 25.0], [0.0, 50.0], [55.0, 60.0]])
    np.testing.assert_allclose(px, want, rtol=0, atol=1e-9)  # exact arithmetic up to rounding
    np.testing.assert_allclose(depth, [10, 10, 10, 20], rtol=0, atol=1e-12)
    assert cam.pixel_size(10.0) == pytest.approx(0.2, rel=1e-12)


def test_orthographic_projects_known_points():
    cam = Camera((0.0, -10.0, 0.0), (0.0, 0.0, 0.0), projection="orthographic", ortho_height=20.0,
                 width=200, height=100)
    px, _ = cam.project(np.array([[3.0, 7.0, -2.0], [3.0, -70.0, -2.0], [0.0, 0.0, 0.0]]))
    # 0.2 world units per pixel, independent of depth.
    np.testing.assert_allclose(px, [[115.0, 60.0], [115.0, 60.0], [100.0, 50.0]], rtol=0, atol=1e-9)
    assert cam.pixel_size(123.0) == pytest.approx(0.2)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_rays_go_through_pixel_centres(rng, projection):
    eye = tuple(rng.normal(size=3) * 10)
    cam = Camera(eye, (0.3, -0.2, 0.5), up=(0.1, 0.2, 1.0), projection=projection, fov_deg=37.0,
                 ortho_height=3.0, width=31, height=17)
    o, d = cam.rays()
    assert o.shape == (17, 31, 3) and d.shape == (17, 31, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=0, atol=1e-12)
    for s in (1.0, 7.5):
        px, depth = cam.project(o + s * d)
        rows, cols = np.mgrid[0:17, 0:31]
        # Any point along a pixel's ray projects back to its centre (float64 rounding).
        np.testing.assert_allclose(px[..., 0], cols + 0.5, rtol=0, atol=1e-8)
        np.testing.assert_allclose(px[..., 1], rows + 0.5, rtol=0, atol=1e-8)
        assert np.all(depth > 0)


def test_view_vectors_point_to_the_eye():
    cam = Camera((1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    v = cam.view_vectors(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]]))
    np.testing.assert_allclose(v, [np.array([1, 2, 3]) / np.sqrt(14), [0, 0, 1]], atol=1e-12)
    ortho = cam.with_(projection="orthographic")
    np.testing.assert_allclose(ortho.view_vectors(np.zeros((2, 3))), np.tile(np.array([1, 2, 3]) / np.sqrt(14), (2, 1)),
                               atol=1e-12)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("size", [(64, 64), (120, 45), (30, 90)])
def test_frame_box_shows_the_whole_box(projection, size):
    lo, hi = np.array([-1.0, 2.0, 0.0]), np.array([3.0, 2.5, 7.0])
    cam = frame_box(lo, hi, width=size[0], height=size[1], projection=projection)
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    px, depth = cam.project(corners)
    assert np.all(depth > 0)
    assert np.all((px[:, 0] >= 0) & (px[:, 0] <= size[0]) & (px[:, 1] >= 0) & (px[:, 1] <= size[1]))
    c, _ = cam.project(0.5 * (lo + hi)[None, :])
    np.testing.assert_allclose(c[0], [size[0] / 2, size[1] / 2], atol=1e-9)


def test_frame_box_along_up_picks_another_up():
    cam = frame_box((0, 0, 0), (1, 1, 1), direction=(0, 0, 1))
    assert np.all(np.isfinite(cam.frame()[0]))


def test_round_trip_and_validation():
    cam = Camera((1, 2, 3), (0, 0, 0), (0, 1, 0), "orthographic", 20.0, 4.0, 33, 21)
    assert Camera.from_dict(cam.to_dict()) == cam
    with pytest.raises(SceneError, match="parallel"):
        Camera((0, 0, 5), (0, 0, 0), up=(0, 0, 1))
    with pytest.raises(SceneError, match="coincide"):
        Camera((1, 1, 1), (1, 1, 1))
    with pytest.raises(SceneError, match="fov"):
        Camera((0, -1, 0), (0, 0, 0), fov_deg=180)
    with pytest.raises(SceneError, match="size"):
        Camera((0, -1, 0), (0, 0, 0), width=0)
