"""The pure job/block state machine, without database or sockets."""

from __future__ import annotations

import random

import pytest
from avrcl.service.state import (
    BLOCK_TRANSITIONS,
    JOB_TRANSITIONS,
    RATE_MIN_BLOCKS,
    BlockCounts,
    BlockState,
    CancelInFlight,
    Claim,
    Commit,
    Finish,
    InvalidTransition,
    JobState,
    JobView,
    Wait,
    block_after_failure,
    block_sources,
    check_block_transition,
    check_job_transition,
    job_sources,
    progress,
    step,
)
from hypothesis import given, settings
from hypothesis import strategies as st


def test_transition_tables_cover_every_state_and_terminals_are_final() -> None:
    assert set(JOB_TRANSITIONS) == set(JobState)
    assert set(BLOCK_TRANSITIONS) == set(BlockState)
    for s in (JobState.DONE, JobState.FAILED, JobState.CANCELLED):
        assert JOB_TRANSITIONS[s] == frozenset()
    check_job_transition("queued", "partitioning")
    check_job_transition("voxelizing", "partitioning")  # an orphaned job is claimed again
    with pytest.raises(InvalidTransition):
        check_job_transition("done", "queued")
    with pytest.raises(InvalidTransition):
        check_job_transition("queued", "voxelizing")  # partitioning comes first
    with pytest.raises(InvalidTransition):
        check_block_transition("failed", "pending")
    check_block_transition("running", "running")  # expired lease re-claimed


def test_sources_are_the_inverse_of_the_tables() -> None:
    assert job_sources("partitioning") == ("queued", "partitioning", "voxelizing")
    assert job_sources("cancelled") == ("queued", "partitioning", "voxelizing")
    assert job_sources("done") == ("voxelizing",)
    assert block_sources("running") == ("pending", "running")
    assert block_sources("failed") == ("running",)
    for new in JobState:
        for old in job_sources(new):
            check_job_transition(old, new)


def test_block_after_failure_is_bounded() -> None:
    assert block_after_failure(1, 3) == BlockState.PENDING
    assert block_after_failure(2, 3) == BlockState.PENDING
    assert block_after_failure(3, 3) == BlockState.FAILED
    assert block_after_failure(1, 1) == BlockState.FAILED
    with pytest.raises(ValueError):
        block_after_failure(1, 0)


def view(pending=0, running=0, done=0, failed=0, **kw) -> JobView:
    kw.setdefault("in_flight", running)
    kw.setdefault("capacity", 2)
    return JobView(counts=BlockCounts(pending, running, done, failed), **kw)


def test_step_fills_the_executor_and_waits() -> None:
    assert step(view(pending=5)) == [Claim(2)]
    assert step(view(pending=5, running=1)) == [Claim(1)]
    assert step(view(pending=5, running=2)) == [Wait()]
    assert step(view(pending=1, capacity=8)) == [Claim(1)]


def test_step_commits_in_batches_and_before_finishing() -> None:
    # records wait while blocks run, unless the commit interval is due
    assert step(view(pending=0, running=2, done=3, uncommitted=1)) == [Wait()]
    assert step(view(pending=0, running=2, uncommitted=1, commit_due=True)) == [Commit()]
    assert step(view(pending=3, running=1, uncommitted=1, commit_due=True)) == [Commit(), Claim(1)]
    assert step(view(running=0, in_flight=0, uncommitted=2)) == [Commit()]
    assert step(view(done=8)) == [Finish(JobState.DONE)]


def test_step_failure_finishes_the_others_first_unless_fail_fast() -> None:
    v = view(pending=3, failed=1, first_failure="block [0,0,0] failed after 3 attempt(s): boom")
    assert step(v) == [Claim(2)]
    assert step(view(pending=0, done=7, failed=1, first_failure="boom")) == [Finish(JobState.FAILED, "boom")]
    ff = view(pending=3, running=1, failed=1, fail_fast=True)
    assert step(ff) == [Wait()]
    assert step(view(pending=3, failed=1, fail_fast=True, first_failure="x")) == [Finish(JobState.FAILED, "x")]


def test_step_cancel_commits_what_is_finished() -> None:
    out = step(view(pending=3, running=2, uncommitted=1, cancel_requested=True))
    assert out == [CancelInFlight(), Commit(), Finish(JobState.CANCELLED, "cancelled on request")]


