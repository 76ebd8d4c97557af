"""A real PostgreSQL server for the tests: Debian's ``postgresql`` (``tools/system-deps.sh``
installs it), started with ``initdb`` and ``pg_ctl`` in a fresh folder and removed after.

PostgreSQL refuses to run as root: as root the server runs as the ``postgres`` user the
package made (else ``nobody``), in a folder under the system's temporary directory
that only that user (and root) can enter. It listens on 127.0.0.1 and a free port
(and a Unix socket in its folder), trusts local connections (a throw-away server) and
skips fsync (its data need not survive a power cut). :meth:`PostgresServer.new_database`
gives each test its own (a schema of its own, named by the URL's ``search_path``).

Skipped (with the reason) only where PostgreSQL or psycopg is not installed; a server
that is there but does not start is an error, with its log.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path

USER = "avrcl"  # the superuser initdb makes


def server_bin_dir() -> Path | None:
    """The folder with ``initdb`` and ``pg_ctl``: on PATH, else Debian's newest
    ``/usr/lib/postgresql/N/bin``; None when PostgreSQL's server is not installed."""
    found = shutil.which("pg_ctl")
    if found and shutil.which("initdb"):
        return Path(found).parent
    versions = sorted((p for p in Path("/usr/lib/postgresql").glob("*/bin") if (p / "pg_ctl").exists()),
                      key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0)
    return versions[-1] if versions else None


def unavailable() -> str | None:
    """Why no PostgreSQL can be started here (a reason to skip), or None."""
    try:
        import psycopg  # noqa: F401
    except ImportError as exc:
        return f"psycopg is not installed ({exc}); pip install -e '.[service]'"
    if server_bin_dir() is None:
        return ("PostgreSQL's server (initdb, pg_ctl) is not installed; tools/system-deps.sh installs "
                "Debian's postgresql")
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PostgresServer:
    """One PostgreSQL server in a temporary folder; :meth:`start`, then :meth:`stop`.

    ``host``: the address it listens on (and the URLs name), e.g. a network namespace's
    10.x address; ``clients``: networks (CIDR) besides this host whose connections it
    trusts, such as ``("10.0.0.0/8",)`` for services in other namespaces."""

    def __init__(self, host: str = "127.0.0.1", clients: tuple[str, ...] = ()) -> None:
        self.bin = server_bin_dir()
        assert self.bin is not None, unavailable()
        self.user: pwd.struct_passwd | None = None
        if os.geteuid() == 0:
            for name in ("postgres", "nobody"):
                with contextlib.suppress(KeyError):
                    self.user = pwd.getpwnam(name)
                    break
        # in memory where there is a tmpfs with room (a container's may have 64 MB): the
        # cluster's 1,600 files, 55 MB, take seconds to write and remove on a busy disk
        shm = Path("/dev/shm")
        roomy = shm.is_dir() and os.access(shm, os.W_OK | os.X_OK) and shutil.disk_usage(shm).free > 1 << 29
        where = shm if roomy else None
        self.root = Path(tempfile.mkdtemp(prefix="avrcl-pg-", dir=where))
        if self.user is not None:
            os.chown(self.root, self.user.pw_uid, self.user.pw_gid)
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.port = free_port()
        self.host = host
        self.clients = clients

    def _run(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        kw = {}
        if self.user is not None:
            kw = {"user": self.user.pw_uid, "group": self.user.pw_gid, "extra_groups": []}
        env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "LC_ALL": "C", "TZ": "UTC"}
        return subprocess.run([str(self.bin / args[0]), *args[1:]], capture_output=True, text=True,
                              timeout=timeout, cwd=self.root, env=env, **kw)

    def start(self) -> PostgresServer:
        r = self._run("initdb", "-D", str(self.data), "-U", USER, "--auth=trust", "-E", "UTF8", "--no-sync",
                      "--no-instructions")
        if r.returncode != 0:
            raise RuntimeError(f"initdb failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
        if self.clients:
            with (self.data / "pg_hba.conf").open("a") as f:
                f.writelines(f"host all all {net} trust\n" for net in self.clients)
        opts = (f"-p {self.port} -k {self.root} -c listen_addresses={self.host} -c fsync=off "
                f"-c synchronous_commit=off -c full_page_writes=off -c max_connections=200")
        r = self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60", "-o", opts, "start")
        if r.returncode != 0:
            log = self.log.read_text()[-3000:] if self.log.exists() else ""
            raise RuntimeError(f"pg_ctl start failed ({r.returncode}):\n{r.stdout}\n{r.stderr}\n{log}")
        return self

    def restart(self) -> None:
        """Stop the server (cutting every connection) and start it again on the same port."""
        r = self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-m", "fast", "-w", "restart")
        if r.returncode != 0:
            raise RuntimeError(f"pg_ctl restart failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")

    def url(self, dbname: str = "postgres") -> str:
        return f"postgresql://{USER}@{self.host}:{self.port}/{dbname}"

    def new_database(self) -> str:
        """A new, empty job database: its own schema (a database each would copy 7 MB), as the
        URL's ``search_path``."""
        import psycopg

        name = f"t_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(self.url(), autocommit=True) as c:
            c.execute(f'CREATE SCHEMA "{name}"')
        return self.url() + f"?options=-csearch_path%3D{name}"

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop", timeout=30)
        shutil.rmtree(self.root, ignore_errors=True)
