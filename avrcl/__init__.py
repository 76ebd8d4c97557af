"""avrcl: Anisotropic Volume Rendering of extremely dense, thin line data on OpenCL.

After Schussman and Ma, "Anisotropic Volume Rendering for Extremely Dense, Thin Line
Data" (IEEE Visualization 2004).

From Python (``docs/python-api.md``)::

    report = avrcl.preprocess(segments_or_paths, "lines.avr", resolution=128, order=6)
    image = avrcl.render("lines.avr", size=(640, 480), view_dir=(1, 0, 0.3))  # (480, 640, 4) float32

``avrcl.preprocess``, ``avrcl.open_store``, ``avrcl.render`` (:mod:`avrcl.api`; the
module :mod:`avrcl.render` itself answers the call), ``avrcl.Scene`` and
``avrcl.Camera``, and ``avrcl.make_segments`` with its ``avrcl.SEGMENT_DTYPE`` for
segments held in memory, imported on first use.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("avrcl")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["SEGMENT_DTYPE", "Camera", "Scene", "__version__", "make_segments", "open_store", "preprocess",
           "render"]

#: The public names, and the module each is imported from on first use.
_LAZY = {"preprocess": ".api", "open_store": ".api", "Scene": ".core.scene", "Camera": ".core.camera",
         "make_segments": ".core.segments", "SEGMENT_DTYPE": ".core.segments"}


def __getattr__(name: str):  # lazy: keeps `avrcl --version` free of numpy
    import importlib

    if name == "render":  # the module avrcl.render is callable: avrcl.render(store, size=...)
        return importlib.import_module(".render", __name__)
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'avrcl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
