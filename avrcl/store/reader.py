"""Reading a store: :class:`Store` (lazy, one block at a time, checksums verified) and :func:`open_store`."""

from __future__ import annotations

import os
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..core.errors import StoreError
from ..core.grid import Grid
from ..io.confine import open_beneath
from .format import (
    ARRAYS,
    FORMAT,
    MANIFEST,
    VERSION,
    BlockRecord,
    StoreKey,
    block_path,
    dequantize,
    row_channel,
)
from .manifest import StoreCheck, check_blocks, check_bytes, read_manifest
from .npz import npz_arrays


def raw_fields(raw: int | Sequence[int] | None, ntypes: int) -> dict[str, Any]:
    """The manifest's raw segment byte fields from a total, one number per type, or None."""
    if raw is None:
        return {"raw_segment_bytes": None, "raw_segment_bytes_per_type": None}
    if isinstance(raw, int | np.integer):
        return {"raw_segment_bytes": int(raw), "raw_segment_bytes_per_type": None}
    per = [int(x) for x in raw]
    if len(per) != ntypes:
        raise StoreError(f"raw_segment_bytes per type: need {ntypes} numbers, got {len(per)}")
    return {"raw_segment_bytes": sum(per), "raw_segment_bytes_per_type": per}


# --------------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class BlockData:
    """One block's arrays as stored (memory-mapped), with what is needed to use them.

    ``voxel`` (n,) uint32 block-frame linear index; ``offsets`` (n*nch+1,) uint32;
    ``lm`` (ncoef,) uint16; ``value`` (ncoef,) stored dtype; ``scale`` (nch,) float32.
    """

    record: BlockRecord
    voxel: np.ndarray
    offsets: np.ndarray
    lm: np.ndarray
    value: np.ndarray
    scale: np.ndarray
    nch: int
    nc: int
    block_size: int

    @property
    def n(self) -> int:
        return len(self.voxel)

    def values_float32(self) -> np.ndarray:
        """Coefficient values (ncoef,) float32, scale applied."""
        return dequantize(self.value, self.scale, row_channel(self.offsets, self.nch))

    def dense(self) -> np.ndarray:
        """Coefficients (n, nch, nc) float32, zero where truncation dropped them."""
        out = np.zeros((self.n * self.nch, self.nc), dtype=np.float32)
        counts = np.diff(self.offsets.astype(np.int64))
        rows = np.repeat(np.arange(self.n * self.nch, dtype=np.int64), counts)
        out[rows, self.lm.astype(np.int64)] = self.values_float32()
        return out.reshape(self.n, self.nch, self.nc)

    def voxel_local(self) -> np.ndarray:
        """Block-frame voxel indices (n, 3) int64: (i, j, k) in [0, B)."""
        v = self.voxel.astype(np.int64)
        b = self.block_size
        return np.stack([v % b, (v // b) % b, v // (b * b)], axis=1)

    def voxel_xyz(self) -> np.ndarray:
        """Grid voxel indices (n, 3) int64 of the stored voxels (voxel frame)."""
        return self.voxel_local() + np.asarray(self.record.block, dtype=np.int64) * self.block_size


def _validate_block(
    rec: BlockRecord, a: Mapping[str, np.ndarray], nch: int, nc: int, block_size: int, precision: str
) -> None:
    """Structural checks of a block's arrays; a wrong file raises StoreError naming it."""
    missing = [k for k in ARRAYS if k not in a]
    if missing:
        raise StoreError(f"{rec.path}: block file lacks arrays {missing}")
    n = len(a["voxel"])
    off = a["offsets"]
    problems = []
    if n != rec.voxels or len(a["value"]) != rec.coeffs or len(a["lm"]) != rec.coeffs:
        problems.append("sizes differ from the manifest")
    elif len(off) != (n * nch + 1 if n else 1) or (len(off) and int(off[-1]) != rec.coeffs):
        problems.append("offsets do not match the voxels and coefficients")
    elif n and (int(a["voxel"].max()) >= block_size**3):
        problems.append("voxel index outside the block")
    elif rec.coeffs and int(a["lm"].max()) >= nc:
        problems.append("lm index beyond the SH order")
    elif n and len(a["scale"]) != nch:
        problems.append("scale has the wrong length")
    elif a["value"].dtype != np.dtype(precision):
        problems.append(f"values are {a['value'].dtype}, the store is {precision}")
    if problems:
        raise StoreError(f"{rec.path}: corrupt block file: {problems[0]}")


class Store:
    """A read-only, lazy view of a store: the manifest now, block files on demand.

    Use :func:`open_store`. Block keys are ``(level, type, (bx, by, bz))`` with type an
    index or name, a :class:`BlockRecord`, or the record's relative path.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        where = self.path / MANIFEST
        self._records = {p: BlockRecord.from_manifest(p, d, where) for p, d in self.manifest["blocks"].items()}
        self._grids = [Grid.from_dict(lv["grid"]) for lv in self.manifest["levels"]]

    # -- description -----------------------------------------------------------

    @property
    def levels(self) -> int:
        return len(self._grids)

    def grid(self, level: int = 0) -> Grid:
        return self._grids[level]

    @property
    def types(self) -> list[str]:
        return list(self.manifest["types"])

    @property
    def channels(self) -> list[str]:
        return list(self.manifest["channels"])

    @property
    def nch(self) -> int:
        return len(self.manifest["channels"])

    @property
    def sh_order(self) -> int:
        return int(self.manifest["sh"]["order"])

    @property
    def nc(self) -> int:
        return (self.sh_order + 1) ** 2

    @property
    def precision(self) -> str:
        return str(self.manifest["precision"])

    @property
    def scene(self) -> dict[str, Any]:
        return dict(self.manifest.get("scene") or {})

    @property
    def expected_blocks(self) -> int | None:
        """Block files the finished store lists (all levels and types); None where the
        manifest does not say (older stores)."""
        want = self.manifest.get("expected_blocks")
        return int(want) if isinstance(want, int) else None

    @property
    def missing_blocks(self) -> int | None:
        """Block files the finished store will list that it does not yet (its job is
        running or was stopped); None where the manifest does not say (older stores)."""
        want = self.expected_blocks
        return max(0, want - len(self._records)) if want is not None else None

    def type_index(self, t: int | str) -> int:
        if isinstance(t, str):
            try:
                return self.types.index(t)
            except ValueError:
                raise StoreError(f"{self.path}: no line type {t!r}; types are {self.types}") from None
        if not 0 <= int(t) < len(self.types):
            raise StoreError(f"{self.path}: type index {t} not in 0..{len(self.types) - 1}")
        return int(t)

    # -- blocks ----------------------------------------------------------------

    def blocks(self, level: int = 0, type: int | str | None = None) -> list[BlockRecord]:  # noqa: A002
        """Committed blocks of ``level`` (and line ``type``, or all), in (type, block) order."""
        ti = None if type is None else self.type_index(type)
        return [r for r in self._records.values() if r.level == level and (ti is None or r.type == ti)]

    def record(self, key: StoreKey | BlockRecord | str) -> BlockRecord:
        """The manifest record of a block; StoreError if the block does not exist."""
        if isinstance(key, BlockRecord):
            path = key.path
        elif isinstance(key, str):
            path = key
        else:
            level, t, xyz = key
            path = block_path(level, self.type_index(t), xyz)
        try:
            return self._records[path]
        except KeyError:
            raise StoreError(f"{self.path}: block {path} is not in the store") from None

    def read_block(self, key: StoreKey | BlockRecord | str, verify: bool = True) -> BlockData:
        """One block's arrays: memory-mapped, or with ``verify`` views into the verified bytes.

        With ``verify`` the file is read once into memory, its size and sha256 are
        checked against the manifest, and the arrays are parsed from those same bytes
        (so what is used is exactly what was verified); a missing or corrupt file
        raises StoreError naming it. Safe to call from several threads at once (file
        reads and hashing release the GIL).
        """
        rec = self.record(key)
        p = self.path / rec.path
        mapped: np.ndarray | None = None
        try:
            # Opened below the store without following links (the record's path is its
            # block's own, checked when the manifest was read).
            f = os.fdopen(open_beneath(self.path, rec.path), "rb")
        except FileNotFoundError:
            raise StoreError(f"{p}: block file missing (listed in the manifest); rerun its job") from None
        except OSError as exc:
            raise StoreError(f"{p}: unreadable block file ({exc.strerror or exc})") from None
        with f:
            size = os.fstat(f.fileno()).st_size
            if verify:
                why = f"{size} bytes, manifest says {rec.bytes}" if size != rec.bytes else None
                if why is None:
                    try:
                        mapped = np.memmap(f, dtype=np.uint8, mode="r")
                    except (ValueError, OSError) as exc:
                        raise StoreError(f"{p}: unreadable block file ({exc})") from exc
                    why = check_bytes(mapped, rec)
                if why is not None:
                    raise StoreError(f"{p}: corrupt block file ({why}); rerun its job")
            elif size:
                try:
                    mapped = np.memmap(f, dtype=np.uint8, mode="r")
                except (ValueError, OSError) as exc:
                    raise StoreError(f"{p}: unreadable block file ({exc})") from exc
            try:
                arrays = npz_arrays(p, mmap=True, mapped=mapped, file=f)
            except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
                raise StoreError(f"{p}: unreadable block file ({exc})") from exc
        _validate_block(rec, arrays, self.nch, self.nc, self._grids[rec.level].block_size, self.precision)
        return BlockData(
            record=rec,
            voxel=arrays["voxel"],
            offsets=arrays["offsets"],
            lm=arrays["lm"],
            value=arrays["value"],
            scale=arrays["scale"],
            nch=self.nch,
            nc=self.nc,
            block_size=self._grids[rec.level].block_size,
        )

    def dense_block(
        self, key: StoreKey | BlockRecord | str, verify: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(voxel_ids (n,) uint32, coeffs (n, nch, nc) float32)`` of one block."""
        b = self.read_block(key, verify)
        return np.asarray(b.voxel), b.dense()

    def region(
        self,
        level: int,
        lo_voxel: Sequence[int],
        hi_voxel: Sequence[int],
        type: int | str | None = None,  # noqa: A002
        verify: bool = True,
    ) -> Iterator[BlockData]:
        """Blocks overlapping the voxel box ``[lo_voxel, hi_voxel)`` (voxel frame), one at a time.

        Whole blocks are yielded; filter with :meth:`BlockData.voxel_xyz` if needed.
        """
        for rec in blocks_in_box(self.blocks(level, type), self._grids[level].block_size, lo_voxel, hi_voxel):
            yield self.read_block(rec, verify)

    def check(self, verify: Literal["size", "sha256"] = "sha256") -> StoreCheck:
        """Which listed block files are valid, missing or corrupt."""
        return check_blocks(self.path, self._records.values(), verify)

    # -- summary -----------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """What ``avrcl info`` prints: grid, types, blocks, voxels, coefficients, bytes.

        ``bytes`` counts block files plus the manifest; ``bytes_vs_raw_segments`` is
        that over the input segments' bytes (the paper's Figure 8), None if unknown.
        ``dense_bytes`` is what the same voxels would take with all nc coefficients.
        ``expected_blocks`` and ``missing_blocks`` are the manifest's count of block
        files the finished store lists and how many of them it lacks (None where the
        manifest does not say: older stores).
        """
        itemsize = 2 if self.precision == "float16" else 4
        manifest_bytes = (self.path / MANIFEST).stat().st_size
        per: list[dict[str, Any]] = []
        for level, g in enumerate(self._grids):
            for ti, name in enumerate(self.types):
                recs = self.blocks(level, ti)
                vox = sum(r.voxels for r in recs)
                coe = sum(r.coeffs for r in recs)
                per.append(
                    {
                        "level": level,
                        "type": name,
                        "blocks": len(recs),
                        "blocks_in_grid": int(np.prod(g.n_blocks)),
                        "voxels": vox,
                        "voxels_in_grid": int(np.prod(g.shape)),
                        "coeffs": coe,
                        "coeffs_per_voxel": coe / vox if vox else 0.0,
                        "coeffs_per_voxel_channel": coe / (vox * self.nch) if vox else 0.0,
                        "bytes": sum(r.bytes for r in recs),
                        "dense_bytes": vox * self.nch * self.nc * itemsize,
                    }
                )
        block_bytes = sum(r.bytes for r in self._records.values())
        total = block_bytes + manifest_bytes
        raw = self.manifest.get("raw_segment_bytes")
        return {
            "path": str(self.path),
            "format": FORMAT,
            "version": VERSION,
            "levels": [{"level": i, "grid": g.to_dict()} for i, g in enumerate(self._grids)],
            "types": self.types,
            "channels": self.channels,
            "sh_order": self.sh_order,
            "n_coeffs": self.nc,
            "precision": self.precision,
            "blocks": len(self._records),
            "expected_blocks": self.expected_blocks,
            "missing_blocks": self.missing_blocks,
            "voxels": sum(r.voxels for r in self._records.values()),
            "coeffs": sum(r.coeffs for r in self._records.values()),
            "bytes": total,
            "block_bytes": block_bytes,
            "manifest_bytes": manifest_bytes,
            "raw_segment_bytes": raw,
            "raw_segment_bytes_per_type": self.manifest.get("raw_segment_bytes_per_type"),
            "bytes_vs_raw_segments": (total / raw) if raw else None,
            "per_level_type": per,
        }


def blocks_in_box(records: Iterable[BlockRecord], block_size: int, lo_voxel: Sequence[int],
                  hi_voxel: Sequence[int]) -> list[BlockRecord]:
    """The records whose block (of ``block_size``^3 voxels) overlaps the voxel box
    ``[lo_voxel, hi_voxel)`` (voxel frame of their level), in their order."""
    lo = np.asarray(lo_voxel, dtype=np.int64)
    hi = np.asarray(hi_voxel, dtype=np.int64)
    out = []
    for rec in records:
        b0 = np.asarray(rec.block, dtype=np.int64) * block_size
        if np.all(b0 < hi) and np.all(b0 + block_size > lo):
            out.append(rec)
    return out


def incomplete_text(missing: int, expected: int) -> str:
    """How ``avrcl info`` and ``avrcl render`` say that a store lacks block files."""
    return (f"{missing} of {expected} block files are missing "
            "(its job is still running or was stopped: rerun it to finish)")


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a coefficient store for reading (reads the manifest only)."""
    return Store(path)
