"""avrcl: Anisotropic Volume Rendering of extremely dense, thin line data on OpenCL.

After Schussman and Ma, "Anisotropic Volume Rendering for Extremely Dense, Thin Line
Data" (IEEE Visualization 2004).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("avrcl")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__", "open_store"]


def __getattr__(name: str):  # lazy: keeps `avrcl --version` free of numpy
    if name == "open_store":
        from .store import open_store

        return open_store
    raise AttributeError(f"module 'avrcl' has no attribute {name!r}")
