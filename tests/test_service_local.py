"""The local process-pool executor with real worker processes (fake pipeline): workers are
reused across blocks with their own PoCL settings, and a worker killed mid-block costs
only that block's attempt."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from avrcl.service.db import JobDatabase
from avrcl.service.executors import LocalExecutor, run_block
from avrcl.service.scheduler import Scheduler, TestHooks
from test_service_api import make_config
from test_service_fakes import FAKE, job_spec, wait_for, write_segments

from avrcl.jobs.jobfile import job_from_dict


def test_workers_are_reused_with_their_own_pocl_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Each fake block takes 0.2 s in the workers (they inherit the variable), so both
    # slots are still busy when the third submit comes: instant blocks could both
    # finish first on a loaded machine, and the submit then rightly succeeded.
    monkeypatch.setenv("FAKE_PIPE_DELAY", "0.2")
    write_segments(tmp_path / "tiny.npy", 50)
    job = job_from_dict(job_spec(), tmp_path)
    from test_service_fakes import partition_job, prepare_store

    part = partition_job(job)
    prepare_store(job, part)
    ex = LocalExecutor(2, threads_per_worker=1, cache_dir=tmp_path / "pocl")
    try:
        results = []
        keys = list(part.blocks)
        while keys:
            assert ex.free_slots() == 2  # every earlier task has finished
            futs = [ex.submit(run_block, FAKE, job, keys.pop(), None) for _ in range(min(2, len(keys)))]
            if len(futs) == 2:
                with pytest.raises(RuntimeError, match="busy"):
                    ex.submit(run_block, FAKE, job, part.blocks[0], None)
            results += [f.result(timeout=60) for f in futs]
            wait_for(lambda: ex.free_slots() == 2, 10, "slots to free")  # done callbacks run in a thread
    finally:
        ex.close()
    records = [r for recs, _, _ in results for r in recs]
    pids = {r["pid"] for r in records}
    assert len(records) == 8 and len(pids) <= 2  # no fresh process per block
    assert max(r["calls_in_process"] for r in records) >= 4  # a worker ran several blocks
    caches = {r["pid"]: r["pocl_cache"] for r in records}
    assert len(set(caches.values())) == len(pids)  # one PoCL cache per worker
    assert all(Path(c).parent == tmp_path / "pocl" and Path(c).name.startswith("worker-") for c in caches.values())
    assert {r["pocl_threads"] for r in records} == {"1"}


@pytest.mark.slow
def test_killed_local_worker_loses_only_its_attempt(tmp_path: Path) -> None:
    cfg = make_config(tmp_path, max_attempts=3, commit_interval=0.05)
    data = Path(cfg.data_roots[0])
    write_segments(data / "tiny.npy", 200)
    db = JobDatabase(cfg.database_path)
    ex = LocalExecutor(2, threads_per_worker=1, cache_dir=tmp_path / "pocl")
    # the first two blocks (one per worker) sleep 5 s before any work, so the kill lands
    # mid-block however slow the machine (a 0.6 s sleep for every block raced it)
    slow = TestHooks(slow=(("[0,0,0]", 5.0), ("[1,0,0]", 5.0)))
    sched = Scheduler(db, cfg, executor=ex, hooks=slow)
    job = job_from_dict(job_spec(), data)
    db.submit("j1", "tiny", job_spec(), str(data), job.output, time.time())
    sched.start()
    try:
        wait_for(lambda: db.block_counts("j1").running == 2, 60, "two blocks running")
        victim = ex.worker_pids()[0]
        os.kill(victim, signal.SIGKILL)
        wait_for(lambda: db.get_job("j1")["state"] in ("done", "failed"), 90, "the job to end", poll=0.1)
    finally:
        sched.stop()
    row = db.get_job("j1")
    assert row["state"] == "done", row["reason"]
    errors = db.block_errors("j1")
    assert len(errors) == 1 and "worker process died" in errors[0]["error"]  # one attempt lost, no other
    assert ex.restarts == 1
    assert db.block_counts("j1").done == 8


def test_worker_exits_when_its_parent_dies(tmp_path: Path) -> None:
    # a SIGKILLed service must not leave workers behind
    import subprocess
    import sys

    code = (
        "import os, sys, time\n"
        "from avrcl.service.executors import LocalExecutor\n"
        "ex = LocalExecutor(1, 1, sys.argv[1])\n"
        "print(ex.worker_pids()[0], flush=True)\n"
        "time.sleep(60)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "pocl")], stdout=subprocess.PIPE, text=True)
    try:
        child = int(p.stdout.readline())
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)

        def gone() -> bool:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            return False

        wait_for(gone, 15, "the orphaned worker to exit", poll=0.1)
    finally:
        if p.poll() is None:
            p.kill()
        p.stdout.close()


@pytest.mark.slow
def test_sigterm_to_the_process_group_hands_the_job_back_without_charging_attempts(tmp_path: Path) -> None:
    # SIGTERM to the whole group, as `timeout`, `kill -- -PGID` or Ctrl-C (SIGINT) do:
    # the workers ignore it, the service hands its job back, then ends them.
    from test_service_e2e import ServiceProcess
    from test_service_fakes import tree_bytes

    (tmp_path / "data").mkdir()
    write_segments(tmp_path / "data" / "tiny.npy", 300)
    cfg = {"server": {"state_dir": str(tmp_path / "state"), "data_roots": [str(tmp_path / "data")]},
           "scheduler": {"workers": 2, "pipeline": FAKE, "poll_seconds": 0.05, "commit_interval": 0.1,
                         "pocl_cache_dir": str(tmp_path / "pocl"),
                         # a lease far longer than the restart may wait: taken over at once, or not at all
                         "lease_seconds": 600.0}}
    svc = ServiceProcess(tmp_path, cfg, env={"AVRCL_SERVICE_BLOCK_DELAY": "0.4"}).start()
    try:
        jid = svc.submit(job_spec())
        wait_for(lambda: svc.job(jid)["blocks_done"] >= 2, 60, "some blocks done", poll=0.05)
        os.killpg(svc.proc.pid, signal.SIGTERM)
        svc.proc.wait(30)
    finally:
        svc.stop()
    db = JobDatabase(tmp_path / "state" / "jobs.sqlite")
    row = db.get_job(jid)
    assert row["state"] == "voxelizing" and row["lease_expires"] <= time.time()  # handed back, no lease wait
    assert db.block_counts(jid).running == 0 and db.block_errors(jid) == []
    again = ServiceProcess(tmp_path, cfg).start()
    try:
        j = again.wait(jid, timeout=60)  # well before the 600 s lease could expire
    finally:
        again.stop()
    assert j["state"] == "done" and j["claims"] == 2 and j["errors"] == [], j
    # identical to an uninterrupted run of the same (deterministic) blocks
    ref = tmp_path / "ref"
    ref.mkdir()
    os.link(tmp_path / "data" / "tiny.npy", ref / "tiny.npy")
    from test_service_fakes import commit_blocks, partition_job, prepare_store, voxelize_block

    rjob = job_from_dict(job_spec(), ref)
    part = partition_job(rjob)
    prepare_store(rjob, part)
    commit_blocks(rjob, [r for k in part.blocks for r in voxelize_block(rjob, k)])
    assert tree_bytes(tmp_path / "data" / "tiny.avr") == tree_bytes(ref / "tiny.avr")


@pytest.mark.opencl
def test_local_workers_resolve_the_configured_device(tmp_path: Path, rt) -> None:  # noqa: ANN001
    """``[scheduler] device`` (``avrcl --device X serve``) reaches every local worker,
    which resolves it once: each reports the device it voxelizes on."""
    from avrcl.service.config import config_from_dict
    from avrcl.service.executors import make_executor, worker_device

    cfg = config_from_dict({"server": {"state_dir": str(tmp_path / "state"), "data_roots": [str(tmp_path)]},
                            "scheduler": {"workers": 2, "device": rt.spec,
                                          "pocl_cache_dir": str(tmp_path / "pocl")}}, tmp_path)
    assert cfg.device == rt.spec
    ex = make_executor(cfg)
    try:
        futs = [ex.submit(worker_device, "avrcl.jobs.pipeline") for _ in range(2)]
        assert [f.result(timeout=120) for f in futs] == [rt.info.describe()] * 2
        # A pipeline without OpenCL (the fakes) is called without a runtime.
        wait_for(lambda: ex.free_slots() == 2, 10, "slots to free")
        assert ex.submit(worker_device, FAKE).result(timeout=60) is None
    finally:
        ex.close()


def test_an_unknown_device_fails_start_up_with_a_clear_error(tmp_path: Path) -> None:
    from avrcl.service.server import StartupError, build_service

    cfg = make_config(tmp_path).with_(device="no-such-platform:no-such-device")
    with pytest.raises(StartupError, match="device 'no-such-platform:no-such-device': (no OpenCL device matches|No OpenCL platform)"):
        build_service(cfg, start_scheduler=True)


def test_serve_takes_the_device_before_or_after_the_subcommand() -> None:
    from avrcl.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["--device", "pocl", "serve"]).device == "pocl"
    assert parser.parse_args(["serve", "--device", "pocl"]).device == "pocl"
    assert parser.parse_args(["serve"]).device is None


def _env_of_worker(name: str) -> tuple[int, int, str | None]:
    return os.getpid(), os.getppid(), os.environ.get(name)


def test_forked_workers_see_the_environment_of_their_pool_not_of_their_forkserver(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The forkserver starts once per process with the environment of that moment; a
    pool made later, after a variable changed, still hands its workers the environment
    it was made in (as spawned workers had), plus its ``env``."""
    first = LocalExecutor(1, 1, tmp_path / "pocl")
    try:
        _, server, seen = first.submit(_env_of_worker, "AVRCL_TEST_LATE").result(timeout=60)
        assert seen is None
    finally:
        first.close()
    monkeypatch.setenv("AVRCL_TEST_LATE", "set after the forkserver started")
    later = LocalExecutor(1, 1, tmp_path / "pocl", env={"AVRCL_TEST_EXTRA": "x"})
    try:
        pid, parent, seen = later.submit(_env_of_worker, "AVRCL_TEST_LATE").result(timeout=60)
        assert parent == server  # forked by the same forkserver, which never saw the variable
        assert seen == "set after the forkserver started"
        assert later.submit(_env_of_worker, "AVRCL_TEST_EXTRA").result(timeout=60)[2] == "x"
    finally:
        later.close()


