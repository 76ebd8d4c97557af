"""The page's view (camera and render-time controls) as the renderer's camera and options,
and as the ``avrcl render`` command line that makes the same image.

The page sends its view as JSON (:func:`parse_view`)::

    {"camera": {"eye": [x, y, z], "target": [...], "up": [...], "projection": "perspective",
                "fov_deg": 30, "ortho_height": 1, "width": 512, "height": 512},
     "level": 0, "roi": [x0, y0, z0, x1, y1, z1] | null,
     "styles": {"TYPE": {"scale": 1, "tint": [r, g, b], "visible": true}},
     "opacity_scale": 1, "opacity_curve": [[0, 0], [1, 1]], "evaluation": "block"}

All keys but ``camera`` may be left out (the renderer's defaults). Camera vectors are world
frame, the ROI a world box; ``level`` a store level.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Mapping
from typing import Any

from ..core.camera import Camera
from ..core.errors import SceneError
from ..render.settings import OpacityTransfer, RenderSettings, TypeStyle

#: Most nodes of the opacity curve the page's shader takes (a uniform array).
MAX_CURVE_NODES = 16
#: Largest image edge a view may ask for, pixels (the server renders fallback frames).
MAX_IMAGE_EDGE = 4096


def _floats(v: Any, n: int, what: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise SceneError(f"view: {what} must be {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise SceneError(f"view: {what} must be {n} numbers, got {v!r}")
    return out


def parse_view(view: Mapping[str, Any] | str, types: list[str] | tuple[str, ...]) -> tuple[Camera, dict[str, Any]]:
    """(camera, options of :func:`avrcl.render.options.settings_from_options`) of the page's view.

    ``types``: the store's line types (a style of another type is refused). Raises
    :class:`~avrcl.core.errors.SceneError` naming what is wrong.
    """
    if isinstance(view, str):
        try:
            view = json.loads(view)
        except ValueError as exc:
            raise SceneError(f"view: not JSON ({exc})") from None
    if not isinstance(view, Mapping):
        raise SceneError("view: expected a JSON object")
    unknown = sorted(set(view) - {"camera", "level", "roi", "styles", "opacity_scale", "opacity_curve",
                                  "evaluation"})
    if unknown:
        raise SceneError(f"view: unknown keys {unknown}")
    cam = view.get("camera")
    if not isinstance(cam, Mapping):
        raise SceneError("view: 'camera' must be an object")
    camera = Camera.from_dict(dict(cam))
    if max(camera.width, camera.height) > MAX_IMAGE_EDGE:
        raise SceneError(f"view: image of {camera.width}x{camera.height} pixels; at most {MAX_IMAGE_EDGE} a side")
    opts: dict[str, Any] = {}
    if view.get("level") is not None:
        opts["level"] = int(view["level"])
    if view.get("roi") is not None:
        opts["roi"] = _floats(view["roi"], 6, "roi")
    styles = view.get("styles") or {}
    if not isinstance(styles, Mapping):
        raise SceneError("view: 'styles' must be an object")
    parsed = {}
    for name, st in styles.items():
        if name not in types:
            raise SceneError(f"view: no line type {name!r} in the store (it has {list(types)})")
        if not isinstance(st, Mapping) or set(st) - {"scale", "tint", "visible"}:
            raise SceneError(f"view: style of {name!r} must have only scale, tint, visible")
        parsed[name] = TypeStyle(**{k: (_floats(v, 3, "tint") if k == "tint" else v) for k, v in st.items()})
    if parsed:
        opts["styles"] = parsed
    if view.get("opacity_scale") is not None:
        opts["opacity_scale"] = float(view["opacity_scale"])
    if view.get("opacity_curve") is not None:
        curve = tuple(_floats(n, 2, "an opacity curve node") for n in view["opacity_curve"])
        if not 1 <= len(curve) <= MAX_CURVE_NODES:
            raise SceneError(f"view: the opacity curve needs 1..{MAX_CURVE_NODES} nodes, got {len(curve)}")
        OpacityTransfer(1.0, curve)  # checked here, with its own message
        opts["opacity_curve"] = curve
    if view.get("evaluation") is not None:
        opts["evaluation"] = str(view["evaluation"])
        RenderSettings(evaluation=opts["evaluation"])  # type: ignore[arg-type]
    return camera, opts


def _num(x: float) -> str:
    return f"{float(x):.9g}"


def _vec(v: Any) -> str:
    return ",".join(_num(x) for x in v)


def render_command(store: str, camera: Camera, options: Mapping[str, Any], output: str = "view.png",
                   incomplete: bool = False) -> str:
    """The ``avrcl render`` command line (POSIX shell quoting) that renders ``camera`` and
    ``options`` (as :func:`parse_view` gives them) of ``store`` into ``output``;
    ``incomplete``: the store misses blocks (``--allow-incomplete``, as the page shows it)."""
    # --flag=value: a value may start with "-" ("--eye -1,2,3" would read as another flag)
    argv = ["avrcl", "render", store, "-o", output, f"--size={camera.width}x{camera.height}",
            f"--projection={camera.projection}", f"--eye={_vec(camera.eye)}", f"--target={_vec(camera.target)}",
            f"--up={_vec(camera.up)}"]
    if camera.orthographic:
        argv += [f"--ortho-height={_num(camera.ortho_height)}"]
    else:
        argv += [f"--fov={_num(camera.fov_deg)}"]
    if options.get("level") is not None:
        argv += [f"--level={int(options['level'])}"]
    if options.get("roi") is not None:
        argv += [f"--roi={_vec(options['roi'])}"]
    for name, st in dict(options.get("styles") or {}).items():
        if st == TypeStyle():
            continue
        parts = []
        if st.scale != 1.0:
            parts.append(f"scale={_num(st.scale)}")
        if st.tint != (1.0, 1.0, 1.0):
            parts.append("tint=" + ":".join(_num(x) for x in st.tint))
        if not st.visible:
            parts.append("visible=0")
        argv += [f"--type={name}:{','.join(parts)}"]
    if options.get("opacity_scale") is not None and float(options["opacity_scale"]) != 1.0:
        argv += [f"--opacity-scale={_num(options['opacity_scale'])}"]
    curve = options.get("opacity_curve")
    if curve is not None and tuple(map(tuple, curve)) != OpacityTransfer().curve:
        argv += ["--opacity-curve=" + ",".join(f"{_num(a)}:{_num(b)}" for a, b in curve)]
    if options.get("evaluation") not in (None, "block"):
        argv += [f"--evaluation={options['evaluation']}"]
    if incomplete:
        argv += ["--allow-incomplete"]
    return shlex.join(argv)
