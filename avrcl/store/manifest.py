"""The store manifest: reading, writing under its flock, and checking the block files it lists."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import StoreError
from ..core.grid import Grid
from ..io.confine import open_beneath
from .files import atomic_write, sha256_fd
from .format import FORMAT, LOCK, MANIFEST, VERSION, BlockRecord

# --------------------------------------------------------------------------------
# Manifest


def grid_dict(g: Grid | Mapping[str, Any]) -> dict[str, Any]:
    """A grid as the manifest stores it (``Grid.to_dict``), from a Grid or a mapping (interim names accepted)."""
    if isinstance(g, Grid):
        return g.to_dict()
    d = dict(g)
    # Accept the contract's interim names too (voxel_size, dims).
    if "h" not in d and "voxel_size" in d:
        d["h"] = d["voxel_size"]
    if "shape" not in d and "dims" in d:
        d["shape"] = d["dims"]
    return Grid.from_dict(d).to_dict()


def jsonable(obj: Any) -> Any:
    """``obj`` as JSON can hold it: a dataclass instance as a dict, anything else unchanged."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    return obj


def read_manifest(root: Path) -> dict[str, Any]:
    """The parsed manifest of the store at ``root``; :class:`StoreError` if it is missing or not a store's."""
    p = root / MANIFEST
    try:
        with os.fdopen(open_beneath(root, MANIFEST), "rb") as f:
            text = f.read().decode("utf-8")
    except FileNotFoundError as exc:
        raise StoreError(f"{root}: not an avrcl store (no {MANIFEST})") from exc
    except OSError as exc:
        raise StoreError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    try:
        man = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StoreError(f"{p}: not valid JSON ({exc})") from exc
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise StoreError(f"{p}: not an avrcl store manifest (format {man.get('format')!r})")
    if man.get("version") != VERSION:
        raise StoreError(
            f"{p}: store format version {man.get('version')!r}; this avrcl reads version {VERSION}"
        )
    for k in ("levels", "types", "channels", "sh", "precision", "blocks"):
        if k not in man:
            raise StoreError(f"{p}: manifest lacks {k!r}")
    return man


def manifest_text(man: Mapping[str, Any]) -> str:
    """The manifest as JSON: the header indented, then one line per block (readable, diffable)."""
    head = {k: v for k, v in man.items() if k != "blocks"}
    rows = [f"  {json.dumps(p)}: {json.dumps(d)}" for p, d in man.get("blocks", {}).items()]
    return json.dumps(head, indent=1)[:-2] + ',\n "blocks": {\n' + ",\n".join(rows) + "\n }\n}\n"


def write_manifest(root: Path, man: Mapping[str, Any]) -> None:
    """Replace the manifest of the store at ``root`` atomically and durably."""
    atomic_write(root, MANIFEST, manifest_text(man).encode("utf-8"))


@contextlib.contextmanager
def manifest_lock(root: Path) -> Iterator[None]:
    """Hold the exclusive flock on ``root/manifest.lock`` for a read-modify-write of the manifest."""
    # flock(2) serialises read-modify-write of the manifest between processes, on
    # this host and (NFSv4; Lustre mounted with -o flock) across hosts.
    fd = open_beneath(root, LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def sort_blocks(blocks: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The manifest's block entries ordered by (level, type, block), as the manifest lists them."""
    def key(item: tuple[str, Mapping[str, Any]]) -> tuple[int, int, tuple[int, ...]]:
        d = item[1]
        return (int(d["level"]), int(d["type"]), tuple(int(x) for x in d["block"]))

    return dict(sorted(blocks.items(), key=key))


@dataclass(frozen=True)
class StoreCheck:
    """Result of checking listed block files: valid, missing and corrupt (path, reason)."""

    ok: tuple[BlockRecord, ...]
    missing: tuple[BlockRecord, ...]
    corrupt: tuple[tuple[BlockRecord, str], ...]

    @property
    def clean(self) -> bool:
        return not self.missing and not self.corrupt


def check_record(root: Path, rec: BlockRecord, verify: str) -> str | None:
    """None if the block file matches its record, else why not ("missing" or a reason)."""
    try:
        fd = open_beneath(root, rec.path)
    except FileNotFoundError:
        return "missing"
    try:
        size = os.fstat(fd).st_size
        if size != rec.bytes:
            return f"{size} bytes, manifest says {rec.bytes}"
        if verify == "sha256":
            got = sha256_fd(fd)
            if got != rec.sha256:
                return f"sha256 {got[:12]}..., manifest says {rec.sha256[:12]}..."
    finally:
        os.close(fd)
    return None


def check_bytes(data: np.ndarray, rec: BlockRecord) -> str | None:
    """None if a block file's bytes (uint8) match its record, else why not (as :func:`check_record`)."""
    if len(data) != rec.bytes:
        return f"{len(data)} bytes, manifest says {rec.bytes}"
    got = hashlib.sha256(data).hexdigest()
    if got != rec.sha256:
        return f"sha256 {got[:12]}..., manifest says {rec.sha256[:12]}..."
    return None


def check_blocks(root: Path, records: Iterable[BlockRecord], verify: str = "sha256") -> StoreCheck:
    """Check block files against their records (``verify``: "sha256" or "size" only)."""
    ok, missing, corrupt = [], [], []
    for rec in records:
        why = check_record(root, rec, verify)
        if why is None:
            ok.append(rec)
        elif why == "missing":
            missing.append(rec)
        else:
            corrupt.append((rec, why))
    return StoreCheck(tuple(ok), tuple(missing), tuple(corrupt))
