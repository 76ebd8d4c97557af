"""A stand-in for ``avrcl.jobs.pipeline`` with the same five functions, cheap and deterministic,
so the service's queue, executors and API can be tested in seconds; plus shared helpers
(job files, a thread executor, a live server) for the ``test_service_*`` modules.

The service imports the pipeline by module name (``ServiceConfig.pipeline``), in the
coordinator and in every worker process, so this module must be importable by name:
pytest puts ``tests/`` on ``sys.path`` and spawned workers inherit it; subprocess
servers get ``PYTHONPATH``.

Fake semantics, mirroring the store contract: the partition is ``workdir/partition.json``
(blocks = every block of the grid); a block writes ``output/b{x}_{y}_{z}.bin`` (bytes a
pure function of the key and the input) to a temporary name, fsyncs and renames; the
manifest ``output/manifest.json`` is written only by ``commit_blocks``; a block not in
the manifest, or whose file's sha256 differs, is pending.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avrcl.core.astlock import parsing
from avrcl.core.segments import SEGMENT_DTYPE
from avrcl.io.durable import write_atomic

# ------------------------------------------------------------------------------------
# The fake pipeline


@dataclass(frozen=True)
class FakePartition:
    blocks: tuple[tuple[int, int, int], ...]
    n_segments: int


_CALLS = {"voxelize": 0}
# Blocks held back (in-process executors only): voxelize_block of these (job name, key)
# pairs waits until the event is set, so a test knows for sure that they still run.
_HOLD: dict[str, Any] = {"blocks": frozenset(), "release": threading.Event()}


@contextlib.contextmanager
def holding(*keys: tuple[int, int, int], job: str = "tiny") -> Iterator[threading.Event]:
    """Hold blocks ``keys`` of job ``job`` running until the context ends (or the returned
    event is set, or a ThreadExecutor closes): deterministic "mid-job" moments."""
    release = threading.Event()
    _HOLD.update(blocks=frozenset((job, tuple(k)) for k in keys), release=release)
    try:
        yield release
    finally:
        release.set()
        _HOLD["blocks"] = frozenset()


def release_held() -> None:
    _HOLD["release"].set()


# The kernels' warm-up (the real pipeline's warm_kernels compiles for seconds on a cold
# cache): instant, unless a test holds it to look at the job meanwhile.
_WARM: dict[str, Any] = {"calls": 0, "release": None}


@contextlib.contextmanager
def holding_warmup() -> Iterator[threading.Event]:
    """Hold every warm_kernels call until the returned event is set (or the context ends)."""
    release = threading.Event()
    _WARM["release"] = release
    try:
        yield release
    finally:
        release.set()
        _WARM["release"] = None


def warm_kernels(job: Any, todo: Any) -> None:
    _WARM["calls"] += 1
    release = _WARM["release"]
    if release is not None:
        assert release.wait(120), "warm-up held for 120 s: a test forgot to release it"
    if os.environ.get("FAKE_WARM_FAIL"):
        raise RuntimeError("fake kernel build failed")


def _records(job: Any) -> int:
    """Segments in the job's inputs. Under avrcl.core.astlock.parsing: numpy parses .npy headers with
    ast.literal_eval, and the service runs these fakes on several threads at once
    (CPython 3.11's AST counter, avrcl.core.astlock; unguarded, this failed a block now
    and then with "AST constructor recursion depth mismatch")."""
    with parsing():
        return sum(len(np.load(i.path, mmap_mode="r")) for i in job.inputs)


def partition_job(job: Any, progress: Any = None) -> FakePartition:
    n = _records(job)
    nb = -(-job.grid.resolution // job.grid.block_size)
    blocks = tuple((x, y, z) for z in range(nb) for y in range(nb) for x in range(nb))
    wd = Path(job.workdir)
    wd.mkdir(parents=True, exist_ok=True)
    (wd / "partition.json").write_text(json.dumps({"blocks": blocks, "n_segments": n}))
    if progress:
        progress({"stage": "partitioning", "segments": n})
    return FakePartition(blocks, n)


def prepare_store(job: Any, part: FakePartition) -> None:
    out = Path(job.output)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "manifest.json").exists():
        write_atomic(out / "manifest.json", json.dumps({"blocks": {}}, sort_keys=True).encode())


def _manifest(job: Any) -> dict[str, Any]:
    return json.loads((Path(job.output) / "manifest.json").read_text())


def pending_blocks(job: Any) -> list[tuple[int, int, int]]:
    part = json.loads((Path(job.workdir) / "partition.json").read_text())
    man = _manifest(job)["blocks"]
    out = []
    for key in part["blocks"]:
        name = block_name(key)
        p = Path(job.output) / name
        if name not in man or not p.exists() or hashlib.sha256(p.read_bytes()).hexdigest() != man[name]:
            out.append(tuple(key))
    return out


def block_name(key: Any) -> str:
    return "b{}_{}_{}.bin".format(*key)


def block_bytes(job: Any, key: Any) -> bytes:
    n = _records(job)
    seed = hashlib.sha256(f"{tuple(key)}:{n}".encode()).digest()
    return seed * 64  # 2 KiB


def voxelize_block(job: Any, key: Any) -> list[dict[str, Any]]:
    delay = float(os.environ.get("FAKE_PIPE_DELAY", "0") or 0)
    if delay:
        time.sleep(delay)
    if (job.name, tuple(key)) in _HOLD["blocks"]:
        assert _HOLD["release"].wait(120), f"block {key} held for 120 s: a test forgot to release it"
    _CALLS["voxelize"] += 1
    data = block_bytes(job, key)
    name = block_name(key)
    write_atomic(Path(job.output) / name, data)
    return [{"path": name, "sha256": hashlib.sha256(data).hexdigest(), "pid": os.getpid(),
             "calls_in_process": _CALLS["voxelize"], "pocl_cache": os.environ.get("POCL_CACHE_DIR"),
             "pocl_threads": os.environ.get("POCL_MAX_PTHREAD_COUNT")}]


def commit_blocks(job: Any, records: Any) -> None:
    man = _manifest(job)
    for r in records:
        man["blocks"][r["path"]] = r["sha256"]
    write_atomic(Path(job.output) / "manifest.json", json.dumps(man, sort_keys=True).encode())


# ------------------------------------------------------------------------------------
# Shared helpers

FAKE = __name__  # the module name the service imports as its pipeline


def write_segments(path: Path, n: int, seed: int = 7) -> Path:
    """``n`` random segments in the unit cube (SEGMENT_DTYPE), saved as .npy."""
    rng = np.random.default_rng(seed)
    segs = np.zeros(n, dtype=SEGMENT_DTYPE)
    p0 = rng.uniform(0.05, 0.95, (n, 3)).astype(np.float32)
    segs["p0"] = p0
    segs["p1"] = np.clip(p0 + rng.normal(0, 0.02, (n, 3)), 0.0, 1.0).astype(np.float32)
    segs["radius"] = 0.002
    np.save(path, segs)
    return path


def job_spec(name: str = "tiny", *, resolution: int = 32, block_size: int = 16, order: int = 2,
             inputs: str = "tiny.npy", output: str | None = None) -> dict[str, Any]:
    return {"job": {"name": name, "output": output or f"{name}.avr"},
            "inputs": [{"path": inputs}],
            "grid": {"resolution": resolution, "block_size": block_size},
            "sh": {"order": order, "subdivisions": 1},
            "resources": {"workers": 1}}


class ThreadExecutor:
    """An in-process executor (threads) with the service Executor interface: fast tests."""

    name = "threads"

    def __init__(self, n: int = 2) -> None:
        self._pool = cf.ThreadPoolExecutor(n)
        self.n = n
        self._out: set[cf.Future] = set()
        self._lock = threading.Lock()

    @property
    def capacity(self) -> int:
        return self.n

    def free_slots(self) -> int:
        with self._lock:
            return self.n - sum(1 for f in self._out if not f.done())

    def submit(self, fn: Any, *args: Any) -> cf.Future:
        f = self._pool.submit(fn, *args)
        with self._lock:
            self._out = {x for x in self._out if not x.done()} | {f}
        return f

    def cancel(self, fut: cf.Future) -> None:
        fut.cancel()

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "capacity": self.n}

    def close(self) -> None:
        release_held()  # a held block would keep the pool from shutting down
        self._pool.shutdown(wait=True, cancel_futures=True)


class LiveServer:
    """uvicorn on 127.0.0.1, port 0, in a thread of this process (a real socket)."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        cfg = uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False)
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


