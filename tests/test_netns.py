"""Workers on other hosts: the service, a Dask scheduler and two Dask workers, each in its
own network namespace (``tests/netns.py``: veth pairs to a bridge, 10.x.y.0/24 addresses
of this test's own), so every connection crosses a real network interface; the test
talks to the service over its own veth. The store lives on one file system all hosts
see, as it would on NFS or Lustre.

Faults, each on the demo job (8 blocks) and each compared byte for byte with the store
a clean local-pool run (``avrcl preprocess --workers 2``) writes:

* a worker host's link cut (``ip link set eth0 down`` in its namespace) while a block
  runs there, and restored 10 s later;
* a worker host killed (SIGKILL to every process in its namespace) mid-block;
* the scheduler host restarted (the scheduler SIGKILLed, a new one on the same address).

Each worker host runs ``dask worker`` under a restart loop (what ``Restart=always`` does
on a real host): a Dask worker exits when it loses its scheduler (distributed 2026.11),
and comes back by that loop. Blocks are slowed with the service's test-only knob
``AVRCL_SERVICE_BLOCK_DELAY`` (seconds each block sleeps in its worker first), so a
block is surely running when the fault strikes. Each run prints its figures (wall
time, the service's claims, failed attempts and lease expiries, the Dask workers the
scheduler removed); docs/service.md, "Workers on other hosts", has a table of them.
"""

from __future__ import annotations

import json
import os
import secrets
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from netns import Network, supervised, unavailable
from test_service_e2e import demo_spec
from test_service_fakes import python_env, tree_bytes, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.opencl]  # the real pipeline, in every host and the reference

BIN = Path(sys.executable).parent
TERMINAL = ("done", "failed", "cancelled")
SCHED_PORT = 8786
SVC_PORT = 8642
# Dask's timeouts, shortened so a lost host is noticed in seconds, not minutes: the
# scheduler checks every WORKER_TTL for workers not heard from for max(WORKER_TTL, 10
# heartbeats: 5 s with 2 workers) and removes them (their tasks rerun elsewhere); a TCP
# connection unanswered for TCP_TIMEOUT (keepalive, TCP_USER_TIMEOUT) is closed.
WORKER_TTL = "3s"
TCP_TIMEOUT = "11s"  # distributed needs >= 11 s (10 keepalive probes)
BLOCK_DELAY = "0.5"  # seconds each block sleeps in its worker (AVRCL_SERVICE_BLOCK_DELAY)
LINK_DOWN_AFTER_S = 2.0  # the link stays down this long after the scheduler gave the worker up


def _toml(d: dict) -> str:
    import tomli_w

    return tomli_w.dumps(d)


