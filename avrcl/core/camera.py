"""Cameras for the renderer: perspective and orthographic, pixel rays and projection.

Frames and units
----------------
* World frame and world units, as everywhere in avrcl.
* Camera frame: ``forward = normalize(target - eye)``, ``right = normalize(forward x up)``,
  ``up' = right x forward`` (screen up). The image's columns grow along ``right``, its
  rows grow *down* (row 0 is the top of the image), as in every image file format.
* Pixel ``(col, row)`` covers ``[col, col+1) x [row, row+1)`` in continuous pixel
  coordinates; its ray goes through the centre ``(col + 0.5, row + 0.5)``. Pixels are
  square: a perspective camera's ``fov_deg`` is the *vertical* full angle, an
  orthographic camera's ``ortho_height`` the world height of the whole image.
* The view vector ``V`` of avrcl (from a point *towards* the eye) is
  ``normalize(eye - p)`` for perspective and ``-forward`` for orthographic cameras.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from .errors import SceneError
from .scene import Vec3, vec3

Projection = Literal["perspective", "orthographic"]

#: Default direction from the data's centre towards the eye when framing a box: a
#: three-quarter view from above, so that no axis is seen end-on.
DEFAULT_VIEW_DIRECTION: Vec3 = (1.0, -1.4, 0.9)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Camera:
    """A pinhole (perspective) or parallel (orthographic) camera and its image size.

    ``eye``, ``target``, ``up``: world frame (``up`` need not be orthogonal to the view,
    only not parallel to it). ``fov_deg``: vertical full field of view (perspective).
    ``ortho_height``: world height of the image (orthographic). ``width``, ``height``:
    pixels.
    """

    eye: Vec3
    target: Vec3
    up: Vec3 = (0.0, 0.0, 1.0)
    projection: Projection = "perspective"
    fov_deg: float = 30.0
    ortho_height: float = 1.0
    width: int = 512
    height: int = 512

    def __post_init__(self) -> None:
        for name in ("eye", "target", "up"):
            object.__setattr__(self, name, vec3(getattr(self, name), f"camera {name}"))
        if self.projection not in ("perspective", "orthographic"):
            raise SceneError(f"camera projection must be perspective or orthographic, got {self.projection!r}")
        fov = float(self.fov_deg)
        if not (0.0 < fov < 180.0):
            raise SceneError(f"camera fov_deg must be in (0, 180), got {self.fov_deg!r}")
        oh = float(self.ortho_height)
        if not (math.isfinite(oh) and oh > 0):
            raise SceneError(f"camera ortho_height must be > 0, got {self.ortho_height!r}")
        w, h = int(self.width), int(self.height)
        if w < 1 or h < 1:
            raise SceneError(f"image size must be at least 1x1, got {self.width}x{self.height}")
        object.__setattr__(self, "fov_deg", fov)
        object.__setattr__(self, "ortho_height", oh)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        f = np.subtract(self.target, self.eye)
        if np.linalg.norm(f) < 1e-12 * max(1.0, float(np.abs(self.eye).max())):
            raise SceneError("camera eye and target coincide")
        if np.linalg.norm(np.cross(_unit(f), _unit(np.asarray(self.up)))) < 1e-9:
            raise SceneError(f"camera up {self.up} is parallel to the view direction")

    # -- frame -------------------------------------------------------------------------

    @property
    def orthographic(self) -> bool:
        return self.projection == "orthographic"

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame unit vectors ``(right, screen_up, forward)``."""
        f = _unit(np.subtract(self.target, self.eye).astype(np.float64))
        r = _unit(np.cross(f, np.asarray(self.up, dtype=np.float64)))
        return r, np.cross(r, f), f

    @property
    def pixel_pitch(self) -> float:
        """Pixel edge: world units for orthographic cameras, per unit depth for perspective."""
        if self.orthographic:
            return self.ortho_height / self.height
        return 2.0 * math.tan(math.radians(self.fov_deg) / 2.0) / self.height

    def pixel_size(self, depth: float | np.ndarray = 1.0) -> float | np.ndarray:
        """World edge of a pixel at ``depth`` (distance along ``forward`` from the eye)."""
        return self.pixel_pitch if self.orthographic else self.pixel_pitch * np.asarray(depth)

    # -- rays and projection -------------------------------------------------------------

    def _screen_offsets(self, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Screen offsets (pixel pitches) of continuous pixel coordinates from the centre."""
        u = np.asarray(cols, dtype=np.float64) - self.width / 2.0
        v = self.height / 2.0 - np.asarray(rows, dtype=np.float64)
        return u, v

    def rays(self, cols: np.ndarray | None = None, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (..., 3) of the rays through pixel centres.

        Default: every pixel, shaped (height, width, 3). Otherwise ``cols``, ``rows``
        are integer pixel indices (broadcast together).
        """
        if cols is None or rows is None:
            rows, cols = np.mgrid[0 : self.height, 0 : self.width]
        u, v = self._screen_offsets(np.asarray(cols) + 0.5, np.asarray(rows) + 0.5)
        r, up, f = self.frame()
        s = self.pixel_pitch
        offset = (u[..., None] * r + v[..., None] * up) * s
        eye = np.asarray(self.eye, dtype=np.float64)
        if self.orthographic:
            return eye + offset, np.broadcast_to(f, offset.shape).copy()
        return np.broadcast_to(eye, offset.shape).copy(), _unit(f + offset)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous pixel coordinates ``(col, row)`` (..., 2) and depth (...) of world points.

        Depth is the distance along ``forward`` from the eye (world units); a point at
        the centre of pixel (c, r) projects to (c + 0.5, r + 0.5).
        """
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.eye, dtype=np.float64)
        r, up, f = self.frame()
        x, y, depth = p @ r, p @ up, p @ f
        if not self.orthographic:
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = x / depth, y / depth
        s = self.pixel_pitch
        col = x / s + self.width / 2.0
        row = self.height / 2.0 - y / s
        return np.stack([col, row], axis=-1), depth

    def view_vectors(self, points: np.ndarray) -> np.ndarray:
        """avrcl's ``V`` (..., 3): unit vectors from world points towards the eye."""
        p = np.asarray(points, dtype=np.float64)
        if self.orthographic:
            return np.broadcast_to(-self.frame()[2], p.shape).copy()
        return _unit(np.asarray(self.eye, dtype=np.float64) - p)

    # -- serialisation ---------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("eye", "target", "up"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        try:
            return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})
        except TypeError as exc:
            raise SceneError(f"not a camera description: {d!r}") from exc

    def with_(self, **changes: Any) -> Camera:
        return Camera.from_dict({**self.to_dict(), **changes})


