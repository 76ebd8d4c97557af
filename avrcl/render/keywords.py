"""``avrcl.render(store, **keywords)``: one image from Python, the keywords being
``avrcl render``'s flags (``_`` for ``-``).

:func:`render` checks the keywords and hands them to
:func:`avrcl.render.options.render_view`, the whole of ``avrcl render`` but for parsing
flags; the package module :mod:`avrcl.render` answers the call with it, and
:mod:`avrcl.api` lists it beside ``preprocess`` and ``open_store``.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from ..core.camera import Camera
    from ..store import Store
    from .options import TypeStyle

__all__ = ["render"]


#: render()'s keywords, for naming close matches of a misspelt one.
_RENDER_KEYWORDS = ("size", "output", "camera", "like", "projection", "eye", "target", "up", "view_dir", "fov",
                    "ortho_height", "background", "evaluation", "styles", "opacity_scale", "opacity_curve", "step",
                    "opacity_path", "roi", "level", "max_voxels", "volume_dtype", "verify", "allow_incomplete",
                    "device")


def render(store: Store | str | os.PathLike[str], *, size: tuple[int, int] | str | None = None,
           output: str | os.PathLike[str] | None = None, camera: Camera | None = None,
           like: str | os.PathLike[str] | None = None, projection: str | None = None,
           eye: Sequence[float] | None = None, target: Sequence[float] | None = None,
           up: Sequence[float] | None = None, view_dir: Sequence[float] | None = None,
           fov: float | None = None, ortho_height: float | None = None,
           background: Sequence[float] | None = None, evaluation: str | None = None,
           styles: Mapping[str, TypeStyle | Mapping[str, Any]] | None = None,
           opacity_scale: float | None = None, opacity_curve: Sequence[tuple[float, float]] | None = None,
           step: float | None = None, opacity_path: str | None = None, roi: Sequence[Any] | None = None,
           level: int | None = None, max_voxels: int | None = None, volume_dtype: str | None = None,
           verify: bool = True, allow_incomplete: bool = False, device: str | None = None,
           **unknown: Any) -> np.ndarray:
    """Render one image of a store (``avrcl render``): an RGBA float32 array.

    Every keyword is the ``avrcl render`` flag of that name (``_`` for ``-``); None
    keeps the default, or the value a ``like`` image records.

    Parameters
    ----------
    store : Store or path
        An opened store (:func:`open_store`) or its folder.
    size : (width, height) or "WxH", optional
        Pixels (default: the ``camera``'s or ``like`` image's, else 512 x 512).
    output : path, optional
        Also write the image: ``.png`` (8-bit sRGB) or ``.exr`` (linear float), with
        the metadata that ``like=`` (``avrcl render --like``) reads back.
    camera : avrcl.Camera, optional
        The whole camera (its size unless ``size``); not combined with the camera
        keywords below (change it with ``camera.with_(...)``).
    like : path, optional
        An image avrcl wrote: start from its camera and settings.
    projection : {"perspective", "orthographic"}, optional
    eye, target, up : 3 floats, optional
        World-frame eye position, look-at point (default: the region's centre) and up
        vector (default ``(0, 0, 1)``).
    view_dir : 3 floats, optional
        From the region's centre towards the eye, for the default framing.
    fov : float, optional
        Vertical field of view, degrees (perspective; default 30).
    ortho_height : float, optional
        World height of the image (orthographic).
    background : 3 or 4 floats, optional
        Linear RGB[A] behind the volume (default opaque black).
    evaluation : {"block", "voxel"}, optional
        SH basis once per block (the paper's, default) or per voxel (exact).
    styles : mapping, optional
        Per line type name: ``{"scale": S, "tint": (r, g, b), "visible": bool}`` or an
        :class:`avrcl.render.TypeStyle` (``--type NAME:scale=S,...``): thickness and
        colour without preprocessing again.
    opacity_scale : float, optional
        Global scale of the optical depth.
    opacity_curve : sequence of (in, out), optional
        Piecewise-linear opacity curve nodes in [0, 1].
    step : float, optional
        Sample spacing, voxel edges (default 0.5).
    opacity_path : {"chord", "edge"}, optional
        Path for which voxel opacity is defined (default chord, 2h/3).
    roi : (lo, hi) or 6 floats, optional
        Render only this world box.
    level : int, optional
        Store level (default: the finest whose region fits ``max_voxels``).
    max_voxels : int, optional
        Voxel budget of the automatic level choice.
    volume_dtype : {"float16", "float32"}, optional
        Precision of the evaluated RGBA volume on the device (default float16).
    verify : bool
        Check the block files' sha256 (``--no-verify`` is False).
    allow_incomplete : bool
        Render a store whose job has not finished (missing blocks are empty space).
    device : str, optional
        OpenCL device (``--device``).

    Returns
    -------
    numpy.ndarray
        ``(height, width, 4)`` float32: linear RGB with premultiplied alpha,
        composited over ``background``, row 0 at the top: the pixels ``avrcl render``
        writes to OpenEXR. ``avrcl.io.imageio.to_srgb8(image)`` gives the 8-bit sRGB
        pixels of its PNG.

    Raises
    ------
    TypeError
        An unknown keyword (naming the close matches), or ``camera`` with camera
        keywords.
    avrcl.core.errors.StoreError
        No store, a corrupt block, or an incomplete store without ``allow_incomplete``.
    avrcl.core.errors.SceneError
        An invalid camera or style value (``step must be in [0.01, 4] voxel edges``).

    Examples
    --------
    >>> image = avrcl.render("helix.avr", size=(64, 48), view_dir=(1, 0, 0.3))  # doctest: +SKIP
    >>> image.shape, image.dtype  # doctest: +SKIP
    ((48, 64, 4), dtype('float32'))
    """
    from ..core.camera import image_size
    from .options import render_view

    if unknown:
        name = sorted(unknown)[0]
        close = difflib.get_close_matches(name, _RENDER_KEYWORDS, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
        raise TypeError(f"render() got an unexpected keyword argument {name!r}{hint}")
    cam_opts = {"projection": projection, "eye": eye, "target": target, "up": up, "view_dir": view_dir,
                "fov": fov, "ortho_height": ortho_height}
    if camera is not None and any(v is not None for v in cam_opts.values()):
        given = sorted(k for k, v in cam_opts.items() if v is not None)
        raise TypeError(f"render(): camera= is a whole camera; give it or {', '.join(given)}, not both "
                        "(camera.with_(...) changes one)")
    result = render_view(
        store, output, like=like, camera=camera, size=image_size(size, "size"), verify=verify,
        allow_incomplete=allow_incomplete, device=device, incomplete_hint="allow_incomplete=True",
        background=background, evaluation=evaluation, styles=styles, opacity_scale=opacity_scale,
        opacity_curve=opacity_curve, step=step, opacity_path=opacity_path, roi=roi, level=level,
        max_voxels=max_voxels, volume_dtype=volume_dtype, **cam_opts)
    return result.image
