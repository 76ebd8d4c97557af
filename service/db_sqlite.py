"""The job database's SQLite backend: one WAL file on a local file system (the default).

A backend gives :class:`avrcl.service.db.JobDatabase` its connections and the few
things the two SQL dialects do differently (see :mod:`avrcl.service.db_postgres`);
the queries themselves are the database's, written once for both.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path


class SqliteBackend:
    """One connection per thread (``isolation_level=None``: autocommit; changes that span
    statements run between ``BEGIN IMMEDIATE`` and ``COMMIT``, taking the write lock up
    front so that two writers never deadlock on upgrading theirs)."""

    name = "sqlite"
    #: Statements that open a transaction of several changes.
    begin: tuple[str, ...] = ("BEGIN IMMEDIATE",)
    #: Appended to the sub-selects that pick rows to claim: nothing (the claim is one
    #: statement, and SQLite has one writer at a time).
    skip_locked = ""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.where = str(self.path)  # for messages
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()

    def connect(self) -> sqlite3.Connection:
        """This thread's connection (made at its first use)."""
        c = getattr(self._local, "conn", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
            c.row_factory = sqlite3.Row
            c.execute("PRAGMA journal_mode=WAL")
            c.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable across process crashes
            c.execute("PRAGMA busy_timeout=30000")
            self._local.conn = c
        return c

    def close(self) -> None:
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()
            self._local.conn = None

    def create_schema(self, conn: sqlite3.Connection, schema: str) -> None:
        conn.executescript(schema)

    def now(self) -> float:
        """The time leases are measured in: this host's clock (SQLite is on this host)."""
        return time.time()