def frame_box(
    lo: np.ndarray | tuple[float, float, float],
    hi: np.ndarray | tuple[float, float, float],
    *,
    width: int = 512,
    height: int = 512,
    projection: Projection = "perspective",
    direction: np.ndarray | tuple[float, float, float] = DEFAULT_VIEW_DIRECTION,
    fov_deg: float = 30.0,
    up: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0),
    margin: float = 1.05,
) -> Camera:
    """A camera looking at the centre of the world box ``[lo, hi]`` that shows all of it.

    ``direction``: from the box centre towards the eye (any length). The box's bounding
    sphere (radius times ``margin``) fits the narrower of the two image axes. ``up`` is
    replaced by another axis when it is parallel to ``direction``.
    """
    lo_a = np.asarray(lo, dtype=np.float64)
    hi_a = np.asarray(hi, dtype=np.float64)
    centre = 0.5 * (lo_a + hi_a)
    radius = max(0.5 * float(np.linalg.norm(hi_a - lo_a)), 1e-12) * float(margin)
    d = np.asarray(direction, dtype=np.float64)
    if not np.linalg.norm(d) > 0:
        raise SceneError(f"view direction must be non-zero, got {direction!r}")
    d = _unit(d)
    up_a = np.asarray(up, dtype=np.float64)
    if np.linalg.norm(np.cross(d, _unit(up_a))) < 1e-3:
        up_a = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    aspect = width / height
    if projection == "orthographic":
        ortho_height = 2.0 * radius / min(1.0, aspect)
        eye = centre + d * (2.0 * radius)
        return Camera(tuple(eye), tuple(centre), tuple(up_a), projection, fov_deg, ortho_height, width, height)
    half_v = math.radians(fov_deg) / 2.0
    half_min = min(half_v, math.atan(math.tan(half_v) * aspect))
    dist = radius / math.sin(half_min)
    eye = centre + d * dist
    return Camera(tuple(eye), tuple(centre), tuple(up_a), projection, fov_deg, 1.0, width, height)


def image_size(size: str | Sequence[int] | None, what: str = "--size") -> tuple[int, int] | None:
    """``(width, height)`` in pixels from ``"WxH"`` text or a pair (None stays None)."""
    if size is None or (isinstance(size, str) and not size):
        return None
    try:
        w, h = (int(x) for x in (size.lower().split("x") if isinstance(size, str) else size))
    except (ValueError, TypeError):
        raise SceneError(f"{what} must be WxH, got {size!r}") from None
    return w, h


def camera_from_options(size: str | Sequence[int] | None, recorded: dict[str, Any] | None, default: Any, *,
                        projection: Projection | None = None, eye: Sequence[float] | None = None,
                        target: Sequence[float] | None = None, up: Sequence[float] | None = None,
                        view_dir: Sequence[float] | None = None, fov: float | None = None,
                        ortho_height: float | None = None) -> Camera:
    """The camera that the camera options of ``avrcl render`` and :func:`avrcl.render` describe.

    ``size``: ``"WxH"`` or ``(width, height)`` pixels; default the recorded camera's,
    else 512x512. ``recorded``: a camera (as :meth:`Camera.to_dict`, e.g. of a ``--like``
    image), used as it is unless another camera option is given.
    ``default(width, height, projection, direction, fov_deg)`` frames the data from
    ``view_dir`` (world, from the data towards the eye); ``eye``, ``target``, ``up``
    (world), ``fov`` (degrees) and ``ortho_height`` (world units) then override it.
    """
    wh = image_size(size)
    if wh is not None:
        w, h = wh
    elif recorded:
        w, h = int(recorded["width"]), int(recorded["height"])
    else:
        w, h = 512, 512
    explicit = any(x is not None for x in (eye, target, up, fov, ortho_height, projection, view_dir))
    if recorded is not None and not explicit:
        return Camera.from_dict({**recorded, "width": w, "height": h})
    projection = projection or (recorded or {}).get("projection", "perspective")
    fov = fov or (recorded or {}).get("fov_deg", 30.0)
    base = default(w, h, projection, view_dir or DEFAULT_VIEW_DIRECTION, fov)
    changes: dict[str, Any] = {}
    for k, v in (("eye", eye), ("target", target), ("up", up), ("fov_deg", fov), ("ortho_height", ortho_height)):
        if v is not None:
            changes[k] = list(v) if isinstance(v, tuple) else v
    return base.with_(**changes) if changes else base
