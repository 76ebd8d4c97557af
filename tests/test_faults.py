"""Pipeline-level faults: killed workers and jobs, a disk that fills up, and recovery.

Each scenario runs ``avrcl preprocess`` (a real process with its spawn pool) or
:func:`run_job`, injects one fault, then reruns the job and compares the store file by
file (sha256 of every block file) with an uninterrupted run of the same job: the
pipeline's promise is that a rerun after any of these faults finishes the job and
writes exactly the bytes an undisturbed run writes (docs/reliability.md).

Store-level faults (a write interrupted before its rename, a writer SIGKILLed half
way, a corrupt block, RLIMIT_FSIZE during a block and a manifest write, concurrent
writers) are in tests/test_store.py; lost and corrupt blocks remade by a rerun in
tests/test_pipeline.py.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from avrcl import open_store
from avrcl.core.errors import AvrclError, StoreError
from avrcl.io.generate import generate
from avrcl.jobs.jobfile import JobSpec, load_job
from avrcl.jobs.pipeline import pending_blocks, run_job

psutil = pytest.importorskip("psutil", reason="psutil (the bench extra) finds the pool's workers")

pytestmark = pytest.mark.opencl

REPO = Path(__file__).resolve().parents[1]

# A sampled-path job (world-fixed sun) of 32 blocks: ~3 s with two workers on two
# cores, long enough to kill things mid-job.
JOB: dict[str, Any] = {
    "job": {"name": "faults"},
    "inputs": [{"path": "spirals.npy"}],
    "grid": {"resolution": 64, "block_size": 16},
    "scene": {"preset": "spirals", "precision": "float32",
              "lights": [{"kind": "ambient", "color": [0.2, 0.2, 0.2]},
                         {"kind": "directional", "frame": "world", "direction": [0.3, 0.2, 1.0],
                          "color": [1.0, 1.0, 1.0]}]},
    "sh": {"order": 6, "subdivisions": 3, "tolerance": 1e-3},
    "resources": {"workers": 2, "memory_cap": "64MiB"},
}
N_SEGMENTS = 300_000


def _digests(store: Path) -> dict[str, str]:
    return {str(p.relative_to(store)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(store.rglob("*.npz")) if not p.name.startswith(".")}


def _write_job(folder: Path, output: str, **resources: Any) -> Path:
    d = json.loads(json.dumps(JOB))
    d["job"]["output"] = output
    d["resources"].update(resources)
    path = folder / f"{Path(output).stem}.toml"
    path.write_text(tomli_w.dumps(d))
    return path


def _preprocess(job_file: Path, **kw: Any) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "avrcl", "preprocess", "--job", str(job_file)],
                            cwd=job_file.parent, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, **kw)


def _workers(proc: subprocess.Popen[str]) -> list[psutil.Process]:
    """The pool's worker processes: those its forkserver forked (or spawned ones), not
    multiprocessing's resource tracker nor the forkserver itself."""
    out = []
    for c in psutil.Process(proc.pid).children(recursive=True):
        with contextlib.suppress(psutil.Error):
            cmd = " ".join(c.cmdline())
            if "resource_tracker" in cmd:
                continue
            if "spawn_main" in cmd or "forkserver import main" in " ".join(c.parent().cmdline()):
                out.append(c)
    return out


def _kill_tree(proc: subprocess.Popen[str]) -> None:
    """SIGKILL a process started here and everything it started, by pid."""
    with contextlib.suppress(psutil.Error):
        kids = psutil.Process(proc.pid).children(recursive=True)
        for p in [psutil.Process(proc.pid), *kids]:
            with contextlib.suppress(psutil.Error):
                p.kill()
    proc.wait(30)


def _wait_for_blocks(store: Path, n: int, proc: subprocess.Popen[str], timeout: float = 120) -> None:
    t0 = time.monotonic()
    while len(list(store.rglob("b*.npz"))) < n:
        assert proc.poll() is None, f"finished before the fault: {proc.communicate()}"
        assert time.monotonic() - t0 < timeout, "no block written"
        time.sleep(0.02)


@dataclass
class Scenario:
    reference: dict[str, str]
    rc: int | None  # exit status of the disturbed run; None: it hung and was killed
    stderr: str
    pending_before_rerun: int
    total_blocks: int
    rerun_rc: int
    rerun_stderr: str
    after: dict[str, str]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("faults")
    generate("spirals", N_SEGMENTS, 11, folder / "spirals.npy")
    ref = _preprocess(_write_job(folder, "reference.avr"))
    out, err = ref.communicate(timeout=300)
    assert ref.returncode == 0, err
    return folder


