"""One job driver: tasks on an executor, finished records committed in batches.

Every way of running a job's blocks goes through :class:`Driver`: ``avrcl preprocess``
in this process or on a local pool (:func:`avrcl.jobs.pipeline.run_job`, executor
"serial" or "local"), on a Dask cluster (executor "dask"), and the service's
scheduler (:mod:`avrcl.service.scheduler`). The driver holds what is in flight on
the executor (:mod:`avrcl.jobs.executors`: anything with ``submit``, ``free_slots`` and
``cancel``) and what finished but is not yet in the manifest, and commits those
through one hook, in batches: the manifest is rewritten whole on each commit.

:meth:`Driver.run` is the whole loop for a list of tasks (keep the executor full,
wait, account failures, commit every :data:`COMMIT_BATCH` records or
:data:`COMMIT_SECONDS`, commit what finished when anything fails or is cancelled,
so a rerun resumes). The service keeps its own loop, decided by the pure state
machine :func:`avrcl.service.state.step` over its database (claims with leases,
attempts), and calls the same primitives: :meth:`Driver.submit`, :meth:`Driver.wait`,
:meth:`Driver.succeeded`, :meth:`Driver.forget`, :meth:`Driver.commit`,
:meth:`Driver.cancel_in_flight`, with its claim and mark-done in the commit hook.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

log = logging.getLogger(__name__)

#: Store records per manifest commit at most, and seconds between commits at most.
COMMIT_BATCH = 64
COMMIT_SECONDS = 2.0

#: Times a block is given to a fresh worker after its worker died, before the job fails.
MAX_LOST_ATTEMPTS = 3

T = TypeVar("T")


@dataclass
class Finished(Generic[T]):
    """A task whose records wait for the manifest; ``seconds`` it ran (0: not measured)."""

    task: T
    records: list[Any] = field(default_factory=list)
    seconds: float = 0.0


#: The commit hook: record these finished tasks (store manifest, then anything else);
#: False when this driver may no longer commit (the service lost its lease).
CommitHook = Callable[[list[Finished[Any]]], bool | None]


class Driver(Generic[T]):
    """Tasks ``T`` in flight on ``executor`` and finished ones waiting for ``commit``.

    ``batch``: records per commit at most (None: the caller decides, by
    :meth:`commit_due` alone); ``interval``: seconds after which what waits is due
    (:meth:`commit_due`).
    """

    def __init__(self, executor: Any, commit: CommitHook, *, batch: int | None = COMMIT_BATCH,
                 interval: float = COMMIT_SECONDS, clock: Callable[[], float] = time.monotonic) -> None:
        self.executor = executor
        self._commit = commit
        self.batch = batch
        self.interval = interval
        self._clock = clock
        self.in_flight: dict[cf.Future, T] = {}
        self.finished: list[Finished[T]] = []
        self.last_commit = clock()
        self.commits = 0

    # ---- primitives ------------------------------------------------------------------
    def submit(self, task: T, fn: Callable[..., Any], *args: Any) -> cf.Future:
        """Run ``fn(*args)`` for ``task`` on the executor."""
        fut = self.executor.submit(fn, *args)
        self.in_flight[fut] = task
        return fut

    def wait(self, timeout: float | None = None) -> list[cf.Future]:
        """Futures in flight that are done (after waiting up to ``timeout`` seconds for
        one); they stay in flight until :meth:`succeeded` or :meth:`forget`."""
        if not self.in_flight:
            return []
        done, _ = cf.wait(list(self.in_flight), timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return [f for f in self.in_flight if f in done]  # in submission order

    def succeeded(self, fut: cf.Future, records: Iterable[Any], seconds: float = 0.0) -> Finished[T]:
        """``fut`` finished with ``records``: out of flight, into the next commit."""
        done = Finished(self.in_flight.pop(fut), list(records), seconds)
        self.finished.append(done)
        return done

    def forget(self, fut: cf.Future) -> T:
        """Take ``fut`` out of flight (its outcome is recorded, or to be ignored)."""
        return self.in_flight.pop(fut)

    def cancel_in_flight(self) -> None:
        """Cancel what the executor still holds; the results are ignored."""
        for fut in self.in_flight:
            self.executor.cancel(fut)
        self.in_flight.clear()

    @property
    def uncommitted(self) -> int:
        return len(self.finished)

    def commit_due(self) -> bool:
        """What waits has waited :attr:`interval` seconds since the last commit."""
        return self._clock() - self.last_commit >= self.interval

    def batch_full(self) -> bool:
        return self.batch is not None and sum(len(f.records) for f in self.finished) >= self.batch

    def commit(self) -> bool:
        """Hand what finished to the commit hook; False when the hook refused (nothing
        is dropped then, nor when it raises: a later commit tries again)."""
        if not self.finished:
            return True
        if self._commit(list(self.finished)) is False:
            return False
        self.finished.clear()
        self.last_commit = self._clock()
        self.commits += 1
        return True

    # ---- the whole loop, for a list of tasks ---------------------------------------------
    def run(self, tasks: Iterable[T], call: Callable[[T], tuple[Callable[..., Any], tuple[Any, ...]]], *,
            on_finished: Callable[[Finished[T]], None] | None = None,
            on_failure: Callable[[T, BaseException], bool] | None = None,
            cancel: threading.Event | None = None) -> int:
        """Run every task to its end; returns how many finished.

        ``call(task)`` is ``(fn, args)``, the executor's work for it; a task's result is
        its store records. ``on_failure(task, exc)`` says whether to run the task again
        (default :func:`lost_worker_retry`'s rule); when it says no, the job stops with
        ``exc``. ``cancel`` set: stop submitting, drop what is in flight, return. Either
        way, what finished is committed before returning or raising, so a rerun resumes.
        """
        queue = deque(tasks)
        retry = on_failure or lost_worker_retry()
        n = 0

        def fill() -> None:
            # Asked once a round: the serial executor's one slot is free again at once.
            for _ in range(min(len(queue), max(0, self.executor.free_slots()))):
                task = queue.popleft()
                fn, args = call(task)
                self.submit(task, fn, *args)

        try:
            while queue or self.in_flight:
                if cancel is not None and cancel.is_set():
                    self.cancel_in_flight()
                    break
                fill()
                if not self.in_flight:  # no slot free yet (a cluster still starting)
                    time.sleep(0.05)
                    continue
                for fut in self.wait(None if cancel is None else 0.5):
                    exc = fut.exception()
                    if exc is not None:
                        task = self.forget(fut)
                        if not retry(task, exc):
                            raise exc
                        queue.append(task)
                        continue
                    done = self.succeeded(fut, fut.result())
                    n += 1
                    if on_finished is not None:
                        on_finished(done)
                if self.finished and (self.batch_full() or self.commit_due()):
                    if getattr(self.executor, "capacity", 1) > 1:  # not the serial one: it would run the task now
                        fill()  # the workers just freed start their next tasks first: the commit's fsyncs run beside them
                    self.commit()
        finally:
            self.commit()
        return n


def lost_worker_retry(max_attempts: int = MAX_LOST_ATTEMPTS) -> Callable[[Any, BaseException], bool]:
    """The local failure rule: a task whose worker died (``BrokenProcessPool``) runs
    again, up to ``max_attempts`` deaths; any other error, or more deaths, end the job
    (:class:`avrcl.core.errors.AvrclError` for the deaths)."""
    from ..core.errors import AvrclError

    lost: dict[Any, int] = {}

    def retry(task: Any, exc: BaseException) -> bool:
        if not isinstance(exc, BrokenProcessPool):
            return False
        lost[task] = lost.get(task, 0) + 1
        if lost[task] >= max_attempts:
            raise AvrclError(f"{describe_task(task)}: its worker died {lost[task]} times; giving up") from None
        log.warning("a worker died; running %s again", describe_task(task))
        return True

    return retry


def describe_task(task: Any) -> str:
    """'block [1, 2, 3] (level 0)' for a (level, block) task; the task otherwise."""
    if isinstance(task, tuple) and len(task) == 2 and isinstance(task[1], tuple):
        return f"block {list(task[1])} (level {task[0]})"
    return str(task)
