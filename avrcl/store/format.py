"""Store format constants, block records and coefficient packing (CSR rows, float16 quantization)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.errors import StoreError

FORMAT = "avrcl-store"
VERSION = 1
MANIFEST = "manifest.json"
LOCK = "manifest.lock"
ARRAYS = ("voxel", "offsets", "lm", "value", "scale")
PRECISIONS = ("float32", "float16")
# Members' .npy data start on this boundary (the .npy header itself pads to 64).
ALIGN = 64
# Extra-field id of the alignment padding; the one Android's zipalign uses.
PAD_EXTRA_ID = 0xD935
# Every zip member gets this timestamp (the zip epoch), so bytes depend on data only.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
# float16 stores value / scale with the channel's largest |value| in [2**14, 2**15):
# far from the float16 overflow (65504 < 2**16) and ~2**28 above its smallest normal.
_F16_TOP_EXP = 15

BlockXYZ = tuple[int, int, int]
# (level, line-type index, block xyz): a block file's address in a store (the grid's
# BlockKey is the block xyz alone).
StoreKey = tuple[int, int, BlockXYZ]


# --------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class BlockRecord:
    """What the manifest knows of one block file (the return value of :func:`write_block`).

    ``path``: POSIX path relative to the store root. ``block``: block index (block
    frame) in the grid of ``level``. ``bytes``: file size. ``voxels``: non-empty
    voxels stored. ``coeffs``: coefficients stored, over all voxels and channels.
    """

    path: str
    level: int
    type: int
    block: BlockXYZ
    sha256: str
    bytes: int
    voxels: int
    coeffs: int

    @property
    def key(self) -> StoreKey:
        return (self.level, self.type, self.block)

    def to_manifest(self) -> dict[str, Any]:
        return {
            "level": self.level,
            "type": self.type,
            "block": list(self.block),
            "sha256": self.sha256,
            "bytes": self.bytes,
            "voxels": self.voxels,
            "coeffs": self.coeffs,
        }

    @classmethod
    def from_manifest(cls, path: str, d: Mapping[str, Any], manifest: str | os.PathLike[str] = "manifest") -> BlockRecord:
        """The record of manifest entry ``path``; its path must be the block's own
        :func:`block_path` (relative, normalised, inside the store), else StoreError
        naming ``manifest`` and the entry: a manifest cannot point a reader elsewhere."""
        try:
            rec = cls(
                path=str(path),
                level=int(d["level"]),
                type=int(d["type"]),
                block=tuple(int(x) for x in d["block"]),  # type: ignore[arg-type]
                sha256=str(d["sha256"]),
                bytes=int(d["bytes"]),
                voxels=int(d["voxels"]),
                coeffs=int(d["coeffs"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{manifest}: entry {str(path)[:200]!r} is malformed: {exc}") from exc
        if len(rec.block) != 3 or rec.path != block_path(rec.level, rec.type, rec.block):
            raise StoreError(f"{manifest}: entry {str(path)[:200]!r} is not the path of its block "
                             f"(level {rec.level}, type {rec.type}, block {list(rec.block)}); block paths "
                             "must be L<level>/T<type>/b<x>_<y>_<z>.npz inside the store")
        return rec


def block_path(level: int, type_index: int, block_xyz: Sequence[int]) -> str:
    """Relative POSIX path of a block file: ``L{level}/T{type}/b{bx}_{by}_{bz}.npz``."""
    bx, by, bz = (int(x) for x in block_xyz)
    return f"L{int(level)}/T{int(type_index)}/b{bx}_{by}_{bz}.npz"


# --------------------------------------------------------------------------------
# Packing and value precision


def pack_coefficients(
    voxel_ids: np.ndarray, dense_coeffs: np.ndarray, keep_mask: np.ndarray, columns: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense truncated coefficients to the store's CSR arrays ``(offsets, lm, values)``.

    ``dense_coeffs``, ``keep_mask``: (n, nch, nc), one row per (voxel, channel) in the
    order of ``voxel_ids`` (n,). Returns ``offsets`` (n*nch + 1,) uint32, ``lm``
    (ncoef,) uint16 and ``values`` (ncoef,) float32. Pass only non-empty voxels: a
    voxel whose rows keep nothing is still stored (as empty rows). ``columns``: the
    flat SH index of each column, increasing, when the arrays hold only some (say the
    even orders); None: column j is index j.
    """
    c = np.asarray(dense_coeffs)
    m = np.asarray(keep_mask, dtype=bool)
    n = len(np.asarray(voxel_ids))
    if c.ndim != 3 or c.shape[0] != n or m.shape != c.shape:
        raise ValueError(
            f"need dense_coeffs and keep_mask of shape (n={n}, nch, nc), got {c.shape} and {m.shape}"
        )
    nc = c.shape[2]
    if nc > 1 << 16:
        raise ValueError(f"{nc} coefficients per row do not fit the uint16 lm index")
    rows = c.reshape(-1, nc)
    mr = m.reshape(-1, nc)
    counts = mr.sum(axis=1, dtype=np.int64)
    offsets = np.zeros(len(rows) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    if offsets[-1] >= 1 << 32:
        raise ValueError(f"{offsets[-1]} coefficients in one block overflow the uint32 offsets")
    cmap = np.arange(nc) if columns is None else np.asarray(columns, dtype=np.int64)
    if len(cmap) != nc or (nc and (cmap.min() < 0 or cmap.max() >= 1 << 16 or np.any(np.diff(cmap) <= 0))):
        raise ValueError(f"columns must be {nc} increasing indices below 65536")
    # np.compress walks the mask row-major (lm increases within a row), as np.nonzero
    # would, without the index arrays and their gather (and faster than a boolean index).
    flat = mr.reshape(-1)
    vals = np.compress(flat, rows.reshape(-1)).astype(np.float32)
    lm = np.compress(flat, np.broadcast_to(cmap.astype(np.uint16), mr.shape).reshape(-1))
    return offsets.astype(np.uint32), lm, vals


def quantize(
    values: np.ndarray, channel: np.ndarray, nch: int, precision: str
) -> tuple[np.ndarray, np.ndarray]:
    """Stored ``(value, scale)`` for float32 coefficients ``values`` of rows' ``channel``.

    float32: values unchanged, scales 1 (a lossless round trip). float16: per channel
    a power-of-two scale ``s`` with max|value|/s in [2**14, 2**15), stored value
    ``float16(value / s)``; the round trip's error per value is at most
    ``2**-11 * |value| + 2**-25 * s`` (float16's unit roundoff, plus half its
    subnormal spacing for values below ``2**-14 * s``, i.e. ~2**-28 of the channel's
    largest), and nothing overflows. Non-finite input raises ValueError.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    v = np.asarray(values, dtype=np.float32)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v))[0])
        raise ValueError(f"coefficient {bad} is not finite ({v[bad]!r})")
    if precision == "float32":
        return v, np.ones(nch, dtype=np.float32)
    peak = np.zeros(nch, dtype=np.float64)
    if len(v):
        np.maximum.at(peak, channel, np.abs(v.astype(np.float64)))
    _, exp = np.frexp(peak)  # peak = f * 2**exp, f in [0.5, 1); exp = 0 for peak 0
    exp = np.where(peak > 0, exp - _F16_TOP_EXP, 0)
    # The smallest float32 is 2**-149; clamp so the scale stays representable (and
    # float16 then holds the channel's largest value a little lower, still finite).
    scale = np.ldexp(1.0, np.clip(exp, -149, 127)).astype(np.float32)
    stored = (v.astype(np.float64) / scale.astype(np.float64)[channel]).astype(np.float16)
    return stored, scale


def quantize_rows(
    values: np.ndarray, offsets: np.ndarray, nch: int, precision: str
) -> tuple[np.ndarray, np.ndarray]:
    """``quantize(values, row_channel(offsets, nch), nch, precision)``: the same arrays,
    from the CSR row starts instead of a channel per coefficient.

    Each channel's peak is the largest of its rows' (one ``maximum.reduceat`` over
    the rows, no ``maximum.at`` scatter), and float16 values are ``value / scale``
    in float32, where the quotient by a power of two is exact (or, below float32's
    normal range, rounds to the same float16 zero) like the float64 one. Anything
    unusual (non-finite values, rows that do not fill the channels) takes
    :func:`quantize` itself, with its messages.
    """
    v = np.asarray(values, dtype=np.float32)
    off = np.asarray(offsets, dtype=np.int64)
    rows = len(off) - 1
    if (precision != "float16" or nch <= 0 or rows < 0 or rows % nch or int(off[0]) != 0
            or int(off[-1]) != len(v) or not np.all(np.isfinite(v))):
        channel = row_channel(off, nch) if precision == "float16" else np.zeros(len(v), np.int64)
        return quantize(v, channel, nch, precision)
    counts = np.diff(off)
    row_peak = np.zeros(rows, dtype=np.float32)
    full = np.flatnonzero(counts)
    if len(full):
        # Segments run from one non-empty row's start to the next's (= its own end).
        row_peak[full] = np.maximum.reduceat(np.abs(v), off[full])
    peak = row_peak.reshape(-1, nch).max(axis=0, initial=0.0).astype(np.float64)
    _, exp = np.frexp(peak)
    exp = np.where(peak > 0, exp - _F16_TOP_EXP, 0)
    scale = np.ldexp(1.0, np.clip(exp, -149, 127)).astype(np.float32)
    stored = (v / np.repeat(np.tile(scale, rows // nch), counts)).astype(np.float16)
    return stored, scale


def dequantize(value: np.ndarray, scale: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """float32 coefficients from stored ``value`` and per-channel ``scale``."""
    v = np.asarray(value).astype(np.float32)
    if len(scale) == 0:
        return v
    return v * np.asarray(scale, dtype=np.float32)[channel]


def row_channel(offsets: np.ndarray, nch: int) -> np.ndarray:
    """Channel of every stored coefficient, from the CSR row starts."""
    counts = np.diff(np.asarray(offsets, dtype=np.int64))
    return np.repeat(np.arange(len(counts), dtype=np.int64) % max(nch, 1), counts)