def test_the_forkserver_outlives_a_sigterm_and_its_pools_keep_working(tmp_path: Path) -> None:
    """A SIGTERM to the process group reaches the forkserver too: it ignores it, so the
    pools whose workers it forked are not broken (their exit statuses pass through it)."""
    ex = LocalExecutor(1, 1, tmp_path / "pocl")
    try:
        pid, server, _ = ex.submit(_env_of_worker, "HOME").result(timeout=60)
        os.kill(server, signal.SIGTERM)
        time.sleep(0.5)
        import psutil

        assert psutil.Process(server).status() != psutil.STATUS_ZOMBIE  # still there
        assert ex.submit(_env_of_worker, "HOME").result(timeout=60)[0] == pid  # the same worker, unbroken
        assert ex.restarts == 0
    finally:
        ex.close()


def test_spawned_workers_are_still_a_choice(tmp_path: Path) -> None:
    ex = LocalExecutor(1, 1, tmp_path / "pocl", start_method="spawn")
    try:
        _, parent, _ = ex.submit(_env_of_worker, "HOME").result(timeout=60)
        assert parent == os.getpid()  # spawned by this process itself
    finally:
        ex.close()
    with pytest.raises(ValueError, match="start_method"):
        LocalExecutor(1, 1, tmp_path / "pocl", start_method="fork")


