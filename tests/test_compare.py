"""avrcl.analysis.compare: metrics, compositing, the voxel-footprint blur, the difference image, the CLI."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from avrcl.analysis.compare import (
    ImageMismatchError,
    background_of,
    blur,
    compare_files,
    compare_images,
    composite,
    difference_image,
    metrics,
    voxel_footprint_px,
)
from avrcl.cli.analysis import compare_command, configure_compare
from avrcl.core.camera import Camera
from avrcl.io.imageio import read_png, write_image


def _opaque(rgb: np.ndarray) -> np.ndarray:
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=2).astype(np.float32)


def _smooth(h: int = 61, w: int = 75, seed: int = 0) -> np.ndarray:
    """A smooth opaque test image (awkward size), values well inside [0, 1]."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    phase = rng.random(3) * 6
    rgb = 0.5 + 0.3 * np.sin(3 * x[..., None] + 2 * y[..., None] + phase)
    return _opaque(rgb)


def test_identical_images():
    a = _smooth()
    c = compare_images(a, a.copy(), sigma_px=1.3)
    assert c.full.rmse == 0.0 and math.isinf(c.full.psnr)
    # SSIM of an image with itself is 1 up to float64 rounding of the window sums.
    assert c.full.ssim == pytest.approx(1.0, abs=1e-12)
    assert c.blurred is not None and c.blurred.rmse == 0.0
    d = c.to_dict()
    assert d["full"]["psnr"] is None  # JSON has no infinity
    json.dumps(d, allow_nan=False)


def test_constant_offset_rmse_and_psnr():
    a = _opaque(np.full((40, 33, 3), 0.2))
    b = _opaque(np.full((40, 33, 3), 0.3))
    m = compare_images(a, b).full
    # float32 storage of 0.2/0.3: the difference is 0.1 to ~1e-8.
    assert m.rmse == pytest.approx(0.1, abs=1e-7)
    assert m.psnr == pytest.approx(20.0, abs=1e-5)


