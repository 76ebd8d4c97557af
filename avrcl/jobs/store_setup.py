"""A job's store, before and after partitioning: the output checked before any work
(:func:`check_output`), then created or reused once the grids are known
(:func:`prepare_store`); an avrcl store made otherwise is replaced only with ``force``,
and nothing avrcl did not write is ever touched."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.grid import Grid
from ..core.scene import Scene
from ..store import StoreWriter
from ..store.differences import inputs_words, rerun_message, store_differences
from ..voxelize.voxelizer import channel_names, resolve_method
from .jobfile import JobSpec

if TYPE_CHECKING:
    from .pipeline import PartitionInfo

log = logging.getLogger(__name__)


def level_resolutions(job: JobSpec) -> tuple[int, ...]:
    """Voxels along the longest axis per level: level 0 first, then ``grid.levels``."""
    return (job.grid.resolution, *job.grid.levels)


#: Voxel edges the float32 kernels compute with: 1/(1.5 h^2) and 2 r l stay normal floats.
H_RANGE = (1e-15, 1e15)


def check_grid(grid: Grid) -> None:
    """Refuse grids whose voxel edge the float32 kernels cannot represent (no silent zeros)."""
    from ..core.errors import SceneError

    if not H_RANGE[0] <= grid.h <= H_RANGE[1]:
        raise SceneError(f"voxel edge h = {grid.h:.3g} world units is outside {H_RANGE[0]:g}..{H_RANGE[1]:g}, "
                         "where the float32 kernels overflow or underflow; rescale the coordinates "
                         "(or give --bounds of a sensible size)")


def prepare_store(job: JobSpec, part: PartitionInfo, force: bool = False) -> None:
    """Create the store skeleton, or reuse the one there when it was made with the same
    settings and inputs (a re-run resumes: its blocks stay).

    An existing store made otherwise is refused with the differences named, unless
    ``force``, which replaces it (an avrcl store only: see :func:`avrcl.store.remove_store`);
    a folder that is no avrcl store is never touched. Temporaries of killed writers are
    removed.
    """
    from ..core.errors import StoreError
    from ..store import remove_store, store_header

    for grid in part.grids or (part.grid,):
        check_grid(grid)

    path = Path(job.output)
    grids = [g.to_dict() for g in (part.grids or (part.grid,))]
    header = store_header(grids, list(job.scene.line_types), list(channel_names(job.scene)),
                          job.scene.sh.order, job.scene.precision, scene_to_dict(job.scene))
    inputs = part.inputs
    if _occupied(path):
        writer = _own_store(path)
        diff = store_differences(writer.header, header, inputs)
        if not diff:
            writer.clean_temporaries()
            return
        if not force:
            raise StoreError(rerun_message(path, diff))
        log.warning("replacing %s (--force): %s", path, rerun_message(path, diff))
        remove_store(path)
    StoreWriter.create(
        path,
        grids_per_level=grids,
        types=list(job.scene.line_types),
        channels=list(channel_names(job.scene)),
        sh_order=job.scene.sh.order,
        precision=job.scene.precision,
        scene_dict=scene_to_dict(job.scene),
        raw_segment_bytes=int(part.n_segments) * 32,
        inputs=inputs or None,
        expected_blocks=part.files,
    )


def _own_store(path: Path) -> StoreWriter:
    """The avrcl store at ``path``, or StoreError refusing to write into what is none."""
    from ..core.errors import StoreError

    try:
        return StoreWriter.open(path)
    except StoreError as exc:
        raise StoreError(f"{path}: refusing to write the store there: {exc}. avrcl writes only into "
                         "an empty folder or a store it wrote; choose another output") from None


def _occupied(path: Path) -> bool:
    """Anything at ``path`` but nothing, an empty folder or a lone lock file (a create
    killed before its manifest)."""
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        return True
    if not path.exists():
        return False
    with os.scandir(path) as it:
        return any(e.name != "manifest.lock" for e in it)


def check_output(job: JobSpec, force: bool = False) -> None:
    """Before any work: refuse an output that is not an avrcl store (never replaced) or,
    without ``force``, a store made with other settings than this job's, as far as
    they are known before partitioning (the grid's bounds and the inputs' digests are
    compared again by :func:`prepare_store`)."""
    from ..core.errors import AvrclError, StoreError
    from ..store import foreign_store_content, store_header

    path = Path(job.output)
    if not _occupied(path):
        return
    old = _own_store(path).header
    if force:
        why = foreign_store_content(path)
        if why is not None:  # remove_store would refuse: say so before the work
            raise StoreError(f"{path}: --force replaces only what avrcl wrote, and {why}; "
                             "move it away or choose another output")
        return
    # The grid as far as the job fixes it: the old bounds stand in where the data decide.
    lv = old["levels"]
    bounds = job.grid.bounds or (tuple(lv[0]["grid"]["bounds"][0]), tuple(lv[0]["grid"]["bounds"][1]))
    try:
        grids = [Grid.from_bounds(bounds[0], bounds[1], r, job.grid.block_size).to_dict()
                 for r in level_resolutions(job)]
    except AvrclError:  # an odd old box: leave the grid to prepare_store
        return
    header = store_header(grids, list(job.scene.line_types), list(channel_names(job.scene)),
                          job.scene.sh.order, job.scene.precision, scene_to_dict(job.scene))
    diff = store_differences(old, header, None, bounds=job.grid.bounds is not None)
    was = [(d.get("bytes"), d.get("radius")) for d in old.get("inputs") or []]
    now = [(_size(i.path), i.radius) for i in job.inputs]
    if was and was != now:
        diff.append(("inputs", inputs_words(old["inputs"]), inputs_words(
            [{"path": i.path, "bytes": n, "radius": r} for i, (n, r) in zip(job.inputs, now, strict=True)])))
    if diff:
        raise StoreError(rerun_message(path, diff))


def _size(p: str) -> int | None:
    try:
        return os.path.getsize(p)
    except OSError:
        return None


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    from dataclasses import asdict

    d = asdict(scene)
    if not d["colours"]:
        del d["colours"]  # stores of uncoloured scenes stay as they were before colouring (docs/colour.md)
    d["method_used"] = resolve_method(scene)
    return d