def test_a_process_that_used_a_pool_is_charged_its_workers_cpu(tmp_path: Path) -> None:
    """The workers are the forkserver's children; the process waits for its forkserver at
    exit, so its parent (time, a benchmark, a batch system) counts their CPU time."""
    import resource
    import subprocess
    import sys

    code = ("import time\n"
            "from avrcl.jobs.executors import LocalExecutor\n"
            "def burn():\n"
            "    t = time.process_time()\n"
            "    while time.process_time() - t < 0.5:\n"
            "        pass\n"
            "if __name__ == '__main__':\n"
            "    ex = LocalExecutor(1, 1, None)\n"
            "    ex.submit(burn).result(timeout=60)\n"
            "    ex.close()\n")
    script = tmp_path / "burn.py"
    script.write_text(code)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, str(script)], check=True, timeout=120, cwd=tmp_path)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime) >= 0.5


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="OpenBLAS starts no thread of its own on one core: nothing to limit; runs on any machine with two cores or more (CI has two)")
def test_the_forkserver_loads_openblas_with_one_thread(tmp_path: Path) -> None:
    """The workers run one BLAS thread each; the forkserver tells OpenBLAS so before its
    preload imports numpy, so that neither it nor a worker starts idle threads (which spin
    ~0.1 s each on the cores the coordinator works on). A fresh interpreter, for a fresh
    forkserver; the worker has no initializer that could limit BLAS itself."""
    import subprocess
    import sys

    code = ("import os, sys\n"
            "from threadpoolctl import threadpool_info\n"
            "from avrcl.jobs.executors import LocalExecutor\n"
            "if __name__ == '__main__':\n"
            "    ex = LocalExecutor(1, 1, None)\n"
            "    info = ex.submit(threadpool_info).result(timeout=60)\n"
            "    ex.close()\n"
            "    print([p['num_threads'] for p in info if p.get('internal_api') == 'openblas'])\n")
    script = tmp_path / "blas.py"
    script.write_text(code)
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[1]"  # numpy's wheel links OpenBLAS: one entry