class Hosts:
    """The simulated hosts: ``sched`` (Dask scheduler), ``w1`` and ``w2`` (Dask workers),
    ``svc`` (the avrcl service), and this test on the root namespace's veth."""

    def __init__(self, root: Path, demo: Reference) -> None:
        self.root = root
        self._dask = None
        self.net = Network()
        try:
            self.addr = {h: self.net.add_host(h) for h in ("sched", "w1", "w2", "svc")}
            self.scheduler_address = f"tcp://{self.addr['sched']}:{SCHED_PORT}"
            self.env = python_env({"DASK_DISTRIBUTED__SCHEDULER__WORKER_TTL": WORKER_TTL,
                                   "DASK_DISTRIBUTED__COMM__TIMEOUTS__TCP": TCP_TIMEOUT,
                                   "AVRCL_TOKEN": secrets.token_hex(16)})
            self.token = self.env["AVRCL_TOKEN"]
            self.sched_logs: list[Path] = []
            self.start_scheduler()
            self.url = f"http://{self.addr['svc']}:{SVC_PORT}"
            self.start_service()
            demo.wait()  # the reference run compiled the kernels meanwhile
            for w in ("w1", "w2"):
                # each worker its own node-local PoCL cache, seeded with the kernels the
                # reference run compiled (the same device and sources: cache hits)
                shutil.copytree(demo.pocl, root / f"pocl-{w}")
                self.start_worker(w)
            self.wait_workers(2)
        except BaseException:
            self.close()
            raise

    # ---- components -----------------------------------------------------------------
    def _log(self, name: str) -> Path:
        return self.root / f"{name}.log"

    def start_scheduler(self) -> None:
        log = self._log(f"scheduler-{len(self.sched_logs)}")
        self.sched_logs.append(log)
        with log.open("a") as out:
            self.net.popen("sched", [str(BIN / "dask"), "scheduler", "--host", self.addr["sched"],
                                     "--port", str(SCHED_PORT), "--no-dashboard"],
                           stdout=out, stderr=subprocess.STDOUT, env=self.env)

    def start_worker(self, w: str) -> None:
        env = {**self.env, "POCL_CACHE_DIR": str(self.root / f"pocl-{w}"), "POCL_MAX_PTHREAD_COUNT": "1"}
        cmd = [str(BIN / "dask"), "worker", self.scheduler_address, "--nthreads", "1", "--nworkers", "1",
               "--host", self.addr[w], "--name", w, "--no-dashboard", "--local-directory", str(self.root / f"dask-{w}")]
        with self._log(w).open("a") as out:
            self.net.popen(w, supervised(cmd), stdout=out, stderr=subprocess.STDOUT, env=env)

    def start_service(self) -> None:
        state = self.root / "state"
        cfg = {"server": {"host": self.addr["svc"], "port": SVC_PORT, "state_dir": str(state),
                          "data_roots": [str(self.root)], "token_env": "AVRCL_TOKEN"},
               "scheduler": {"executor": "dask", "dask_scheduler": self.scheduler_address, "poll_seconds": 0.05,
                             "commit_interval": 0.2, "lease_seconds": 6.0}}
        path = self.root / "service.toml"
        path.write_text(_toml(cfg))
        env = {**self.env, "AVRCL_SERVICE_BLOCK_DELAY": BLOCK_DELAY}
        with self._log("service").open("a") as out:
            self.svc = self.net.popen("svc", [sys.executable, "-m", "avrcl", "serve", "--config", str(path),
                                              "--log-level", "info"],
                                      stdout=out, stderr=subprocess.STDOUT, env=env)
        self.http = httpx.Client(base_url=self.url, timeout=10, headers={"Authorization": f"Bearer {self.token}"})
        wait_for(self._healthy, 90, "the service in its namespace to answer /healthz", poll=0.2)

    def _healthy(self) -> bool:
        assert self.svc.poll() is None, f"service exited:\n{self._log('service').read_text()[-3000:]}"
        try:
            return self.http.get("/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def threads(self) -> int:
        try:
            return int(self.http.get("/healthz", timeout=5).json()["scheduler"].get("threads") or 0)
        except (httpx.HTTPError, KeyError, ValueError):
            return 0

    def wait_workers(self, n: int, timeout: float = 90) -> None:
        """Until the service's Dask client sees ``n`` worker threads."""
        wait_for(lambda: self.threads() == n, timeout, f"{n} Dask workers seen by the service", poll=0.5)

    def processing(self) -> dict[str, list[str]]:
        """Worker name -> the tasks the scheduler has it running (asked from this host)."""
        from distributed import Client

        if self._dask is None:
            self._dask = Client(self.scheduler_address, timeout=10)
        info = self._dask.scheduler_info(n_workers=-1)["workers"]
        names = {a: w.get("name") for a, w in info.items()}
        return {str(names.get(a, a)): list(t) for a, t in self._dask.processing().items()}

    def drop_dask_client(self) -> None:
        if self._dask is not None:
            self._dask.close()
            self._dask = None

    def removed_workers(self) -> int:
        """Workers the schedulers removed so far (their logs' "Remove worker" lines)."""
        return sum(p.read_text().count("Remove worker") for p in self.sched_logs if p.exists())

    # ---- jobs -----------------------------------------------------------------------
    def submit(self, data: Path) -> str:
        r = self.http.post("/jobs", json={"spec": demo_spec(), "base_dir": str(data)})
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def job(self, jid: str) -> dict:
        return self.http.get(f"/jobs/{jid}").json()

    def wait(self, jid: str, timeout: float = 120) -> dict:
        return wait_for(lambda: (j := self.job(jid))["state"] in TERMINAL and j, timeout, f"job {jid}", poll=0.2)

    def running_on(self, worker: str, jid: str) -> bool:
        """A block of job ``jid`` runs on ``worker`` now, and one block is done."""
        j = self.job(jid)
        if j["blocks_done"] < 1 or j["state"] in TERMINAL:
            return False
        return any("run_block" in t or "on_device" in t for t in self.processing().get(worker, []))

    def close(self) -> None:
        http = getattr(self, "http", None)
        if http is not None:
            http.close()
        self.drop_dask_client()
        self.net.close()


class Reference:
    """The demo input, and the store a clean local-pool run of ``avrcl preprocess
    --workers 2`` writes (run in the background while the hosts start; its PoCL cache
    seeds the workers')."""

    def __init__(self, root: Path) -> None:
        from avrcl.io.generate import generate

        self.root = root
        self.input = root / "demo.npy"
        generate("vortex-spirals", 3000, 1, self.input)
        (root / "job.toml").write_text(_toml(demo_spec()))
        self.pocl = root / "pocl-seed"
        env = python_env({"POCL_CACHE_DIR": str(self.pocl), "POCL_MAX_PTHREAD_COUNT": "1"})
        self.log = root / "preprocess.log"
        with self.log.open("w") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "avrcl", "preprocess", "--job", str(root / "job.toml"),
                                          "--workers", "2"], cwd=root, env=env, stdout=out, stderr=subprocess.STDOUT)
        self._store: dict[str, bytes] | None = None

    def wait(self) -> None:
        if self._store is None:
            rc = self.proc.wait(300)
            assert rc == 0, f"avrcl preprocess failed ({rc}):\n{self.log.read_text()[-3000:]}"
            self._store = tree_bytes(self.root / "demo.avr")

    @property
    def store(self) -> dict[str, bytes]:
        self.wait()
        assert self._store
        return self._store


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory):
    ref = Reference(Path(tmp_path_factory.mktemp("netns-ref")))
    try:
        yield ref
    finally:
        if ref.proc.poll() is None:
            ref.proc.kill()
            ref.proc.wait(10)


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest):
    why = unavailable()
    if why is not None:
        pytest.skip(f"network namespaces unavailable: {why}; the test runs as root where `ip netns add` "
                    "works (a host, or a container with CAP_SYS_ADMIN and CAP_NET_ADMIN)")
    root = Path(tmp_path_factory.mktemp("netns"))
    h = Hosts(root, request.getfixturevalue("demo"))
    try:
        yield h
    finally:
        h.close()


