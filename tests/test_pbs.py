"""The service's ``executor = "pbs"`` end to end, on a stand-in PBS: ``qsub`` and ``qdel``
scripts that run each submitted job script on this host at once, as a PBS server with a
free node would, and kill its processes. No PBS server is packaged for Debian, so this
checks avrcl's side of PBS, not PBS: dask-jobqueue's ``PBSCluster`` writes the job
scripts from the ``[cluster]`` table (``#PBS -l select=1:ncpus=N:mem=...``, the PoCL
prologue, ``POCL_MAX_PTHREAD_COUNT``), submits them with ``qsub`` and reads the job id
from its output; the blocks voxelize in those workers, the store is byte for byte the
one ``run_job`` makes locally; a worker job ``qdel``-ed mid-job is replaced and the job
finishes identical; the service's stop ``qdel``-s its workers and none outlives it.
"""

from __future__ import annotations

import os
import signal
import stat
import subprocess
from pathlib import Path

import pytest
from test_service_e2e import ServiceProcess
from test_service_fakes import tree_bytes, wait_for
from test_slurm import FAST_REPLACE, _root, _submit, _verify
from test_slurm import demo as demo  # noqa: F401 (a fixture: the demo input and its local store)

pytestmark = pytest.mark.opencl  # the demo store and the workers' blocks need a device

#: qsub SCRIPT: a job id (``N.fakepbs``, as PBS prints ``N.server``), the script copied (dask-jobqueue deletes its
#: temporary file once qsub returns) and started in a session of its own with PBS's
#: variables; its pid kept for qdel. Serialised with flock: the cluster submits at once.
QSUB = r"""#!/usr/bin/env bash
set -euo pipefail
d="$FAKEPBS_DIR"
exec 9>"$d/lock"; flock 9
n=$(( $(cat "$d/seq" 2>/dev/null || echo 0) + 1 )); echo "$n" > "$d/seq"
id="$n.fakepbs"
cp "$1" "$d/$id.sh"
(cd "$d" && PBS_JOBID="$id" PBS_O_WORKDIR="$PWD" exec setsid bash "$d/$id.sh" > "$d/$id.out" 2>&1 < /dev/null) &
echo $! > "$d/$n.pid"
echo "$id"
"""
#: qdel ID...: the job's session killed, as PBS kills a deleted job's processes. Like PBS
#: it takes the id with or without the server's suffix (dask-jobqueue keeps the number).
QDEL = r"""#!/usr/bin/env bash
d="$FAKEPBS_DIR"
for id in "$@"; do
  pid=$(cat "$d/${id%%.*}.pid" 2>/dev/null) || { echo "qdel: Unknown Job Id $id" >&2; exit 1; }
  kill -TERM -- "-$pid" 2>/dev/null || true
  echo "$id" >> "$d/deleted"
done
"""


@pytest.fixture
def fakepbs(tmp_path: Path) -> Path:
    d = tmp_path / "pbs"
    d.mkdir()
    for name, text in (("qsub", QSUB), ("qdel", QDEL)):
        (d / name).write_text(text)
        (d / name).chmod((d / name).stat().st_mode | stat.S_IXUSR)
    yield d
    for pid_file in d.glob("*.pid"):  # nothing outlives the test, whatever failed
        try:
            os.killpg(int(pid_file.read_text()), signal.SIGKILL)
        except (ProcessLookupError, PermissionError, ValueError):
            pass


def _alive(pid: int) -> bool:
    try:
        os.killpg(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _config(root: Path, demo: dict) -> dict:
    return {"server": {"state_dir": str(root / "state"), "data_roots": [str(root)], "token_env": "AVRCL_TOKEN"},
            "scheduler": {"executor": "pbs", "workers": 2, "poll_seconds": 0.05, "commit_interval": 0.2},
            "cluster": {"name": "avrcl-worker", "cores": 1, "memory": "1GB", "walltime": "00:10:00", "keep_seconds": 1,
                        "queue": "workq", "log_directory": str(root / "worker-logs"),
                        "pocl_cache_dir": str(demo["pocl"]),
                        "scheduler_options": {"host": "127.0.0.1", "dashboard_address": ":0"}}}


@pytest.mark.slow
def test_pbs_executor_runs_blocks_in_worker_jobs_and_survives_qdel(tmp_path: Path, fakepbs: Path, demo: dict) -> None:
    root = _root(tmp_path, demo, "clean", "deleted")
    env = {**FAST_REPLACE, "AVRCL_SERVICE_BLOCK_DELAY": "0.3", "FAKEPBS_DIR": str(fakepbs),
           "PATH": f"{fakepbs}{os.pathsep}{os.environ['PATH']}"}
    svc = ServiceProcess(root, _config(root, demo), env=env).start()
    try:
        # 1. a clean job, every block in the two PBS worker jobs
        j = svc.wait(_submit(svc, root / "clean"), timeout=120)
        assert j["state"] == "done" and j["blocks_done"] == 8, j
        sched = wait_for(lambda: (s := svc.http.get("/healthz").json()["scheduler"])["threads"] == 2 and s, 60,
                         "two PBS workers connected")
        assert sched["executor"] == "pbs", sched
        jobs = dict(sched["worker_jobs"])
        assert sorted(jobs.values()) == ["1", "2"], jobs  # the numbers of the ids qsub printed
        assert tree_bytes(root / "clean" / "demo.avr") == demo["store"]
        # the job scripts as PBSCluster wrote them from [cluster]
        script = (fakepbs / "1.fakepbs.sh").read_text()
        for line in ("#PBS -N avrcl-worker", "#PBS -q workq", "#PBS -l select=1:ncpus=1:mem=953MB",
                     "#PBS -l walltime=00:10:00", "export POCL_MAX_PTHREAD_COUNT=1"):
            assert line in script.splitlines(), (line, script)
        assert str(demo["pocl"]) in script and "--no-nanny" in script, script
        # 2. one worker job deleted while blocks run: the job still finishes, identical,
        # and the keeper asks for a job in its place
        jid = _submit(svc, root / "deleted")
        wait_for(lambda: (x := svc.job(jid))["blocks"]["running"] > 0 and x["blocks_done"] >= 1, 90,
                 "blocks to run", poll=0.05)
        victim = sorted(jobs.values())[0]
        subprocess.run([str(fakepbs / "qdel"), victim], env={**os.environ, "FAKEPBS_DIR": str(fakepbs)}, check=True)
        j = svc.wait(jid, timeout=120)
        assert j["state"] == "done", j
        assert tree_bytes(root / "deleted" / "demo.avr") == demo["store"]
        _verify(root / "deleted" / "demo.avr")
        after = wait_for(lambda: (w := svc.http.get("/healthz").json()["scheduler"]["worker_jobs"])
                         and victim not in w.values() and len(w) == 2 and w, 60, "a worker job in the deleted one's place")
        assert set(after.values()) - set(jobs.values()) == {"3"}, (jobs, after)
        assert svc.http.get("/healthz").json()["scheduler"]["jobs_replaced"] >= 1
    finally:
        svc.stop()
    # the service's stop deleted its worker jobs (qdel), and their processes are gone
    pids = [int(p.read_text()) for p in fakepbs.glob("*.pid")]
    assert len(pids) == 3, pids
    wait_for(lambda: not any(_alive(pid) for pid in pids), 30, "the worker jobs' processes to end")
    deleted = set((fakepbs / "deleted").read_text().split())
    assert set(after.values()) <= deleted, (after, deleted)
