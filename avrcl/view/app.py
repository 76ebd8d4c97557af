"""The viewer's HTTP side: the page, a store's manifest, its coefficients and fallback frames.

:func:`add_view_routes` adds the viewer's endpoints under a prefix to any FastAPI app
(``avrcl view``'s own, :func:`create_view_app`, at ``/``; ``avrcl serve``'s per finished
job, at ``/jobs/{job_id}/view``), the store found per request by a callable. Endpoints,
relative to the prefix (the page uses relative URLs, so it works under either)::

    GET /                      the page (static/index.html)
    GET /shaders.js, /viewer.js  its scripts
    GET /manifest              levels, line types, channels, SH order, default level and camera
    GET /region?level=&roi=    the region's texture layout (encoding.RegionTexture.meta)
    GET /region.bin?level=&roi=  its texels, float32 little endian (avrcl.view.encoding)
    GET /frame.png?view=JSON   a frame from the server's OpenCL renderer (the fallback)
    GET /command?view=JSON     the matching ``avrcl render`` command line

Security is the service's (:mod:`avrcl.service.security`): bound to loopback, any
request whose ``Host`` is not a loopback name is refused (DNS rebinding); bound to
anything else, a token is needed to start and every endpoint wants it
(``Authorization: Bearer``; the page takes it from its URL's ``#token=`` fragment).
"""

from __future__ import annotations

import sys
import tempfile
import threading
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..core.camera import DEFAULT_VIEW_DIRECTION, frame_box
from ..core.errors import AvrclError, SceneError
from ..render.volume import grid_of, region_voxels
from ..service.security import HostCheck, allowed_hosts, is_loopback, token_matches
from .encoding import (
    DEFAULT_BUDGET,
    MIN_TEXTURE_ROWS,
    RegionTexture,
    fitting_level,
    load_texture,
    region_bytes,
)
from .state import parse_view, render_command

#: The page's scripts (static/NAME.js).
SCRIPTS = ("shaders", "viewer")
#: Encoded regions kept per store (the page asks for the meta, then the texels).
KEEP_REGIONS = 2
#: Largest region the server encodes, texture bytes (no browser takes more than a few hundred MiB).
MAX_REGION_BYTES = 1 << 30


class ViewStore:
    """One store the viewer shows: its opened reader, the last encoded regions, and a
    renderer for fallback frames (made on the first, on ``device``). Thread-safe. ``max_bytes``:
    the largest region it encodes (:data:`MAX_REGION_BYTES`)."""

    def __init__(self, path: str | Path, device: str | None = None, verify: bool = True,
                 max_bytes: int = MAX_REGION_BYTES) -> None:
        from ..store import open_store

        self.path = str(Path(path).resolve())
        self.store = open_store(self.path)
        self.device = device
        self.verify = verify
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._render_lock = threading.Lock()
        self._regions: dict[tuple[Any, ...], RegionTexture] = {}
        self._renderer: Any = None

    def manifest(self, budget: int, max_rows: int) -> dict[str, Any]:
        s = self.store
        levels = []
        for lv in range(int(s.levels)):
            g = grid_of(s, lv)
            levels.append({"level": lv, "shape": [int(x) for x in g.shape], "h": float(g.h),
                           "lo": np.asarray(g.lo, dtype=np.float64).tolist(),
                           "hi": np.asarray(g.hi, dtype=np.float64).tolist(), "block_size": int(g.block_size)})
        level = fitting_level(s, None, budget, max_rows)
        g = grid_of(s, level)
        lo, hi = region_voxels(g, None)
        cam = frame_box(g.lo + lo * g.h, g.lo + hi * g.h, width=512, height=512, direction=DEFAULT_VIEW_DIRECTION)
        return {"store": self.path, "name": Path(self.path).name, "levels": levels, "types": list(s.types),
                "channels": list(s.channels), "sh_order": int(s.sh_order), "default_level": level,
                "default_camera": cam.to_dict(), "missing_blocks": s.missing_blocks}

    def region(self, level: int, roi: tuple[Any, Any] | None) -> RegionTexture:
        key = (level, roi)
        with self._lock:
            hit = self._regions.get(key)
            if hit is None:
                need = region_bytes(self.store, level, roi) if 0 <= level < int(self.store.levels) else 0
                if need > self.max_bytes:
                    raise SceneError(f"level {level}'s region needs up to {need / 2**20:.0f} MiB of textures, more "
                                     f"than the viewer's {self.max_bytes / 2**20:.0f} MiB; choose a coarser level "
                                     f"or a region")
                hit = load_texture(self.store, level, roi, verify=self.verify)
                if len(self._regions) >= KEEP_REGIONS:
                    self._regions.pop(next(iter(self._regions)))
                self._regions[key] = hit
            return hit

    def frame_png(self, view: str) -> bytes:
        """The view rendered by :class:`avrcl.render.Renderer`, as an sRGB PNG."""
        from ..io.imageio import write_png
        from ..ocl import get_runtime
        from ..render import Renderer
        from ..render.options import settings_from_options

        camera, options = parse_view(view, list(self.store.types))
        settings, _ = settings_from_options(None, **options)
        with self._render_lock:
            if self._renderer is None:
                self._renderer = Renderer(self.store, get_runtime(self.device), verify=self.verify)
            result = self._renderer.render(camera, settings)
        with tempfile.TemporaryDirectory(prefix="avrcl-view-") as d:
            out = Path(d) / "frame.png"
            write_png(out, result.image, result.metadata())
            return out.read_bytes()

    def command(self, view: str) -> str:
        camera, options = parse_view(view, list(self.store.types))
        return render_command(self.path, camera, options, incomplete=bool(self.store.missing_blocks))


