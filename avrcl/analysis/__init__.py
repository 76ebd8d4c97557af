"""Accuracy against ground truth: the tube reference, image comparison, the trade study.

``reference`` renders segments as supersampled opaque tubes (the ground truth, ``avrcl
reference``); ``compare`` measures two images against each other (``avrcl compare``);
the speed-accuracy trade study (``avrcl tradeoff``) is ``tradeoff_grid`` (light cases,
settings, the job of each point), ``tradeoff_reference`` (the cached reference and the
fixed view), ``tradeoff_run`` (running the points: :func:`run_study`,
:func:`reanalyse`), ``tradeoff_result`` (rows), ``fronts`` (Pareto fronts, the
recommendation), ``tradeoff_report`` (tables, plot, images) and ``figure4`` (the paper's
Figure 4); ``pilot`` and ``autotune`` choose settings from a target PSNR
(``avrcl preprocess --target-psnr``).

The entry points below are imported on first use, so that ``import avrcl.analysis``
stays free of numpy and OpenCL.
"""

from __future__ import annotations

__all__ = ["TubeRenderer", "compare_files", "compare_images", "figure4", "reanalyse", "render_tubes", "run_study"]

#: The public names, and the module each is imported from on first use.
_LAZY = {"TubeRenderer": ".reference", "render_tubes": ".reference", "compare_images": ".compare",
         "compare_files": ".compare", "run_study": ".tradeoff_run", "reanalyse": ".tradeoff_run",
         "figure4": ".figure4"}


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'avrcl.analysis' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
