"""Rendered images to files and back: 8-bit sRGB PNG and linear float OpenEXR, with metadata.

Pixels in memory are linear, *premultiplied* RGBA float32 (height, width, 4), row 0 at
the top, as :mod:`avrcl.render` makes them.

* PNG: 8-bit RGBA, sRGB-encoded colour with straight (non-premultiplied) alpha, as the
  PNG specification requires; an ``sRGB`` chunk says so. Metadata is one ``tEXt``
  chunk with keyword ``avrcl`` holding ASCII JSON. Written with zlib alone (a few
  lines, exactly the chunks above); read by Pillow, any PNG.
* OpenEXR: float32 R, G, B, A, linear and premultiplied (the OpenEXR convention), ZIP
  compressed, through the ``OpenEXR`` package; metadata is the string attribute
  ``avrcl`` holding the same JSON.

The readers return ``(pixels, metadata)`` so that an image can be reproduced from its
own file (``avrcl render --like IMAGE``).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import AvrclError
from .durable import replacing, write_atomic

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
METADATA_KEY = "avrcl"


class ImageFormatError(AvrclError):
    """An image file that is not one avrcl can read, or an unknown file extension."""


# ------------------------------------------------------------------------- colour


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1), clamped."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear [0, 1]."""
    x = np.asarray(encoded, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def to_srgb8(rgba: np.ndarray) -> np.ndarray:
    """Premultiplied linear float RGBA (h, w, 4) -> uint8 sRGB with straight alpha."""
    a = np.asarray(rgba, dtype=np.float64)
    alpha = np.clip(a[..., 3:4], 0.0, 1.0)
    straight = np.divide(a[..., :3], alpha, out=np.zeros_like(a[..., :3]), where=alpha > 0)
    rgb = np.round(srgb_encode(straight) * 255.0)
    out = np.concatenate([rgb, np.round(alpha * 255.0)], axis=-1)
    return out.astype(np.uint8)


def from_srgb8(pixels: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_srgb8` up to quantisation: premultiplied linear float32 RGBA."""
    p = np.asarray(pixels, dtype=np.float64) / 255.0
    alpha = p[..., 3:4]
    return np.concatenate([srgb_decode(p[..., :3]) * alpha, alpha], axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------- PNG


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_png(path: str | os.PathLike[str], rgba: np.ndarray, metadata: dict[str, Any] | None = None) -> None:
    """Write premultiplied linear float RGBA (h, w, 4), or uint8 sRGB RGBA, as an sRGB PNG."""
    px = np.asarray(rgba)
    if px.ndim != 3 or px.shape[2] != 4:
        raise ImageFormatError(f"expected (height, width, 4) pixels, got shape {px.shape}")
    if px.dtype != np.uint8:
        px = to_srgb8(px)
    h, w = px.shape[:2]
    # Filter type 0 (None) on every row: the image is mostly background, which zlib
    # compresses well unfiltered, and the writer stays trivial.
    raw = np.concatenate([np.zeros((h, 1), np.uint8), px.reshape(h, w * 4)], axis=1).tobytes()
    parts = [
        PNG_SIGNATURE,
        _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)),
        _chunk(b"sRGB", b"\x00"),  # rendering intent: perceptual
    ]
    if metadata is not None:
        text = json.dumps(metadata, sort_keys=True, ensure_ascii=True, allow_nan=False)
        parts.append(_chunk(b"tEXt", METADATA_KEY.encode("latin-1") + b"\x00" + text.encode("latin-1")))
    parts.append(_chunk(b"IDAT", zlib.compress(raw, 6)))
    parts.append(_chunk(b"IEND", b""))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # as preprocess and generate do
    write_atomic(path, b"".join(parts))


def read_png(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, Any]]:
    """Read a PNG of any colour type and depth: uint8 sRGB RGBA pixels (h, w, 4) with
    straight alpha, and avrcl metadata.

    Greyscale becomes grey RGB, no alpha becomes opaque, 16 bits are rounded to 8.
    Metadata is the parsed JSON of the ``avrcl`` text chunk, ``{}`` when there is none.
    Decoded by Pillow: a pure-Python decoder is far too slow for full-HD images
    (docs/performance.md, "Design measurements").
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.format != "PNG":
                raise ImageFormatError(f"{path}: not a PNG file (a {im.format} image)")
            text = getattr(im, "text", {}).get(METADATA_KEY)  # every text chunk, after the image too
            px = _rgba8(im)
    except (UnidentifiedImageError, SyntaxError) as exc:  # Pillow raises SyntaxError on a bad chunk CRC
        raise ImageFormatError(f"{path}: not a PNG file, or a damaged one: {exc}") from exc
    except OSError as exc:
        raise ImageFormatError(f"{path}: cannot read the PNG: {exc}") from exc
    try:
        meta = json.loads(text) if text else {}
    except ValueError as exc:
        raise ImageFormatError(f"{path}: the {METADATA_KEY!r} text chunk is not JSON: {exc}") from exc
    return px, meta


def _rgba8(im: Any) -> np.ndarray:
    """A Pillow image as uint8 RGBA (h, w, 4)."""
    if im.mode.startswith("I"):  # 16-bit (or 32-bit integer) greyscale: Pillow's convert clips at 255
        grey = np.asarray(im, dtype=np.float64)
        grey8 = np.clip(np.round(grey * (255.0 / 65535.0)), 0, 255).astype(np.uint8)
        return np.dstack([grey8, grey8, grey8, np.full_like(grey8, 255)])
    return np.array(im.convert("RGBA"), dtype=np.uint8)


# ---------------------------------------------------------------------------- EXR


def write_exr(path: str | os.PathLike[str], rgba: np.ndarray, metadata: dict[str, Any] | None = None) -> None:
    """Write linear premultiplied float RGBA (h, w, 4) as a float32 ZIP-compressed OpenEXR."""
    import OpenEXR

    px = np.ascontiguousarray(np.asarray(rgba, dtype=np.float32))
    if px.ndim != 3 or px.shape[2] != 4:
        raise ImageFormatError(f"expected (height, width, 4) pixels, got shape {px.shape}")
    header: dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if metadata is not None:
        header[METADATA_KEY] = json.dumps(metadata, sort_keys=True, allow_nan=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The OpenEXR writer opens its file by name (and goes by its ending).
    with replacing(path, suffix=".exr") as tmp:
        OpenEXR.File(header, {"RGBA": px}).write(str(tmp))


def read_exr(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, Any]]:
    """Read an RGBA OpenEXR: float32 pixels (h, w, 4) and avrcl metadata (``{}`` if none)."""
    import OpenEXR

    try:
        f = OpenEXR.File(str(path))
    except Exception as exc:  # the binding raises plain RuntimeError on anything unreadable
        raise ImageFormatError(f"{path}: not a readable OpenEXR file: {exc}") from exc
    channels = f.channels()
    if "RGBA" in channels:
        px = np.asarray(channels["RGBA"].pixels, dtype=np.float32)
    elif "RGB" in channels:
        rgb = np.asarray(channels["RGB"].pixels, dtype=np.float32)
        px = np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,), np.float32)], axis=2)
    else:
        raise ImageFormatError(f"{path}: no RGB(A) channels, found {sorted(channels)}")
    text = f.header().get(METADATA_KEY)
    return px, (json.loads(text) if text else {})


# ------------------------------------------------------------------------- dispatch


def image_format(path: str | os.PathLike[str]) -> str:
    """``"png"`` or ``"exr"`` from the file extension."""
    ext = Path(path).suffix.lower()
    if ext == ".png":
        return "png"
    if ext == ".exr":
        return "exr"
    raise ImageFormatError(f"{path}: unknown image extension {ext!r}; use .png or .exr")


def write_image(path: str | os.PathLike[str], rgba: np.ndarray, metadata: dict[str, Any] | None = None) -> None:
    """Write PNG or EXR by extension; ``rgba`` is premultiplied linear float (h, w, 4)."""
    (write_png if image_format(path) == "png" else write_exr)(path, rgba, metadata)


def read_image(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, Any]]:
    """Read PNG or EXR by extension as premultiplied linear float32 RGBA and metadata."""
    if image_format(path) == "png":
        px, meta = read_png(path)
        return from_srgb8(px), meta
    return read_exr(path)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The avrcl metadata of an image written by :func:`write_image`."""
    return read_image(path)[1]