def _roi(text: str | None) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    if not text:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise HTTPException(400, f"roi must be six comma-separated numbers, got {text[:100]!r}") from None
    if len(v) != 6:
        raise HTTPException(400, f"roi must be six comma-separated numbers, got {text[:100]!r}")
    return v[:3], v[3:]


def _static(name: str) -> str:
    return resources.files("avrcl.view").joinpath(f"static/{name}").read_text(encoding="utf-8")


def add_view_routes(app: FastAPI, prefix: str, store_of: Callable[[Request], ViewStore]) -> None:
    """The viewer's endpoints under ``prefix`` ("" or a path like ``/jobs/{job_id}/view``, whose
    parameters ``store_of`` reads from ``request.path_params``). ``store_of`` raises
    HTTPException when there is nothing to show."""

    def guarded(fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except AvrclError as exc:
            raise HTTPException(400, str(exc)) from None

    if prefix:
        @app.get(prefix, include_in_schema=False)
        def slash(request: Request) -> RedirectResponse:
            return RedirectResponse(request.url.path + "/")

    @app.get(prefix + "/", response_class=HTMLResponse, summary="the viewer page")
    def page(request: Request) -> HTMLResponse:
        store_of(request)
        return HTMLResponse(_static("index.html"))

    @app.get(prefix + "/{script}.js", include_in_schema=False)
    def script(script: str) -> Response:
        if script not in SCRIPTS:
            raise HTTPException(404, f"no script {script}.js")
        return Response(_static(f"{script}.js"), media_type="text/javascript")

    @app.get(prefix + "/manifest", summary="the store's levels, types and the default view")
    def manifest(request: Request, budget: int = Query(DEFAULT_BUDGET, ge=1),
                 max_rows: int = Query(MIN_TEXTURE_ROWS, ge=1)) -> JSONResponse:
        vs = store_of(request)
        return JSONResponse(guarded(lambda: vs.manifest(budget, max_rows)))

    @app.get(prefix + "/region", summary="the layout of a level's region in the coefficient texture")
    def region(request: Request, level: int = Query(..., ge=0), roi: str | None = None) -> JSONResponse:
        vs = store_of(request)
        return JSONResponse(guarded(lambda: vs.region(level, _roi(roi)).meta))

    @app.get(prefix + "/region.bin", summary="the region's coefficient texels (float32 little endian)")
    def region_bin(request: Request, level: int = Query(..., ge=0), roi: str | None = None) -> Response:
        vs = store_of(request)
        tex = guarded(lambda: vs.region(level, _roi(roi)))
        return Response(tex.data.astype("<f4", copy=False).tobytes(), media_type="application/octet-stream")

    @app.get(prefix + "/frame.png", summary="a frame from the server's renderer (the page's fallback)")
    def frame(request: Request, view: str = Query(..., max_length=20000)) -> Response:
        vs = store_of(request)
        return Response(guarded(lambda: vs.frame_png(view)), media_type="image/png")

    @app.get(prefix + "/command", summary="the avrcl render command line of a view")
    def command(request: Request, view: str = Query(..., max_length=20000)) -> JSONResponse:
        vs = store_of(request)
        return JSONResponse({"command": guarded(lambda: vs.command(view))})


def create_view_app(store: ViewStore, host: str, token: str | None,
                    configured_hosts: tuple[str, ...] = ()) -> FastAPI:
    """``avrcl view``'s app over one store: the viewer at ``/``, the service's rules
    (loopback: Host checked; elsewhere: the token on every endpoint, and needed to start)."""
    protect_all = not is_loopback(host)
    if protect_all and not token:
        raise AvrclError(f"refusing to serve on {host} without a token: set $AVRCL_TOKEN or pass --token-file")
    bearer = HTTPBearer(auto_error=False)

    async def need_token(creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:  # noqa: B008
        given = creds.credentials if creds is not None and creds.scheme.lower() == "bearer" else None
        if not token_matches(token, given):
            raise HTTPException(401, "a valid bearer token is required (Authorization: Bearer TOKEN)",
                                headers={"WWW-Authenticate": "Bearer"})

    deps = [Depends(need_token)] if protect_all else []
    app = FastAPI(title="avrcl viewer", dependencies=deps, openapi_url=None, docs_url=None, redoc_url=None)
    add_view_routes(app, "", lambda request: store)
    names = allowed_hosts(host, configured_hosts)
    if names is not None:
        app.add_middleware(HostCheck, names=names)
    return app


def serve_view(store: ViewStore, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
               configured_hosts: tuple[str, ...] = (), log_level: str = "warning") -> None:
    """Serve the viewer until interrupted; prints ``avrcl view: http://HOST:PORT/`` once listening."""
    import uvicorn

    app = create_view_app(store, host, token, configured_hosts)

    class Server(uvicorn.Server):
        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            for srv in getattr(self, "servers", []):
                for s in srv.sockets:
                    h, p = s.getsockname()[:2]
                    shown = f"[{h}]" if ":" in h else h
                    print(f"avrcl view: http://{shown}:{p}/", flush=True)

    print(f"avrcl view: {store.path}", file=sys.stderr, flush=True)
    try:
        Server(uvicorn.Config(app, host=host, port=port, log_level=log_level, lifespan="off",
                              access_log=False, server_header=False)).run()
    except SystemExit as exc:  # uvicorn's exit after a failed start (it logged why: a port in use)
        if exc.code:
            raise AvrclError(f"cannot serve on {host}:{port} (see the message above)") from None
        raise
