"""What a long command shows while it works: a live bar on a terminal, plain lines elsewhere.

``avrcl preprocess`` hands :class:`ProgressPrinter` the pipeline's progress events
(``stage``, ``level``, ``blocks_done``/``blocks_total`` or ``segments_done``/
``segments_total``). :data:`NOTICE` is one of the :data:`BUILD_LISTENERS`:
a first run compiles the OpenCL kernels for seconds, which would otherwise look like a
hang, so it says that it is compiling and then how long it took.
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO

#: Units completed after the first one of a stage before an ETA is shown: the first
#: unit carries the start-up (worker processes, kernel loads), so the rate is measured
#: from its end over at least this many more.
ETA_MIN_UNITS = 3

#: Seconds between plain progress lines (logs, CI), besides each stage's first and last.
PLAIN_EVERY_S = 5.0


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _fixed_size(stream: TextIO) -> tuple[int, int] | None:
    """None where the terminal knows its size (the bar follows it); else (columns,
    lines) to draw in: a pseudo-terminal made without a size (``script`` under a pipe,
    a CI runner) says 0 x 0, where tqdm draws nothing at all (its bar falls outside
    the screen's 0 lines)."""
    try:
        size = os.get_terminal_size(stream.fileno())
        if size.columns > 0 and size.lines > 0:
            return None
    except (OSError, ValueError, AttributeError):
        pass
    fallback = shutil.get_terminal_size()  # $COLUMNS and $LINES, else 80 x 24
    return fallback.columns, fallback.lines


#: Called as ``fn(event, detail)`` by :func:`avrcl.ocl.program.notify_build` around every
#: build from source, that is one that
#: neither this process's memo nor the binary cache served (a first run compiles for
#: seconds: a front end says so, see :class:`BuildNotice`). ``event`` is
#: ``"start"`` or ``"done"``; ``detail`` holds ``device`` (its name) and, when done,
#: ``seconds``, ``how`` (:class:`avrcl.ocl.program.BuildInfo`'s, or ``"failed"``); a start announced late
#: may give ``since``, its ``time.perf_counter()``.
BUILD_LISTENERS: list[Callable[[str, dict[str, object]], None]] = []


class BuildNotice:
    """Announces OpenCL builds from source: one line when a burst of builds starts, one
    with its duration when it ends.

    A voxelizer builds several programs in a row (and pyopencl's template kernels in
    between, which are not announced): they are one burst, opened by the first build,
    closed by :meth:`finish` at the command's next output or its end. Builds may run on other threads (the partition's
    block test is built in the background).
    """

    def __init__(self, write: Callable[[str], None] = _stderr_line) -> None:
        self.write = write
        self.lock = threading.Lock()
        self.t0: float | None = None
        self.t_last: float | None = None
        self.inflight = 0
        self.failed = False

    def __call__(self, event: str, detail: dict[str, object]) -> None:
        with self.lock:
            now = time.perf_counter()
            if event == "start":
                if self.t0 is None:
                    since = detail.get("since")  # announced late: began then (perf_counter)
                    self.t0, self.failed = (since if isinstance(since, float) else now), False
                    self.write(f"compiling OpenCL kernels for {detail.get('device', 'the device')} "
                               "(first run; cached afterwards)...")
                self.inflight += 1
            elif event == "done" and self.t0 is not None:
                self.inflight = max(0, self.inflight - 1)
                self.t_last = now
                self.failed = self.failed or detail.get("how") == "failed"

    def finish(self, to_now: bool = True) -> bool:
        """End the open burst, if no build is still running: say how long it took, up
        to now (the command's next output: PoCL compiles each kernel again at its first
        launch, after the build) or, ``to_now=False``, to the last build's end (at the
        command's end, after its work). True when a burst was ended."""
        with self.lock:
            if self.t0 is None or self.inflight:
                return False
            took = (time.perf_counter() if to_now or self.t_last is None else self.t_last) - self.t0
            self.write(f"build failed after {took:.1f} s" if self.failed else f"built in {took:.1f} s")
            self.t0 = self.t_last = None
            return True

    @contextmanager
    def listening(self) -> Iterator[BuildNotice]:
        """Hear the builds of the block inside; the burst still open at its end is ended."""
        BUILD_LISTENERS.append(self)
        try:
            yield self
        finally:
            BUILD_LISTENERS.remove(self)
            self.inflight = 0
            self.finish(to_now=False)


#: The command line's one notice (``avrcl.cli.main`` listens for commands that use a device).
NOTICE = BuildNotice()


def say(text: str) -> None:
    """Print a progress line to stderr, ending an open build burst first."""
    NOTICE.finish()
    _stderr_line(text)


class Eta:
    """Seconds left at the rate of completed work, once that rate means something: from
    the end of the stage's first completed unit (start-up and compiling before it),
    over at least :data:`ETA_MIN_UNITS` more."""

    def __init__(self) -> None:
        self.start: int | None = None
        self.ref: tuple[float, int] | None = None

    def update(self, now: float, done: int, total: int | None) -> float | None:
        if self.start is None:
            self.start = done
        elif self.ref is None and done > self.start:
            self.ref = (now, done)
        if self.ref is None or not total:
            return None
        t0, d0 = self.ref
        if done - d0 < ETA_MIN_UNITS or now <= t0:
            return None
        return max(total - done, 0) * (now - t0) / (done - d0)


class ProgressPrinter:
    """A live progress bar per stage on a terminal, plain lines elsewhere (batch jobs, CI,
    a file). Writes to ``stream`` (stderr), so that stdout keeps only the result."""

    def __init__(self, label: str, stream: TextIO | None = None, notice: BuildNotice = NOTICE) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.notice = notice
        self.bar: Any = None
        self.key: tuple[str, int] | None = None
        self.eta = Eta()
        self.t_stage = time.perf_counter()
        self.last_line = 0.0
        self.printed: int | None = None
        self._write_before = notice.write

    def __enter__(self) -> ProgressPrinter:
        self.notice.write = self.say  # build lines go through the bar, which clears and redraws itself
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def say(self, text: str) -> None:
        if self.bar is not None:
            from tqdm import tqdm

            tqdm.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def __call__(self, event: dict[str, Any]) -> None:
        now = time.perf_counter()
        stage = str(event.get("stage", ""))
        level = int(event.get("level", 0) or 0)
        blocks = "blocks_done" in event
        done = int(event.get("blocks_done" if blocks else "segments_done", 0) or 0)
        total = event.get("blocks_total" if blocks else "segments_total")
        total = int(total) if total else None
        unit = "block" if blocks else "segment"
        if (stage, level) != self.key:
            self._end_stage()
            self.key, self.t_stage, self.eta, self.printed = (stage, level), now, Eta(), None
            if self.tty:
                self._open_bar(stage, level, unit, total)
        if self.notice.finish():
            # The compile is not the work: rate and ETA start again from here.
            self.eta = Eta()
            if self.bar is not None:
                self.bar.reset(total=total)
        eta = self.eta.update(now, done, total)
        if self.bar is not None:
            self._update_bar(done, total, eta)
        else:
            self._line(now, stage, level, unit, done, total, eta)

    def _desc(self, stage: str, level: int) -> str:
        return f"{self.label}: {stage}" + (f" (level {level})" if level else "")

    def _open_bar(self, stage: str, level: int, unit: str, total: int | None) -> None:
        from tqdm import tqdm

        # tqdm's own {remaining} is left out: it is an ETA from the first update on,
        # compile included; ours comes in the postfix once it means something.
        counts = "{n_fmt}/{total_fmt}" if total else "{n_fmt}"
        bar = "{percentage:3.0f}%|{bar}| " if total else ""
        size = _fixed_size(self.stream)
        ncols, nrows = size if size else (None, None)
        self.bar = tqdm(total=total, desc=self._desc(stage, level), unit=unit, unit_scale=unit == "segment",
                        file=self.stream, dynamic_ncols=size is None, ncols=ncols, nrows=nrows, smoothing=0,
                        bar_format="{desc}: " + bar + counts + " [{elapsed}, {rate_fmt}{postfix}]")

    def _update_bar(self, done: int, total: int | None, eta: float | None) -> None:
        if total and self.bar.total != total:
            self.bar.total = total
        if eta is not None or self.bar.postfix:
            left = eta is not None and not (total and done >= total)
            self.bar.set_postfix_str(f"ETA {eta:.0f} s" if left else "", refresh=False)
        if done >= self.bar.n:
            self.bar.update(done - self.bar.n)
        else:
            self.bar.n = done
            self.bar.refresh()

    def _line(self, now: float, stage: str, level: int, unit: str, done: int, total: int | None,
              eta: float | None) -> None:
        last = bool(total) and done >= (total or 0)
        due = self.printed is None or (now - self.last_line >= PLAIN_EVERY_S) or last
        if not due or done == self.printed and self.printed is not None:
            return
        el = now - self.t_stage
        text = f"[{self._desc(stage, level)}] {done}/{total if total else '?'} {unit}s after {el:.1f} s"
        if el > 0 and done:
            text += f" ({done / el:,.0f} {unit}s/s)" if unit == "segment" else ""
        if eta is not None and not last:
            text += f", ETA {eta:.0f} s"
        print(text, file=self.stream, flush=True)
        self.last_line, self.printed = now, done

    def _end_stage(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def close(self) -> None:
        """End the open build burst and the bar; build lines go back to stderr."""
        self.notice.finish()
        self._end_stage()
        self.notice.write = self._write_before
