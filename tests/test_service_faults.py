"""Service faults in one process (fake pipeline, thread executor, a real uvicorn socket):
a job database that cannot be written (issue 15 item 8), a job stuck past its leases,
a coordinator that died holding the last block (item 2), and the log's hygiene
(repeated errors folded, control characters escaped: items 8 and 9)."""

from __future__ import annotations

import io
import logging
import sqlite3
import time
from pathlib import Path
from typing import Any

from avrcl.service.db import JobDatabase, key_text
from avrcl.service.logs import EscapeControl, FoldRepeats, escape_control, install
from test_service_api import AUTH, Service
from test_service_fakes import (
    commit_blocks,
    holding,
    job_spec,
    partition_job,
    prepare_store,
    voxelize_block,
    wait_for,
)

from avrcl.jobs.jobfile import job_from_dict

FULL = "database or disk is full"
_WRITES = ("INSERT", "UPDATE", "DELETE", "REPLACE", "BEGIN")


class FullDisk:
    """Makes a JobDatabase's writes fail as SQLite's do on a full file system (reads still
    work, as they do there); ``full`` switches it."""

    def __init__(self, db: JobDatabase) -> None:
        self.full = False
        self.refused = 0
        self._open = db.connect
        db.connect = self.connect  # type: ignore[method-assign]

    def connect(self) -> Any:
        return _Conn(self._open(), self)


class _Conn:
    def __init__(self, conn: sqlite3.Connection, disk: FullDisk) -> None:
        self._c, self._disk = conn, disk

    def _check(self, sql: str) -> None:
        if self._disk.full and sql.lstrip().upper().startswith(_WRITES):
            self._disk.refused += 1
            raise sqlite3.OperationalError(FULL)

    def execute(self, sql: str, *args: Any) -> sqlite3.Cursor:
        self._check(sql)
        return self._c.execute(sql, *args)

    def executemany(self, sql: str, *args: Any) -> sqlite3.Cursor:
        self._check(sql)
        return self._c.executemany(sql, *args)


class _Lines(logging.Handler):
    """The formatted lines the service's log would get, with the service's filters."""

    def __init__(self) -> None:
        super().__init__()
        self.out = io.StringIO()
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        install(self)

    def emit(self, record: logging.LogRecord) -> None:
        self.out.write(self.format(record) + "\n")

    def lines(self) -> list[str]:
        return self.out.getvalue().splitlines()


def _capture() -> _Lines:
    h = _Lines()
    logging.getLogger("avrcl").addHandler(h)
    return h


def test_database_disk_full_degrades_health_503s_writes_and_resumes(tmp_path: Path) -> None:
    lines = _capture()
    try:
        with Service(tmp_path) as s, holding((1, 1, 1)) as release:
            disk = FullDisk(s.db)
            jid = s.submit().json()["id"]
            wait_for(lambda: s.db.block_counts(jid).done == 7, 30, "7 of 8 blocks done")
            assert s.http.get("/healthz").status_code == 200
            disk.full = True
            release.set()  # the last block finishes into a database that cannot take it
            wait_for(lambda: disk.refused >= 5, 30, "the scheduler to retry its writes")
            h = s.http.get("/healthz")
            assert h.status_code == 503, h.text
            assert h.json()["status"] == "degraded" and FULL in h.json()["reasons"][0]
            r = s.submit(job_spec("other"))
            assert r.status_code == 503 and FULL in r.json()["detail"] and r.headers["retry-after"]
            assert "nothing was changed" in r.json()["detail"]
            c = s.http.post(f"/jobs/{jid}/cancel", headers=AUTH)
            assert c.status_code == 503 and FULL in c.json()["detail"]
            assert s.http.get(f"/jobs/{jid}").json()["state"] == "voxelizing"  # reads still answer
            disk.full = False  # space is back
            done = s.wait_state(jid)
            assert s.http.get("/healthz").status_code == 200
            assert s.submit(job_spec("other")).status_code == 201
    finally:
        logging.getLogger("avrcl").removeHandler(lines)
    assert done["state"] == "done" and done["blocks_done"] == 8 and done["errors"] == [], done
    assert done["claims"] == 1  # retried in place, not handed back and partitioned again
    # every refused write was retried, but each distinct error was logged once
    db_lines = [ln for ln in lines.lines() if FULL in ln]
    assert disk.refused > len(db_lines) and len(db_lines) == len(set(db_lines))
    assert not any("Traceback" in ln for ln in lines.lines())


def test_health_names_a_job_stuck_past_its_lease(tmp_path: Path) -> None:
    with Service(tmp_path, scheduler=False) as s:
        jid = s.submit().json()["id"]
        s.db.claim_job("gone:1", 5.0, time.time() - 1000)  # claimed long ago by a dead service
        h = s.http.get("/healthz")
        assert h.status_code == 503 and h.json()["status"] == "degraded"
        assert any(jid in r and "no coordinator took it over" in r for r in h.json()["reasons"])


