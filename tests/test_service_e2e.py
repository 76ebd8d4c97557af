"""End to end with real parts: the service as a subprocess (``python -m avrcl.service serve``
on a socket bound to 127.0.0.1 port 0), the real pipeline, a real ``dask scheduler``
with two ``dask worker`` processes; stores compared byte for byte with one made by
``avrcl.jobs.pipeline.run_job`` locally. Faults: a Dask worker killed mid-job, the service
killed mid-job and restarted."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from test_service_fakes import (
    FAKE,
    fake_reference,
    job_spec,
    python_env,
    tree_bytes,
    wait_for,
    write_segments,
)

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
TERMINAL = ("done", "failed", "cancelled")


def demo_spec(name: str = "demo") -> dict:
    # a few thousand segments, 32^3 grid, blocks of 16, SH order 2, 1 subdivision;
    # "sampled" so the job runs whatever the scene's lights are
    return {"job": {"name": name, "output": f"{name}.avr"}, "inputs": [{"path": "demo.npy"}],
            "grid": {"resolution": 32, "block_size": 16}, "scene": {"preset": "vortex-spirals"},
            "sh": {"order": 2, "subdivisions": 1, "method": "sampled"}, "resources": {"workers": 1}}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The demo input and its reference store, made by run_job in this process."""
    from avrcl.io.generate import generate
    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import run_job

    root = Path(tmp_path_factory.mktemp("demo-ref"))
    generate("vortex-spirals", 3000, 1, root / "demo.npy")
    t0 = time.perf_counter()
    run_job(job_from_dict(demo_spec(), root), workers=1)
    return {"input": root / "demo.npy", "store": tree_bytes(root / "demo.avr"),
            "seconds": time.perf_counter() - t0, "pocl": Path(tmp_path_factory.mktemp("pocl"))}


