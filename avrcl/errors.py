"""The project's own error types: every failure a user can cause names what and where."""

from __future__ import annotations


class AvrclError(Exception):
    """Base class of every error avrcl raises on purpose."""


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


class SceneError(AvrclError):
    """An invalid scene or job description (materials, lights, grid, SH settings)."""


class StoreError(AvrclError):
    """A coefficient store that is missing, of an unknown version, or corrupt."""
