"""The job and block state machine, pure: no database, no sockets, no clocks of its own.

Jobs go ``queued -> partitioning -> voxelizing -> done`` and may end ``failed`` or
``cancelled`` instead; a job whose coordinator lost its lease is claimed again and
goes back to ``partitioning`` (partitioning is idempotent and re-reading the store
tells which blocks are already done). Blocks go ``pending -> running -> done`` and a
failed attempt goes back to ``pending`` until ``max_attempts`` is spent, then
``failed``.

The database (:mod:`avrcl.service.db`) applies every transition as one atomic
``UPDATE ... WHERE state IN (sources)``, with the sources taken from the tables here,
so two coordinators can never both move the same row. The job driver
(:mod:`avrcl.service.scheduler`) asks :func:`step` what to do next, in the manner of
dask/distributed's ``worker_state_machine``: a snapshot in, instructions out.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class JobState(StrEnum):
    QUEUED = "queued"
    PARTITIONING = "partitioning"
    VOXELIZING = "voxelizing"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class BlockState(StrEnum):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


TERMINAL_JOB_STATES = frozenset({JobState.DONE, JobState.FAILED, JobState.CANCELLED})
ACTIVE_JOB_STATES = frozenset({JobState.PARTITIONING, JobState.VOXELIZING})

# old state -> states it may move to. A claim of an active job with an expired lease
# (its coordinator died) re-enters PARTITIONING from either active state.
JOB_TRANSITIONS: dict[JobState, frozenset[JobState]] = {
    JobState.QUEUED: frozenset({JobState.PARTITIONING, JobState.CANCELLED}),
    JobState.PARTITIONING: frozenset({JobState.PARTITIONING, JobState.VOXELIZING, JobState.FAILED,
                                      JobState.CANCELLED}),
    JobState.VOXELIZING: frozenset({JobState.PARTITIONING, JobState.DONE, JobState.FAILED,
                                    JobState.CANCELLED}),
    JobState.DONE: frozenset(),
    JobState.FAILED: frozenset(),
    JobState.CANCELLED: frozenset(),
}

# A RUNNING block whose lease expired is claimed again (RUNNING -> RUNNING, one more
# attempt); DONE -> PENDING happens when the store says the block is not valid after
# all (a crash between the database and the manifest), and reconciliation with the
# store may mark any non-failed block DONE.
BLOCK_TRANSITIONS: dict[BlockState, frozenset[BlockState]] = {
    BlockState.PENDING: frozenset({BlockState.RUNNING, BlockState.DONE}),
    BlockState.RUNNING: frozenset({BlockState.RUNNING, BlockState.PENDING, BlockState.DONE,
                                   BlockState.FAILED}),
    BlockState.DONE: frozenset({BlockState.PENDING, BlockState.DONE}),
    BlockState.FAILED: frozenset(),
}


class InvalidTransition(ValueError):
    """A transition the tables do not allow."""


def check_job_transition(old: str, new: str) -> None:
    if JobState(new) not in JOB_TRANSITIONS[JobState(old)]:
        raise InvalidTransition(f"job cannot go from {old} to {new}")


def check_block_transition(old: str, new: str) -> None:
    if BlockState(new) not in BLOCK_TRANSITIONS[BlockState(old)]:
        raise InvalidTransition(f"block cannot go from {old} to {new}")


def job_sources(new: str) -> tuple[str, ...]:
    """States a job may enter ``new`` from, in table order (for ``WHERE state IN``)."""
    return tuple(s.value for s, targets in JOB_TRANSITIONS.items() if JobState(new) in targets)


def block_sources(new: str) -> tuple[str, ...]:
    return tuple(s.value for s, targets in BLOCK_TRANSITIONS.items() if BlockState(new) in targets)


def block_after_failure(attempts: int, max_attempts: int) -> BlockState:
    """Where a block goes after its ``attempts``-th attempt failed: retry or give up."""
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    return BlockState.PENDING if attempts < max_attempts else BlockState.FAILED


# ------------------------------------------------------------------------------------
# The voxelizing loop: a snapshot of one job in, instructions out.


@dataclass(frozen=True)
class BlockCounts:
    pending: int = 0
    running: int = 0
    done: int = 0
    failed: int = 0

    @property
    def total(self) -> int:
        return self.pending + self.running + self.done + self.failed


@dataclass(frozen=True)
class JobView:
    """What the driver knows about its job at one moment.

    ``counts`` come from the database (``running`` includes this driver's own claims);
    ``in_flight`` counts tasks this driver has handed to its executor and not yet seen
    finish; ``uncommitted`` counts finished blocks whose records wait for the manifest;
    ``expired`` counts RUNNING rows whose lease has run out (their coordinator or worker
    is gone: a killed service, a paused one, a restarted one), part of ``running``.
    """

    counts: BlockCounts
    in_flight: int
    capacity: int
    uncommitted: int = 0
    commit_due: bool = False  # uncommitted records waited the commit interval
    cancel_requested: bool = False
    fail_fast: bool = False
    first_failure: str | None = None  # "block KEY failed after N attempts: reason"
    expired: int = 0  # RUNNING rows past their lease (see above)


@dataclass(frozen=True)
class Claim:
    """Claim up to ``n`` blocks and hand them to the executor."""

    n: int


@dataclass(frozen=True)
class Commit:
    """Write the finished blocks' records to the manifest, then mark them done."""


@dataclass(frozen=True)
class CancelInFlight:
    """Cancel what the executor still holds for this job (results are ignored)."""


@dataclass(frozen=True)
class Finish:
    """End the job in ``state`` (DONE, FAILED or CANCELLED) with ``reason``."""

    state: JobState
    reason: str | None = None


@dataclass(frozen=True)
class Wait:
    """Nothing to do until a task finishes (or the poll interval passes)."""


Instruction = Claim | Commit | CancelInFlight | Finish | Wait


def step(view: JobView) -> list[Instruction]:
    """The next instructions for a job in VOXELIZING.

    Rules: a cancel ends the job at once (finished blocks are still committed, they
    are valid); otherwise keep the executor full while blocks are pending or held under
    an expired lease (claiming sweeps those: without it a job whose last block's worker
    died would wait for ever); a block that failed for good stops new claims only under ``fail_fast``, else the other blocks
    still run (so a resubmission has only the bad block left) and the job fails at the
    end with that block's reason; finished blocks are committed in batches (when the
    interval is due or nothing else runs); a job ends once nothing is pending, running
    or uncommitted.
    """
    c = view.counts
    if view.cancel_requested:
        out: list[Instruction] = [CancelInFlight()]
        if view.uncommitted:
            out.append(Commit())
        out.append(Finish(JobState.CANCELLED, "cancelled on request"))
        return out
    out = []
    if view.uncommitted and (view.commit_due or view.in_flight == 0):
        out.append(Commit())
    stop_claiming = view.fail_fast and c.failed > 0
    free = max(0, view.capacity - view.in_flight)
    claimable = c.pending + view.expired
    if not stop_claiming and claimable > 0 and free > 0:
        return [*out, Claim(min(free, claimable))]
    if view.in_flight > 0 or out:
        return out or [Wait()]
    if c.failed > 0:
        return [Finish(JobState.FAILED, view.first_failure or f"{c.failed} block(s) failed")]
    if c.pending == 0 and c.running == 0:
        return [Finish(JobState.DONE)]
    # Rows RUNNING under someone else's live lease (not ours: in_flight is 0): wait
    # for the lease to expire (a coordinator renews only its own jobs' blocks), then
    # they are claimed again above.
    return [Wait()]


# ------------------------------------------------------------------------------------
# Progress: elapsed, rate and ETA from timestamps (seconds, any common epoch).


#: Blocks finished in this run before a rate and an ETA are given: fewer say little
#: (the first ones finish together on several workers), as avrcl.core.progress.ETA_MIN_UNITS.
RATE_MIN_BLOCKS = 3


@dataclass(frozen=True)
class Progress:
    blocks_done: int
    blocks_total: int
    percent: float
    elapsed_s: float | None
    segments_per_second: float | None
    eta_s: float | None


def progress(*, state: str, blocks_done: int, blocks_total: int, n_segments: int | None,
             started_at: float | None, finished_at: float | None, run_started_at: float | None,
             run_blocks_done: int, now: float) -> Progress:
    """Progress of a job.

    ``run_started_at`` / ``run_blocks_done``: when this coordinator's blocks began (after
    the kernels' warm-up) and how many it finished since (blocks found done in the store
    at a restart are excluded from the rate, they cost nothing). Segments per second
    counts the segments of the blocks done in this run, pro rata to blocks, over the
    run's time. Rate and ETA are None until :data:`RATE_MIN_BLOCKS` blocks finished in
    this run (a 0 seg/s before the first block would only say that none has finished).
    """
    percent = 100.0 * blocks_done / blocks_total if blocks_total else (100.0 if state == "done" else 0.0)
    elapsed = None if started_at is None else max(0.0, (finished_at or now) - started_at)
    rate = eta = None
    if run_started_at is not None and blocks_total and run_blocks_done >= RATE_MIN_BLOCKS:
        span = max(1e-9, (finished_at or now) - run_started_at)
        blocks_rate = run_blocks_done / span
        if n_segments is not None:
            rate = n_segments * (run_blocks_done / blocks_total) / span
        if blocks_rate > 0 and state not in TERMINAL_JOB_STATES:
            eta = (blocks_total - blocks_done) / blocks_rate
    if state == JobState.DONE:
        eta = 0.0
        if n_segments is not None and started_at is not None and finished_at:
            rate = n_segments / max(1e-9, finished_at - started_at)
    return Progress(blocks_done, blocks_total, percent, elapsed, rate, eta)
