"""The job database on PostgreSQL (issue 20): services on several hosts share one database.

A real PostgreSQL server is started for the session (conftest's ``postgres``,
tests/pg_server.py). Two real service processes (``python -m avrcl.service serve``, the
fake pipeline behind them) on one database claim each job exactly once; one SIGKILLed
mid-job is taken over by the other once its lease has run out, and the store is
byte-identical to an undisturbed run. Leases are on the database's clock, so a host
whose clock is an hour off takes no lease early. A URL that is wrong or a server that
does not answer stops ``avrcl serve`` with one line naming the URL, password redacted.
(The job database's own contract runs on both backends in test_service_db.py.)
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import tomli_w
from avrcl.service.config import ConfigError, ServiceConfig, config_from_dict
from avrcl.service.db import JobDatabase
from avrcl.service.db_postgres import redact
from avrcl.service.server import StartupError, build_service
from gated_pipeline import gate
from pg_server import free_port
from test_service_e2e import TERMINAL, ServiceProcess
from test_service_fakes import fake_reference, job_spec, python_env, tree_bytes, wait_for, write_segments

LEASE = 2.0  # seconds: short, so that the takeover comes soon


def test_the_database_value_selects_the_backend(tmp_path: Path) -> None:
    state = {"state_dir": str(tmp_path / "state")}
    assert ServiceConfig(**state).database_target == tmp_path / "state" / "jobs.sqlite"  # the default
    for value, want in [("jobs.sqlite", tmp_path / "jobs.sqlite"), ("sqlite:///rel/jobs.sqlite",
                                                                     tmp_path / "rel" / "jobs.sqlite"),
                        ("sqlite:////abs/jobs.sqlite", Path("/abs/jobs.sqlite"))]:
        cfg = config_from_dict({"server": {"database": value, "data_roots": [str(tmp_path)]}}, tmp_path)
        assert cfg.database_target == want and cfg.database_path == want, value
    url = "postgresql://avrcl:pw@10.0.0.2:5432/jobs?sslmode=disable"
    cfg = config_from_dict({"server": {"database": url, "data_roots": [str(tmp_path)]}}, tmp_path)
    assert cfg.database_target == url  # as written: no path made of it
    with pytest.raises(ConfigError, match="a PostgreSQL URL, not a file"):
        _ = cfg.database_path
    with pytest.raises(ConfigError, match=r"unknown scheme 'mysql'.*postgresql://"):
        config_from_dict({"server": {"database": "mysql://u:pw@h/db"}}, tmp_path, source="svc.toml")
    assert redact(url) == "postgresql://avrcl:***@10.0.0.2:5432/jobs?sslmode=disable"
    assert redact("postgresql://u@h/db?password=pw&port=1") == "postgresql://u@h/db?password=***&port=1"


def test_a_host_whose_clock_is_an_hour_off_takes_no_lease_early(postgres) -> None:  # noqa: ANN001
    url = postgres.new_database()
    here, there = JobDatabase(url), JobDatabase(url)
    there.backend.clock = lambda: time.time() + 3600  # the other host's clock
    assert abs(there.now() - here.now()) < 5  # both read the server's clock
    here.submit("j1", "tiny", {"job": {}}, "/data", "/data/j1.avr", here.now())
    assert here.claim_job("host-a", 30, here.now())["owner"] == "host-a"
    assert there.claim_job("host-b", 30, there.now()) is None  # the lease holds on the database's clock
    # with its own clock the other host would have taken the job (what the test guards against)
    assert there.claim_job("host-b", 30, time.time() + 3600)["owner"] == "host-b"
    here.close()
    there.close()


def test_a_restarted_server_is_reconnected_to(postgres) -> None:  # noqa: ANN001
    db = JobDatabase(postgres.new_database())
    db.submit("j1", "tiny", {"job": {}}, "/data", "/data/j1.avr", db.now())
    postgres.restart()  # every connection to it is cut
    with pytest.raises(sqlite3.OperationalError):  # what the service retries on, as SQLite's errors
        db.get_job("j1")
    assert db.get_job("j1")["state"] == "queued"  # the next use connects again
    assert db.claim_job("c1", 10, db.now())["id"] == "j1"
    db.close()


@pytest.mark.slow
def test_a_bad_or_unreachable_database_url_stops_start_up_with_the_url_redacted(tmp_path: Path) -> None:
    port = free_port()  # nothing listens there
    url = f"postgresql://avrcl:s3cret@127.0.0.1:{port}/jobs"
    server = {"state_dir": str(tmp_path / "state"), "database": url, "data_roots": [str(tmp_path)]}
    (tmp_path / "svc.toml").write_text(tomli_w.dumps({"server": server}))
    r = subprocess.run([sys.executable, "-m", "avrcl", "serve", "--config", str(tmp_path / "svc.toml")],
                       capture_output=True, text=True, timeout=60, env=python_env({"AVRCL_TOKEN": ""}))
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert f"cannot open the job database postgresql://avrcl:***@127.0.0.1:{port}/jobs: cannot connect" in out
    assert "refused" in out and "s3cret" not in out and "Traceback" not in out
    # a URL libpq cannot parse: the same, without a connection tried
    bad = ServiceConfig(state_dir=str(tmp_path / "state"), data_roots=(str(tmp_path),),
                        database=f"postgresql://avrcl:s3cret@127.0.0.1:{port}/jobs?no_such_option=1")
    with pytest.raises(StartupError) as err:
        build_service(bad, start_scheduler=False)
    assert "postgresql://avrcl:***@" in str(err.value) and "no_such_option" in str(err.value)
    assert "s3cret" not in str(err.value)


def _service(host: Path, url: str, data: Path) -> ServiceProcess:
    cfg = {"server": {"state_dir": str(host / "state"), "database": url, "data_roots": [str(data)]},
           "scheduler": {"workers": 1, "pipeline": "gated_pipeline", "poll_seconds": 0.05, "commit_interval": 0.1,
                         "lease_seconds": LEASE, "pocl_cache_dir": str(host / "pocl")}}
    host.mkdir()
    return ServiceProcess(host, cfg)


def _submit(svc: ServiceProcess, data: Path, spec: dict) -> str:
    r = svc.http.post("/jobs", json={"spec": spec, "base_dir": str(data)})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.mark.slow
def test_two_services_on_one_postgres_run_each_job_once_and_take_over_a_killed_one(postgres, tmp_path: Path
                                                                                   ) -> None:  # noqa: ANN001
    url = postgres.new_database()
    data = tmp_path / "shared"  # the store's file system, which both hosts mount
    data.mkdir()
    two_services_share_one_database([_service(tmp_path / name, url, data) for name in ("host-a", "host-b")],
                                    url, data, tmp_path)


def two_services_share_one_database(services: list, url: str, data: Path, tmp_path: Path) -> None:
    """Both ``services`` (not started; ``start``, ``http``, ``wait``, ``kill``, ``stop``,
    ``proc``) on the job database ``url``, the store's folder ``data`` shared: jobs
    submitted to either are each claimed and run once, by both services between them;
    one SIGKILLed mid-job is taken over by the other after its lease, byte-identical."""
    segments = write_segments(data / "tiny.npy", 200)
    db = JobDatabase(url)  # what an operator reads
    try:
        with cf.ThreadPoolExecutor(2) as pool:  # both hosts start at once
            list(pool.map(lambda s: s.start(), services))
        owners = {s.http.get("/healthz").json()["scheduler"]["owner"]: s for s in services}
        assert len(owners) == 2 and all(s.http.get("/healthz").json()["database"] == url for s in services)
        # 1. jobs submitted to either service: each claimed and run once, by one of the two
        specs = [job_spec(f"job{i}") for i in range(4)]
        jids = [_submit(services[i % 2], data, sp) for i, sp in enumerate(specs)]
        for jid in jids:
            assert services[0].wait(jid, timeout=60)["state"] == "done"
        ran_by = set()
        for jid, sp in zip(jids, specs, strict=True):
            (claim,) = db.claim_history(jid)  # one claim, no second
            assert claim["owner"] in owners and db.get_job(jid)["claims"] == 1
            ran_by.add(claim["owner"])
            attempts = [r[0] for r in db.connect().execute("SELECT attempts FROM blocks WHERE job_id=?", (jid,))]
            assert attempts == [1] * 8 and db.block_errors(jid) == []  # every block once
            ref = fake_reference(tmp_path / "ref" / sp["job"]["name"], segments, sp)
            assert tree_bytes(data / sp["job"]["output"]) == ref
        assert ran_by == set(owners)  # both services took jobs from the one queue
        # 2. a service SIGKILLed mid-job (its last block held by the gate): the other takes over
        victim = job_spec("victim")
        gate(data / victim["job"]["output"]).touch()
        jid = _submit(services[0], data, victim)
        wait_for(lambda: (c := db.block_counts(jid)).done == 7 and c.running == 1, 60, "7 blocks done, 1 held")
        first = db.get_job(jid)["owner"]
        dead = owners[first]
        dead.kill()
        gate(data / victim["job"]["output"]).unlink()
        other = next(s for s in services if s is not dead)
        j = other.wait(jid, timeout=60)
        assert j["state"] == "done" and j["claims"] == 2, j
        assert [c["owner"] for c in db.claim_history(jid)] == [first, next(o for o in owners if o != first)]
        (lost,) = db.block_errors(jid)  # the held block's attempt, lost with its service
        assert lost["key"] == "[1,1,1]" and "lease expired" in lost["error"]
        ref = fake_reference(tmp_path / "ref" / "victim", segments, victim)
        assert tree_bytes(data / victim["job"]["output"]) == ref  # byte-identical to an undisturbed run
    finally:
        gate(data / "victim.avr").unlink(missing_ok=True)
        for s in services:
            if s.proc is not None and s.proc.poll() is None:
                s.stop()
        db.close()


class NsService:
    """``python -m avrcl.service serve`` on host ``name`` of ``net`` (a network namespace
    of its own, tests/netns.py), bound to that host's address: the test reaches it, and it
    reaches the database, over real interfaces, with the token every request off
    loopback needs."""

    TOKEN = "netns-test-token"
    PORT = 8640  # the host's own network namespace: nothing else listens there

    def __init__(self, net, name: str, root: Path, url: str, data: Path) -> None:  # noqa: ANN001
        self.net, self.name, self.root = net, name, root
        self.addr = net.add_host(name)
        root.mkdir()
        cfg = {"server": {"host": self.addr, "port": self.PORT, "state_dir": str(root / "state"), "database": url,
                          "data_roots": [str(data)]},
               "scheduler": {"workers": 1, "pipeline": "gated_pipeline", "poll_seconds": 0.05, "commit_interval": 0.1,
                             "lease_seconds": LEASE, "pocl_cache_dir": str(root / "pocl")}}
        self.cfg = root / "service.toml"
        self.cfg.write_text(tomli_w.dumps(cfg))
        self.url = f"http://{self.addr}:{self.PORT}"
        self.proc: subprocess.Popen | None = None
        self.http: httpx.Client | None = None

    def start(self) -> NsService:
        with (self.root / "service.log").open("a") as log:
            self.proc = self.net.popen(self.name, [sys.executable, "-m", "avrcl.service", "serve", "--config",
                                                   str(self.cfg), "--log-level", "warning"],
                                       stdout=log, stderr=subprocess.STDOUT, env=python_env({"AVRCL_TOKEN": self.TOKEN}))
        self.http = httpx.Client(base_url=self.url, timeout=10, headers={"Authorization": f"Bearer {self.TOKEN}"})
        wait_for(self._healthy, 60, f"the service on {self.name} to answer /healthz", poll=0.1)
        return self

    def _healthy(self) -> bool:
        assert self.proc.poll() is None, f"service exited:\n{(self.root / 'service.log').read_text()[-3000:]}"
        try:
            return self.http.get("/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def wait(self, jid: str, timeout: float = 150) -> dict:
        return wait_for(lambda: (j := self.http.get(f"/jobs/{jid}").json())["state"] in TERMINAL and j, timeout,
                        f"job {jid}", poll=0.2)

    def kill(self) -> None:
        """SIGKILL the host's service and its session (the host dies)."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self.http.close()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        if self.http is not None:
            self.http.close()


@pytest.mark.slow
def test_two_services_on_two_hosts_share_one_postgres_over_the_network(tmp_path: Path) -> None:
    """The same as above with every connection on a real interface: PostgreSQL listens on
    the test's bridge address, each service runs in a network namespace of its own (its
    host name too) and reaches the database and is reached over its veth."""
    import netns
    import pg_server

    why = netns.unavailable() or pg_server.unavailable()
    if why is not None:
        pytest.skip(f"services on two simulated hosts need network namespaces and PostgreSQL: {why}; the test "
                    "runs where both are available (as root, after tools/system-deps.sh)")
    data = tmp_path / "shared"
    data.mkdir()
    with netns.Network() as net:
        pg = pg_server.PostgresServer(host=net.root_address, clients=(str(net.subnet),)).start()
        try:
            url = pg.new_database()
            services = [NsService(net, name, tmp_path / name, url, data) for name in ("svc-a", "svc-b")]
            two_services_share_one_database(services, url, data, tmp_path)
        finally:
            pg.stop()