def _data(hosts: Hosts, demo: Reference, case: str) -> Path:
    data = hosts.root / f"data-{case}"
    data.mkdir()
    os.link(demo.input, data / "demo.npy")
    return data


@pytest.fixture
def report(capsys: pytest.CaptureFixture):
    """Print a line to the terminal even when output is captured (the run's figures)."""
    def out(line: str) -> None:
        with capsys.disabled():
            print(line)

    return out


def _figures(hosts: Hosts, case: str, j: dict, seconds: float, removed_before: int, report=print) -> dict:
    errors = [e["error"] for e in j["errors"]]
    figures = {"case": case, "state": j["state"], "wall_s": round(seconds, 1), "claims": j["claims"],
               "failed_attempts_retried": len(errors),
               "lease_expiries": sum(e.startswith("lease expired") for e in errors),
               "dask_workers_removed": hosts.removed_workers() - removed_before, "errors": sorted(set(errors))}
    report(f"\nnetns {case}: " + json.dumps(figures))
    return figures


def test_worker_link_cut_mid_block_and_restored(hosts: Hosts, demo: Reference, report) -> None:
    data = _data(hosts, demo, "link")
    removed = hosts.removed_workers()
    t0 = time.monotonic()
    jid = hosts.submit(data)
    wait_for(lambda: hosts.running_on("w1", jid), 90, "a block running on w1", poll=0.1)
    hosts.net.link("w1", False)
    try:
        # down until the scheduler has given w1 up (WORKER_TTL without a heartbeat), and a while longer
        wait_for(lambda: hosts.removed_workers() > removed, 60, "the scheduler to remove w1", poll=0.2)
        time.sleep(LINK_DOWN_AFTER_S)
    finally:
        hosts.net.link("w1", True)
    j = hosts.wait(jid)
    f = _figures(hosts, "link cut", j, time.monotonic() - t0, removed, report)
    assert j["state"] == "done", j
    assert tree_bytes(data / "demo.avr") == demo.store
    assert f["dask_workers_removed"] >= 1  # the scheduler gave w1 up and ran its block elsewhere
    hosts.wait_workers(2)  # w1 is back (its worker restarted and joined again)