def test_step_waits_for_foreign_leases() -> None:
    # rows RUNNING under another coordinator's live lease: not ours, wait for expiry
    assert step(view(running=2, in_flight=0, done=6)) == [Wait()]


# Issue 15 item 2: expired leases are swept whether or not other blocks are pending.
# Before the fix each of these returned [Wait()] for ever.


def test_step_reclaims_the_last_block_when_its_worker_died() -> None:
    # 7 of 8 done; the last one RUNNING under our own claim, but its worker died
    # without a word (the executor lost it): nothing pending, nothing in flight
    assert step(view(running=1, done=7, in_flight=0, expired=1)) == [Claim(1)]


def test_step_takes_over_blocks_of_an_owner_paused_past_its_lease() -> None:
    # another coordinator held 3 blocks and was SIGSTOPped; the job is ours now
    assert step(view(running=3, done=5, in_flight=0, expired=3, capacity=2)) == [Claim(2)]
    # with our executor busy on one of them, the next
    assert step(view(running=3, done=5, in_flight=1, expired=2, capacity=2)) == [Claim(1)]
    # pending blocks and expired ones are claimed together
    assert step(view(pending=1, running=1, in_flight=0, expired=1, capacity=4)) == [Claim(2)]


def test_step_after_the_owner_restarted() -> None:
    # a restarted service (a new owner id) claims the job: the old process's RUNNING
    # rows are not ours and expire; until then it waits, then claims them
    assert step(view(running=2, done=6, in_flight=0, expired=0)) == [Wait()]
    assert step(view(running=2, done=6, in_flight=0, expired=2)) == [Claim(2)]
    # once everything is done or failed the job ends, it does not wait
    assert step(view(done=8, in_flight=0)) == [Finish(JobState.DONE)]
    assert step(view(done=7, failed=1, in_flight=0, first_failure="block x")) == [
        Finish(JobState.FAILED, "block x")]


class _Sim:
    """A driver over an in-memory block table, to drive step() with random outcomes."""

    def __init__(self, n: int, max_attempts: int, fail_prob: float, always_fail: set[int], rng: random.Random,
                 lose_prob: float = 0.0):
        self.lose_prob = lose_prob  # a task vanishes (worker or coordinator lost): its lease expires
        self.expired: set[int] = set()
        self.state = {i: "pending" for i in range(n)}
        self.attempts = dict.fromkeys(range(n), 0)
        self.max_attempts, self.fail_prob, self.always_fail, self.rng = max_attempts, fail_prob, always_fail, rng
        self.in_flight: list[int] = []
        self.uncommitted: list[int] = []
        self.first_failure = None

    def counts(self) -> BlockCounts:
        c = {s: 0 for s in ("pending", "running", "done", "failed")}
        for s in self.state.values():
            c[s] += 1
        return BlockCounts(**c)

    def run(self, capacity: int) -> tuple[JobState, int]:
        for steps in range(10_000):
            v = JobView(self.counts(), len(self.in_flight), capacity, len(self.uncommitted),
                        commit_due=self.rng.random() < 0.3, first_failure=self.first_failure,
                        expired=len(self.expired))
            for ins in step(v):
                if isinstance(ins, Claim):
                    assert 0 < ins.n <= capacity - len(self.in_flight)
                    todo = [b for b, s in self.state.items() if s == "pending" or b in self.expired][: ins.n]
                    assert len(todo) == ins.n
                    for b in todo:
                        if b in self.expired:  # as JobDatabase.claim_blocks: the lost attempt counted
                            self.expired.discard(b)
                            if self.attempts[b] >= self.max_attempts:
                                self.state[b] = "failed"
                                self.first_failure = self.first_failure or f"block {b}"
                                continue
                        self.state[b] = "running"
                        self.attempts[b] += 1
                        self.in_flight.append(b)
                elif isinstance(ins, Commit):
                    for b in self.uncommitted:
                        self.state[b] = "done"
                    self.uncommitted.clear()
                elif isinstance(ins, Finish):
                    assert not self.in_flight and not self.uncommitted
                    return ins.state, steps
            if self.in_flight:  # one task finishes
                b = self.in_flight.pop(self.rng.randrange(len(self.in_flight)))
                if self.rng.random() < self.lose_prob:
                    self.expired.add(b)  # still RUNNING in the table, nobody renews it
                elif b in self.always_fail or self.rng.random() < self.fail_prob:
                    self.state[b] = block_after_failure(self.attempts[b], self.max_attempts).value
                    if self.state[b] == "failed" and self.first_failure is None:
                        self.first_failure = f"block {b}"
                else:
                    self.uncommitted.append(b)
        raise AssertionError("the job never finished")


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 40), capacity=st.integers(1, 6), max_attempts=st.integers(1, 4),
       fail_prob=st.sampled_from([0.0, 0.2, 0.5]), n_bad=st.integers(0, 2), seed=st.integers(0, 2**31),
       lose_prob=st.sampled_from([0.0, 0.0, 0.3]))
