"""The job database, on each backend (SQLite and a real PostgreSQL server, the ``target``
fixture): atomic claims across processes, leases, reconciliation, restarts."""

from __future__ import annotations

import multiprocessing as mp
import sqlite3
from pathlib import Path

import pytest
from avrcl.service.db import JobDatabase, key_text
from avrcl.service.state import BlockState, JobState

KEYS = [key_text((x, y, z)) for z in range(3) for y in range(3) for x in range(3)]  # 27 blocks


@pytest.fixture(params=["sqlite", "postgresql"])
def target(request: pytest.FixtureRequest, tmp_path: Path) -> Path | str:
    """Where a test's job database is: an SQLite file, or a new database on the session's
    PostgreSQL server (conftest's ``postgres``)."""
    if request.param == "sqlite":
        return tmp_path / "jobs.sqlite"
    return request.getfixturevalue("postgres").new_database()


def _db(target: Path | str) -> JobDatabase:
    return JobDatabase(target)


def _job(db: JobDatabase, jid: str = "j1", now: float = 0.0) -> None:
    db.submit(jid, "tiny", {"job": {}}, "/data", f"/data/{jid}.avr", now)


def test_wal_mode_and_survives_reopen(tmp_path: Path) -> None:
    db = _db(tmp_path / "jobs.sqlite")
    _job(db)
    db.close()
    c = sqlite3.connect(tmp_path / "jobs.sqlite")
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    c.close()
    again = _db(tmp_path / "jobs.sqlite")
    assert again.get_job("j1")["state"] == "queued"


def test_survives_reopen(target: Path | str) -> None:
    db = _db(target)
    _job(db)
    db.claim_job("c1", 10, 1.0)
    db.close()
    again = _db(target)
    assert again.get_job("j1")["state"] == "partitioning"
    assert again.claim_history("j1") == [{"claim": 1, "owner": "c1", "at": 1.0}]


def test_claim_job_is_exclusive_and_in_order(target: Path | str) -> None:
    db = _db(target)
    _job(db, "a", 1.0)
    _job(db, "b", 2.0)
    first = db.claim_job("c1", lease=10, now=5.0)
    second = db.claim_job("c2", lease=10, now=5.0)
    assert (first["id"], second["id"]) == ("a", "b")
    assert first["state"] == "partitioning" and first["owner"] == "c1"
    assert db.claim_job("c3", lease=10, now=5.0) is None
    # c1 dies: after its lease expires, c3 takes the job over (claims counts the resume)
    db.renew("c2", lease=10, now=14.0)
    assert db.claim_job("c3", lease=10, now=14.9) is None
    taken = db.claim_job("c3", lease=10, now=15.5)
    assert taken["id"] == "a" and taken["owner"] == "c3" and taken["claims"] == 2
    assert not db.owns("a", "c1") and db.owns("a", "c3")


def test_block_claims_leases_and_bounded_attempts(target: Path | str) -> None:
    db = _db(target)
    _job(db)
    db.claim_job("c1", 10, 0.0)
    assert db.reconcile_blocks("j1", KEYS, KEYS, 0.0) == 0
    got = db.claim_blocks("j1", "c1", 4, lease=10, max_attempts=2, now=1.0)
    assert got == [(k, 1) for k in KEYS[:4]]  # partition order, first attempt
    assert db.block_counts("j1").running == 4
    # a failed attempt is retried, then fails for good
    assert db.block_failed("j1", KEYS[0], "c1", 1, "boom", 2, 2.0) == BlockState.PENDING
    again = db.claim_blocks("j1", "c1", 1, lease=10, max_attempts=2, now=2.0)
    assert again == [(KEYS[0], 2)]
    assert db.block_failed("j1", KEYS[0], "c1", 2, "boom again", 2, 3.0) == BlockState.FAILED
    assert db.block_failed("j1", KEYS[0], "c1", 2, "late", 2, 3.0) is None  # not running any more
    errs = db.block_errors("j1")
    assert [(e["key"], e["attempt"], e["error"]) for e in errs] == [(KEYS[0], 1, "boom"), (KEYS[0], 2, "boom again")]
    # the coordinator dies holding KEYS[1:4]: after the lease they are claimed again,
    # the lost attempt recorded
    lost = db.claim_blocks("j1", "c2", 10, lease=10, max_attempts=2, now=20.0)
    assert [k for k, _ in lost][:3] == KEYS[1:4] and all(a == 2 for _, a in lost[:3])
    assert sum("lease expired" in e["error"] for e in db.block_errors("j1")) == 3
    assert db.blocks_done("j1", "c2", [(KEYS[1], 2, 0.5)], 21.0) == 1
    assert db.blocks_done("j1", "c1", [(KEYS[2], 1, 0.5)], 21.0) == 0  # stale owner: refused
    c = db.block_counts("j1")
    assert (c.done, c.failed, c.total) == (1, 1, 27)


def test_reconcile_follows_the_store(target: Path | str) -> None:
    db = _db(target)
    _job(db)
    db.claim_job("c1", 10, 0.0)
    assert db.reconcile_blocks("j1", KEYS, KEYS[5:], 0.0) == 5  # 5 already in the store
    db.claim_blocks("j1", "c1", 27, 10, 3, 1.0)
    db.blocks_done("j1", "c1", [(k, 1, 0.1) for k in KEYS[5:10]], 2.0)
    assert db.block_counts("j1").done == 10
    # the manifest lost KEYS[7] (crash between database and manifest): back to pending
    pending = [KEYS[7], *KEYS[10:]]
    assert db.reconcile_blocks("j1", KEYS, pending, 3.0) == 9
    assert db.block_counts("j1").pending == 1