def test_a_service_that_died_holding_the_last_block_is_taken_over(tmp_path: Path) -> None:
    # The dead service's work, as the database and the store hold it: 7 blocks committed,
    # the last RUNNING under its lease, which ran out long ago. Before the fix the new
    # coordinator found nothing pending and waited for ever.
    with Service(tmp_path, start=False) as s:
        jid = s.submit().json()["id"]
        job = job_from_dict(job_spec(), s.data)
        part = partition_job(job)
        prepare_store(job, part)
        keys = [key_text(k) for k in part.blocks]
        past = time.time() - 1000
        s.db.claim_job("dead:1", s.config.lease_seconds, past)
        s.db.reconcile_blocks(jid, keys, keys, past)
        s.db.start_voxelizing(jid, "dead:1", 8, part.n_segments, 0, past)
        assert len(s.db.claim_blocks(jid, "dead:1", 8, s.config.lease_seconds, 3, past)) == 8
        commit_blocks(job, [r for k in part.blocks[:7] for r in voxelize_block(job, k)])
        assert s.db.blocks_done(jid, "dead:1", [(k, 1, 0.1) for k in keys[:7]], past) == 7
        s.scheduler.start()
        j = s.wait_state(jid)
    assert j["state"] == "done" and j["blocks_done"] == 8 and j["claims"] == 2, j
    assert j["blocks_skipped"] == 7


def _record(msg: str, *args: Any, at: float, level: int = logging.ERROR, exc: BaseException | None = None
            ) -> logging.LogRecord:
    r = logging.LogRecord("avrcl.service.scheduler", level, __file__, 1, msg, args,
                          (type(exc), exc, None) if exc else None)
    r.created = at
    return r


def test_repeated_errors_are_logged_once_with_a_count() -> None:
    fold = FoldRepeats(interval=60, forget=600)
    exc = sqlite3.OperationalError(FULL)
    t0 = 1_000_000.0
    # the 1,078 errors in 12 minutes
    kept = [(i, r) for i in range(1078)
            if fold.filter(r := _record("loop: %s", "x", at=t0 + i * 0.668, exc=exc))]
    assert kept[0][1].getMessage() == "loop: x" and kept[0][1].exc_info is not None  # the first in full
    again = kept[1:]
    assert len(again) == 11  # then once a minute (the first's minute, 11 more), without traceback
    assert all(r.exc_info is None for _, r in again)
    assert [r.getMessage() for _, r in again] == [
        f"same error again (x{i} in {f'{i * 0.668:.0f} s' if i * 0.668 < 120 else f'{i * 0.668 / 60:.0f} min'}): "
        f"loop: x" for i, _ in again]
    assert again[-1][1].getMessage() == "same error again (x990 in 11 min): loop: x"
    # another message is not a repeat; WARNING-and-above only; silence forgets
    assert fold.filter(_record("other", at=t0 + 800))
    assert fold.filter(_record("info", at=t0, level=logging.INFO))
    assert fold.filter(_record("loop: %s", "x", at=t0 + 800 + 601, exc=exc))
    assert fold.filter(_record("loop: %s", "x", at=t0 + 800 + 601, exc=ValueError("other")))


def test_control_characters_cannot_forge_log_lines(tmp_path: Path) -> None:
    # Issue 15 item 9: a newline in a job name wrote a second, forged log line.
    assert escape_control("a\nb\r\tc\x1b[31m\x85\u2028é") == "a\\nb\\r\\tc\\x1b[31m\\x85\\u2028é"
    r = _record("job %s submitted", "x\nERROR forged", at=0.0)
    assert EscapeControl().filter(r) and r.getMessage() == "job x\\nERROR forged submitted"
    lines = _capture()
    logging.getLogger("avrcl").setLevel(logging.INFO)
    try:
        with Service(tmp_path, scheduler=False) as s:
            forged = "tiny\n2026-12-20 12:00:00 ERROR avrcl.service: forged"
            r = s.submit(job_spec(forged, output="tiny.avr"))
            assert r.status_code == 201, r.text
    finally:
        logging.getLogger("avrcl").removeHandler(lines)
        logging.getLogger("avrcl").setLevel(logging.NOTSET)
    submitted = [ln for ln in lines.lines() if "submitted" in ln]
    assert len(submitted) == 1 and "tiny\\n2026-12-20" in submitted[0], lines.lines()
    assert not any(ln.startswith("2026-12-20") for ln in lines.lines())


def test_serve_installs_the_log_filters() -> None:
    from avrcl.service.logs import configure

    root = logging.getLogger()
    added = None
    if not root.handlers:
        added = logging.StreamHandler(io.StringIO())
        root.addHandler(added)
    try:
        configure("warning")
        assert all(any(isinstance(f, EscapeControl) for f in h.filters) for h in root.handlers)
        assert all(any(isinstance(f, FoldRepeats) for f in h.filters) for h in root.handlers)
    finally:
        for h in root.handlers:
            for f in [f for f in h.filters if isinstance(f, EscapeControl | FoldRepeats)]:
                h.removeFilter(f)
        if added is not None:
            root.removeHandler(added)
        logging.getLogger("avrcl").setLevel(logging.NOTSET)


def test_stopping_while_the_database_cannot_be_written_does_not_spin(tmp_path: Path) -> None:
    # the hand-back itself cannot be written: the driver gives up at once (the lease runs
    # out instead) rather than retrying the write in a tight loop until stop() times out
    with Service(tmp_path) as s, holding((1, 1, 1)):
        disk = FullDisk(s.db)
        jid = s.submit().json()["id"]
        wait_for(lambda: s.db.block_counts(jid).done == 7, 30, "7 of 8 blocks done")
        disk.full = True
        s.scheduler.stop(timeout=30)
        assert not s.scheduler.running
        refused = disk.refused
        disk.full = False
    assert refused < 50  # a handful of attempts, not a spin
    assert s.db.get_job(jid)["state"] == "voxelizing"  # still owned: taken over after its lease
