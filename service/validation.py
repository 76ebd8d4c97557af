"""Checking a submitted job before anything is queued or allocated.

The same checks run again when a coordinator picks the job up (a symlink may have
changed in between): the job table passes the job model (:mod:`avrcl.jobs.model`, the
one validation the job file and the command line use too, with the configured size
limits on top), every path it reads or writes resolves under a data root, the inputs
exist and together stay under ``limits.max_input_bytes``.
"""

from __future__ import annotations

import os
import stat
from typing import Any

from avrcl.core.errors import AvrclError
from avrcl.jobs.jobfile import JobSpec, job_from_dict
from avrcl.jobs.model import JobModel
from avrcl.jobs.paths import check_job_paths

from .config import ServiceConfig
from .security import PathNotAllowed, check_under_roots, real_path


class JobTooLarge(AvrclError):
    """A job over the service's configured limits."""


class JobInvalid(AvrclError):
    """A job that cannot run (missing input, ...)."""


def validate_job(spec: Any, base_dir: str | None, config: ServiceConfig) -> tuple[JobSpec, str]:
    """The JobSpec and the real base directory of a submission (``spec``: a job table or a
    validated :class:`~avrcl.jobs.model.JobModel`); raises :class:`~avrcl.jobs.model.JobError`
    (bad table: key paths and reasons), :class:`PathNotAllowed`, :class:`JobTooLarge` or
    :class:`JobInvalid`, each with a message for the user."""
    roots = config.roots
    base = real_path(base_dir) if base_dir else roots[0]
    check_under_roots([base], roots)
    if not os.path.isdir(base):
        raise JobInvalid(f"base_dir {base}: not a directory")
    inputs = spec.inputs if isinstance(spec, JobModel) else spec.get("inputs") if isinstance(spec, dict) else None
    if isinstance(inputs, list) and len(inputs) > config.limits.max_inputs:
        raise JobTooLarge(f"{len(inputs)} inputs; this service takes at most {config.limits.max_inputs}")
    job = job_from_dict(spec, base, limits=config.limits.for_jobfile(), where="request body")
    for p in job.all_paths:
        try:
            p.encode("utf-8")
        except UnicodeEncodeError:  # a lone surrogate: no file system or database takes it
            raise JobInvalid(f"path {p.encode('utf-8', 'backslashreplace').decode()[:300]}: "
                             "not valid Unicode") from None
    check_under_roots(job.all_paths, roots)
    try:  # output and working folder apart from the inputs, from each other, not too long
        check_job_paths(job)
    except AvrclError as exc:
        raise JobInvalid(str(exc)) from None
    total = 0
    for inp in job.inputs:
        try:
            st = os.stat(inp.path)
        except (OSError, ValueError) as exc:
            reason = "no such file" if isinstance(exc, FileNotFoundError) else f"cannot read it ({exc})"
            raise JobInvalid(f"input {inp.path[:300]}: {reason}") from None
        if not stat.S_ISREG(st.st_mode):
            raise JobInvalid(f"input {inp.path[:300]}: not a regular file")
        total += st.st_size
    if total > config.limits.max_input_bytes:
        raise JobTooLarge(f"inputs total {total} bytes; this service takes at most "
                          f"{config.limits.max_input_bytes} bytes")
    for lvl in job.grid.levels:
        if lvl > config.limits.max_resolution:  # job_from_dict checks too; belt and braces
            raise JobTooLarge(f"grid level {lvl} exceeds max_resolution {config.limits.max_resolution}")
    if job.grid.levels:
        # The scheduler farms out level 0's blocks only; refuse rather than drop levels silently.
        raise JobInvalid("grid.levels (extra resolutions) are made by `avrcl preprocess`; "
                         "the service schedules level 0 only, submit one job per resolution")
    if job.target_psnr is not None:
        # The pilot that picks the settings runs in `avrcl preprocess`; refuse rather than
        # accept a job that would fail when it is scheduled.
        raise JobInvalid(f"job.target_psnr {job.target_psnr:g} dB: settings from a target PSNR are chosen by "
                         "`avrcl preprocess --target-psnr` (or avrcl.preprocess(target_psnr=...)); submit the "
                         "settings it picks (resolution, sh.order, sh.tolerance) instead")
    return job, str(base)


__all__ = ["JobInvalid", "JobTooLarge", "PathNotAllowed", "validate_job"]
