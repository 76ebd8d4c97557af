"""The job database: an embedded SQLite database (WAL) that survives restarts, or a
PostgreSQL database that services on several hosts share.

Nothing here assumes one process. Every state change is one atomic statement of the
form ``UPDATE ... WHERE state IN (allowed sources) [AND owner = me]`` (sources from
:mod:`avrcl.service.state`), or a transaction where a change spans statements
(SQLite's ``BEGIN IMMEDIATE``; on PostgreSQL one advisory lock), so several
coordinators can share one database: threads or processes on one host with SQLite
(it needs a local file system), services on several hosts with PostgreSQL. Claims
carry a lease: a job or block claimed by a coordinator that stops renewing it
(crashed) is claimed again once the lease has expired.

The queries are written once, in the SQL both speak (``?`` placeholders, ``INSERT ...
ON CONFLICT``, ``UPDATE ... RETURNING``); the backend (:mod:`avrcl.service.db_sqlite`,
:mod:`avrcl.service.db_postgres`) gives the connections, the transaction's opening and
the row locking of claims. Which one is the ``database`` the service is configured with:
a path (or ``sqlite:///PATH``) or a ``postgresql://`` URL.

Times are seconds since the epoch, passed in by the caller so the queue logic can be
tested with a fake clock; the service takes them from :meth:`JobDatabase.now` (this
host's clock for SQLite, the server's for PostgreSQL, so that the clocks of several
hosts need not agree).
"""

from __future__ import annotations

import contextlib
import functools
import json
import sqlite3
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from .db_postgres import PostgresBackend, is_postgres_url
from .db_sqlite import SqliteBackend
from .state import (
    ACTIVE_JOB_STATES,
    TERMINAL_JOB_STATES,
    BlockCounts,
    BlockState,
    JobState,
    block_after_failure,
    block_sources,
    job_sources,
)

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,      -- submission order
    id TEXT NOT NULL UNIQUE,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,                          -- JSON: the job table as submitted
    base_dir TEXT NOT NULL,                      -- relative job paths resolve here
    output TEXT NOT NULL,                        -- the store path (real path)
    state TEXT NOT NULL,
    reason TEXT,                                 -- why it failed / was cancelled
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    owner TEXT,                                  -- coordinator holding the lease
    lease_expires REAL,
    claims INTEGER NOT NULL DEFAULT 0,           -- times a coordinator took it
    submitted_at REAL NOT NULL,
    started_at REAL,
    run_started_at REAL,                         -- this claim's voxelizing start
    run_blocks_done INTEGER NOT NULL DEFAULT 0,  -- blocks finished since run_started_at
    finished_at REAL,
    n_blocks INTEGER,
    n_segments INTEGER,
    blocks_skipped INTEGER NOT NULL DEFAULT 0,   -- found done in the store when (re)started
    updated_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state, seq);
CREATE TABLE IF NOT EXISTS blocks (
    job_id TEXT NOT NULL,
    key TEXT NOT NULL,                           -- JSON of the pipeline's block key
    seq INTEGER NOT NULL,                        -- partition order
    state TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    lease_expires REAL,
    started_at REAL,
    finished_at REAL,
    seconds REAL,                                -- worker time of the successful attempt
    error TEXT,                                  -- last error
    PRIMARY KEY (job_id, key)
);
CREATE INDEX IF NOT EXISTS blocks_state ON blocks(job_id, state, seq);
CREATE TABLE IF NOT EXISTS block_errors (
    job_id TEXT NOT NULL,
    key TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    error TEXT NOT NULL,
    at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS block_errors_job ON block_errors(job_id, key);
CREATE TABLE IF NOT EXISTS job_claims (             -- who took a job, each time (claim_history)
    job_id TEXT NOT NULL,
    claim INTEGER NOT NULL,                      -- jobs.claims after this claim: 1, 2, ...
    owner TEXT NOT NULL,
    at REAL NOT NULL,
    PRIMARY KEY (job_id, claim)
);
"""
# job_claims came after schema 1 without changing it: CREATE ... IF NOT EXISTS adds it to
# an older database, whose earlier claims it does not list.

#: ``attempts - 1``, not below 0 (SQLite's two-argument MAX is not PostgreSQL's GREATEST).
_ATTEMPT_BACK = "CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END"

_ACTIVE = tuple(s.value for s in ACTIVE_JOB_STATES)
_TERMINAL = tuple(s.value for s in TERMINAL_JOB_STATES)


def key_text(key: Any) -> str:
    """The database text of a block key (tuples of ints become ``[bx,by,bz]``)."""
    return json.dumps(list(key) if isinstance(key, tuple | list) else key, separators=(",", ":"))


def _in(values: Sequence[str]) -> str:
    return "(" + ",".join("?" * len(values)) + ")"


_F = TypeVar("_F", bound=Callable[..., Any])


def _writes(fn: _F) -> _F:
    """Marks a method that writes: its outcome is the database's ``write_error`` (what
    /healthz reports), the last write's error or None. The error is re-raised."""

    @functools.wraps(fn)
    def wrapper(self: JobDatabase, *args: Any, **kw: Any) -> Any:
        try:
            out = fn(self, *args, **kw)
        except sqlite3.OperationalError as exc:
            since = self.write_error[1] if self.write_error else self.now()
            self.write_error = (str(exc), since)
            self.write_failures += 1
            raise
        self.write_error = None
        return out

    return wrapper  # type: ignore[return-value]