def test_cancel_queued_at_once_running_by_flag(target: Path | str) -> None:
    db = _db(target)
    _job(db, "q")
    _job(db, "r")
    assert db.request_cancel("q", 1.0) == "cancelled"
    row = db.claim_job("c1", 10, 1.0)
    assert row["id"] == "r"  # the cancelled job is never claimed
    assert db.request_cancel("r", 2.0) == "partitioning"
    assert db.get_job("r")["cancel_requested"] == 1
    assert db.finish_job("r", "c1", JobState.CANCELLED, "cancelled on request", 3.0)
    assert not db.finish_job("r", "c1", JobState.DONE, None, 4.0)  # terminal stays terminal
    assert db.request_cancel("nope", 1.0) is None


def test_release_job_returns_blocks_without_spending_attempts(target: Path | str) -> None:
    db = _db(target)
    _job(db)
    db.claim_job("c1", 10, 0.0)
    db.reconcile_blocks("j1", KEYS, KEYS, 0.0)
    db.claim_blocks("j1", "c1", 3, 10, 3, 1.0)
    db.release_job("j1", "c1", 2.0)
    assert db.block_counts("j1").pending == 27
    assert db.claim_job("c2", 10, 2.5)["id"] == "j1"  # at once, no lease wait
    assert db.claim_blocks("j1", "c2", 1, 10, 3, 3.0) == [(KEYS[0], 1)]


def _claimer(path: str, owner: str, out: mp.Queue) -> None:  # path: the target, a file or a URL
    db = JobDatabase(path)
    got = []
    while True:
        claimed = db.claim_blocks("j1", owner, 2, lease=1000, max_attempts=3, now=1.0)
        if not claimed:
            break
        got.extend(k for k, _ in claimed)
    out.put(got)


def test_concurrent_claims_from_processes_never_overlap(target: Path | str) -> None:
    path = target
    db = JobDatabase(path)
    _job(db)
    db.claim_job("c0", 1000, 0.0)
    keys = [key_text((i, 0, 0)) for i in range(300)]
    db.reconcile_blocks("j1", keys, keys, 0.0)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_claimer, args=(str(path), f"p{i}", q)) for i in range(3)]
    for p in procs:
        p.start()
    results = [q.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
    flat = [k for r in results for k in r]
    assert sorted(flat) == sorted(keys)  # every block claimed exactly once
    assert len(set(flat)) == len(flat)


def test_a_paused_owner_no_longer_renews_a_job_taken_over(target: Path | str) -> None:
    # Issue 15 item 2: c1 is SIGSTOPped past its lease; c2 takes the job over. When c1
    # wakes up its heartbeat must not keep the job's blocks alive (before: it renewed
    # every RUNNING row it owned, so they never expired and the job hung at n-1 blocks).
    db = _db(target)
    _job(db)
    db.claim_job("c1", 10, 0.0)
    db.reconcile_blocks("j1", KEYS[:4], KEYS[:4], 0.0)
    assert [k for k, _ in db.claim_blocks("j1", "c1", 2, lease=10, max_attempts=3, now=1.0)] == KEYS[:2]
    assert db.claim_job("c2", 10, 12.0)["owner"] == "c2"  # c1's lease ran out at 10
    db.renew("c1", lease=10, now=13.0)  # c1 wakes up
    assert db.expired_blocks("j1", 13.5) == 2  # its rows stay expired: c2 may sweep them
    got = db.claim_blocks("j1", "c2", 4, lease=10, max_attempts=3, now=13.5)
    assert sorted(k for k, _ in got) == sorted(KEYS[:4])
    db.renew("c2", lease=10, now=14.0)
    assert db.expired_blocks("j1", 20.0) == 0  # the owner's renewals hold


def test_renew_of_one_job_and_release_of_a_lost_job_s_blocks(target: Path | str) -> None:
    db = _db(target)
    _job(db, "a")
    _job(db, "b")
    db.claim_job("c1", 10, 0.0)
    db.claim_job("c1", 10, 0.0)
    db.renew("c1", lease=10, now=5.0, job_id="a")  # the job being driven, nothing else
    assert db.get_job("a")["lease_expires"] == 15.0 and db.get_job("b")["lease_expires"] == 10.0
    db.reconcile_blocks("a", KEYS[:3], KEYS[:3], 0.0)
    db.claim_blocks("a", "c1", 3, lease=10, max_attempts=3, now=1.0)
    assert db.release_blocks("a", "c1") == 3
    c = db.block_counts("a")
    assert (c.pending, c.running) == (3, 0) and db.block_errors("a") == []
    assert db.claim_blocks("a", "c2", 3, lease=10, max_attempts=1, now=2.0) != []  # attempts not spent


def test_stuck_names_jobs_and_blocks_past_their_lease(target: Path | str) -> None:
    db = _db(target)
    _job(db)
    db.claim_job("c1", 10, 0.0)
    db.reconcile_blocks("j1", KEYS[:2], KEYS[:2], 0.0)
    db.claim_blocks("j1", "c1", 1, lease=10, max_attempts=3, now=0.0)
    assert db.stuck(now=15.0, grace=10) == []
    lines = db.stuck(now=25.0, grace=10)
    assert len(lines) == 2 and all("j1" in ln for ln in lines)
    assert "no coordinator took it over" in lines[0] and "1 running block(s)" in lines[1]
