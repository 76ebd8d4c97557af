"""A real Slurm cluster (Debian's slurm-wlm: munged, slurmctld, a slurmd per node name
n1, n2 and n3 on this host; ``deploy/slurm/minicluster.py``) started by a module fixture,
and the service's ``executor = "slurm"`` on it: dask-jobqueue's ``SLURMCluster`` submits
the worker jobs (``squeue`` shows them running on n1 and n2, ``sacct -c`` lists them
after), the blocks voxelize in those Slurm-launched workers and the store is byte for
byte the one ``run_job`` makes locally. Faults: a worker job ``scancel``-ed mid-job and
a worker job past its walltime; the job finishes, identical, and new worker jobs are
asked for. The scripts in ``deploy/slurm/`` as written, submitted with ``sbatch``: the
Dask cluster script (the service then connects with ``executor = "dask"``) and the
one-job-file ``avrcl preprocess`` batch script.

Without the Slurm programs (``tools/system-deps.sh`` installs them as root) the
cluster tests skip with that reason; installed but failing to start, they fail with
the daemons' logs.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_service_e2e import ServiceProcess, demo_spec
from test_service_fakes import python_env, tree_bytes, wait_for

ROOT = Path(__file__).resolve().parents[1]
SLURM_DIR = ROOT / "deploy" / "slurm"
sys.path.insert(0, str(SLURM_DIR))
import minicluster  # noqa: E402  (deploy/slurm/minicluster.py, a script beside the sbatch files)

MISSING = minicluster.missing_programs()
VENV = Path(sys.executable).parent.parent
#: Dask forgets a lost worker's job this long after it left (15 s by default), then the
#: keeper (every keep_seconds) asks Slurm for a new one.
FAST_REPLACE = {"DASK_DISTRIBUTED__DEPLOY__LOST_WORKER_TIMEOUT": "2s"}


@pytest.fixture(scope="module")
def slurm(tmp_path_factory: pytest.TempPathFactory):
    if MISSING:
        pytest.skip(f"Slurm is not installed here ({', '.join(MISSING)} missing; tools/system-deps.sh "
                    "installs slurmctld slurmd slurm-client munge)")
    cluster = minicluster.MiniSlurm(tmp_path_factory.mktemp("slurm"), nodes=("n1", "n2", "n3"), cpus=2)
    try:
        cluster.start()
    except minicluster.SlurmStartError as exc:
        pytest.fail(f"the Slurm cluster did not start: {exc}")
    yield cluster
    cluster.stop()
    # no daemon (named by its config folder) and no job's process (SLURM_CONF in its
    # environment: the Dask workers) outlives the cluster
    left = [p for p in Path("/proc").iterdir()
            if p.name.isdigit() and (str(cluster.root) in _read(p / "cmdline") or str(cluster.conf) in _read(p / "environ"))]
    assert not left, f"processes of the test cluster left: {[_read(p / 'cmdline') for p in left]}"


def _read(path: Path) -> str:
    try:
        return path.read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The demo input (3000 segments, 32^3, 8 blocks) and its store from run_job, here."""
    from avrcl.io.generate import generate
    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import run_job

    root = Path(tmp_path_factory.mktemp("slurm-demo"))
    generate("vortex-spirals", 3000, 1, root / "demo.npy")
    run_job(job_from_dict(demo_spec(), root), workers=1)
    pocl = Path(tmp_path_factory.mktemp("slurm-pocl"))
    # The kernels this process just built (or found) in its PoCL cache, copied to the
    # caches the Slurm jobs will use: the tests time Slurm, not five cold compiles
    # (~25 s each here). Without a POCL_CACHE_DIR of its own the jobs compile cold.
    if os.environ.get("POCL_CACHE_DIR") and Path(os.environ["POCL_CACHE_DIR"]).is_dir():
        for name in ("slot-0", "slot-1", "pre", "dask-0", "dask-1", "walltime/slot-0", "walltime/slot-1"):
            shutil.copytree(os.environ["POCL_CACHE_DIR"], pocl / name)
    return {"input": root / "demo.npy", "store": tree_bytes(root / "demo.avr"), "pocl": pocl}


def _root(tmp_path: Path, demo: dict, *folders: str) -> Path:
    for f in folders:
        (tmp_path / f).mkdir(parents=True)
        os.link(demo["input"], tmp_path / f / "demo.npy")
    return tmp_path


