"""Where a job may write: path checks shared by ``avrcl preprocess`` and the service.

The rules hold on resolved real paths (symlinks and ``..`` gone): a job's output and
working folders may not overlap its inputs, each other, or what another running job
reads or writes (one inside another counts; :func:`overlaps`); path names must fit the
file system (:func:`check_path_length`). Files below a store or partition folder are
then opened without following links (:mod:`avrcl.io.confine`).

Whether an existing folder may be replaced (it carries avrcl's own marker) is decided
by the stage that owns its format: :func:`avrcl.partition.partition` for a partition,
:func:`avrcl.jobs.pipeline.prepare_store` for a store.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .. import partition, store
from ..core.errors import SceneError

#: Fallbacks where pathconf cannot answer (Linux's own values).
_NAME_MAX, _PATH_MAX = 255, 4096



def real(p: str | os.PathLike[str]) -> Path:
    """``p`` with ``~``, ``..`` and symlinks resolved (as far as it exists)."""
    return Path(os.path.realpath(os.path.expanduser(os.fspath(p))))


def overlaps(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """True when ``a`` and ``b`` are the same path or one lies inside the other (real paths)."""
    ra, rb = real(a), real(b)
    return ra == rb or ra.is_relative_to(rb) or rb.is_relative_to(ra)


def _existing_ancestor(p: Path) -> Path:
    for q in (p, *p.parents):
        try:
            if q.exists():
                return q
        except OSError:  # a name too long to stat: its parent answers
            continue
    return Path("/")


def check_path_length(p: str | os.PathLike[str], what: str) -> None:
    """Refuse a path the file system cannot hold: a name over NAME_MAX or a whole over
    PATH_MAX (asked of the nearest existing folder), so the job fails now, not at run time."""
    text = os.fspath(p)
    where = _existing_ancestor(Path(os.path.abspath(text)))
    try:
        name_max = os.pathconf(where, "PC_NAME_MAX")
        path_max = os.pathconf(where, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = _NAME_MAX, _PATH_MAX
    full = os.path.abspath(text)
    if len(os.fsencode(full)) >= path_max:
        raise SceneError(f"{what} path is {len(os.fsencode(full))} bytes long, over this file system's "
                         f"limit of {path_max - 1}: {full[:80]}...")
    for part in Path(full).parts:
        if len(os.fsencode(part)) > name_max:
            raise SceneError(f"{what} path has a name of {len(os.fsencode(part))} bytes, over this file "
                             f"system's limit of {name_max}: {part[:80]}...")


def job_writes(job: Any) -> list[tuple[str, Path]]:
    """(role, real path) of every folder a job writes: its output, its working folder
    and the extra levels' working folders beside it (see :func:`avrcl.jobs.pipeline.partition_dir`)."""
    work = Path(job.workdir)
    out = [("output", real(job.output)), ("working folder", real(work))]
    for level in range(1, 1 + len(job.grid.levels)):
        out.append((f"level {level} working folder", real(work.with_name(f"{work.name}.L{level}"))))
    return out


def job_reads(job: Any) -> list[tuple[str, Path]]:
    return [(f"input {i.path}", real(i.path)) for i in job.inputs]


def check_job_paths(job: Any) -> None:
    """Refuse a job whose own paths collide, with a message naming both paths.

    Its output and working folders may not lie inside, contain or be one of its inputs
    or each other (a working folder "." would otherwise hold the inputs it replaces),
    may not be existing files, and a working folder may not be an avrcl store (nor the
    output a partition): those are another job's results. Path lengths are checked too.
    Whether an existing folder's contents may be replaced is checked where it is
    replaced (it must be empty or carry avrcl's marker).
    """
    try:
        _check_job_paths(job)
    except OSError as exc:  # a path the OS cannot look at (permissions, odd names): the user's to fix
        raise SceneError(f"cannot check the job's paths: {exc.strerror or exc} ({exc.filename})") from None


def _check_job_paths(job: Any) -> None:
    for role, p in [("input", Path(i.path)) for i in job.inputs] + [("output", Path(job.output)),
                                                                     ("working folder", Path(job.workdir))]:
        check_path_length(p, role)
    writes = job_writes(job)
    for i, (role, p) in enumerate(writes):
        if p.exists() and not p.is_dir():
            raise SceneError(f"the {role} {p} exists and is not a folder; refusing to replace it")
        for other_role, q in job_reads(job) + writes[i + 1:]:
            if overlaps(p, q):
                raise SceneError(f"the {role} {p} overlaps the {other_role} ({q}): they must be separate "
                                 "folders, neither inside the other")
    for role, p in writes[1:]:
        if (p / store.MANIFEST).is_file() and manifest_format(p / store.MANIFEST) == store.FORMAT:
            raise SceneError(f"the {role} {p} is an avrcl store; refusing to use it as a working folder")
    out = writes[0][1]
    if (out / partition.MANIFEST).is_file() and manifest_format(out / partition.MANIFEST) == partition.FORMAT_NAME:
        raise SceneError(f"the output {out} is an avrcl partition (a working folder); refusing to replace it")


def manifest_format(path: Path) -> str | None:
    """The ``format`` field of a JSON manifest, or None when it has none or cannot be read."""
    import json

    try:
        with open(path, "rb") as f:
            d = json.loads(f.read(1 << 26))
    except (OSError, ValueError):
        return None
    return d.get("format") if isinstance(d, dict) and isinstance(d.get("format"), str) else None


def conflicting_job(job: Any, others: Iterable[tuple[str, Any]]) -> str | None:
    """A message naming the first of ``others`` (``(id, JobSpec)``, jobs queued or
    running) whose paths overlap this job's writes, or whose writes overlap this job's
    paths; None when there is none."""
    mine_w = job_writes(job)
    mine = mine_w + job_reads(job)
    for jid, other in others:
        theirs_w = job_writes(other)
        for role, p in mine_w:
            for their_role, q in theirs_w + job_reads(other):
                if overlaps(p, q):
                    return f"this job's {role} {p} overlaps the {their_role} {q} of job {jid}, which is queued or running"
        for their_role, q in theirs_w:
            for role, p in mine:
                if overlaps(p, q):
                    return f"this job's {role} {p} overlaps the {their_role} {q} of job {jid}, which is queued or running"
    return None
