#!/usr/bin/env python3
"""A real one-host Slurm cluster in a folder: munged, slurmctld and one slurmd per node name.

What ``tests/test_slurm.py`` and ``benchmarks/bench_slurm.py`` start, and what a user
can start by hand to try ``executor = "slurm"`` or the scripts beside this file on a
laptop (Debian's ``slurm-wlm``: ``slurmctld slurmd slurm-client munge``, see
``tools/system-deps.sh``)::

    python deploy/slurm/minicluster.py /tmp/slurm      # prints `export SLURM_CONF=...`, Ctrl-C stops it

Everything lives under the folder: a generated munge key and munged's socket (the
cluster's ``AuthInfo=socket=...``), ``slurm.conf``, the controller's state, the
spool and log of each node, the job-completion log. The daemons run in the
foreground (``-D``) as children of this process, as root (``SlurmUser=root``), without
cgroups (``ProctrackType=proctrack/pgid``, ``TaskPlugin=task/none``): what a
container without systemd allows. ``proctrack/pgid``, not ``linuxproc``: linuxproc
finds a job's processes by their parent, so a Dask worker whose job shell died
first (a cancel while the worker was still closing) was reparented, missed by the
SIGKILL after ``KillWait`` and left running; pgid kills the job's process group.
Several node names on one host (``NodeName=n1 ... Port=...``, ``slurmd -N n1``),
``CPUs`` each, one partition ``debug``. There is
no slurmdbd: ``sacct -c`` (``--completion``) reads ``JobCompType=jobcomp/filetxt``'s
log instead of an accounting database.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

#: The programs a cluster needs (Debian: slurmctld, slurmd, slurm-client, munge).
PROGRAMS = ("munged", "mungekey", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo", "scancel", "sacct")


class SlurmStartError(RuntimeError):
    """A daemon of the cluster did not come up; the message carries the daemons' logs."""


def missing_programs() -> list[str]:
    """The programs of :data:`PROGRAMS` not on PATH (also /usr/sbin, where Debian puts the daemons)."""
    path = os.environ.get("PATH", "") + os.pathsep + "/usr/sbin:/sbin"
    return [p for p in PROGRAMS if shutil.which(p, path=path) is None]


def _program(name: str) -> str:
    found = shutil.which(name, path=os.environ.get("PATH", "") + os.pathsep + "/usr/sbin:/sbin")
    if found is None:
        raise SlurmStartError(f"{name} is not installed (Debian: apt-get install slurmctld slurmd slurm-client munge)")
    return found


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


