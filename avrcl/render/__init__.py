"""The thin renderer (paper Section 6): AVR voxels -> RGBA voxels for a view -> ray-cast image.

Two stages, timed separately:

1. **Evaluation** (``kernels/evaluate.cl``): every stored voxel's truncated SH series of
   area ``A``, colour x area ``CA`` and optical depth ``tau`` (the store contract,
   ``docs/store.md``) is evaluated at the view vector ``V`` (from the voxel towards the
   eye) and its line types are recombined into one opacity-weighted RGBA voxel. The SH
   basis is evaluated once per block at ``V`` of the block centre (the paper's shortcut,
   ``evaluation="block"``) or at every voxel's own ``V`` (``"voxel"``, exact);
   :func:`evaluation_difference` measures what the shortcut costs.
2. **Ray casting** (``kernels/raycast.cl``): front-to-back compositing of trilinear,
   opacity-weighted samples with step-size opacity correction, early termination and
   empty-space skipping.

Frames and units: world frame and world units; the *region* is the voxel box
``[lo, lo + dims)`` of one level's grid that is loaded (the whole grid or a region of
interest); region voxel ``(i, j, k)`` is stored at ``i + nx*(j + ny*k)``. Semantics,
formulas and every departure from the contract: ``docs/render.md``.

Modules: :mod:`.settings` (styles, transfer, frame settings), :mod:`.volume` (loading a
region), :mod:`.evaluate` and :mod:`.raycast` (numpy references of the two stages),
:mod:`.renderer` (the host wrapper), :mod:`.programs` (its one program, compiled off a first
image's path), :mod:`.result`, :mod:`.difference` (per-block against
per-voxel), :mod:`.options` (keyword and flag settings -> one frame). Their public names are
re-exported here.

:class:`Renderer` is the host wrapper: it reads the store's blocks for a region once,
uploads their coefficients once, and per frame uploads only the per-block basis and the
style table. :func:`evaluate_reference` and :func:`raycast_reference` are the float64
numpy references the kernels are tested against.
"""

from __future__ import annotations

import sys
import types
from typing import Any

from .difference import EvaluationDifference, alpha_difference_bound, evaluation_difference
from .evaluate import (
    block_view_vectors,
    channel_sums,
    combine,
    correct_for_step,
    evaluate_reference,
    step_ratio,
    style_arrays,
)
from .raycast import premultiplied_background, raycast_reference
from .renderer import BRICK, Renderer, render
from .result import RenderResult
from .settings import (
    AREA_FLOOR,
    MAX_PER_VOXEL_ORDER,
    OPACITY_PATHS,
    BlockXYZ,
    Evaluation,
    OpacityPath,
    OpacityTransfer,
    RenderSettings,
    TypeStyle,
    Vec3,
)
from .volume import (
    RegionData,
    choose_level,
    corner_bits,
    dilate_cells,
    grid_of,
    leap_distances,
    load_region,
    occupied_cells,
    region_voxels,
)

__all__ = [
    "AREA_FLOOR", "BRICK", "MAX_PER_VOXEL_ORDER", "OPACITY_PATHS", "BlockXYZ", "Evaluation",
    "EvaluationDifference", "OpacityPath", "OpacityTransfer", "RegionData", "RenderResult",
    "RenderSettings", "Renderer", "TypeStyle", "Vec3", "alpha_difference_bound", "block_view_vectors",
    "channel_sums", "choose_level", "combine", "corner_bits", "correct_for_step", "dilate_cells", "evaluate_reference",
    "evaluation_difference", "grid_of", "leap_distances", "load_region", "occupied_cells", "premultiplied_background",
    "raycast_reference", "region_voxels", "render", "step_ratio", "style_arrays",
]

class _CallableModule(types.ModuleType):
    """This module, callable: ``avrcl.render(store, size=...)`` is :func:`avrcl.render.keywords.render`.

    The public function and this module share the name ``avrcl.render``; importing the
    module rebinds the package's attribute to it, so the module itself answers the call
    (the data model's "Customizing module attribute access": a ModuleType subclass).
    """

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from .keywords import render as api_render

        return api_render(*args, **kwargs)

    @property
    def __signature__(self) -> Any:  # what help() and notebooks show for the call
        import inspect

        from .keywords import render as api_render

        return inspect.signature(api_render)


sys.modules[__name__].__class__ = _CallableModule

