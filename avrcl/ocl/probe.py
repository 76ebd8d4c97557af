"""Can this device build kernels here? A tiny trial build, its verdict kept on disk.

A device can be listed and still fail every build: the PyPI wheel's PoCL 3.0 (LLVM 14)
reports a ``...-generic`` device on CPUs its LLVM does not know (AMD Zen 5 among them)
and each build then ends in ``error: unknown target CPU 'generic'``. Selection asks
first, so that such a device is skipped with one line instead of failing later deep
inside a stage (or a worker process).

The verdict is kept in ``$POCL_CACHE_DIR/avrcl-devices.json`` (per node by default,
like PoCL's own cache), keyed by everything that decides it: the host, the platform's
name and version, the device's name and version and the driver version. A new PoCL
or driver is a new key, so it is tried again. The first selection pays the trial build
(a compile, which PoCL's own cache shortens but does not skip), every later one only a
file read (docs/performance.md, "Design measurements").
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..io.durable import write_atomic

if TYPE_CHECKING:
    from .device import DeviceInfo

#: The file beside PoCL's kernel cache that keeps the verdicts.
VERDICTS_FILE = "avrcl-devices.json"

# The kind of code every avrcl kernel has: a global buffer, a work-item id, float maths.
TRIAL_SOURCE = """
__kernel void avrcl_trial(__global float *a, const uint n) {
    const size_t i = get_global_id(0);
    if (i < n) a[i] = sqrt(a[i]) * 0.5f + 1.0f;
}
"""

# Bump when TRIAL_SOURCE or the key changes: old verdicts are then ignored.
_FORMAT = 1


@dataclass(frozen=True)
class Verdict:
    """Whether the device built the trial kernel; ``cause`` is the build log's error line."""

    ok: bool
    cause: str = ""
    seconds: float = 0.0  # of the trial build (0 when read from the file)
    cached: bool = False


_memo: dict[str, Verdict] = {}
_lock = threading.Lock()


def forget_verdicts() -> None:
    """Forget this process's verdicts (those in the file stay), as a new process would."""
    with _lock:
        _memo.clear()


def device_key(info: DeviceInfo) -> str:
    """What the verdict depends on, readable in the file."""
    return " | ".join((socket.gethostname(), info.platform, info.platform_version, info.name,
                       info.version, info.driver_version))


def cause_of(log: str) -> str:
    """The line of a build log that says why: the first ``error:`` line, else the last line."""
    lines = [ln.strip() for ln in log.splitlines() if ln.strip()]
    for ln in lines:
        m = re.search(r"error:.*", ln)
        if m:
            return m.group(0)[:300]
    return (lines[-1] if lines else "the build failed without a log")[:300]


# The context of each device that passed its trial, until the runtime takes it
# (:func:`take_context`): PoCL drops its compiler's state with its last context, and
# loading it again cost the first build of the runtime's own context 0.45-0.5 s
# (docs/performance.md, "Fifth round (issue 18): the first image on a cold kernel cache").
_trial_contexts: dict[int, object] = {}
_contexts_lock = threading.Lock()  # not _lock: verdict() holds that around the trial


def trial_build(device: object) -> str | None:
    """Build :data:`TRIAL_SOURCE` on ``device``: None when it built, else the build log.
    The context it built in is kept for :func:`take_context`.

    Tests replace this function to simulate a device that cannot build.
    """
    import pyopencl as cl

    try:
        ctx = cl.Context([device])
        cl.Program(ctx, TRIAL_SOURCE).build()
    except cl.Error as exc:  # the message holds the compiler's log
        return str(exc)
    with _contexts_lock:
        _trial_contexts[_device_id(device)] = ctx
    return None


def take_context(device: object) -> object | None:
    """The context ``device``'s trial build was made in, once (None: no trial ran in this
    process, its verdict was read from the file)."""
    with _contexts_lock:
        return _trial_contexts.pop(_device_id(device), None)


def _device_id(device: object) -> int:
    return int(getattr(device, "int_ptr", id(device)))


def _read(path: Path) -> dict[str, dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):  # none yet, or damaged: the trial runs again
        return {}
    if not isinstance(data, dict) or data.get("format") != _FORMAT or not isinstance(data.get("devices"), dict):
        return {}
    return data["devices"]


def _write(path: Path, key: str, verdict: Verdict) -> None:
    """Add one verdict: read, update, write a temporary file and rename it (a lost race
    between two processes only costs one of them a trial build next time)."""
    devices = _read(path)
    devices[key] = {"ok": verdict.ok, "cause": verdict.cause, "seconds": round(verdict.seconds, 4),
                    "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    text = json.dumps({"format": _FORMAT, "devices": devices}, indent=1, sort_keys=True)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, text.encode(), durable=False)  # a cache: a lost verdict costs a trial build
    except OSError:  # a read-only cache only costs the next process a trial build
        pass


def verdict(info: DeviceInfo, device: object, cache_dir: Path) -> Verdict:
    """Can ``device`` build kernels? From this process's memo, the file, or a trial build."""
    key = device_key(info)
    path = cache_dir / VERDICTS_FILE
    with _lock:
        if key in _memo:
            return _memo[key]
        kept = _read(path).get(key)
        if isinstance(kept, dict) and isinstance(kept.get("ok"), bool):
            v = Verdict(kept["ok"], str(kept.get("cause", "")), 0.0, True)
        else:
            t0 = time.perf_counter()
            log = trial_build(device)
            v = Verdict(log is None, "" if log is None else cause_of(log), time.perf_counter() - t0, False)
            _write(path, key, v)
        _memo[key] = v
        return v