def _slurm_config(root: Path, demo: dict, **cluster) -> dict:
    return {"server": {"state_dir": str(root / "state"), "data_roots": [str(root)], "token_env": "AVRCL_TOKEN"},
            "scheduler": {"executor": "slurm", "workers": 2, "poll_seconds": 0.05, "commit_interval": 0.2},
            # a whole node (2 CPUs) per worker job: one runs on n1, the other on n2 (n3 is
            # the walltime test's)
            "cluster": {"name": "avrcl-worker", "cores": 2, "memory": "1GB", "walltime": "00:10:00", "keep_seconds": 1,
                        "job_extra_directives": ["--exclude=n3"],
                        "log_directory": str(root / "worker-logs"), "pocl_cache_dir": str(demo["pocl"]),
                        "scheduler_options": {"host": "127.0.0.1", "dashboard_address": ":0"}, **cluster}}


def _squeue(slurm) -> dict[str, tuple[str, str, str]]:
    """Job id -> (name, state, node) for every job in the queue."""
    out = slurm.run("squeue", "-h", "-o", "%i|%j|%T|%N").stdout
    return {i: (n, s, node) for i, n, s, node in (ln.split("|") for ln in out.splitlines())}


def _sacct(slurm) -> dict[str, tuple[str, str]]:
    """Job id -> (name, state) from the job-completion log (``sacct -c``; no slurmdbd)."""
    out = slurm.run("sacct", "-c", "-n", "-P", "-o", "jobid,jobname,state").stdout
    return {i: (n, s) for i, n, s in (ln.split("|")[:3] for ln in out.splitlines() if ln.count("|") >= 2)}


def _workers_running(svc: ServiceProcess, slurm, n: int) -> dict[str, str]:
    """Wait until ``n`` worker jobs run and their Dask workers are connected."""
    seen: dict = {}

    def ready():
        seen["scheduler"] = sched = svc.http.get("/healthz").json()["scheduler"]
        jobs = sched.get("worker_jobs", {})
        seen["squeue"] = q = _squeue(slurm)
        running = {w: j for w, j in jobs.items() if q.get(j, ("", "", ""))[1] == "RUNNING"}
        return sched.get("threads") == n and len(running) == n and running

    try:
        return wait_for(ready, 90, f"{n} Slurm worker jobs running and connected", poll=0.3)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; last seen {seen}\n{svc.log.read_text()[-3000:]}") from None