def wait_for(pred: Any, timeout: float, what: str, poll: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def tree_bytes(root: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes]:
    """Every regular file under ``root`` (relative POSIX path -> bytes), temporaries excluded."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and not p.name.startswith(".") and not any(rel.startswith(s) for s in skip):
            out[rel] = p.read_bytes()
    return out


def fake_reference(folder: Path, segments: Path, spec: dict[str, Any]) -> dict[str, bytes]:
    """The store an undisturbed run of the fake pipeline writes for ``spec`` (in ``folder``,
    with ``segments`` linked in as the job's input)."""
    from avrcl.jobs.jobfile import job_from_dict

    folder.mkdir(parents=True, exist_ok=True)
    os.link(segments, folder / spec["inputs"][0]["path"])
    job = job_from_dict(spec, folder)
    part = partition_job(job)
    prepare_store(job, part)
    commit_blocks(job, [r for k in part.blocks for r in voxelize_block(job, k)])
    return tree_bytes(Path(job.output))


def python_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for a subprocess that must import this module (tests/ on PYTHONPATH)."""
    env = dict(os.environ)
    here = str(Path(__file__).parent)
    env["PYTHONPATH"] = os.pathsep.join([here, *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    env.update(extra or {})
    return env


PY = sys.executable


# ------------------------------------------------------------------------------------
# The fake honours the contract the service relies on.


def test_fake_pipeline_resumes_and_is_deterministic(tmp_path: Path) -> None:
    from avrcl.jobs.jobfile import job_from_dict

    write_segments(tmp_path / "tiny.npy", 100)
    job = job_from_dict(job_spec(), tmp_path)
    part = partition_job(job)
    prepare_store(job, part)
    assert len(part.blocks) == 8 and pending_blocks(job) == list(part.blocks)
    commit_blocks(job, voxelize_block(job, part.blocks[3]))
    assert part.blocks[3] not in pending_blocks(job) and len(pending_blocks(job)) == 7
    first = (tmp_path / "tiny.avr" / block_name(part.blocks[3])).read_bytes()
    voxelize_block(job, part.blocks[3])
    assert (tmp_path / "tiny.avr" / block_name(part.blocks[3])).read_bytes() == first
