"""deploy/: the systemd unit (systemd-analyze verify), the Slurm script (run through fake
sbatch/srun/dask shims), the dask-jobqueue factory and config (a fake sbatch receives
the job scripts), and the sample service config (loaded and served)."""

from __future__ import annotations

import configparser
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import httpx
import yaml
from avrcl.service.config import load_config
from avrcl.service.executors import jobqueue_kwargs, make_jobqueue_cluster, pocl_prologue
from avrcl.service.server import build_service
from test_service_fakes import LiveServer, wait_for

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
BIN = Path(sys.executable).parent


def _unit(tmp_path: Path) -> Path:
    text = (DEPLOY / "systemd" / "avrcl.service").read_text()
    assert "ExecStart=/opt/avrcl/venv/bin/avrcl serve --config /etc/avrcl/service.toml" in text
    # verify checks that ExecStart's program exists: point it at this venv's avrcl
    out = tmp_path / "avrcl.service"
    out.write_text(text.replace("/opt/avrcl/venv/bin/avrcl", str(BIN / "avrcl")))
    return out


def test_systemd_unit_verifies_and_says_what_we_mean(tmp_path: Path) -> None:
    unit = _unit(tmp_path)
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # keys are case-sensitive in systemd
    cp.read(unit)
    svc = cp["Service"]
    assert svc["KillMode"] == "mixed" and svc["KillSignal"] == "SIGTERM"  # graceful hand-back first
    assert svc["Restart"] == "on-failure" and svc["StateDirectory"] == "avrcl"
    assert svc["User"] == "avrcl" and svc["NoNewPrivileges"] == "yes"
    assert "/srv/avrcl" in svc["ReadWritePaths"]  # the sample config's data root
    assert cp["Install"]["WantedBy"] == "multi-user.target"
    analyze = shutil.which("systemd-analyze")
    assert analyze, "systemd-analyze is needed to verify the unit (Debian: apt-get install systemd)"
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on mere warnings (an unknown KillMode value, say): demand silence too
    assert r.returncode == 0 and r.stderr.strip() == "" and r.stdout.strip() == "", r.stderr + r.stdout


def test_systemd_verify_catches_a_broken_unit(tmp_path: Path) -> None:
    unit = _unit(tmp_path)
    unit.write_text(unit.read_text().replace("KillMode=mixed", "KillMode=sideways"))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert "sideways" in r.stderr  # the check above would fail on this unit


def _shim(path: Path, body: str) -> None:
    path.write_text("#!/usr/bin/env bash\nset -euo pipefail\n" + body)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


