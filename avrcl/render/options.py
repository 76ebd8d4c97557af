"""One image of a store from the options that ``avrcl render`` and :func:`avrcl.render` share.

:func:`render_view` is the whole of ``avrcl render`` but for parsing flags: the
settings (:func:`settings_from_options`, over those a ``like`` image records), the
camera (:func:`avrcl.core.camera.camera_from_options`), the refusal of an incomplete store,
the frame, and the image file with its metadata. The command line and the Python API
call it with the same names (a flag's name with ``_`` for ``-``), so they make the
same pixels.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from ..core.camera import Camera, camera_from_options
from ..core.errors import SceneError, StoreError
from .renderer import Renderer
from .result import RenderResult
from .settings import OpacityTransfer, RenderSettings, TypeStyle

log = logging.getLogger(__name__)

#: The style options (keywords of :func:`settings_from_options`; ``avrcl render``'s flags
#: ``--background``, ``--type`` (``styles``), ``--opacity-scale``, ...).
STYLE_OPTIONS = ("background", "evaluation", "styles", "opacity_scale", "opacity_curve", "step",
                 "opacity_path", "roi", "level", "max_voxels", "volume_dtype")
#: The camera options (keywords of :func:`avrcl.core.camera.camera_from_options` but ``size``).
CAMERA_OPTIONS = ("projection", "eye", "target", "up", "view_dir", "fov", "ortho_height")

Styles = Mapping[str, TypeStyle | Mapping[str, Any]] | Sequence[tuple[str, TypeStyle | Mapping[str, Any]]]


def settings_from_options(like: str | Path | None = None, *, background: Sequence[float] | None = None,
                          evaluation: str | None = None, styles: Styles | None = None,
                          opacity_scale: float | None = None,
                          opacity_curve: Sequence[tuple[float, float]] | None = None, step: float | None = None,
                          opacity_path: str | None = None, roi: Sequence[Any] | None = None,
                          level: int | None = None, max_voxels: int | None = None,
                          volume_dtype: str | None = None) -> tuple[RenderSettings, dict[str, Any] | None]:
    """Render settings and the recorded camera (a dict, or None) of the style options.

    ``like``: an image written by avrcl, whose recorded settings and camera are the
    starting point. ``styles``: per line type name, :class:`~avrcl.render.TypeStyle`
    fields (``scale``, ``tint``, ``visible``) changing that type's style. ``roi``: world
    box ``(lo, hi)`` or six numbers ``x0, y0, z0, x1, y1, z1``. The other options are
    :class:`~avrcl.render.RenderSettings` fields (``opacity_scale`` and
    ``opacity_curve`` its ``transfer``); None keeps the starting value.
    """
    from ..io.imageio import read_metadata

    base: dict[str, Any] = {}
    cam: dict[str, Any] | None = None
    if like:
        meta = read_metadata(like)
        if "settings" not in meta:
            raise SceneError(f"{like}: no avrcl metadata to start from")
        base = dict(meta["settings"])
        cam = dict(meta["camera"])
    s = RenderSettings.from_dict(base) if base else RenderSettings()
    ch: dict[str, Any] = {}
    if background is not None:
        ch["background"] = background
    if evaluation is not None:
        ch["evaluation"] = evaluation
    if styles:
        merged = dict(s.styles)
        for name, kw in (styles.items() if isinstance(styles, Mapping) else styles):
            kw = asdict(kw) if isinstance(kw, TypeStyle) else kw
            merged[name] = replace(merged.get(name, TypeStyle()), **kw)
        ch["styles"] = tuple(merged.items())
    if opacity_scale is not None or opacity_curve is not None:
        ch["transfer"] = OpacityTransfer(
            opacity_scale if opacity_scale is not None else s.transfer.scale,
            opacity_curve if opacity_curve is not None else s.transfer.curve)
    if step is not None:
        ch["step"] = step
    if opacity_path is not None:
        ch["opacity_path"] = opacity_path
    if roi is not None:
        ch["roi"] = (roi[:3], roi[3:]) if len(roi) == 6 else roi
    if level is not None:
        ch["level"] = level
    if max_voxels is not None:
        ch["max_voxels"] = max_voxels
    if volume_dtype is not None:
        ch["volume_dtype"] = volume_dtype
    return (s.with_(**ch) if ch else s), cam


def render_view(store: Any, output: str | Path | None = None, *, like: str | Path | None = None,
                camera: Camera | None = None, size: str | Sequence[int] | None = None, verify: bool = True,
                allow_incomplete: bool = False, device: str | None = None, incomplete_hint: str = "--allow-incomplete",
                **options: Any) -> RenderResult:
    """One frame of ``store`` (a path or an opened store), written to ``output`` when given.

    ``output``: ``.png`` (8-bit sRGB) or ``.exr`` (linear float), with the metadata that
    reproduces the image (``like``). ``camera``: a whole camera, in place of the one a
    ``like`` image records. ``size``: ``"WxH"`` or ``(width, height)``. ``verify``:
    check the block files' sha256. ``allow_incomplete``: render a store whose job has
    not finished (missing blocks are empty space) instead of raising
    :class:`~avrcl.core.errors.StoreError` (whose message says to pass ``incomplete_hint``). ``device``: the OpenCL device
    (:func:`avrcl.ocl.get_runtime`). ``options``: :data:`STYLE_OPTIONS` (see
    :func:`settings_from_options`) and :data:`CAMERA_OPTIONS` (see
    :func:`avrcl.core.camera.camera_from_options`).
    """
    from ..io.imageio import image_format, write_image
    from ..ocl import get_runtime
    from ..store import Store, incomplete_text, open_store

    if output is not None:
        image_format(output)  # fail on a bad extension before any work
    settings, cam = settings_from_options(like, **{k: options.pop(k) for k in STYLE_OPTIONS if k in options})
    if camera is not None:
        cam = camera.to_dict()
    camera_options = {k: options.pop(k) for k in CAMERA_OPTIONS if k in options}
    if options:
        raise TypeError(f"render_view() got unexpected options {sorted(options)}")
    opened = store if isinstance(store, Store) else open_store(store)
    name = store if not isinstance(store, Store) else store.path
    missing = opened.missing_blocks
    if missing and not allow_incomplete:
        raise StoreError(f"{name}: the store is incomplete, "
                         f"{incomplete_text(missing, int(opened.expected_blocks or 0))}; pass "
                         f"{incomplete_hint} to render what is there")
    if missing:
        log.warning("%s: rendering an incomplete store, %d block file(s) missing", name, missing)
    renderer = Renderer(opened, get_runtime(device), verify=verify)
    frame_camera = camera_from_options(
        size, cam, lambda w, h, projection, direction, fov: renderer.default_camera(
            settings, w, h, projection, direction, fov), **camera_options)
    result = renderer.render(frame_camera, settings)
    result.store_path = str(Path(opened.path).resolve())
    if output is not None:
        write_image(output, result.image, result.metadata())
    return result