def open_backend(target: str | Path) -> Any:
    """The backend for ``target``: a ``postgresql://`` URL, else an SQLite file's path."""
    if is_postgres_url(target):
        return PostgresBackend(str(target))  # psycopg is imported here, when used
    return SqliteBackend(target)


class JobDatabase:
    """The job database at ``target`` (an SQLite file's path or a ``postgresql://`` URL); one
    connection per thread, safe across processes (and, on PostgreSQL, across hosts)."""

    def __init__(self, target: str | Path) -> None:
        self.backend = open_backend(target)
        self.path: Path | str = self.backend.path  # the file, or the URL without its password
        self.write_error: tuple[str, float] | None = None  # (message, failing since); see _writes
        self.write_failures = 0  # failed writes since the database was opened
        c = self.connect()
        self.backend.create_schema(c, _SCHEMA)
        row = c.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is None:
            c.execute("INSERT INTO meta VALUES ('schema_version', ?) ON CONFLICT DO NOTHING", (str(SCHEMA_VERSION),))
        elif int(row[0]) != SCHEMA_VERSION:
            from avrcl.core.errors import AvrclError

            raise AvrclError(f"{self.path}: job database schema {row[0]}, this avrcl reads {SCHEMA_VERSION}")

    def connect(self) -> Any:
        """This thread's connection to the database (made at its first use): an
        ``sqlite3.Connection``, or its PostgreSQL counterpart
        (:class:`avrcl.service.db_postgres.PgConnection`)."""
        return self.backend.connect()

    def close(self) -> None:
        self.backend.close()

    def now(self) -> float:
        """The time to pass as ``now``: the clock leases are measured in (seconds since the
        epoch; the database server's for PostgreSQL)."""
        return self.backend.now()

    class _Tx:
        def __init__(self, c: Any, begin: Sequence[str]) -> None:
            self.c, self.begin = c, begin

        def __enter__(self) -> Any:
            self.c.execute(self.begin[0])
            try:
                for st in self.begin[1:]:
                    self.c.execute(st)
            except BaseException:
                with contextlib.suppress(Exception):
                    self.c.execute("ROLLBACK")
                raise
            return self.c

        def __exit__(self, exc_type, exc, tb) -> None:
            if exc_type is None:
                self.c.execute("COMMIT")
                return
            with contextlib.suppress(Exception):  # the error that ended it is the one to raise
                self.c.execute("ROLLBACK")

    def _tx(self) -> JobDatabase._Tx:
        return JobDatabase._Tx(self.connect(), self.backend.begin)

    # ---- jobs: submission and queries ---------------------------------------------
    @_writes
    def submit(self, job_id: str, name: str, spec: dict[str, Any], base_dir: str, output: str,
               now: float) -> dict[str, Any]:
        self.connect().execute(
            "INSERT INTO jobs (id, name, spec, base_dir, output, state, submitted_at, updated_at) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (job_id, name, json.dumps(spec, sort_keys=True), base_dir, output, JobState.QUEUED.value, now, now),
        )
        return self.get_job(job_id)  # type: ignore[return-value]

    def get_job(self, job_id: str) -> dict[str, Any] | None:
        row = self.connect().execute("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone()
        return dict(row) if row else None

    def list_jobs(self, state: str | None = None, limit: int = 1000) -> list[dict[str, Any]]:
        if state:
            rows = self.connect().execute("SELECT * FROM jobs WHERE state=? ORDER BY seq DESC LIMIT ?",
                                        (state, limit))
        else:
            rows = self.connect().execute("SELECT * FROM jobs ORDER BY seq DESC LIMIT ?", (limit,))
        return [dict(r) for r in rows]

    def unfinished_with_output(self, output: str) -> str | None:
        """Id of a queued or active job writing ``output``, if any."""
        row = self.connect().execute(
            f"SELECT id FROM jobs WHERE output=? AND state NOT IN {_in(_TERMINAL)} LIMIT 1",
            (output, *_TERMINAL)).fetchone()
        return row[0] if row else None

    def count_unfinished(self) -> int:
        return self.connect().execute(f"SELECT COUNT(*) FROM jobs WHERE state NOT IN {_in(_TERMINAL)}",
                                    _TERMINAL).fetchone()[0]

    # ---- jobs: the coordinator's side ----------------------------------------------
    @_writes
    def claim_job(self, owner: str, lease: float, now: float) -> dict[str, Any] | None:
        """Atomically take the oldest queued job, or an active one whose lease expired; the
        claim is recorded in :meth:`claim_history`."""
        src = job_sources(JobState.PARTITIONING)
        active = [s for s in src if s in _ACTIVE]
        cond = f"(state=? OR (state IN {_in(active)} AND lease_expires < ?))"
        args = (JobState.QUEUED.value, *active, now)
        with self._tx() as c:
            rows = c.execute(
                f"UPDATE jobs SET state=?, owner=?, lease_expires=?, claims=claims+1, "
                f"started_at=COALESCE(started_at, ?), run_started_at=NULL, run_blocks_done=0, updated_at=? "
                f"WHERE id=(SELECT id FROM jobs WHERE {cond} ORDER BY seq LIMIT 1{self.backend.skip_locked}) "
                f"AND {cond} RETURNING *",
                (JobState.PARTITIONING.value, owner, now + lease, now, now, *args, *args),
            ).fetchall()
            if not rows:
                return None
            row = dict(rows[0])
            c.execute("INSERT INTO job_claims (job_id, claim, owner, at) VALUES (?, ?, ?, ?)",
                      (row["id"], row["claims"], owner, now))
        return row

    def claim_history(self, job_id: str) -> list[dict[str, Any]]:
        """Who claimed the job, in order: ``{"claim": 1, "owner": ..., "at": ...}`` each time."""
        rows = self.connect().execute("SELECT claim, owner, at FROM job_claims WHERE job_id=? ORDER BY claim",
                                      (job_id,)).fetchall()
        return [dict(r) for r in rows]

    @_writes
    def renew(self, owner: str, lease: float, now: float, job_id: str | None = None) -> None:
        """Heartbeat: extend the leases of the active jobs ``owner`` holds (only ``job_id``,
        when given) and of their blocks. Only of those: a coordinator that was paused past
        its lease and whose job another one took over must not keep that job's blocks
        alive (they would never expire, and the job would wait for them for ever)."""
        only, arg = ("AND id=?", (job_id,)) if job_id is not None else ("", ())
        with self._tx() as c:
            c.execute(f"UPDATE jobs SET lease_expires=? WHERE owner=? AND state IN {_in(_ACTIVE)} {only}",
                      (now + lease, owner, *_ACTIVE, *arg))
            c.execute(f"UPDATE blocks SET lease_expires=? WHERE owner=? AND state=? AND job_id IN "
                      f"(SELECT id FROM jobs WHERE owner=? AND state IN {_in(_ACTIVE)} {only})",
                      (now + lease, owner, BlockState.RUNNING.value, owner, *_ACTIVE, *arg))

    @_writes
    def release_blocks(self, job_id: str, owner: str) -> int:
        """A coordinator that lost its job's lease gives back the blocks it still holds
        (they go to pending without spending an attempt, as on a graceful stop), so the
        new owner need not wait for their leases. Returns how many."""
        with self._tx() as c:  # several rows: in a transaction (no deadlock with one on PostgreSQL)
            cur = c.execute(
                f"UPDATE blocks SET state=?, owner=NULL, lease_expires=NULL, attempts={_ATTEMPT_BACK} "
                "WHERE job_id=? AND owner=? AND state=?",
                (BlockState.PENDING.value, job_id, owner, BlockState.RUNNING.value))
            return cur.rowcount

    def owns(self, job_id: str, owner: str) -> bool:
        row = self.connect().execute(
            f"SELECT 1 FROM jobs WHERE id=? AND owner=? AND state IN {_in(_ACTIVE)}",
            (job_id, owner, *_ACTIVE)).fetchone()
        return row is not None

    @_writes
    def start_voxelizing(self, job_id: str, owner: str, n_blocks: int, n_segments: int,
                         skipped: int, now: float) -> bool:
        src = job_sources(JobState.VOXELIZING)
        cur = self.connect().execute(
            f"UPDATE jobs SET state=?, n_blocks=?, n_segments=?, blocks_skipped=?, run_started_at=?, "
            f"run_blocks_done=0, updated_at=? WHERE id=? AND owner=? AND state IN {_in(src)}",
            (JobState.VOXELIZING.value, n_blocks, n_segments, skipped, now, now, job_id, owner, *src))
        return cur.rowcount == 1

    @_writes
    def restart_run(self, job_id: str, owner: str, now: float) -> bool:
        """This run's rate counts from ``now``: the kernels' warm-up before the first
        blocks is no block work (no block ran meanwhile, so none is lost from the count)."""
        cur = self.connect().execute(
            "UPDATE jobs SET run_started_at=?, run_blocks_done=0, updated_at=? WHERE id=? AND owner=? AND state=?",
            (now, now, job_id, owner, JobState.VOXELIZING.value))
        return cur.rowcount == 1

    @_writes
    def finish_job(self, job_id: str, owner: str | None, state: JobState, reason: str | None,
                   now: float) -> bool:
        """End a job (DONE/FAILED/CANCELLED); its running blocks go back to pending."""
        src = job_sources(state)
        with self._tx() as c:
            own = "" if owner is None else " AND owner=?"
            cur = c.execute(
                f"UPDATE jobs SET state=?, reason=?, finished_at=?, owner=NULL, lease_expires=NULL, "
                f"updated_at=? WHERE id=? AND state IN {_in(src)}{own}",
                (state.value, reason, now, now, job_id, *src, *(() if owner is None else (owner,))))
            if cur.rowcount != 1:
                return False
            c.execute(f"UPDATE blocks SET state=?, owner=NULL, lease_expires=NULL, attempts={_ATTEMPT_BACK} "
                      "WHERE job_id=? AND state=?", (BlockState.PENDING.value, job_id, BlockState.RUNNING.value))
        return True

    @_writes
    def release_job(self, job_id: str, owner: str, now: float) -> None:
        """A graceful stop: hand the job back to the queue at once (no lease wait); running
        blocks return to pending without spending an attempt."""
        with self._tx() as c:
            c.execute(f"UPDATE jobs SET lease_expires=?, updated_at=? WHERE id=? AND owner=? "
                      f"AND state IN {_in(_ACTIVE)}", (now, now, job_id, owner, *_ACTIVE))
            c.execute(f"UPDATE blocks SET state=?, owner=NULL, lease_expires=NULL, attempts={_ATTEMPT_BACK} "
                      "WHERE job_id=? AND owner=? AND state=?",
                      (BlockState.PENDING.value, job_id, owner, BlockState.RUNNING.value))

    @_writes
    def request_cancel(self, job_id: str, now: float) -> str | None:
        """Cancel: a queued job ends at once, an active one is flagged for its driver.

        Returns the job's state afterwards, or None when there is no such job.
        """
        with self._tx() as c:
            row = c.execute("SELECT state FROM jobs WHERE id=?", (job_id,)).fetchone()
            if row is None:
                return None
            if row[0] == JobState.QUEUED:
                c.execute("UPDATE jobs SET state=?, reason=?, finished_at=?, updated_at=? WHERE id=? AND state=?",
                          (JobState.CANCELLED.value, "cancelled on request", now, now, job_id,
                           JobState.QUEUED.value))
                return JobState.CANCELLED.value
            if row[0] in _ACTIVE:
                c.execute("UPDATE jobs SET cancel_requested=1, updated_at=? WHERE id=?", (now, job_id))
            return row[0]

    # ---- blocks -----------------------------------------------------------------------
    @_writes
    def reconcile_blocks(self, job_id: str, keys: Sequence[str], pending: Iterable[str], now: float) -> int:
        """Make the block rows agree with the store: insert missing rows, mark DONE the blocks the
        store holds, send DONE rows the store lacks back to PENDING. Returns how many are done."""
        pending = set(pending)
        with self._tx() as c:
            c.executemany(
                "INSERT INTO blocks (job_id, key, seq, state) VALUES (?, ?, ?, ?) ON CONFLICT DO NOTHING",
                [(job_id, k, i, BlockState.PENDING.value) for i, k in enumerate(keys)])
            have_done = [k for k in keys if k not in pending]
            c.executemany(
                f"UPDATE blocks SET state=?, owner=NULL, lease_expires=NULL, finished_at=COALESCE(finished_at, ?) "
                f"WHERE job_id=? AND key=? AND state IN {_in(block_sources(BlockState.DONE))}",
                [(BlockState.DONE.value, now, *[job_id, k], *block_sources(BlockState.DONE)) for k in have_done])
            c.executemany(
                "UPDATE blocks SET state=?, finished_at=NULL WHERE job_id=? AND key=? AND state=?",
                [(BlockState.PENDING.value, job_id, k, BlockState.DONE.value) for k in pending])
            n = c.execute("SELECT COUNT(*) FROM blocks WHERE job_id=? AND state=?",
                          (job_id, BlockState.DONE.value)).fetchone()[0]
        return int(n)

    @_writes
    def claim_blocks(self, job_id: str, owner: str, n: int, lease: float, max_attempts: int,
                     now: float) -> list[tuple[str, int]]:
        """Atomically claim up to ``n`` pending blocks (or running ones whose lease expired:
        their attempt is lost and recorded). Returns (key, attempt number) pairs."""
        if n <= 0:
            return []
        run, pend, fail = BlockState.RUNNING.value, BlockState.PENDING.value, BlockState.FAILED.value
        expired = "state=? AND lease_expires < ?"
        with self._tx() as c:
            lost = c.execute(f"SELECT key, attempts FROM blocks WHERE job_id=? AND {expired}",
                             (job_id, run, now)).fetchall()
            c.executemany("INSERT INTO block_errors VALUES (?, ?, ?, ?, ?)",
                          [(job_id, k, a, "lease expired: the coordinator or worker was lost", now)
                           for k, a in lost])
            c.execute(f"UPDATE blocks SET state=?, owner=NULL, error=? WHERE job_id=? AND {expired} "
                      f"AND attempts >= ?", (fail, "lease expired on every attempt", job_id, run, now, max_attempts))
            cond = f"attempts < ? AND (state=? OR ({expired}))"
            args = (max_attempts, pend, run, now)
            # The rows are picked once (a MATERIALIZED CTE): a sub-select in the WHERE may be run
            # again for every row on PostgreSQL, and with SKIP LOCKED each run finds others.
            rows = c.execute(
                f"WITH picked AS MATERIALIZED (SELECT key FROM blocks WHERE job_id=? AND {cond} "
                f"ORDER BY seq LIMIT ?{self.backend.skip_locked}) "
                f"UPDATE blocks SET state=?, attempts=attempts+1, owner=?, lease_expires=?, started_at=? "
                f"WHERE job_id=? AND key IN (SELECT key FROM picked) AND {cond} RETURNING key, attempts, seq",
                (job_id, *args, n, run, owner, now + lease, now, job_id, *args)).fetchall()
        return [(r[0], int(r[1])) for r in sorted(rows, key=lambda r: r[2])]

    @_writes
    def block_failed(self, job_id: str, key: str, owner: str, attempt: int, error: str,
                     max_attempts: int, now: float) -> BlockState | None:
        """Record a failed attempt; the block is retried or fails for good. None when the
        block was not ours to fail (claimed by someone else meanwhile)."""
        new = block_after_failure(attempt, max_attempts)
        with self._tx() as c:
            cur = c.execute(
                "UPDATE blocks SET state=?, owner=NULL, lease_expires=NULL, error=? "
                "WHERE job_id=? AND key=? AND owner=? AND attempts=? AND state=?",
                (new.value, error, job_id, key, owner, attempt, BlockState.RUNNING.value))
            if cur.rowcount != 1:
                return None
            c.execute("INSERT INTO block_errors VALUES (?, ?, ?, ?, ?)", (job_id, key, attempt, error, now))
        return new

    @_writes
    def blocks_done(self, job_id: str, owner: str, done: Sequence[tuple[str, int, float]], now: float) -> int:
        """Mark blocks DONE after their records reached the manifest: (key, attempt, seconds)."""
        src = block_sources(BlockState.DONE)
        with self._tx() as c:
            n = 0
            for key, attempt, secs in done:
                cur = c.execute(
                    f"UPDATE blocks SET state=?, owner=NULL, lease_expires=NULL, finished_at=?, seconds=? "
                    f"WHERE job_id=? AND key=? AND owner=? AND attempts=? AND state IN {_in(src)}",
                    (BlockState.DONE.value, now, secs, job_id, key, owner, attempt, *src))
                n += cur.rowcount
            c.execute("UPDATE jobs SET run_blocks_done=run_blocks_done+?, updated_at=? WHERE id=?",
                      (n, now, job_id))
        return n

    def block_counts(self, job_id: str) -> BlockCounts:
        rows = self.connect().execute("SELECT state, COUNT(*) FROM blocks WHERE job_id=? GROUP BY state",
                                    (job_id,)).fetchall()
        return BlockCounts(**{r[0]: int(r[1]) for r in rows})

    def expired_blocks(self, job_id: str, now: float) -> int:
        """RUNNING blocks of the job whose lease ran out (their holder is gone)."""
        return int(self.connect().execute(
            "SELECT COUNT(*) FROM blocks WHERE job_id=? AND state=? AND lease_expires < ?",
            (job_id, BlockState.RUNNING.value, now)).fetchone()[0])

    def stuck(self, now: float, grace: float) -> list[str]:
        """What has waited more than ``grace`` seconds past its lease with nobody taking it
        over: active jobs, and running blocks of active jobs. One line each, for /healthz."""
        c = self.connect()
        out = [f"job {r[0]}: {r[1]}, its lease ran out {now - r[2]:.0f} s ago and no coordinator took it over"
               for r in c.execute(f"SELECT id, state, lease_expires FROM jobs WHERE state IN {_in(_ACTIVE)} "
                                  f"AND lease_expires < ? ORDER BY seq LIMIT 10", (*_ACTIVE, now - grace))]
        out += [f"job {r[0]}: {r[1]} running block(s) past their lease for over {grace:.0f} s"
                for r in c.execute(
                    f"SELECT b.job_id, COUNT(*) FROM blocks b JOIN jobs j ON j.id=b.job_id "
                    f"WHERE j.state IN {_in(_ACTIVE)} AND b.state=? AND b.lease_expires < ? "
                    f"GROUP BY b.job_id LIMIT 10", (*_ACTIVE, BlockState.RUNNING.value, now - grace))]
        return out

    @_writes
    def probe_write(self, now: float) -> None:
        """One small write (the health check's): raises ``sqlite3.OperationalError`` when the
        database cannot be written (disk full, read-only, locked past the busy timeout; on
        PostgreSQL also unreachable)."""
        self.connect().execute("INSERT INTO meta VALUES ('health_probe', ?) "
                               "ON CONFLICT (key) DO UPDATE SET value=excluded.value", (repr(now),))

    def block_errors(self, job_id: str, limit: int = 200) -> list[dict[str, Any]]:
        rows = self.connect().execute(
            "SELECT key, attempt, error, at FROM block_errors WHERE job_id=? ORDER BY at, key, attempt LIMIT ?",
            (job_id, limit)).fetchall()
        return [dict(r) for r in rows]

    def failed_blocks(self, job_id: str) -> list[dict[str, Any]]:
        rows = self.connect().execute(
            "SELECT key, attempts, error FROM blocks WHERE job_id=? AND state=? ORDER BY seq",
            (job_id, BlockState.FAILED.value)).fetchall()
        return [dict(r) for r in rows]

    # ---- metrics ------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        c = self.connect()
        jobs = {r[0]: int(r[1]) for r in c.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state")}
        blocks = {r[0]: int(r[1]) for r in c.execute("SELECT state, COUNT(*) FROM blocks GROUP BY state")}
        secs = c.execute("SELECT COUNT(seconds), COALESCE(SUM(seconds), 0) FROM blocks WHERE seconds IS NOT NULL"
                         ).fetchone()
        errors = c.execute("SELECT COUNT(*) FROM block_errors").fetchone()[0]
        return {"jobs": jobs, "blocks": blocks, "block_seconds_count": int(secs[0]),
                "block_seconds_sum": float(secs[1]), "block_errors": int(errors)}