def test_random_runs_end_correctly(n, capacity, max_attempts, fail_prob, n_bad, seed, lose_prob) -> None:
    rng = random.Random(seed)
    bad = set(rng.sample(range(n), min(n_bad, n)))
    sim = _Sim(n, max_attempts, fail_prob, bad, rng, lose_prob)
    final, _ = sim.run(capacity)
    assert all(a <= max_attempts for a in sim.attempts.values())
    failed = {b for b, s in sim.state.items() if s == "failed"}
    assert bad <= failed
    assert all(sim.attempts[b] == max_attempts for b in failed)
    # every block not failed for good is done: a failure never harms the others
    assert all(s in ("done", "failed") for s in sim.state.values())
    assert final == (JobState.FAILED if failed else JobState.DONE)


def test_progress_rate_and_eta() -> None:
    # 10 of 40 blocks done in 5 s of this run (2 blocks/s) -> 15 s left; 4000 segments
    # over 40 blocks -> 1000 segments in 5 s = 200/s. Exact arithmetic, tolerance 1e-9.
    p = progress(state="voxelizing", blocks_done=10, blocks_total=40, n_segments=4000, started_at=100.0,
                 finished_at=None, run_started_at=102.0, run_blocks_done=10, now=107.0)
    assert p.percent == pytest.approx(25.0, abs=1e-9)
    assert p.elapsed_s == pytest.approx(7.0, abs=1e-9)
    assert p.eta_s == pytest.approx(15.0, abs=1e-9)
    assert p.segments_per_second == pytest.approx(200.0, abs=1e-9)
    # blocks found in the store at a restart count for percent, not for the rate
    r = progress(state="voxelizing", blocks_done=30, blocks_total=40, n_segments=4000, started_at=0.0,
                 finished_at=None, run_started_at=10.0, run_blocks_done=5, now=15.0)
    assert r.percent == pytest.approx(75.0, abs=1e-9) and r.eta_s == pytest.approx(10.0, abs=1e-9)
    d = progress(state="done", blocks_done=40, blocks_total=40, n_segments=4000, started_at=0.0,
                 finished_at=8.0, run_started_at=1.0, run_blocks_done=40, now=99.0)
    assert d.eta_s == 0.0 and d.elapsed_s == pytest.approx(8.0, abs=1e-9)
    assert d.segments_per_second == pytest.approx(500.0, abs=1e-9)
    q = progress(state="queued", blocks_done=0, blocks_total=0, n_segments=None, started_at=None,
                 finished_at=None, run_started_at=None, run_blocks_done=0, now=5.0)
    assert q.percent == 0.0 and q.eta_s is None and q.elapsed_s is None
    # Issue 16 item 4: no "0 seg/s, ETA 2926 s" from the first block or two: rate and ETA
    # only once RATE_MIN_BLOCKS blocks finished in this run
    for n in range(RATE_MIN_BLOCKS):
        e = progress(state="voxelizing", blocks_done=n, blocks_total=40, n_segments=4000, started_at=0.0,
                     finished_at=None, run_started_at=1.0, run_blocks_done=n, now=30.0)
        assert e.segments_per_second is None and e.eta_s is None, n
    e = progress(state="voxelizing", blocks_done=RATE_MIN_BLOCKS, blocks_total=40, n_segments=4000,
                 started_at=0.0, finished_at=None, run_started_at=1.0, run_blocks_done=RATE_MIN_BLOCKS, now=4.0)
    assert e.eta_s == pytest.approx((40 - RATE_MIN_BLOCKS) / (RATE_MIN_BLOCKS / 3.0), abs=1e-9)
    # a job found complete at a restart (no block in this run) is done: ETA 0
    z = progress(state="done", blocks_done=40, blocks_total=40, n_segments=4000, started_at=0.0,
                 finished_at=2.0, run_started_at=1.0, run_blocks_done=0, now=9.0)
    assert z.eta_s == 0.0 and z.segments_per_second == pytest.approx(2000.0, abs=1e-9)