class MiniSlurm:
    """munged + slurmctld + ``len(nodes)`` slurmd, all under ``root``; :meth:`start`,
    :meth:`stop` (cancels every job, waits for them, then ends the daemons), or use it
    as a context manager. :attr:`env` is the environment a Slurm client needs
    (``SLURM_CONF``)."""

    def __init__(self, root: str | Path, nodes: tuple[str, ...] = ("n1", "n2"), cpus: int = 2,
                 memory_mb: int = 2000, kill_wait: int = 2, cluster: str = "avrcl",
                 proctrack: str = "proctrack/pgid") -> None:
        self.root = Path(root).resolve()
        self.nodes = tuple(nodes)
        self.cpus, self.memory_mb, self.kill_wait, self.cluster = int(cpus), int(memory_mb), int(kill_wait), cluster
        self.proctrack = proctrack
        self.conf = self.root / "slurm.conf"
        self.socket = self.root / "munge" / "munge.socket"
        self.jobcomp = self.root / "jobcomp.txt"
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, Path] = {}

    @property
    def env(self) -> dict[str, str]:
        """The variables a client (sbatch, squeue, dask-jobqueue, the service) needs."""
        return {"SLURM_CONF": str(self.conf)}

    def client_env(self) -> dict[str, str]:
        return {**os.environ, **self.env}

    # -------------------------------------------------------------------- start

    def write_config(self) -> None:
        r = self.root
        for d in ("munge", "state", *(f"spool/{n}" for n in self.nodes), "log"):
            (r / d).mkdir(parents=True, exist_ok=True)
        (r / "munge").chmod(0o700)
        ctld, *node_ports = _free_ports(1 + len(self.nodes))
        nodes = "\n".join(f"NodeName={n} NodeHostname=localhost NodeAddr=127.0.0.1 Port={p} CPUs={self.cpus} "
                          f"RealMemory={self.memory_mb} State=UNKNOWN" for n, p in zip(self.nodes, node_ports, strict=True))
        self.conf.write_text(f"""\
# Written by deploy/slurm/minicluster.py: a one-host Slurm cluster without cgroups or slurmdbd.
ClusterName={self.cluster}
SlurmctldHost=localhost
SlurmctldPort={ctld}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={self.socket}
SlurmUser=root
SlurmdUser=root
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool/%n
SlurmctldPidFile={r}/slurmctld.pid
SlurmdPidFile={r}/spool/%n/slurmd.pid
SlurmctldLogFile={r}/log/slurmctld.log
SlurmdLogFile={r}/log/slurmd-%n.log
ProctrackType={self.proctrack}
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc={self.jobcomp}
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
KillWait={self.kill_wait}
MailProg=/bin/true
{nodes}
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
""")

    def _spawn(self, name: str, cmd: list[str]) -> None:
        log = self.root / "log" / f"{name}.out"
        self._logs[name] = log
        with log.open("ab") as f:
            # own session: a Ctrl-C in the terminal reaches this process, which stops them in order
            self.procs[name] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                                env=self.client_env(), start_new_session=True)

    def _wait(self, pred, timeout: float, what: str) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout
        while not pred():
            dead = [n for n, p in self.procs.items() if p.poll() is not None]
            if dead:
                raise SlurmStartError(f"{', '.join(dead)} exited while waiting for {what}:\n{self.logs()}")
            if time.monotonic() > deadline:
                raise SlurmStartError(f"timed out after {timeout:.0f} s waiting for {what}:\n{self.logs()}")
            time.sleep(0.1)

    def run(self, *cmd: str, check: bool = True, timeout: float = 30) -> subprocess.CompletedProcess:
        """A Slurm client command against this cluster (text output)."""
        r = subprocess.run([_program(cmd[0]), *cmd[1:]], capture_output=True, text=True, env=self.client_env(),
                           timeout=timeout)
        if check and r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}: {r.stderr.strip()}")
        return r

    def node_states(self) -> dict[str, str]:
        r = self.run("sinfo", "-h", "-N", "-o", "%N %t", check=False, timeout=10)
        return dict(ln.split() for ln in r.stdout.splitlines() if len(ln.split()) == 2) if r.returncode == 0 else {}

    def start(self, timeout: float = 60) -> MiniSlurm:
        for p in ("munged", "mungekey", "slurmctld", "slurmd"):
            _program(p)
        self.write_config()
        key = self.root / "munge" / "munge.key"
        if not key.exists():
            subprocess.run([_program("mungekey"), "--create", "--keyfile", str(key)], check=True,
                           capture_output=True)
        key.chmod(0o600)
        try:
            m = self.root / "munge"
            self._spawn("munged", [_program("munged"), "--foreground", "--force", f"--key-file={key}",
                                   f"--socket={self.socket}", f"--pid-file={m}/munged.pid",
                                   f"--log-file={self.root}/log/munged.log", f"--seed-file={m}/munged.seed"])
            self._wait(self.socket.exists, timeout, "munged's socket")
            self._spawn("slurmctld", [_program("slurmctld"), "-D", "-f", str(self.conf)])
            self._wait(lambda: self.run("scontrol", "ping", check=False, timeout=10).stdout.count("UP") > 0,
                       timeout, "slurmctld to answer `scontrol ping`")
            for n in self.nodes:
                self._spawn(f"slurmd-{n}", [_program("slurmd"), "-D", "-f", str(self.conf), "-N", n])
            self._wait(lambda: (s := self.node_states()) and all(s.get(n) == "idle" for n in self.nodes),
                       timeout, f"nodes {', '.join(self.nodes)} to be idle in sinfo")
        except BaseException:
            self.stop()
            raise
        return self

    # --------------------------------------------------------------------- stop

    def job_ids(self) -> list[str]:
        r = self.run("squeue", "-h", "-o", "%i", check=False, timeout=10)
        return r.stdout.split() if r.returncode == 0 else []

    def stop(self, timeout: float = 30) -> None:
        """Cancel every job and wait for them to leave the queue (their processes end
        with them), then SIGTERM the daemons (slurmd, slurmctld, munged) and SIGKILL
        whatever is left after a few seconds."""
        if "slurmctld" in self.procs and self.procs["slurmctld"].poll() is None:
            with contextlib.suppress(Exception):
                ids = self.job_ids()
                if ids:
                    self.run("scancel", *ids, check=False)
                    deadline = time.monotonic() + timeout
                    while self.job_ids() and time.monotonic() < deadline:
                        time.sleep(0.2)
        order = [n for n in self.procs if n.startswith("slurmd-")] + ["slurmctld", "munged"]
        for name in order:
            p = self.procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        self.procs.clear()

    def __enter__(self) -> MiniSlurm:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def logs(self, tail: int = 40) -> str:
        """The last lines of each daemon's output and log file."""
        out = []
        for f in sorted({*self._logs.values(), *(self.root / "log").glob("*.log")}):
            if f.exists():
                lines = f.read_text(errors="replace").splitlines()[-tail:]
                out.append(f"--- {f.name}\n" + "\n".join(lines))
        return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="where the key, configuration, state and logs go (created)")
    ap.add_argument("--nodes", type=int, default=2, help="node names n1..nN on this host (default 2)")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs per node (default 2)")
    a = ap.parse_args(argv)
    missing = missing_programs()
    if missing:
        print(f"minicluster: not installed: {' '.join(missing)} (tools/system-deps.sh installs them)", file=sys.stderr)
        return 1
    cluster = MiniSlurm(a.folder, nodes=tuple(f"n{i + 1}" for i in range(a.nodes)), cpus=a.cpus)
    try:
        cluster.start()
    except SlurmStartError as exc:
        print(f"minicluster: {exc}", file=sys.stderr)
        return 1
    print(f"export SLURM_CONF={cluster.conf}\n# nodes: {cluster.node_states()}; Ctrl-C stops the cluster", flush=True)
    try:
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
        while all(p.poll() is None for p in cluster.procs.values()):
            time.sleep(1)
        print(f"minicluster: a daemon exited:\n{cluster.logs()}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, SystemExit):
        return 0
    finally:
        cluster.stop()


if __name__ == "__main__":
    sys.exit(main())