def _scenario(folder: Path, name: str, fault: str, hang_timeout: float = 60) -> Scenario:
    job_file = _write_job(folder, f"{name}.avr")
    store = folder / f"{name}.avr"
    proc = _preprocess(job_file)
    _wait_for_blocks(store, 3, proc)
    if fault == "worker":
        workers = _workers(proc)
        assert len(workers) == 2, workers
        workers[0].kill()
    else:  # the whole job: the main process and its pool at once
        _kill_tree(proc)
    try:
        _, err = proc.communicate(timeout=hang_timeout)
        rc: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        _kill_tree(proc)
        err, rc = proc.communicate()[1] + "\n(hung: killed by the test)", None
    job = load_job(job_file)
    pending = len(pending_blocks(job)) if (store / "manifest.json").exists() else -1
    rerun = _preprocess(job_file)
    _, rerun_err = rerun.communicate(timeout=300)
    return Scenario(_digests(folder / "reference.avr"), rc, err, pending, len(_digests(folder / "reference.avr")),
                    rerun.returncode, rerun_err, _digests(store))


@pytest.fixture(scope="module")
def worker_killed(data: Path) -> Scenario:
    return _scenario(data, "worker-killed", "worker", hang_timeout=45)


@pytest.fixture(scope="module")
def job_killed(data: Path) -> Scenario:
    return _scenario(data, "job-killed", "job")


@pytest.mark.slow
def test_rerun_after_a_worker_is_killed_is_byte_identical(worker_killed: Scenario) -> None:
    s = worker_killed
    assert s.rerun_rc == 0, s.rerun_stderr
    assert s.after == s.reference and len(s.after) == s.total_blocks


@pytest.mark.slow
def test_a_killed_worker_does_not_hang_the_job(worker_killed: Scenario) -> None:
    s = worker_killed
    assert s.rc is not None, "the job hung after one of its workers was SIGKILLed"
    # Either it retried the block and finished, or it failed with a message, not a traceback.
    assert s.rc == 0 or ("error" in s.stderr.lower() and "Traceback" not in s.stderr), s.stderr


@pytest.mark.slow
def test_rerun_after_the_job_is_killed_resumes_and_is_byte_identical(job_killed: Scenario) -> None:
    s = job_killed
    assert s.rc == -signal.SIGKILL
    # Blocks finished before the kill are kept (committed in batches, or re-verified
    # on disk): the rerun has less to do, and writes the same bytes.
    assert 0 <= s.pending_before_rerun <= s.total_blocks
    assert s.rerun_rc == 0, s.rerun_stderr
    assert s.after == s.reference


# --------------------------------------------------------------------------- disk full


def _try_mount_tmpfs(where: Path, size: int) -> bool:
    if os.geteuid() != 0:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                       capture_output=True, text=True)
    return r.returncode == 0


@contextlib.contextmanager
def small_disk(where: Path, size: int, monkeypatch: pytest.MonkeyPatch,
               mode: str = "auto") -> Iterator[dict[str, Any]]:
    """A file system under ``where`` that holds about ``size`` bytes: a size-limited
    tmpfs when this process may mount one (root), else a write shim that fails
    ``os.write`` to files under ``where`` with ENOSPC past ``size`` bytes (in this
    process only: use it with workers = 1). ``grow()`` makes room for the rerun."""
    where.mkdir(parents=True, exist_ok=True)
    mounted = mode == "auto" and _try_mount_tmpfs(where, size)
    state: dict[str, Any] = {"kind": "tmpfs" if mounted else "shim"}
    if state["kind"] == "tmpfs":
        state["grow"] = lambda: subprocess.run(
            ["mount", "-o", f"remount,size={64 << 20}", str(where)], check=True)
    else:
        budget = {"left": size}
        real_write = os.write

        def write(fd: int, data: Any) -> int:
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                target = ""
            if target.startswith(str(where)):
                n = len(memoryview(data).cast("B"))
                if n > budget["left"]:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                budget["left"] -= n
            return real_write(fd, data)

        monkeypatch.setattr(os, "write", write)
        state["grow"] = lambda: budget.update(left=1 << 40)
    try:
        yield state
    finally:
        if state["kind"] == "tmpfs":
            subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _small_job(folder: Path, output: Path, workdir: Path) -> JobSpec:
    d = json.loads(json.dumps(JOB))
    d["job"].update(output=str(output), workdir=str(workdir))
    d["resources"]["workers"] = 1
    d["sh"].update(order=4, subdivisions=2)
    d["grid"].update(resolution=32, block_size=8)
    path = folder / f"{output.stem}.toml"
    path.write_text(tomli_w.dumps(d))
    return load_job(path)


