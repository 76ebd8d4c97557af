"""The store's one coordinator: :class:`StoreWriter` creates a store and commits block records to its manifest."""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from ..core.errors import StoreError
from ..core.grid import Grid
from ..io.confine import pid_alive
from .cleanup import store_temporary
from .files import sync_files
from .format import FORMAT, LOCK, MANIFEST, PRECISIONS, VERSION, BlockRecord, StoreKey, block_path
from .manifest import (
    StoreCheck,
    check_blocks,
    check_record,
    grid_dict,
    jsonable,
    manifest_lock,
    read_manifest,
    sort_blocks,
    write_manifest,
)
from .reader import raw_fields


def store_header(
    grids_per_level: Sequence[Grid | Mapping[str, Any]],
    types: Sequence[str],
    channels: Sequence[str],
    sh_order: int,
    precision: str = "float32",
    scene_dict: Mapping[str, Any] | Any = None,
) -> dict[str, Any]:
    """The manifest's description of a store (everything but its blocks and sizes): what
    :meth:`StoreWriter.create` writes and what a re-run is compared against."""
    if not grids_per_level:
        raise StoreError("a store needs at least one level")
    if not types or len(set(types)) != len(types):
        raise StoreError(f"line type names must be non-empty and unique, got {list(types)}")
    if not channels or len(set(channels)) != len(channels):
        raise StoreError(f"channel names must be non-empty and unique, got {list(channels)}")
    if precision not in PRECISIONS:
        raise StoreError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    order = int(sh_order)
    if not 0 <= order <= 255:
        raise StoreError(f"SH order must be in 0..255 (uint16 lm), got {sh_order}")
    grids = [grid_dict(g) for g in grids_per_level]
    header: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "grid": grids[0],
        "levels": [{"level": i, "grid": g} for i, g in enumerate(grids)],
        "types": [str(t) for t in types],
        "channels": [str(c) for c in channels],
        "sh": {
            "order": order,
            "n_coeffs": (order + 1) ** 2,
            "index": "l*l+l+m",
            # Part of the format: the words every store has carried, so that stores stay
            # byte-identical across versions (the function is avrcl.core.sh.real_sh now).
            "basis": "real orthonormal spherical harmonics (avrcl.sh.real_sh)",
        },
        "precision": precision,
        "scene": jsonable(scene_dict) if scene_dict is not None else {},
    }
    try:
        header = json.loads(json.dumps(header))  # tuples to lists, and fail early
    except (TypeError, ValueError) as exc:
        raise StoreError(f"scene description is not JSON-serialisable: {exc}") from exc
    return header


