"""Render settings (paper Section 6): per-type style, opacity transfer, and the knobs of one frame.

Plain frozen dataclasses with JSON round trips (``avrcl render --like``); the evaluation and
ray-casting code reads them (``docs/render.md``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from ..core.errors import SceneError
from ..core.scene import MAX_SH_ORDER

Vec3 = tuple[float, float, float]
BlockXYZ = tuple[int, int, int]
Evaluation = Literal["block", "voxel"]
OpacityPath = Literal["chord", "edge"]

#: Path length, in voxel edges, for which a voxel's opacity is defined. "edge": the
#: contract's h. "chord": the mean chord of a cube, 4V/S = 2h/3 (Cauchy), the path for
#: which Eq. 7's S_c/4 normalisation makes a thin line's integrated image opacity equal
#: its projected area (docs/render.md, "Opacity path").
OPACITY_PATHS: dict[str, float] = {"edge": 1.0, "chord": 2.0 / 3.0}

#: Highest SH order the per-voxel evaluation kernel accepts (its private basis array):
#: the job bound itself, so every store a job can make renders in every mode.
MAX_PER_VOXEL_ORDER = MAX_SH_ORDER

#: Colour quotient floor, relative to S_c/4 = 1.5 h^2 (contract: "1e-12 * 1.5 h^2").
AREA_FLOOR = 1e-12


# ------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class TypeStyle:
    """Render-time look of one line type: radius (opacity) scale, linear RGB tint, visibility."""

    scale: float = 1.0
    tint: Vec3 = (1.0, 1.0, 1.0)
    visible: bool = True

    def __post_init__(self) -> None:
        s = float(self.scale)
        if not (math.isfinite(s) and s >= 0):
            raise SceneError(f"type scale must be finite and >= 0, got {self.scale!r}")
        tint = tuple(float(x) for x in self.tint)
        if len(tint) != 3 or not all(math.isfinite(x) and x >= 0 for x in tint):
            raise SceneError(f"type tint must be three finite numbers >= 0, got {self.tint!r}")
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "tint", tint)
        object.__setattr__(self, "visible", bool(self.visible))

    @property
    def effective_scale(self) -> float:
        return self.scale if self.visible else 0.0


@dataclass(frozen=True)
class OpacityTransfer:
    """Opacity transfer: ``alpha = curve(1 - exp(-scale * tau))``.

    ``scale`` multiplies the optical depth (a global thickness); ``curve`` is a small
    table of ``(alpha_in, alpha_out)`` nodes, piecewise linear, constant beyond its ends
    (``np.interp``), with ``alpha_in`` ascending in [0, 1].
    """

    scale: float = 1.0
    curve: tuple[tuple[float, float], ...] = ((0.0, 0.0), (1.0, 1.0))

    def __post_init__(self) -> None:
        s = float(self.scale)
        if not (math.isfinite(s) and s >= 0):
            raise SceneError(f"opacity scale must be finite and >= 0, got {self.scale!r}")
        try:
            nodes = tuple((float(x), float(y)) for x, y in self.curve)
        except (TypeError, ValueError) as exc:
            raise SceneError(f"opacity curve must be (alpha_in, alpha_out) pairs, got {self.curve!r}") from exc
        if not nodes:
            raise SceneError("opacity curve needs at least one node")
        xs = [x for x, _ in nodes]
        if any(b < a for a, b in zip(xs, xs[1:], strict=False)) or min(xs) < 0 or max(xs) > 1:
            raise SceneError(f"opacity curve inputs must ascend within [0, 1], got {xs}")
        if not all(0.0 <= y <= 1.0 for _, y in nodes):
            raise SceneError(f"opacity curve outputs must lie in [0, 1], got {[y for _, y in nodes]}")
        object.__setattr__(self, "scale", s)
        object.__setattr__(self, "curve", nodes)

    def apply(self, alpha: np.ndarray) -> np.ndarray:
        xs, ys = np.array(self.curve).T
        return np.interp(np.asarray(alpha, dtype=np.float64), xs, ys)

    @property
    def is_identity(self) -> bool:
        """Whether the curve is alpha -> alpha on [0, 1] (the default): then the evaluation
        kernel takes the step-corrected opacity in one step, 1 - exp(-ratio scale tau)."""
        return self.curve[0][0] == 0.0 and self.curve[-1][0] == 1.0 and all(x == y for x, y in self.curve)

    @property
    def max_slope(self) -> float:
        """Largest |d curve / d alpha| (the curve's Lipschitz constant)."""
        xs, ys = np.array(self.curve).T
        dx = np.diff(xs)
        dy = np.abs(np.diff(ys))
        slopes = np.divide(dy, dx, out=np.where(dy > 0, np.inf, 0.0), where=dx > 0)
        return float(slopes.max()) if len(slopes) else 0.0


@dataclass(frozen=True)
class RenderSettings:
    """Everything besides the camera that decides an image (all of it goes into its metadata).

    ``styles``: per line type name (types not named get :class:`TypeStyle` defaults).
    ``evaluation``: SH basis per "block" (paper) or per "voxel" (exact).
    ``background``: straight RGBA (linear), composited behind the volume.
    ``step``: sample spacing in voxel edges. ``alpha_stop``: early ray termination.
    ``opacity_path``: "chord" (default) or "edge", see :data:`OPACITY_PATHS`.
    ``roi``: world box ``(lo, hi)`` to render, None for the whole grid. ``level``: store
    level, None to choose the finest whose region has at most ``max_voxels`` voxels.
    ``volume_dtype``: precision of the evaluated RGBA volume on the device (float16 by
    default: the ray caster is bound by memory traffic; accumulation is float32).
    ``cell_size``: macro-cell edge (voxels) for empty-space skipping; it changes no pixel
    (only where the ray caster leaps), and 4 (the volume's bricks) is faster than 8 on every
    store measured (docs/performance.md, seventh round).
    """

    styles: tuple[tuple[str, TypeStyle], ...] = ()
    transfer: OpacityTransfer = field(default_factory=OpacityTransfer)
    evaluation: Evaluation = "block"
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    step: float = 0.5
    alpha_stop: float = 0.995
    opacity_path: OpacityPath = "chord"
    roi: tuple[Vec3, Vec3] | None = None
    level: int | None = None
    max_voxels: int = 1 << 25
    volume_dtype: Literal["float32", "float16"] = "float16"
    cell_size: int = 4

    def __post_init__(self) -> None:
        styles = self.styles.items() if isinstance(self.styles, Mapping) else self.styles
        st = tuple((str(k), v if isinstance(v, TypeStyle) else TypeStyle(**dict(v))) for k, v in styles)
        if len({k for k, _ in st}) != len(st):
            raise SceneError(f"a line type is styled twice: {[k for k, _ in st]}")
        object.__setattr__(self, "styles", st)
        if not isinstance(self.transfer, OpacityTransfer):
            object.__setattr__(self, "transfer", OpacityTransfer(**dict(self.transfer)))
        if self.evaluation not in ("block", "voxel"):
            raise SceneError(f"evaluation must be 'block' or 'voxel', got {self.evaluation!r}")
        bg = tuple(float(x) for x in self.background)
        if len(bg) == 3:
            bg = (*bg, 1.0)
        if len(bg) != 4 or not all(math.isfinite(x) and x >= 0 for x in bg) or bg[3] > 1:
            raise SceneError(f"background must be RGB or RGBA, non-negative, alpha <= 1, got {self.background!r}")
        object.__setattr__(self, "background", bg)
        if not (math.isfinite(float(self.step)) and 0.01 <= float(self.step) <= 4.0):
            raise SceneError(f"step must be in [0.01, 4] voxel edges, got {self.step!r}")
        object.__setattr__(self, "step", float(self.step))
        if not (0.0 < float(self.alpha_stop) <= 1.0):
            raise SceneError(f"alpha_stop must be in (0, 1], got {self.alpha_stop!r}")
        object.__setattr__(self, "alpha_stop", float(self.alpha_stop))
        if self.opacity_path not in OPACITY_PATHS:
            raise SceneError(f"opacity_path must be one of {sorted(OPACITY_PATHS)}, got {self.opacity_path!r}")
        if self.roi is not None:
            lo, hi = (tuple(float(x) for x in b) for b in self.roi)
            if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise SceneError(f"roi must be (lo, hi) with lo < hi on every axis, got {self.roi!r}")
            object.__setattr__(self, "roi", (lo, hi))
        if self.volume_dtype not in ("float32", "float16"):
            raise SceneError(f"volume_dtype must be float32 or float16, got {self.volume_dtype!r}")
        if int(self.cell_size) < 2:
            raise SceneError(f"cell_size must be >= 2, got {self.cell_size!r}")
        object.__setattr__(self, "cell_size", int(self.cell_size))
        object.__setattr__(self, "max_voxels", int(self.max_voxels))

    def style(self, name: str) -> TypeStyle:
        return dict(self.styles).get(name, TypeStyle())

    def with_(self, **changes: Any) -> RenderSettings:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["styles"] = {k: asdict(v) for k, v in self.styles}
        return json.loads(json.dumps(d))  # tuples to lists

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RenderSettings:
        d = dict(d)
        if "styles" in d:
            d["styles"] = tuple((k, TypeStyle(**v)) for k, v in dict(d["styles"]).items())
        if "transfer" in d:
            t = dict(d["transfer"])
            d["transfer"] = OpacityTransfer(t.get("scale", 1.0), tuple(tuple(n) for n in t.get("curve", ((0, 0), (1, 1)))))
        if d.get("roi") is not None:
            d["roi"] = tuple(tuple(b) for b in d["roi"])
        try:
            return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})
        except TypeError as exc:
            raise SceneError(f"not render settings: {exc}") from exc
