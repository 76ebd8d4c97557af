"""The one job driver (avrcl.jobs.driver): batching, failure accounting, cancellation, and
the same store bytes from every executor run_job accepts."""

from __future__ import annotations

import concurrent.futures as cf
import filecmp
import threading
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import pytest

from avrcl.core.errors import AvrclError
from avrcl.jobs.driver import Driver, Finished, lost_worker_retry
from avrcl.jobs.executors import SerialExecutor


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _driver(commits: list[list[Any]], clock: Callable[[], float] | None = None, **kw: Any) -> Driver[int]:
    def commit(done: list[Finished[int]]) -> bool:
        commits.append([f.task for f in done])
        return True

    return Driver(SerialExecutor(), commit, clock=clock or Clock(), **kw)


def _records(n: int) -> list[str]:
    return [f"r{n}"]


def test_commits_in_batches_of_records_and_the_rest_at_the_end() -> None:
    commits: list[list[Any]] = []
    d = _driver(commits, batch=3)
    n = d.run(range(7), lambda t: (_records, (t,)))
    assert n == 7
    assert commits == [[0, 1, 2], [3, 4, 5], [6]]


def test_commits_once_the_interval_has_passed() -> None:
    clock = Clock()
    commits: list[list[Any]] = []
    d = _driver(commits, clock, batch=None, interval=2.0)

    def slow(t: int) -> list[str]:
        clock.t += 1.0  # each task takes a second
        return _records(t)

    d.run(range(5), lambda t: (slow, (t,)))
    assert commits == [[0, 1], [2, 3], [4]]


def test_a_failure_commits_what_finished_and_raises() -> None:
    commits: list[list[Any]] = []
    d = _driver(commits, batch=100)

    def task(t: int) -> list[str]:
        if t == 3:
            raise AvrclError("stopped by the test")
        return _records(t)

    with pytest.raises(AvrclError, match="stopped by the test"):
        d.run(range(6), lambda t: (task, (t,)))
    assert commits == [[0, 1, 2]]


def test_a_lost_worker_is_retried_then_given_up() -> None:
    deaths: dict[int, int] = {}

    def task(t: int, die: int) -> list[str]:
        if deaths.get(t, 0) < die:
            deaths[t] = deaths.get(t, 0) + 1
            raise BrokenProcessPool("worker died")
        return _records(t)

    commits: list[list[Any]] = []
    assert _driver(commits).run([0, 1], lambda t: (task, (t, 2 if t == 1 else 0))) == 2
    assert sorted(x for c in commits for x in c) == [0, 1]
    deaths.clear()
    with pytest.raises(AvrclError, match="died 3 times"):
        _driver([]).run([(0, (1, 2, 3))], lambda t: (task, (0, 5)), on_failure=lost_worker_retry(3))


def test_a_cancel_drops_what_is_in_flight_and_keeps_what_finished() -> None:
    stop = threading.Event()
    commits: list[list[Any]] = []
    pool = cf.ThreadPoolExecutor(1)

    class Threads(SerialExecutor):
        def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future:
            return pool.submit(fn, *args)

    def task(t: int) -> list[str]:
        if t == 2:
            stop.set()
        return _records(t)

    def commit(done: list[Finished[int]]) -> bool:
        commits.append([f.task for f in done])
        return True

    try:
        n = Driver(Threads(), commit).run(range(10), lambda t: (task, (t,)), cancel=stop)
    finally:
        pool.shutdown()
    assert 3 <= n < 10 and [x for c in commits for x in c] == list(range(n))


def test_a_refused_commit_keeps_the_finished_tasks() -> None:
    ok = [False]

    def commit(done: list[Finished[int]]) -> bool:
        return ok[0]

    d: Driver[int] = Driver(SerialExecutor(), commit, batch=None)
    d.submit(1, _records, 1)
    (fut,) = d.wait(0)
    d.succeeded(fut, fut.result(), 0.5)
    assert not d.commit() and d.uncommitted == 1
    ok[0] = True
    assert d.commit() and d.uncommitted == 0 and d.commits == 1


# ------------------------------------------------------------------------------------
# run_job's executors make the same store


def _job(tmp: Path, name: str) -> Any:
    from avrcl.io.generate import generate
    from avrcl.jobs.jobfile import job_from_dict

    src = tmp / "spirals.npy"
    if not src.exists():
        generate("spirals", 4000, 5, src)
    return job_from_dict({"job": {"name": name, "output": str(tmp / f"{name}.avr")},
                          "inputs": [{"path": str(src)}], "grid": {"resolution": 24, "block_size": 8},
                          "scene": {"preset": "spirals"}, "sh": {"order": 2, "subdivisions": 1},
                          "resources": {"workers": 2}}, tmp)


def _same_tree(a: Path, b: Path) -> None:
    cmp = filecmp.dircmp(a, b)
    stack = [cmp]
    while stack:
        c = stack.pop()
        assert not c.left_only and not c.right_only, (c.left_only, c.right_only)
        _, mismatch, errors = filecmp.cmpfiles(c.left, c.right, c.common_files, shallow=False)
        assert not mismatch and not errors, (mismatch, errors)
        stack.extend(c.subdirs.values())


def test_an_unknown_executor_is_refused(tmp_path: Path) -> None:
    from avrcl.jobs.pipeline import run_job

    with pytest.raises(ValueError, match="serial, local, dask"):
        run_job(_job(tmp_path, "x"), executor="slurm")
    with pytest.raises(ValueError, match="scheduler="):
        run_job(_job(tmp_path, "y"), executor="dask")


@pytest.mark.opencl
@pytest.mark.slow
def test_serial_local_and_dask_write_the_same_store(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    from avrcl.jobs.pipeline import pending_blocks, run_job

    serial = _job(tmp_path, "serial")
    run_job(serial, executor="serial")
    local = _job(tmp_path, "local")
    run_job(local, executor="local", workers=2)
    _same_tree(Path(serial.output), Path(local.output))
    # In-process workers (threads), so the test needs no spawned cluster; the tasks
    # and the commits are the ones a remote cluster gets.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        dask = _job(tmp_path, "dask")
        report = run_job(dask, executor="dask", scheduler=client)
        assert client.status == "running"  # the caller's client is left open
    assert report.blocks > 1 and pending_blocks(dask) == []
    _same_tree(Path(serial.output), Path(dask.output))


def test_freed_workers_get_their_next_tasks_before_a_commit() -> None:
    """A commit (the store's fsyncs) runs while the workers it waits for are busy again:
    with two slots, the tasks that follow are submitted before each commit, not after it;
    the serial executor (one slot, run at submit) still commits first."""
    class TwoSlots(SerialExecutor):
        @property
        def capacity(self) -> int:
            return 2

        def free_slots(self) -> int:
            return 2 - len(d.in_flight)

    seen: list[tuple[list[int], int]] = []

    def commit(done: list[Finished[int]]) -> bool:
        seen.append(([f.task for f in done], len(d.in_flight)))
        return True

    d: Driver[int] = Driver(TwoSlots(), commit, batch=2, clock=Clock())
    assert d.run(range(6), lambda t: (_records, (t,))) == 6
    assert seen == [([0, 1], 2), ([2, 3], 2), ([4, 5], 0)]
    serial: list[int] = []
    d = Driver(SerialExecutor(), lambda done: serial.append(len(d.in_flight)) or True, batch=1, clock=Clock())
    d.run(range(3), lambda t: (_records, (t,)))
    assert serial == [0, 0, 0]