@pytest.fixture(scope="module")
def small_data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str], int]:
    folder = tmp_path_factory.mktemp("disk")
    generate("spirals", 20_000, 12, folder / "spirals.npy")
    ref = _small_job(folder, folder / "ref.avr", folder / "ref.parts")
    run_job(ref)
    size = sum(p.stat().st_size for p in (folder / "ref.avr").rglob("*") if p.is_file())
    return folder, _digests(folder / "ref.avr"), size


@pytest.mark.parametrize("mode", ["auto", "shim"])  # auto: a real tmpfs where we may mount one
def test_disk_full_during_store_writes_fails_clearly_and_rerun_completes(
        small_data: tuple[Path, dict[str, str], int], monkeypatch: pytest.MonkeyPatch, mode: str) -> None:
    folder, reference, store_bytes = small_data
    mnt = folder / f"small-{mode}"
    # Room for the manifest and about half the blocks: the disk fills mid-job.
    with small_disk(mnt, max(store_bytes // 2, 64 << 10), monkeypatch, mode) as disk:
        job = _small_job(folder, mnt / "out.avr", folder / f"out-{mode}.parts")
        with pytest.raises(StoreError, match="ran out of space") as info:
            run_job(job)
        assert "out.avr" in str(info.value)  # names the file it could not write
        store = open_store(job.output)  # still a valid store
        assert store.check().clean  # every committed block is whole and matches its checksum
        assert not list(Path(job.output).rglob(".*.tmp-*"))  # no half-written temporaries
        done = _digests(Path(job.output))
        assert done and all(reference[k] == v for k, v in done.items())
        assert 0 < len(pending_blocks(job)) < len(reference)
        disk["grow"]()
        run_job(job)
        assert _digests(Path(job.output)) == reference
        assert pending_blocks(job) == []


def test_disk_full_during_partitioning_is_a_store_error(
        small_data: tuple[Path, dict[str, str], int], monkeypatch: pytest.MonkeyPatch) -> None:
    folder, _, _ = small_data
    mnt = folder / "small-parts"
    with small_disk(mnt, 64 << 10, monkeypatch):
        job = _small_job(folder, folder / "p.avr", mnt / "p.parts")
        with warnings.catch_warnings():
            # The open block files of the failed run are reclaimed here, not in a later test.
            warnings.simplefilter("ignore", ResourceWarning)
            try:
                run_job(job)
                raised: tuple[type[BaseException], str] | None = None
            except Exception as exc:
                raised = (type(exc), str(exc))
            gc.collect()
        assert not (mnt / "p.parts").exists() and not list(mnt.glob(".p.parts.partial-*"))
        assert raised is not None and issubclass(raised[0], AvrclError) and "p.parts" in raised[1], raised


@pytest.mark.parametrize("mode", ["auto", "shim"])
def test_small_disk_really_fills(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str) -> None:
    """Guards the fixture: writes past its size fail with ENOSPC."""
    with small_disk(tmp_path / "m", 64 << 10, monkeypatch, mode) as disk:
        fd = os.open(tmp_path / "m" / "f", os.O_WRONLY | os.O_CREAT)
        try:
            with pytest.raises(OSError) as info:
                for _ in range(100):
                    os.write(fd, bytes(4096))
            assert info.value.errno == errno.ENOSPC, disk["kind"]
        finally:
            os.close(fd)


def test_digest_helper_ignores_temporaries(tmp_path: Path) -> None:
    (tmp_path / "L0").mkdir()
    (tmp_path / "L0" / "b.npz").write_bytes(b"x")
    (tmp_path / "L0" / ".b.npz.tmp-host-1-ab").write_bytes(b"y")
    assert list(_digests(tmp_path)) == ["L0/b.npz"]
