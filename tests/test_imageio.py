"""PNG reading through Pillow: every colour type a user may hand to ``avrcl compare``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image, PngImagePlugin

from avrcl.io.imageio import ImageFormatError, read_image, read_png, write_image, write_png


@pytest.fixture
def rng():
    return np.random.default_rng(16)


def test_greyscale_8_bit_reads_as_grey_rgb_opaque(rng, tmp_path):
    grey = rng.integers(0, 256, (7, 9), dtype=np.uint8)
    p = tmp_path / "grey.png"
    Image.fromarray(grey).save(p)
    px, meta = read_png(p)
    assert meta == {}
    assert px.shape == (7, 9, 4) and px.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(px[..., c], grey)
    assert np.all(px[..., 3] == 255)


def test_greyscale_with_alpha(rng, tmp_path):
    la = rng.integers(0, 256, (5, 6, 2), dtype=np.uint8)
    p = tmp_path / "la.png"
    Image.fromarray(la).save(p)
    px, _ = read_png(p)
    np.testing.assert_array_equal(px[..., 0], la[..., 0])
    np.testing.assert_array_equal(px[..., 3], la[..., 1])


def test_greyscale_16_bit_is_scaled_not_clipped(tmp_path):
    # 0, 257*k and 65535 map exactly to 0, k and 255; Pillow's own convert would clip
    # everything above 255 to white.
    grey = np.array([[0, 257, 257 * 100], [257 * 200, 65535, 128]], dtype=np.uint16)
    p = tmp_path / "grey16.png"
    Image.fromarray(grey).save(p)
    with Image.open(p) as im:
        assert im.mode.startswith("I")  # really a 16-bit file
    px, _ = read_png(p)
    np.testing.assert_array_equal(px[..., 0], [[0, 1, 100], [200, 255, 0]])
    assert np.all(px[..., 3] == 255)


def test_rgba_and_rgb_and_palette(rng, tmp_path):
    rgba = rng.integers(0, 256, (4, 5, 4), dtype=np.uint8)
    Image.fromarray(rgba).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_png(tmp_path / "a.png")[0], rgba)
    Image.fromarray(rgba[..., :3]).save(tmp_path / "b.png")
    got, _ = read_png(tmp_path / "b.png")
    np.testing.assert_array_equal(got[..., :3], rgba[..., :3])
    assert np.all(got[..., 3] == 255)
    pal = Image.fromarray(rgba[..., :3]).convert("P", palette=Image.Palette.ADAPTIVE, colors=8)
    pal.save(tmp_path / "p.png")
    np.testing.assert_array_equal(read_png(tmp_path / "p.png")[0], np.asarray(pal.convert("RGBA")))


def test_metadata_after_the_image_data_is_read(tmp_path):
    info = PngImagePlugin.PngInfo()
    info.add_text("avrcl", json.dumps({"voxel_size": 0.5}))
    Image.fromarray(np.zeros((2, 2, 3), np.uint8)).save(tmp_path / "m.png", pnginfo=info)
    assert read_png(tmp_path / "m.png")[1] == {"voxel_size": 0.5}


def test_damaged_and_foreign_files_are_image_format_errors(tmp_path):
    p = tmp_path / "a.png"
    write_png(p, np.zeros((3, 3, 4), np.float32), {"a": 1})
    data = bytearray(p.read_bytes())
    data[-20] ^= 0xFF  # inside the image data: its CRC no longer matches
    (tmp_path / "crc.png").write_bytes(bytes(data))
    with pytest.raises(ImageFormatError, match="crc.png"):
        read_png(tmp_path / "crc.png")
    Image.fromarray(np.zeros((2, 2, 3), np.uint8)).save(tmp_path / "x.jpg.png", format="JPEG")
    with pytest.raises(ImageFormatError, match="not a PNG"):
        read_png(tmp_path / "x.jpg.png")


def test_writers_create_missing_folders(rng, tmp_path):
    img = rng.random((3, 4, 4)).astype(np.float32)
    for name in ("a/b/x.png", "c/d/x.exr"):
        write_image(tmp_path / name, img, {"k": name})
        assert read_image(tmp_path / name)[1] == {"k": name}
