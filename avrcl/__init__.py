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

__all__ = ["__version__"]