class ServiceProcess:
    """``python -m avrcl.service serve`` in its own session (so the test can kill it and its
    workers as the OS would), on a socket this test bound."""

    def __init__(self, root: Path, config: dict, env: dict[str, str] | None = None) -> None:
        self.root = root
        self.cfg_path = root / "service.toml"
        self.cfg_path.write_text(_toml(config))
        self.env = python_env({"AVRCL_TOKEN": "", **(env or {})})
        self.log = root / "service.log"
        self.proc: subprocess.Popen | None = None

    def start(self, answers: tuple[int, ...] = (200,)) -> ServiceProcess:
        """Start it and wait until ``/healthz`` answers with one of ``answers`` (503: a
        service up but degraded, e.g. by an executor error); a service that never does is
        killed before the failure is raised (no process outlives its test)."""
        self.answers = answers
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        fd = self.sock.fileno()
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "avrcl.service", "serve", "--config", str(self.cfg_path), "--fd", str(fd),
                 "--log-level", "warning"],
                pass_fds=(fd,), stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True)
        self.sock.close()  # the child holds its own copy
        try:
            wait_for(self._healthy, 60, "the service to answer /healthz", poll=0.1)
        except BaseException:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
            raise
        self.token = (self.root / "state" / "token").read_text().strip()
        self.http = httpx.Client(base_url=self.url, timeout=10, headers={"Authorization": f"Bearer {self.token}"})
        return self

    def _healthy(self) -> bool:
        assert self.proc.poll() is None, f"service exited:\n{self.log.read_text()[-3000:]}"
        try:
            return httpx.get(self.url + "/healthz", timeout=2).status_code in self.answers
        except httpx.HTTPError:
            return False

    def kill(self) -> None:
        """SIGKILL the service's whole session (service and its local workers)."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self.http.close()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)  # any worker left in the session
        except (ProcessLookupError, PermissionError):
            pass
        self.http.close()

    def submit(self, spec: dict) -> str:
        r = self.http.post("/jobs", json={"spec": spec, "base_dir": str(self.root / "data")})
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def job(self, jid: str) -> dict:
        return self.http.get(f"/jobs/{jid}").json()

    def wait(self, jid: str, timeout: float = 150) -> dict:
        return wait_for(lambda: (j := self.job(jid))["state"] in TERMINAL and j, timeout, f"job {jid}", poll=0.2)


def _toml(d: dict) -> str:
    import tomli_w

    return tomli_w.dumps(d)


def _service_root(tmp_path: Path, demo: dict) -> Path:
    data = tmp_path / "data"
    data.mkdir(parents=True)
    os.link(demo["input"], data / "demo.npy")
    return tmp_path


def _config(root: Path, demo: dict, **scheduler) -> dict:
    return {"server": {"state_dir": str(root / "state"), "data_roots": [str(root / "data")],
                       "token_env": "AVRCL_TOKEN"},
            "scheduler": {"workers": 2, "pocl_cache_dir": str(demo["pocl"]), "poll_seconds": 0.05,
                          "commit_interval": 0.2, **scheduler}}


class DaskCluster:
    """``dask scheduler`` + ``dask worker`` processes from the venv, on 127.0.0.1."""

    def __init__(self, root: Path, pocl: Path, n_workers: int = 2) -> None:
        self.root = root
        self.file = root / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.workers: list[subprocess.Popen] = []
        env = python_env()
        self.log = (root / "dask.log").open("a")
        self.procs.append(subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(self.file)], stdout=self.log, stderr=subprocess.STDOUT, env=env))
        wait_for(lambda: self.file.exists() and self.file.stat().st_size > 0, 60, "the Dask scheduler file", poll=0.1)
        self.address = json.loads(self.file.read_text())["address"]
        for i in range(n_workers):
            # the local workers' caches (worker-i): one process per cache at a time, and
            # the kernels compiled by an earlier test are reused
            wenv = {**env, "POCL_CACHE_DIR": str(pocl / f"worker-{i}"), "POCL_MAX_PTHREAD_COUNT": "1"}
            w = subprocess.Popen(
                [str(BIN / "dask"), "worker", "--scheduler-file", str(self.file), "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}",
                 "--local-directory", str(root / f"dask-{i}")],
                stdout=self.log, stderr=subprocess.STDOUT, env=wenv)
            self.workers.append(w)
            self.procs.append(w)
        from distributed import Client

        with Client(self.address, timeout=30) as c:
            c.wait_for_workers(n_workers, timeout=60)

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.log.close()


def test_demo_job_through_the_service_matches_run_job_local_and_dask(tmp_path: Path, demo: dict) -> None:
    timings = {"run_job_in_process": demo["seconds"]}
    # local executor
    root = _service_root(tmp_path / "local", demo)
    svc = ServiceProcess(root, _config(root, demo)).start()
    try:
        t0 = time.perf_counter()
        j = svc.wait(svc.submit(demo_spec()))
        timings["service_local"] = time.perf_counter() - t0
        png = svc.http.get(f"/jobs/{j['id']}/preview.png", params={"width": 64, "height": 48})
    finally:
        svc.stop()
    assert png.status_code == 200 and png.headers["content-type"] == "image/png", png.text[:300]
    from avrcl.io.imageio import read_png

    (tmp_path / "preview.png").write_bytes(png.content)
    img, meta = read_png(tmp_path / "preview.png")
    assert img.shape == (48, 64, 4) and meta["store"] == str(root / "data" / "demo.avr")
    assert img[..., :3].std() > 1.0  # something drawn, not a flat background (8-bit levels)
    assert j["state"] == "done", j
    assert j["blocks_done"] == j["blocks_total"] == 8 and j["n_segments"] == 3000
    assert tree_bytes(root / "data" / "demo.avr") == demo["store"]
    # Dask executor, two workers
    droot = _service_root(tmp_path / "dask", demo)
    cluster = DaskCluster(droot, demo["pocl"])
    try:
        svc = ServiceProcess(droot, _config(droot, demo, executor="dask", dask_scheduler=str(cluster.file))).start()
        try:
            t0 = time.perf_counter()
            j = svc.wait(svc.submit(demo_spec()))
            timings["service_dask"] = time.perf_counter() - t0
            health = svc.http.get("/healthz").json()
        finally:
            svc.stop()
    finally:
        cluster.close()
    assert j["state"] == "done", j
    assert health["scheduler"]["executor"] == "dask" and health["scheduler"]["threads"] == 2
    assert tree_bytes(droot / "data" / "demo.avr") == demo["store"]
    print("\ndemo job seconds:", json.dumps({k: round(v, 2) for k, v in timings.items()}))


def test_dask_worker_killed_mid_job(tmp_path: Path, demo: dict) -> None:
    root = _service_root(tmp_path, demo)
    cluster = DaskCluster(root, demo["pocl"])
    try:
        # each block sleeps 0.5 s in its worker first, so there is a "mid-block" to kill in
        svc = ServiceProcess(root, _config(root, demo, executor="dask", dask_scheduler=str(cluster.file)),
                             env={"AVRCL_SERVICE_BLOCK_DELAY": "0.5"}).start()
        try:
            jid = svc.submit(demo_spec())
            wait_for(lambda: svc.job(jid)["blocks"]["running"] > 0 and svc.job(jid)["blocks_done"] >= 1, 120,
                     "blocks to run", poll=0.1)
            victim = cluster.workers[0]
            victim.kill()
            victim.wait(10)
            j = svc.wait(jid)
        finally:
            svc.stop()
    finally:
        cluster.close()
    assert j["state"] == "done", j
    assert tree_bytes(root / "data" / "demo.avr") == demo["store"]


def _last_block(demo: dict) -> tuple[str, int]:
    """The demo job's last block in partition order (the last one the service claims) and
    the block count."""
    from avrcl.service.db import key_text

    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import partition_job

    part = partition_job(job_from_dict(demo_spec(), demo["input"].parent))
    return key_text(part.blocks[-1]), len(part.blocks)


def test_service_killed_and_restarted_resumes_to_the_same_store(tmp_path: Path, demo: dict) -> None:
    # The case with the real pipeline: SIGKILL while only the last block runs
    # (it sleeps 10 min in the first service, so that state is waited for, not raced).
    root = _service_root(tmp_path, demo)
    last, n = _last_block(demo)
    # a short lease so the restarted service takes the orphaned job over quickly
    cfg = _config(root, demo, lease_seconds=2.0)
    svc = ServiceProcess(root, cfg, env={"AVRCL_SERVICE_SLOW_BLOCKS": json.dumps({last: 600})}).start()
    jid = svc.submit(demo_spec())
    try:
        wait_for(lambda: (j := svc.job(jid))["blocks_done"] == n - 1 and j["blocks"]["running"] == 1, 120,
                 "all blocks but the last done", poll=0.05)
    except BaseException:
        svc.stop()
        raise
    before = svc.job(jid)
    svc.kill()
    assert before["state"] == "voxelizing" and before["blocks_done"] == n - 1
    again = ServiceProcess(root, cfg).start()
    try:
        j = again.wait(jid)
    finally:
        again.stop()
    assert j["state"] == "done", j
    assert j["claims"] == 2  # taken over once, after the lease expired
    assert j["blocks_skipped"] >= before["blocks_done"]  # what the store held was not redone
    assert tree_bytes(root / "data" / "demo.avr") == demo["store"]


# ------------------------------------------------------------------------------------
# Issue 15 item 2: stale leases. The fake pipeline (tests/test_service_fakes.py) runs in
# the services' real worker processes, so SIGKILL and SIGSTOP hit real processes; the
# last block ([1,1,1] of 8) sleeps 10 min in the first service, so "only the last block
# runs" is a state the test waits for, not a moment it hopes to catch.

SLOW_LAST = {"AVRCL_SERVICE_SLOW_BLOCKS": json.dumps({"[1,1,1]": 600})}


def _fake_service(tmp_path: Path) -> tuple[dict, Path]:
    data = tmp_path / "data"
    data.mkdir()
    write_segments(data / "tiny.npy", 300)
    cfg = {"server": {"state_dir": str(tmp_path / "state"), "data_roots": [str(data)], "token_env": "AVRCL_TOKEN"},
           "scheduler": {"workers": 2, "pipeline": FAKE, "poll_seconds": 0.05, "commit_interval": 0.1,
                         "lease_seconds": 2.0, "pocl_cache_dir": str(tmp_path / "pocl")}}
    return cfg, data


def _only_the_last_block_runs(svc: ServiceProcess, jid: str) -> None:
    wait_for(lambda: (j := svc.job(jid))["blocks_done"] == 7 and j["blocks"]["running"] == 1, 60,
             "7 of 8 blocks done and the last one running", poll=0.05)


def test_service_killed_while_only_the_last_block_runs_finishes_after_a_restart(tmp_path: Path) -> None:
    # Before: the restarted service claimed the job, found nothing pending and waited for
    # ever on the dead service's RUNNING row ("voxelizing 7/8", /healthz "ok").
    cfg, data = _fake_service(tmp_path)
    svc = ServiceProcess(tmp_path, cfg, env=SLOW_LAST).start()
    try:
        jid = svc.submit(job_spec())
        _only_the_last_block_runs(svc, jid)
    finally:
        svc.kill()
    again = ServiceProcess(tmp_path, cfg).start()
    try:
        j = again.wait(jid, timeout=60)
        health = again.http.get("/healthz")
    finally:
        again.stop()
    assert j["state"] == "done" and j["blocks_done"] == 8 and j["claims"] == 2, j
    assert j["blocks_skipped"] == 7  # the store's 7 blocks were not redone
    assert [e["error"] for e in j["errors"]] == ["lease expired: the coordinator or worker was lost"]
    assert health.status_code == 200 and health.json()["status"] == "ok"
    assert tree_bytes(data / "tiny.avr") == fake_reference(tmp_path / "ref", data / "tiny.npy", job_spec())


def test_two_services_owner_paused_past_its_lease_the_other_finishes_the_job(tmp_path: Path) -> None:
    # Before: the paused owner, once resumed, kept renewing the RUNNING row of the job it
    # had lost, so the other service waited at 7/8 for ever (and so would a restart).
    cfg, data = _fake_service(tmp_path)
    owner = ServiceProcess(tmp_path, cfg, env=SLOW_LAST).start()
    other = None
    try:
        jid = owner.submit(job_spec())
        _only_the_last_block_runs(owner, jid)
        other = ServiceProcess(tmp_path, cfg).start()  # same database, no slow block
        os.killpg(owner.proc.pid, signal.SIGSTOP)  # the owner and its workers, as a debugger or OOM pause would
        try:
            wait_for(lambda: other.job(jid)["claims"] == 2, 30, "the other service to take the job over", poll=0.1)
        finally:
            os.killpg(owner.proc.pid, signal.SIGCONT)  # awake again, renewing what it still owns
        j = other.wait(jid, timeout=60)
    finally:
        owner.stop()
        if other is not None:
            other.stop()
    assert j["state"] == "done" and j["blocks_done"] == 8, j
    assert tree_bytes(data / "tiny.avr") == fake_reference(tmp_path / "ref", data / "tiny.npy", job_spec())