def _submit(svc: ServiceProcess, folder: Path) -> str:
    r = svc.http.post("/jobs", json={"spec": demo_spec(), "base_dir": str(folder)})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _verify(store: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "avrcl", "info", "--verify", str(store)], capture_output=True,
                       text=True, env=python_env(), timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_pocl_cache_slots_are_one_per_running_job(tmp_path: Path) -> None:
    """The worker-job prologue (as dask-jobqueue writes it into the job script): two jobs
    at once on a node get slot-0 and slot-1; the next job after them reuses slot-0."""
    from avrcl.service.executors import pocl_prologue

    script = "\n".join([*pocl_prologue(str(tmp_path / "pocl")), 'echo "$POCL_CACHE_DIR"', "read -r _"])
    a, b = (subprocess.Popen(["bash", "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            for _ in range(2))
    try:
        got = {a.stdout.readline().strip(), b.stdout.readline().strip()}  # both hold their slot now
    finally:
        for p in (a, b):
            p.communicate("\n", timeout=10)
    assert got == {str(tmp_path / "pocl" / "slot-0"), str(tmp_path / "pocl" / "slot-1")}
    third = subprocess.run(["bash", "-c", script], input="\n", capture_output=True, text=True, timeout=10)
    assert third.stdout.strip() == str(tmp_path / "pocl" / "slot-0")


@pytest.mark.slow
def test_slurm_executor_runs_blocks_in_worker_jobs_and_survives_scancel(tmp_path: Path, slurm, demo: dict,
                                                                        walltime_job: dict) -> None:
    root = _root(tmp_path, demo, "clean", "cancelled")
    # each block sleeps 0.3 s in its worker first: a "mid-job" for the scancel below
    svc = ServiceProcess(root, _slurm_config(root, demo),
                         env={**slurm.env, **FAST_REPLACE, "AVRCL_SERVICE_BLOCK_DELAY": "0.3"}).start()
    try:
        # 1. a clean job, every block on the two Slurm workers (the service asks for
        # them when it takes its first job, and keeps them)
        j = svc.wait(_submit(svc, root / "clean"), timeout=120)
        assert j["state"] == "done" and j["blocks_done"] == 8, j
        jobs = _workers_running(svc, slurm, 2)
        q = _squeue(slurm)
        assert {q[j][0] for j in jobs.values()} == {"avrcl-worker"}, q
        assert {q[j][2] for j in jobs.values()} == {"n1", "n2"}, q  # a node each
        assert q[next(iter(walltime_job["first"]))][2] == "n3"  # the walltime test's, running meanwhile
        assert tree_bytes(root / "clean" / "demo.avr") == demo["store"]
        # the two worker jobs' prologues took a PoCL cache slot each (held side by side)
        assert sorted(p.name for p in demo["pocl"].glob("slot-*.lock")) == ["slot-0.lock", "slot-1.lock"]
        # 2. one worker job cancelled while blocks run: the job still finishes, identical
        jid = _submit(svc, root / "cancelled")
        wait_for(lambda: (x := svc.job(jid))["blocks"]["running"] > 0 and x["blocks_done"] >= 1, 90,
                 "blocks to run", poll=0.05)
        victim = sorted(jobs.values())[0]
        slurm.run("scancel", victim)
        j = svc.wait(jid, timeout=120)
        assert j["state"] == "done", j
        assert tree_bytes(root / "cancelled" / "demo.avr") == demo["store"]
        _verify(root / "cancelled" / "demo.avr")
        # the keeper asked Slurm for a worker job in the cancelled one's place
        after = _workers_running(svc, slurm, 2)
        assert victim not in after.values() and len(set(after.values()) - set(jobs.values())) == 1, (jobs, after)
        health = svc.http.get("/healthz").json()["scheduler"]
        assert health["executor"] == "slurm" and health["jobs_replaced"] >= 1, health
    finally:
        svc.stop()
    # the service's stop cancelled its worker jobs; the completion log has them all
    wait_for(lambda: not set(after.values()) & set(_squeue(slurm)), 60, "the worker jobs to leave the queue")
    done = _sacct(slurm)
    assert done[victim] == ("avrcl-worker", "CANCELLED"), done
    assert all(done[i][0] == "avrcl-worker" for i in {*jobs.values(), *after.values()}), done


@pytest.mark.slow
def test_a_worker_job_slurm_refuses_is_a_clear_executor_error(tmp_path: Path, slurm, demo: dict) -> None:
    root = _root(tmp_path, demo, "data")
    # Up but degraded (503) as soon as the executor's check of the worker job fails, which
    # may come before the first /healthz: either answer means it started.
    svc = ServiceProcess(root, _slurm_config(root, demo, memory="64GB", name="refused-worker"),
                         env=slurm.env).start(answers=(200, 503))
    try:
        _submit(svc, root / "data")
        err = wait_for(lambda: svc.http.get("/healthz").json()["scheduler"]["executor_error"], 60,
                       "the executor error in /healthz", poll=0.2)
    finally:
        svc.stop()
    assert "Slurm refuses the worker job" in err and "Requested node configuration is not available" in err, err
    assert "refused-worker" not in {n for n, _, _ in _squeue(slurm).values()} | {n for n, _ in _sacct(slurm).values()}


@pytest.mark.slow
def test_a_failed_sbatch_is_tried_again(tmp_path: Path, slurm, demo: dict) -> None:
    """``sbatch`` fails for the first worker job (a busy controller): dask-jobqueue
    logs it, and the worker job is submitted again (the next rescale: the cluster's
    own or the keeper's); the job runs on it."""
    shims = tmp_path / "shims"
    shims.mkdir()
    real = subprocess.run(["bash", "-c", "command -v sbatch"], capture_output=True, text=True).stdout.strip()
    (shims / "sbatch").write_text(f"""#!/bin/bash
echo "sbatch $*" >> {tmp_path}/calls
if [ "$1" != --test-only ] && [ ! -e {tmp_path}/failed-once ]; then
  touch {tmp_path}/failed-once; echo "sbatch: error: Socket timed out on send/recv operation" >&2; exit 1
fi
exec {real} "$@"
""")
    (shims / "sbatch").chmod(0o755)
    root = _root(tmp_path, demo, "data")
    svc = ServiceProcess(root, _slurm_config(root, demo, jobs=1),
                         env={**slurm.env, "PATH": f"{shims}:{os.environ['PATH']}"}).start()
    try:
        j = svc.wait(_submit(svc, root / "data"), timeout=120)
        health = svc.http.get("/healthz").json()["scheduler"]
    finally:
        svc.stop()
    assert (tmp_path / "failed-once").exists() and j["state"] == "done", j
    assert len(health["worker_jobs"]) == 1 and health["worker_jobs"]["SLURMCluster-0"] not in ("", "None"), health
    calls = (tmp_path / "calls").read_text().splitlines()
    assert len([c for c in calls if "--test-only" not in c]) == 2, calls  # failed, then submitted again
    assert tree_bytes(root / "data" / "demo.avr") == demo["store"]


@pytest.fixture(scope="module")
def walltime_job(tmp_path_factory: pytest.TempPathFactory, slurm, demo: dict):
    """A service whose one worker job (on n3) has ``walltime = "00:01:00"``, and a job on
    it that outlasts that: each block sleeps 12 s first (8 blocks, ~100 s). Slurm's time
    limits have a resolution of one minute and slurmctld checks them every 30 s, so
    the worker job ends 60-90 s in. The first slow test asks for this fixture, so the
    minute passes while the other tests run; the walltime test, last, checks it."""
    root = _root(tmp_path_factory.mktemp("walltime"), demo, "data")
    cfg = _slurm_config(root, demo, walltime="00:01:00", jobs=1, job_extra_directives=["--nodelist=n3"],
                        pocl_cache_dir=str(demo["pocl"] / "walltime"))
    svc = ServiceProcess(root, cfg, env={**slurm.env, **FAST_REPLACE, "AVRCL_SERVICE_BLOCK_DELAY": "12"}).start()
    try:
        jid = _submit(svc, root / "data")
        first = set(_workers_running(svc, slurm, 1).values())
        yield {"svc": svc, "jid": jid, "root": root, "first": first}
    finally:
        svc.stop()


@pytest.mark.slow
def test_deploy_dask_sbatch_script_as_written_with_the_service(tmp_path: Path, slurm, demo: dict) -> None:
    """``sbatch deploy/slurm/avrcl-dask.sbatch``: the script unchanged, its 16 cores and
    32G per task lowered on the command line to what this cluster has (two nodes, one
    task each); the service connects to its scheduler file with ``executor = "dask"``."""
    root = _root(tmp_path, demo, "data")
    sched_file = tmp_path / "dask-scheduler.json"
    env = {**slurm.env, "AVRCL_VENV": str(VENV), "AVRCL_SCHEDULER_FILE": str(sched_file),
           "AVRCL_POCL_CACHE_DIR": str(demo["pocl"] / "dask")}
    r = subprocess.run(["sbatch", "--parsable", "--cpus-per-task=1", "--mem=500M", "--exclude=n3", f"--chdir={tmp_path}",
                        str(SLURM_DIR / "avrcl-dask.sbatch")], capture_output=True, text=True,
                       env=python_env(env), timeout=30)
    assert r.returncode == 0, r.stderr
    batch = r.stdout.strip().split(";")[0]
    log = tmp_path / f"avrcl-dask-{batch}.log"
    try:
        wait_for(lambda: sched_file.exists() and sched_file.stat().st_size > 0
                 or (_squeue(slurm).get(batch) is None and pytest.fail(_tail(log))), 60, "the scheduler file")
        from distributed import Client

        with Client(scheduler_file=str(sched_file), timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
            names = sorted(w["name"] for w in c.scheduler_info()["workers"].values())
        assert names == [f"avrcl-{batch}-0", f"avrcl-{batch}-1"], names
        assert _squeue(slurm)[batch][2] == "n[1-2]"
        cfg = _slurm_config(root, demo)
        cfg["scheduler"].update(executor="dask", dask_scheduler=str(sched_file))
        del cfg["cluster"]
        svc = ServiceProcess(root, cfg, env=slurm.env).start()
        try:
            j = svc.wait(_submit(svc, root / "data"), timeout=120)
        finally:
            svc.stop()
    finally:
        slurm.run("scancel", batch, check=False)
        wait_for(lambda: batch not in _squeue(slurm), 60, "the Dask batch job to end")
    assert j["state"] == "done", (j, _tail(log))
    assert tree_bytes(root / "data" / "demo.avr") == demo["store"]


@pytest.mark.slow
def test_deploy_preprocess_sbatch_script_runs_one_job_file(tmp_path: Path, slurm, demo: dict) -> None:
    """``sbatch deploy/slurm/avrcl-preprocess.sbatch JOB.toml``: avrcl without the service,
    as a batch job (cores and memory lowered on the command line, as above)."""
    import tomli_w

    data = _root(tmp_path, demo, "data") / "data"
    (data / "job.toml").write_text(tomli_w.dumps(demo_spec()))
    env = {**slurm.env, "AVRCL_VENV": str(VENV), "AVRCL_WORKERS": "1", "AVRCL_POCL_CACHE_DIR": str(demo["pocl"] / "pre")}
    r = subprocess.run(["sbatch", "--parsable", "--wait", "--cpus-per-task=2", "--mem=500M", "--exclude=n3",
                        f"--chdir={tmp_path}",
                        str(SLURM_DIR / "avrcl-preprocess.sbatch"), str(data / "job.toml")],
                       capture_output=True, text=True, env=python_env(env), timeout=180)
    batch = r.stdout.strip().split(";")[0]
    log = _tail(tmp_path / f"avrcl-preprocess-{batch}.log")
    assert r.returncode == 0, (r.stderr, log)
    assert f"avrcl-preprocess: job {batch} on n" in log
    assert tree_bytes(data / "demo.avr") == demo["store"]
    wait_for(lambda: batch in _sacct(slurm), 30, "the batch job in the completion log")
    assert _sacct(slurm)[batch] == ("avrcl-preprocess", "COMPLETED")


@pytest.mark.slow
def test_worker_job_past_its_walltime_is_replaced_and_the_job_finishes(slurm, demo: dict, walltime_job: dict) -> None:
    svc, first = walltime_job["svc"], walltime_job["first"]
    j = svc.wait(walltime_job["jid"], timeout=240)
    health = svc.http.get("/healthz").json()["scheduler"]
    assert j["state"] == "done", j
    assert tree_bytes(walltime_job["root"] / "data" / "demo.avr") == demo["store"]
    assert health["jobs_replaced"] >= 1 and not first & set(health["worker_jobs"].values()), (first, health)
    wait_for(lambda: first.issubset(_sacct(slurm)), 30, "the first worker job in the completion log")
    assert {_sacct(slurm)[i][1] for i in first} == {"TIMEOUT"}


def _tail(path: Path, n: int = 40) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-n:]) if path.exists() else f"({path} missing)"


def test_cluster_config_keys_are_checked(tmp_path: Path) -> None:
    from avrcl.service.config import ConfigError, config_from_dict

    base = {"server": {"data_roots": [str(tmp_path)]}, "scheduler": {"executor": "slurm"}}
    ok = config_from_dict({**base, "cluster": {"jobs": 3, "pocl_cache_dir": "pocl", "env": {"OMP_NUM_THREADS": 1},
                                               "adapt": {"minimum": 0, "maximum": 4}}}, tmp_path)
    assert ok.cluster["pocl_cache_dir"] == str(tmp_path / "pocl") and ok.cluster["jobs"] == 3
    for bad, msg in (({"jobs": 0}, "jobs must be an integer >= 1"), ({"adapt": {"most": 3}}, "adapt must be"),
                     ({"env": {"A B": "x"}}, "is not a variable name"), ({"keep_seconds": 0}, "keep_seconds"),
                     ({"pocl_cache_dir": 'a"b'}, "pocl_cache_dir must be a path")):
        with pytest.raises(ConfigError, match=msg):
            config_from_dict({**base, "cluster": bad}, tmp_path)
    from avrcl.service.executors import jobqueue_kwargs

    kw = jobqueue_kwargs("slurm", {"partition": "debug", "job_extra": ["--exclusive"], "env": {"X": "a b"},
                                   "cores": 4, "jobs": 2, "keep_seconds": 3})
    assert kw["queue"] == "debug" and kw["job_extra_directives"] == ["--exclusive"] and kw["python"] == sys.executable
    assert "export X='a b'" in kw["job_script_prologue"] and "jobs" not in kw and "keep_seconds" not in kw
    assert json.dumps(kw)  # plain values only: what dask-jobqueue writes into the job script
