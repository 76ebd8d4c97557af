"""The project's own error types: every failure a user can cause names what and where.

They cross process boundaries intact (a pool worker's error is pickled back to its
parent): each rebuilds from what it was made with. :func:`portable` turns anything
else a worker raises (pyopencl's errors hold an ``_ErrorRecord`` that does not
pickle) into one of them, message kept.
"""

from __future__ import annotations

import pickle


class AvrclError(Exception):
    """Base class of every error avrcl raises on purpose."""

    def __reduce__(self):  # type: ignore[override]
        # (class, args, state): subclasses with their own __init__ override _init_args.
        return (type(self), self._init_args(), self.__dict__ or None)

    def _init_args(self) -> tuple[object, ...]:
        return tuple(self.args)


class OpenCLUnavailable(AvrclError):
    """No usable OpenCL platform or device, with the fix in the message."""


class KernelBuildError(AvrclError):
    """An OpenCL program failed to compile; the message holds the build log."""


class InputError(AvrclError):
    """Bad line data: names the file, the record (segment or line index) and the reason."""

    def __init__(self, path: str, record: int | None, reason: str) -> None:
        self.path = str(path)
        self.record = record
        self.reason = reason
        where = f"{self.path}" if record is None else f"{self.path}: record {record}"
        super().__init__(f"{where}: {reason}")

    def _init_args(self) -> tuple[object, ...]:
        return (self.path, self.record, self.reason)


class SceneError(AvrclError):
    """An invalid scene or job description (materials, lights, grid, SH settings)."""


class StoreError(AvrclError):
    """A coefficient store that is missing, of an unknown version, or corrupt."""


def portable(exc: BaseException) -> BaseException:
    """``exc`` when it survives a pickle round trip, else the project's own error with its
    message: :class:`KernelBuildError` for a failed OpenCL build (the log included),
    :class:`AvrclError` naming the original type otherwise. For a worker to raise
    before its error is sent to the parent process."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - any failure to pickle or unpickle is what is handled here
        text = str(exc)
        kind = f"{type(exc).__module__}.{type(exc).__qualname__}"
        if "BUILD_PROGRAM_FAILURE" in text or "clBuildProgram" in text:
            return KernelBuildError(f"OpenCL build failed ({kind}):\n{text}")
        return AvrclError(f"{kind}: {text}")
    return exc