def test_slurm_script_starts_scheduler_and_one_worker_per_task(tmp_path: Path) -> None:
    shims, venv, log = tmp_path / "shims", tmp_path / "venv" / "bin", tmp_path / "calls.log"
    shims.mkdir()
    venv.mkdir(parents=True)
    # sbatch: read the #SBATCH lines like Slurm, run the script as the batch step
    _shim(shims / "sbatch", f"""
script="$1"
nodes=$(sed -n 's/^#SBATCH --nodes=//p' "$script")
per_node=$(sed -n 's/^#SBATCH --ntasks-per-node=//p' "$script")
cpus=$(sed -n 's/^#SBATCH --cpus-per-task=//p' "$script")
echo "sbatch nodes=$nodes per_node=$per_node cpus=$cpus" >> {log}
export SLURM_JOB_ID=4242 SLURM_NTASKS=$((nodes * per_node)) SLURM_CPUS_PER_TASK=$cpus
bash "$script"
""")
    # srun: run the step once per task, SLURM_PROCID set, like a real srun would
    _shim(shims / "srun", f"""
n=1
while [ "$1" != "bash" ]; do
  case "$1" in --ntasks=*) n="${{1#--ntasks=}}";; esac
  echo "srun option $1" >> {log}
  shift
done
for ((i = 0; i < n; i++)); do SLURM_PROCID=$i "$@"; done
""")
    # dask: the scheduler writes its file, a worker records what it was given
    _shim(venv / "dask", f"""
echo "dask $* POCL_CACHE_DIR=${{POCL_CACHE_DIR:-}} POCL_MAX_PTHREAD_COUNT=${{POCL_MAX_PTHREAD_COUNT:-}}" >> {log}
if [ "$1" = scheduler ]; then
  while [ "$1" != --scheduler-file ]; do shift; done
  echo '{{"address": "tcp://127.0.0.1:8786"}}' > "$2"
  exec sleep 30
fi
""")
    env = {**os.environ, "PATH": f"{shims}:{os.environ['PATH']}", "AVRCL_VENV": str(tmp_path / "venv"),
           "AVRCL_SCHEDULER_FILE": str(tmp_path / "sched" / "scheduler.json"), "TMPDIR": str(tmp_path / "node")}
    r = subprocess.run(["sbatch", str(DEPLOY / "slurm" / "avrcl-dask.sbatch")], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "scheduler up" in r.stdout
    calls = log.read_text().splitlines()
    assert calls[0] == "sbatch nodes=2 per_node=1 cpus=16"
    sched = [c for c in calls if c.startswith("dask scheduler")]
    workers = [c for c in calls if c.startswith("dask worker")]
    assert len(sched) == 1 and f"--scheduler-file {tmp_path}/sched/scheduler.json" in sched[0]
    assert len(workers) == 2  # two nodes x one task
    for i, w in enumerate(workers):
        assert f"--scheduler-file {tmp_path}/sched/scheduler.json" in w and "--nthreads 1" in w
        assert f"--name avrcl-4242-{i}" in w
        assert f"POCL_CACHE_DIR={tmp_path}/node/avrcl-pocl-4242-{i}" in w  # node-local, per worker
        assert "POCL_MAX_PTHREAD_COUNT=16" in w
        assert (tmp_path / "node" / f"avrcl-pocl-4242-{i}").is_dir()
    assert "srun option --ntasks=2" in calls and "srun option --cpus-per-task=16" in calls


def test_jobqueue_factory_submits_worker_jobs_with_the_pocl_prologue(tmp_path: Path, monkeypatch) -> None:
    import dask.config

    shims = tmp_path / "shims"
    shims.mkdir()
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    # dask-jobqueue runs `sbatch SCRIPT` and reads the job id from its output
    # (avrcl first asks `sbatch --test-only SCRIPT` whether Slurm would take the job)
    _shim(shims / "sbatch", f'if [ "$1" = --test-only ]; then echo "$2" >> {tmp_path}/test-only.log; exit 0; fi\n'
                            f'cp "$1" "$(mktemp {scripts}/job.XXXXXX)"\necho "Submitted batch job $$"\n')
    _shim(shims / "scancel", f'echo "$@" >> {tmp_path}/scancel.log\n')
    _shim(shims / "squeue", "exit 0\n")
    monkeypatch.setenv("PATH", f"{shims}:{os.environ['PATH']}")
    conf = yaml.safe_load((DEPLOY / "dask-jobqueue.yaml").read_text())
    assert jobqueue_kwargs("slurm", {})["processes"] == 1  # no jobqueue.yaml: one process per job
    pbs = jobqueue_kwargs("pbs", {"cores": 8, "memory": "16GiB"})
    assert pbs["cores"] == 1 and pbs["resource_spec"] == "select=1:ncpus=8:mem=16384MB"
    with dask.config.set(conf):
        kw = jobqueue_kwargs("slurm", {"jobs": 2, "queue": "compute"})
        assert "processes" not in kw  # the yaml says 1; avrcl fills it in only when nothing does
        assert kw["queue"] == "compute" and "jobs" not in kw
        assert "export POCL_MAX_PTHREAD_COUNT=16" in kw["job_script_prologue"]
        cluster = make_jobqueue_cluster("slurm", {"jobs": 2, "queue": "compute",
                                                  "scheduler_options": {"host": "127.0.0.1",
                                                                        "dashboard_address": None}})
        try:
            wait_for(lambda: len(list(scripts.iterdir())) == 2, 60, "two sbatch calls", poll=0.1)
            script = next(scripts.iterdir()).read_text()
        finally:
            cluster.close()
    assert (tmp_path / "test-only.log").read_text().count("\n") == 1  # checked once, before the jobs
    assert "#SBATCH -p compute" in script and "#SBATCH --cpus-per-task=16" in script
    assert "#SBATCH -J avrcl-worker" in script
    assert all(line in script for line in pocl_prologue())  # a node-local PoCL cache slot per job
    assert "export POCL_MAX_PTHREAD_COUNT=16" in script
    assert "module load python/3.11" in script  # the yaml's own prologue is kept
    assert "distributed.cli.dask_worker" in script
    assert "--nthreads 1 " in script  # one block at a time per worker process ...
    assert "#SBATCH --cpus-per-task=16" in script  # ... on all the cores booked


def test_sample_config_loads_and_serves(tmp_path: Path) -> None:
    text = (DEPLOY / "service.toml").read_text()
    assert "/srv/avrcl/data" in text and "/var/lib/avrcl" in text
    (tmp_path / "data").mkdir()
    cfg_path = tmp_path / "service.toml"
    cfg_path.write_text(text.replace("/srv/avrcl/data", str(tmp_path / "data"))
                        .replace("/var/lib/avrcl", str(tmp_path / "state")))
    cfg = load_config(cfg_path)
    assert cfg.host == "127.0.0.1" and cfg.port == 8642 and cfg.executor == "local"
    assert cfg.roots == (tmp_path / "data",) and cfg.database_path == tmp_path / "state" / "jobs.sqlite"
    assert cfg.limits.max_input_bytes == 2**40 and cfg.limits.max_request_bytes == 2**20
    assert cfg.max_attempts == 3 and cfg.lease_seconds == 30.0 and cfg.cluster == {}
    app, db, scheduler = build_service(cfg, start_scheduler=False)
    with LiveServer(app) as live:
        h = httpx.get(live.url + "/healthz").json()
    assert h["status"] == "ok" and h["database"] == str(tmp_path / "state" / "jobs.sqlite")
    tok = tmp_path / "state" / "token"
    assert tok.exists() and stat.S_IMODE(tok.stat().st_mode) == 0o600
