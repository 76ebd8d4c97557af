"""The scene: materials, lights, line types and SH settings, read by every stage.

One frozen value object (:class:`Scene`) describes what is being voxelized. Kernel
specialisation is derived from it in exactly one place, :func:`features`, so that a
headlight-only, grey, diffuse scene compiles to less work than coloured materials
under a sun ("model only what the scene requires").

Frames and units
----------------
* World frame: the coordinates of the input segments.
* Eye frame of a view direction ``V`` (unit vector from the voxel *towards* the eye):
  ``z_e = V``, ``x_e = normalize(U x V)`` (screen right), ``y_e = V x x_e`` (screen up),
  with world up ``U = +z``, or ``+y`` when ``|V . z| > 0.999``. A light with
  ``frame="eye"`` gives its direction in this frame, so the headlight is ``(0, 0, 1)``.
* Light directions point from the surface *towards* the light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .errors import SceneError

Vec3 = tuple[float, float, float]

# Bounds of what a scene may ask for, checked here and, with key paths, by the job model
# (avrcl.jobs.model) for the job file, the command line and the REST API alike.

#: Highest SH order a job may ask for: what every evaluation path supports, the per-voxel
#: render kernel's private array of (L+1)^2 floats included (avrcl.render imports it),
#: within the SH numerics' range (avrcl.core.sh.MAX_ORDER, 64); order 12 already gains nothing
#: measurable (docs/accuracy.md).
MAX_SH_ORDER = 32
#: Octahedron subdivisions k: 8 * 4**5 = 8192 view samples per voxel at most.
MAX_SUBDIVISIONS = 5
#: Specular table entries. Each distinct shininess keeps (size, 2) float64 on the host
#: (and a copy on the device), allocated once per worker: 65536 entries are 1 MiB. The
#: linear table's error falls as size**-2 (docs/model.md: 4.7e-6 at 1024, so ~1e-9 at
#: 65536, the exact reference's own accuracy); a larger table buys nothing in any dtype.
MIN_SPECULAR_TABLE_SIZE = 16
MAX_SPECULAR_TABLE_SIZE = 65536
#: Materials and lights a scene may name (one material per line type; at most 256 inputs).
MAX_MATERIALS = 256
MAX_LIGHTS = 64


def vec3(v: object, what: str) -> Vec3:
    """``v`` as three finite floats; SceneError naming ``what`` otherwise."""
    try:
        t = tuple(float(x) for x in v)  # type: ignore[union-attr]
    except TypeError as exc:
        raise SceneError(f"{what}: expected three numbers, got {v!r}") from exc
    if len(t) != 3 or not all(math.isfinite(x) for x in t):
        raise SceneError(f"{what}: expected three finite numbers, got {v!r}")
    return t  # type: ignore[return-value]


@dataclass(frozen=True)
class Material:
    """OpenGL-style Phong material; colours are linear RGB in [0, inf)."""

    ambient: Vec3 = (0.1, 0.1, 0.1)
    diffuse: Vec3 = (0.8, 0.8, 0.8)
    specular: Vec3 = (0.0, 0.0, 0.0)
    shininess: float = 16.0

    def __post_init__(self) -> None:
        for name in ("ambient", "diffuse", "specular"):
            v = vec3(getattr(self, name), f"material {name}")
            if min(v) < 0:
                raise SceneError(f"material {name} must be non-negative, got {v}")
            object.__setattr__(self, name, v)
        k = float(self.shininess)
        if not math.isfinite(k) or k < 0:
            raise SceneError(f"material shininess must be finite and >= 0, got {self.shininess!r}")
        object.__setattr__(self, "shininess", k)

    @property
    def has_specular(self) -> bool:
        return max(self.specular) > 0

    @property
    def has_diffuse(self) -> bool:
        return max(self.diffuse) > 0

    @property
    def has_ambient(self) -> bool:
        return max(self.ambient) > 0

    @property
    def grey(self) -> bool:
        return all(len(set(getattr(self, n))) == 1 for n in ("ambient", "diffuse", "specular"))


@dataclass(frozen=True)
class Light:
    """An ambient light, or a directional light fixed in the world or in the eye frame."""

    kind: Literal["ambient", "directional"] = "directional"
    color: Vec3 = (1.0, 1.0, 1.0)
    direction: Vec3 = (0.0, 0.0, 1.0)
    frame: Literal["world", "eye"] = "eye"

    def __post_init__(self) -> None:
        if self.kind not in ("ambient", "directional"):
            raise SceneError(f"light kind must be 'ambient' or 'directional', got {self.kind!r}")
        if self.frame not in ("world", "eye"):
            raise SceneError(f"light frame must be 'world' or 'eye', got {self.frame!r}")
        c = vec3(self.color, "light color")
        if min(c) < 0:
            raise SceneError(f"light color must be non-negative, got {c}")
        object.__setattr__(self, "color", c)
        d = np.asarray(vec3(self.direction, "light direction"))
        n = float(np.linalg.norm(d))
        if self.kind == "directional":
            if n < 1e-12:
                raise SceneError("a directional light needs a non-zero direction")
            object.__setattr__(self, "direction", tuple(float(x) for x in d / n))

    @classmethod
    def headlight(cls, color: Vec3 = (1.0, 1.0, 1.0)) -> Light:
        return cls("directional", color, (0.0, 0.0, 1.0), "eye")

    @classmethod
    def sun(cls, direction: Vec3, color: Vec3 = (1.0, 1.0, 1.0)) -> Light:
        return cls("directional", color, direction, "world")

    @classmethod
    def ambient_light(cls, color: Vec3 = (1.0, 1.0, 1.0)) -> Light:
        return cls("ambient", color, (0.0, 0.0, 1.0), "world")

    @property
    def is_headlight(self) -> bool:
        return (
            self.kind == "directional"
            and self.frame == "eye"
            and np.allclose(self.direction, (0.0, 0.0, 1.0), rtol=0, atol=1e-12)
        )

    @property
    def grey(self) -> bool:
        return len(set(self.color)) == 1


@dataclass(frozen=True)
class SHSettings:
    """Laplace-series settings.

    ``order``: highest SH order l kept. ``subdivisions``: octahedron subdivisions k
    (8 * 4**k view samples). ``tolerance``: largest share of a channel's energy
    (sum |C_lm|^2) that truncation may discard. ``max_coeffs``: cap per voxel and
    channel (None: no cap). ``fit``: plain projection (Eq. 24) or least squares.
    ``method``: "sampled" (view samples, any lights), "funk-hecke" (direct per-segment
    accumulation, headlights and ambient only) or "auto" (Funk-Hecke where exact).
    """

    order: int = 6  # the recommended point of docs/accuracy.md
    subdivisions: int = 2
    tolerance: float = 1e-3
    max_coeffs: int | None = None
    fit: Literal["project", "lstsq"] = "lstsq"
    method: Literal["auto", "sampled", "funk-hecke"] = "auto"

    def __post_init__(self) -> None:
        if not (0 <= int(self.order) <= MAX_SH_ORDER):
            raise SceneError(f"SH order must be in 0..{MAX_SH_ORDER}, got {self.order}")
        if not (0 <= int(self.subdivisions) <= MAX_SUBDIVISIONS):
            raise SceneError(f"octahedron subdivisions must be in 0..{MAX_SUBDIVISIONS}, got {self.subdivisions}")
        if not (0.0 <= float(self.tolerance) < 1.0):
            raise SceneError(f"tolerance must be in [0, 1), got {self.tolerance}")
        if self.max_coeffs is not None and int(self.max_coeffs) < 1:
            raise SceneError(f"max_coeffs must be >= 1, got {self.max_coeffs}")
        if self.fit not in ("project", "lstsq"):
            raise SceneError(f"fit must be 'project' or 'lstsq', got {self.fit!r}")
        if self.method not in ("auto", "sampled", "funk-hecke"):
            raise SceneError(f"method must be auto, sampled or funk-hecke, got {self.method!r}")


@dataclass(frozen=True)
class Scene:
    """Everything the voxelizer needs besides the segments themselves.

    ``materials[i]`` shades segments whose material index is ``i``; by default a
    segment's material is its line type. ``precision`` is the stored value type,
    ``kernel_dtype`` the floating type the OpenCL kernels compute in. ``colours``:
    per line type, how its lines are coloured (``""``: by material; ``dec``,
    ``scalar:FIELD:CMAP[:LO,HI]``: by a palette of materials appended to ``materials``,
    :func:`avrcl.core.colour.colour_scene`); empty: every line type by material.
    """

    materials: tuple[Material, ...] = (Material(),)
    lights: tuple[Light, ...] = (Light.ambient_light((0.2, 0.2, 0.2)), Light.headlight())
    line_types: tuple[str, ...] = ("lines",)
    sh: SHSettings = field(default_factory=SHSettings)
    precision: Literal["float32", "float16"] = "float16"  # no measurable error (docs/accuracy.md), 0.6x the bytes
    kernel_dtype: Literal["float32", "float64"] = "float32"
    specular_table_size: int = 1024
    colours: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.materials:
            raise SceneError("a scene needs at least one material")
        if not self.line_types:
            raise SceneError("a scene needs at least one line type")
        if len(set(self.line_types)) != len(self.line_types):
            raise SceneError(f"line type names must be unique, got {self.line_types}")
        object.__setattr__(self, "colours", tuple(str(c) for c in self.colours))
        if self.colours and len(self.colours) != len(self.line_types):
            raise SceneError(f"{len(self.line_types)} line types but {len(self.colours)} colour settings")
        if self.precision not in ("float32", "float16"):
            raise SceneError(f"precision must be float32 or float16, got {self.precision!r}")
        if self.kernel_dtype not in ("float32", "float64"):
            raise SceneError(f"kernel_dtype must be float32 or float64, got {self.kernel_dtype!r}")
        if not MIN_SPECULAR_TABLE_SIZE <= int(self.specular_table_size) <= MAX_SPECULAR_TABLE_SIZE:
            raise SceneError(f"specular_table_size must be in {MIN_SPECULAR_TABLE_SIZE}..{MAX_SPECULAR_TABLE_SIZE}, "
                             f"got {self.specular_table_size}")

    def with_(self, **changes: object) -> Scene:
        return replace(self, **changes)  # type: ignore[arg-type]


@dataclass(frozen=True)
class KernelFeatures:
    """What the kernels must compute for a scene, derived once by :func:`features`."""

    channels: int  # 1 when every material and light is grey, else 3 (RGB)
    ambient: bool  # some material has ambient and some ambient light exists
    diffuse: bool  # some material has diffuse and some directional light exists
    specular: bool  # some material has specular and some directional light exists
    headlight_only: bool  # every directional light is the headlight (L = V)
    n_directional: int
    n_materials: int
    eye_lights: bool = False  # some directional light is eye-fixed and not the headlight

    @property
    def colour_odd_linear(self) -> bool:
        """Colour's odd part in V is of order 1 at most, in closed form: no specular and
        no eye-fixed light but headlights (whose terms are even). A segment's
        area-weighted diffuse under a world light L is (w/4)(|a| + (pi - alpha) b),
        a = V.(L x T), b = V.L_p, whose odd part is (w pi / 8) V.L_p (docs/model.md,
        "The odd part under world lights"); under headlights alone it is zero."""
        return not self.specular and not self.eye_lights

    @property
    def colour_even(self) -> bool:
        """Colour is even in V (odd orders vanish, half the sphere suffices)."""
        return self.headlight_only

    @property
    def colour_constant(self) -> bool:
        """Ambient-only colour: the colour series is order 0 alone."""
        return not (self.diffuse or self.specular)

    def defines(self) -> dict[str, int]:
        """``-D`` constants for the OpenCL lighting kernels."""
        return {
            "AVR_CHANNELS": self.channels,
            "AVR_AMBIENT": int(self.ambient),
            "AVR_DIFFUSE": int(self.diffuse),
            "AVR_SPECULAR": int(self.specular),
            "AVR_HEADLIGHT_ONLY": int(self.headlight_only),
            "AVR_N_DIRECTIONAL": self.n_directional,
        }


def features(scene: Scene) -> KernelFeatures:
    """The single place where kernel specialisation is derived from a scene."""
    directional = [lt for lt in scene.lights if lt.kind == "directional"]
    ambient_lights = [lt for lt in scene.lights if lt.kind == "ambient"]
    grey = all(m.grey for m in scene.materials) and all(lt.grey for lt in scene.lights)
    return KernelFeatures(
        channels=1 if grey else 3,
        ambient=bool(ambient_lights) and any(m.has_ambient for m in scene.materials),
        diffuse=bool(directional) and any(m.has_diffuse for m in scene.materials),
        specular=bool(directional) and any(m.has_specular for m in scene.materials),
        headlight_only=all(lt.is_headlight for lt in directional),
        n_directional=len(directional),
        n_materials=len(scene.materials),
        eye_lights=any(lt.frame == "eye" and not lt.is_headlight for lt in directional),
    )


def eye_frame(v: np.ndarray) -> np.ndarray:
    """Eye frames for view directions ``v`` (..., 3): returns (..., 3, 3) rows x_e, y_e, z_e."""
    v = np.asarray(v, dtype=np.float64)
    up = np.zeros_like(v)
    polar = np.abs(v[..., 2]) > 0.999
    up[..., 2] = np.where(polar, 0.0, 1.0)
    up[..., 1] = np.where(polar, 1.0, 0.0)
    x = np.cross(up, v)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(v, x)
    return np.stack([x, y, v], axis=-2)


def light_directions(light: Light, v: np.ndarray) -> np.ndarray:
    """World-frame direction of a directional light for view directions ``v`` (..., 3)."""
    d = np.asarray(light.direction, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if light.frame == "world":
        return np.broadcast_to(d, v.shape).copy()
    if light.is_headlight:
        return v.copy()
    frame = eye_frame(v)
    return np.einsum("...ij,i->...j", frame, d)