def test_worker_host_killed_mid_block(hosts: Hosts, demo: Reference, report) -> None:
    data = _data(hosts, demo, "kill")
    removed = hosts.removed_workers()
    t0 = time.monotonic()
    jid = hosts.submit(data)
    wait_for(lambda: hosts.running_on("w2", jid), 90, "a block running on w2", poll=0.1)
    assert hosts.net.kill_host("w2") >= 2  # the restart loop and the worker (and its nanny)
    assert hosts.net.pids("w2") == []
    j = hosts.wait(jid)
    f = _figures(hosts, "host killed", j, time.monotonic() - t0, removed, report)
    assert j["state"] == "done", j
    assert tree_bytes(data / "demo.avr") == demo.store
    assert f["dask_workers_removed"] >= 1
    hosts.start_worker("w2")  # the host is back
    hosts.wait_workers(2)


def test_scheduler_host_restarted_mid_job(hosts: Hosts, demo: Reference, report) -> None:
    from avrcl.jobs.executors import DaskExecutor

    data = _data(hosts, demo, "sched")
    removed = hosts.removed_workers()
    hosts.drop_dask_client()
    # an executor of this test's own whose client gives up reconnecting after 1.5 s (the
    # service's waits 30 s, and reconnects by itself): it must make a new client
    ex = DaskExecutor(hosts.scheduler_address, timeout=1.5)
    try:
        t0 = time.monotonic()
        jid = hosts.submit(data)
        wait_for(lambda: hosts.job(jid)["blocks_done"] >= 1 and hosts.job(jid)["blocks"]["running"] > 0, 90,
                 "blocks running", poll=0.1)
        hosts.net.kill_host("sched")
        wait_for(lambda: ex.client.status == "closed", 30, "the short-timeout client to give up", poll=0.1)
        down = ex.submit(sum, [1, 2])  # no scheduler: this attempt fails, submit does not raise
        assert down.exception(timeout=30) is not None
        hosts.start_scheduler()  # the same address
        j = hosts.wait(jid)
        f = _figures(hosts, "scheduler restarted", j, time.monotonic() - t0, removed, report)
        assert ex.submit(sum, [1, 2]).result(timeout=60) == 3 and ex.reconnects >= 1
    finally:
        ex.close()
    assert j["state"] == "done", j
    assert tree_bytes(data / "demo.avr") == demo.store
    # the blocks in flight when the scheduler went were lost to the service's client and
    # claimed again (a failed attempt each), none failed for good
    assert f["failed_attempts_retried"] >= 1 and j["failed_blocks"] == []
    hosts.wait_workers(2)