def test_ssim_is_skimage_with_stated_settings():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(3)
    a = _smooth(seed=1)
    b = a.copy()
    b[..., :3] = np.clip(b[..., :3] + rng.normal(0, 0.05, b[..., :3].shape), 0, 1)
    m = compare_images(a, b).full
    want = structural_similarity(a[..., :3].astype(np.float64), b[..., :3].astype(np.float64), channel_axis=-1,
                                 data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    # Same function on the same float64 arrays: equal to rounding.
    assert m.ssim == pytest.approx(want, abs=1e-12)
    assert 0.0 < m.ssim < 0.99  # the noise is visible to SSIM


def test_premultiplied_alpha_is_composited_over_the_background():
    bg = (1.0, 0.5, 0.0)
    # Half-covered grey 0.5 (premultiplied 0.25) over bg: 0.25 + 0.5 * bg.
    a = np.zeros((20, 24, 4))
    a[..., :3] = 0.25
    a[..., 3] = 0.5
    want = 0.25 + 0.5 * np.array(bg)
    np.testing.assert_allclose(composite(a, bg), np.broadcast_to(want, (20, 24, 3)), rtol=0, atol=1e-15)
    b = _opaque(np.broadcast_to(want, (20, 24, 3)).copy())
    # b was stored as float32: want to float32 rounding.
    assert compare_images(a, b, background=bg).full.rmse < 1e-7
    # Over black the two differ by 0.5 * bg.
    assert compare_images(a, b).full.rmse > 0.2


def test_values_are_clipped_to_the_data_range():
    a = _opaque(np.full((16, 16, 3), 1.0))
    b = _opaque(np.full((16, 16, 3), 3.0))  # brighter than white: displayed as white
    assert compare_images(a, b).full.rmse == 0.0


def test_different_sizes_are_refused(tmp_path):
    a, b = _smooth(61, 75), _smooth(61, 74)
    with pytest.raises(ImageMismatchError, match="75x61 and 74x61"):
        compare_images(a, b)
    pa, pb = tmp_path / "a.png", tmp_path / "b.png"
    write_image(pa, a)
    write_image(pb, b)
    with pytest.raises(ImageMismatchError, match="same size"):
        compare_files(pa, pb)


def test_blur_removes_sub_footprint_detail_but_keeps_calibration_error():
    a = _smooth(64, 80)
    y, x = np.mgrid[0:64, 0:80]
    checker = 0.1 * np.where((x + y) % 2 == 0, 1.0, -1.0)
    b_fine = a.copy()
    b_fine[..., :3] += checker[..., None]
    c = compare_images(a, b_fine, sigma_px=2.0)
    assert c.full.rmse == pytest.approx(0.1, abs=1e-6)  # |checker| = 0.1 everywhere, float32 storage
    # A Gaussian of sigma 2 px passes the Nyquist checkerboard with gain exp(-2 pi^2 s^2 f^2)
    # ~ 3e-9; what is left comes from the border rows, where "nearest" padding breaks the
    # alternation (gain there < 0.3, on ~6 of 64 rows): well under a tenth of the full error.
    assert c.blurred is not None and c.blurred.rmse < 0.1 * c.full.rmse
    # A calibration error (a 10 % darker image) survives the blur almost unchanged.
    b_dark = a.copy()
    b_dark[..., :3] *= 0.9
    c2 = compare_images(a, b_dark, sigma_px=2.0)
    assert c2.blurred is not None
    # The blur averages a smooth field: the RMS of 0.1 * a changes by < 5 %.
    assert c2.blurred.rmse == pytest.approx(c2.full.rmse, rel=0.05)


def test_blur_of_zero_is_identity():
    a = composite(_smooth())
    np.testing.assert_array_equal(blur(a, 0.0), a)


def test_metrics_shape_mismatch_and_tiny_images():
    with pytest.raises(ImageMismatchError):
        metrics(np.zeros((20, 20, 3)), np.zeros((20, 21, 3)))
    with pytest.raises(ImageMismatchError, match="too small"):
        metrics(np.zeros((10, 20, 3)), np.zeros((10, 20, 3)))


def test_voxel_footprint_orthographic_and_perspective():
    ortho = Camera((0, 0, 5), (0, 0, 0), (0, 1, 0), "orthographic", ortho_height=2.0, width=120, height=100)
    # pixel = 2 / 100 = 0.02 world units; voxel 0.04: 2 px (exact in binary to ~1e-16).
    assert voxel_footprint_px({"camera": ortho.to_dict(), "voxel_size": 0.04}) == pytest.approx(2.0, rel=1e-12)
    persp = Camera((0, -4, 3), (0, 0, 0), (0, 0, 1), "perspective", fov_deg=40.0, width=64, height=48)
    depth = 5.0  # |target - eye|
    want = 0.01 / (2 * math.tan(math.radians(20.0)) / 48 * depth)
    assert voxel_footprint_px({"camera": persp.to_dict()}, voxel_size=0.01) == pytest.approx(want, rel=1e-12)
    assert voxel_footprint_px({"camera": persp.to_dict()}) is None  # no voxel edge, no store
    assert voxel_footprint_px({}) is None


def test_background_from_metadata():
    assert background_of({"settings": {"background": [0.2, 0.4, 0.6, 0.5]}}) == pytest.approx((0.1, 0.2, 0.3))
    assert background_of({"settings": {"background": [1, 1, 1]}}) == (1.0, 1.0, 1.0)
    assert background_of({}) is None


def test_difference_image_sign_and_zero():
    a = _opaque(np.full((20, 30, 3), 0.5))
    b = a.copy()
    b[:, :10, :3] = 0.7  # brighter
    b[:, 20:, :3] = 0.3  # darker
    px, scale = difference_image(a, b)
    assert px.shape == (20, 30, 4) and px.dtype == np.uint8
    assert scale == pytest.approx(0.2, abs=1e-6)  # 99.5th percentile of |d|, float32 storage
    bright, zero, dark = px[10, 5].astype(int), px[10, 15].astype(int), px[10, 25].astype(int)
    assert bright[0] > bright[2] + 50  # red
    assert dark[2] > dark[0] + 50  # blue
    assert abs(zero[0] - zero[2]) < 10 and zero[1] > 200  # near white


def test_compare_command_json_and_diff(tmp_path, capsys):
    a = _smooth(48, 52, seed=4)
    b = a.copy()
    b[..., :3] *= 0.8
    cam = Camera((0, 0, 5), (0, 0, 0), (0, 1, 0), "orthographic", ortho_height=2.0, width=52, height=48)
    meta = {"camera": cam.to_dict(), "voxel_size": 2.0 / 48 * 1.5,
            "settings": {"background": [0.0, 0.0, 0.0, 1.0]}}
    pa, pb = tmp_path / "ref.exr", tmp_path / "avr.exr"
    write_image(pa, a)
    write_image(pb, b, meta)
    p = argparse.ArgumentParser()
    configure_compare(p)
    diff = tmp_path / "d.png"
    assert compare_command(p.parse_args([str(pa), str(pb), "--json", "--diff", str(diff)])) == 0
    out = json.loads(capsys.readouterr().out)
    # The footprint comes from B's metadata: 1.5 px (voxel = 1.5 pixel edges).
    assert out["sigma_px"] == pytest.approx(1.5, rel=1e-12)
    direct = compare_images(a, b, sigma_px=1.5)
    assert out["full"]["rmse"] == pytest.approx(direct.full.rmse, rel=1e-12)
    assert out["blurred"]["ssim"] == pytest.approx(direct.blurred.ssim, rel=1e-12)
    px, dmeta = read_png(diff)
    assert px.shape == (48, 52, 4) and dmeta["difference"]["colormap"] == "RdBu_r"
    # Plain text, explicit footprint, no blur.
    assert compare_command(p.parse_args([str(pa), str(pb), "--footprint", "3"])) == 0
    assert "sigma 3.00 px" in capsys.readouterr().out
    assert compare_command(p.parse_args([str(pa), str(pb), "--no-blur"])) == 0
    assert "blurred" not in capsys.readouterr().out