class StoreWriter:
    """The coordinator's handle on a store: creates it and commits block records.

    Only the manifest is shared state; every update of it takes the store's flock, so
    even two coordinator processes cannot lose each other's records.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._header = read_manifest(self.path)

    # -- construction ----------------------------------------------------------

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        grids_per_level: Sequence[Grid | Mapping[str, Any]],
        types: Sequence[str],
        channels: Sequence[str],
        sh_order: int,
        precision: Literal["float32", "float16"] = "float32",
        scene_dict: Mapping[str, Any] | Any = None,
        raw_segment_bytes: int | Sequence[int] | None = None,
        exist_ok: bool = False,
        inputs: Sequence[Mapping[str, Any]] | None = None,
        expected_blocks: int | None = None,
    ) -> StoreWriter:
        """Create an empty store (no blocks) at ``path``.

        ``grids_per_level``: level 0 (finest) first. ``types``: line type names (type
        index = position). ``channels``: channel names, in array order. ``sh_order``:
        highest SH order L (nc = (L+1)**2). ``scene_dict``: JSON-ready scene description
        (a dataclass is converted). ``raw_segment_bytes``: bytes of the input segments,
        total or per type (for Figure 8's comparison). With ``exist_ok`` an existing
        store of identical description is opened for resuming; a different one is an error.
        ``inputs``: what the store was made from (bytes, digest and radius per input
        file, no path), recorded so a re-run with other inputs is told apart
        (``manifest["inputs"]``).
        ``expected_blocks``: block files the finished store will list (all levels and
        types), so a reader can tell an incomplete store (``manifest["expected_blocks"]``).
        """
        root = Path(path)
        header = store_header(grids_per_level, types, channels, sh_order, precision, scene_dict)
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create store directory {root}: {exc.strerror or exc}") from exc
        # Decide under the lock, so that two coordinators creating one store agree.
        with manifest_lock(root):
            if not (root / MANIFEST).exists():
                from .. import __version__  # here: avrcl/__init__ may be importing this module

                man = dict(
                    header,
                    writer=f"avrcl {__version__}",
                    **raw_fields(raw_segment_bytes, len(types)),
                    **({"inputs": [dict(i) for i in inputs]} if inputs is not None else {}),
                    **({"expected_blocks": int(expected_blocks)} if expected_blocks is not None else {}),
                    blocks={},
                )
                write_manifest(root, man)
            elif not exist_ok:
                raise StoreError(f"{root}: a store exists already (pass exist_ok to resume it)")
            else:
                man = read_manifest(root)
                old = {k: man.get(k) for k in header}
                if old != header:
                    diff = sorted(k for k in header if old[k] != header[k])
                    raise StoreError(f"{root}: existing store differs in {diff}; use another path")
                if raw_segment_bytes is not None:
                    man.update(raw_fields(raw_segment_bytes, len(types)))
                    write_manifest(root, man)
        return cls(root)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> StoreWriter:
        """Open an existing store to resume writing it."""
        return cls(path)

    # -- description -------------------------------------------------------------

    @property
    def header(self) -> dict[str, Any]:
        """The manifest as read when opened (blocks as then)."""
        return dict(self._header)

    @property
    def precision(self) -> str:
        return str(self._header["precision"])

    @property
    def types(self) -> list[str]:
        return list(self._header["types"])

    @property
    def channels(self) -> list[str]:
        return list(self._header["channels"])

    def grid(self, level: int = 0) -> Grid:
        return Grid.from_dict(self._header["levels"][level]["grid"])

    def records(self) -> list[BlockRecord]:
        """Committed block records, as the manifest holds them now."""
        man = read_manifest(self.path)
        return [BlockRecord.from_manifest(p, d, self.path / MANIFEST) for p, d in man["blocks"].items()]

    # -- updates -------------------------------------------------------------------

    def commit(self, records: Iterable[BlockRecord], verify: Literal["size", "sha256"] = "size") -> None:
        """Merge block records into the manifest, atomically and under the store's lock.

        Each record's file must exist with the recorded size (``verify="sha256"`` also
        rehashes it), and is synced to disk with its directory before the manifest
        names it (a no-op for files written durably; workers write with
        ``durable=False`` so the disk works while they compute). A record replaces an
        earlier one of the same block. Commit in batches: each call rewrites the
        whole manifest.
        """
        recs = list(records)
        if not recs:
            return
        levels = self._header["levels"]
        ntypes = len(self._header["types"])
        for r in recs:
            if not 0 <= r.level < len(levels):
                raise StoreError(f"{r.path}: level {r.level} not in 0..{len(levels) - 1}")
            if not 0 <= r.type < ntypes:
                raise StoreError(f"{r.path}: type {r.type} not in 0..{ntypes - 1}")
            nb = Grid.from_dict(levels[r.level]["grid"]).n_blocks
            if len(r.block) != 3 or not all(0 <= b < n for b, n in zip(r.block, nb, strict=True)):
                raise StoreError(f"{r.path}: block {r.block} outside the level's {nb} blocks")
            if r.path != block_path(r.level, r.type, r.block):
                raise StoreError(f"{r.path}: path does not match block {r.key}")
            why = check_record(self.path, r, verify)
            if why is not None:
                raise StoreError(f"{self.path / r.path}: cannot commit, block file {why}")
        sync_files(self.path, [r.path for r in recs])
        with manifest_lock(self.path):
            man = read_manifest(self.path)  # fresh: another coordinator may have committed
            blocks = dict(man["blocks"])
            for r in recs:
                blocks[r.path] = r.to_manifest()
            man["blocks"] = sort_blocks(blocks)
            write_manifest(self.path, man)

    def forget(self, keys: Iterable[StoreKey | BlockRecord]) -> None:
        """Drop blocks from the manifest (their files stay; readers no longer see them)."""
        paths = {k.path if isinstance(k, BlockRecord) else block_path(k[0], k[1], k[2]) for k in keys}
        with manifest_lock(self.path):
            man = read_manifest(self.path)
            man["blocks"] = {p: d for p, d in man["blocks"].items() if p not in paths}
            write_manifest(self.path, man)

    def set_raw_segment_bytes(self, raw_segment_bytes: int | Sequence[int]) -> None:
        """Record the input segments' size (total or per type) for the store/raw ratio."""
        fields = raw_fields(raw_segment_bytes, len(self._header["types"]))
        with manifest_lock(self.path):
            man = read_manifest(self.path)
            man.update(fields)
            write_manifest(self.path, man)

    # -- resuming ------------------------------------------------------------------

    def check(self, verify: Literal["size", "sha256"] = "sha256") -> StoreCheck:
        """Committed blocks whose files are valid, missing, or corrupt."""
        return check_blocks(self.path, self.records(), verify)

    def done_blocks(self, verify: Literal["size", "sha256"] = "sha256") -> set[StoreKey]:
        """Keys ``(level, type, (bx, by, bz))`` of committed blocks whose files are valid.

        Anything else (never written, interrupted, missing, corrupt) is to be redone:
        rerunning its job rewrites the file and recommits the record.
        """
        return {r.key for r in self.check(verify).ok}

    def clean_temporaries(self) -> list[Path]:
        """Remove temporary files left by interrupted writers of this host; return them.

        Only files whose writer process (host and pid in the name) is gone are removed,
        so running writers are safe.
        """
        host = socket.gethostname()
        removed = []
        # The store's own folders only (the root and L*/T*), links not followed, and
        # only temporaries of the store's files (avrcl.io.durable.temporary_name):
        # .<manifest.json|bN_N_N.npz>.tmp-<host>-<pid>-<8 hex>.
        for folder, dirs, files in os.walk(self.path, followlinks=False):
            rel = Path(folder).relative_to(self.path).parts
            dirs[:] = [d for d in dirs if len(rel) < 2 and re.fullmatch(r"[LT]\d+", d)]
            for name in files:
                m = store_temporary(name)
                if m is None or m["host"] != host or pid_alive(int(m["pid"])):
                    continue
                if not (m["final"] in (MANIFEST, LOCK) if not rel else re.fullmatch(r"b\d+_\d+_\d+\.npz", m["final"])):
                    continue
                p = Path(folder) / name
                with contextlib.suppress(FileNotFoundError):
                    if not p.is_symlink() and p.is_file():
                        p.unlink()
                        removed.append(p)
        return removed