# ------------------------------------------------------------------------------------
# The store on a file system other than the one it lives on. No NFS here: this kernel
# has neither the NFS client nor nfsd (docs/service.md, "Store on a shared file
# system"). What can be tested: the store written through a FUSE mount (bindfs, its
# renames, fsyncs, O_EXCL/O_NOFOLLOW opens and flock going through the FUSE protocol)
# in a mount namespace of its own, and read through a read-only bind mount in another.


def _in_mount_ns(setup: str, cmd: list[str], teardown: str, env: dict, cwd: Path) -> subprocess.CompletedProcess:
    """``cmd`` in a new mount namespace (``unshare -m``) after the shell ``setup``;
    ``teardown`` runs after it whatever its exit status."""
    script = (f"mount --make-rprivate / && {setup} && {{ {shlex.join(cmd)}; rc=$?; {teardown}; exit $rc; }}")
    return subprocess.run(["unshare", "-m", "--", "sh", "-c", script], env=env, cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_store_written_through_fuse_and_read_through_a_bind_mount(tmp_path: Path, demo: Reference,
                                                                   report) -> None:
    if os.geteuid() != 0:
        pytest.skip(f"mount namespaces need root; running as uid {os.geteuid()}: the test runs as root")
    assert shutil.which("unshare"), "no `unshare` (util-linux): tools/system-deps.sh installs it"
    if shutil.which("bindfs") is None:
        pytest.skip("bindfs (FUSE) not installed: tools/system-deps.sh installs it")
    if not Path("/dev/fuse").exists():
        pytest.skip("no /dev/fuse: this kernel or container has no FUSE; the test runs where /dev/fuse "
                    "exists (a kernel with FUSE, a container given the device)")
    demo.wait()
    disk = tmp_path / "disk"  # the file server's own disk
    disk.mkdir()
    os.link(demo.input, disk / "demo.npy")
    (disk / "job.toml").write_text(_toml(demo_spec()))
    shutil.copytree(demo.pocl, tmp_path / "pocl")
    env = python_env({"POCL_CACHE_DIR": str(tmp_path / "pocl"), "POCL_MAX_PTHREAD_COUNT": "1"})
    wmnt, rmnt = tmp_path / "writer-mnt", tmp_path / "reader-mnt"
    wmnt.mkdir()
    rmnt.mkdir()
    w = _in_mount_ns(f"bindfs --no-allow-other {shlex.quote(str(disk))} {shlex.quote(str(wmnt))} "
                     f"&& grep -q ' {wmnt} fuse' /proc/self/mounts",
                     [sys.executable, "-m", "avrcl", "preprocess", "--job", str(wmnt / "job.toml"), "--workers", "1"],
                     f"fusermount -u {shlex.quote(str(wmnt))}", env, tmp_path)
    assert w.returncode == 0, f"writer through bindfs failed:\n{w.stdout[-2000:]}\n{w.stderr[-3000:]}"
    assert tree_bytes(disk / "demo.avr") == demo.store
    r = _in_mount_ns(f"mount --bind {shlex.quote(str(disk))} {shlex.quote(str(rmnt))} "
                     f"&& mount -o remount,bind,ro {shlex.quote(str(rmnt))}",
                     [sys.executable, "-m", "avrcl", "info", "--json", "--verify", str(rmnt / "demo.avr")],
                     f"umount {shlex.quote(str(rmnt))}", env, tmp_path)
    assert r.returncode == 0, f"reader through a read-only bind mount failed:\n{r.stderr[-3000:]}"
    info = json.loads(r.stdout)
    ref = subprocess.run([sys.executable, "-m", "avrcl", "info", "--json", "--verify", str(demo.root / "demo.avr")],
                         env=env, capture_output=True, text=True, timeout=120)
    assert ref.returncode == 0, ref.stderr[-2000:]
    expected = json.loads(ref.stdout)
    assert info.pop("path") == str(rmnt / "demo.avr") and expected.pop("path")
    assert info == expected  # the same store, every block file's sha256 checked through the mount
    report(f"\nstore written through bindfs, read through a read-only bind mount: {len(demo.store)} files identical")
