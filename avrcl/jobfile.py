"""Job descriptions: the TOML file that `avrcl preprocess` and `avrcl submit` take.

A job names its inputs (one line type each), the grid, the scene (a preset and/or
explicit materials and lights), SH settings and resources. Paths are resolved
relative to the job file's folder. Example::

    [job]
    name = "spirals"
    output = "spirals.avr"

    [[inputs]]
    path = "spirals.npy"
    type = "spirals"

    [grid]
    resolution = 256        # voxels along the longest axis
    block_size = 32

    [scene]
    preset = "spirals"      # materials per type and lights, see avrcl.generate

    [sh]
    order = 6
    subdivisions = 2
    tolerance = 1e-3

    [resources]
    memory_cap = "1GiB"
    workers = 2
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .errors import SceneError
from .scene import Light, Material, Scene, SHSettings

_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgt]?i?b?)?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "kib": 2**10, "m": 1e6, "mb": 1e6, "mib": 2**20,
          "g": 1e9, "gb": 1e9, "gib": 2**30, "t": 1e12, "tb": 1e12, "tib": 2**40}


def parse_size(value: int | str, what: str = "size") -> int:
    """Bytes from ``1073741824``, ``"1GiB"``, ``"512 MB"``."""
    if isinstance(value, bool):
        raise SceneError(f"{what}: expected a size, got {value!r}")
    if isinstance(value, int):
        if value <= 0:
            raise SceneError(f"{what} must be positive, got {value}")
        return value
    m = _SIZE.match(str(value))
    if not m or (m.group(2) or "").lower() not in _UNITS:
        raise SceneError(f"{what}: cannot read {value!r} as a size (try '1GiB')")
    x = float(m.group(1)) * _UNITS[(m.group(2) or "").lower()]
    if not math.isfinite(x) or x >= 2**63:
        raise SceneError(f"{what}: {str(value)[:40]!r} is too large")
    n = int(x)
    if n <= 0:
        raise SceneError(f"{what} must be positive, got {value!r}")
    return n


@dataclass(frozen=True)
class InputFile:
    """One input file; its lines form one line type unless the file carries a type field."""

    path: str
    type: str | None = None  # line type name; None: the file's own type field
    radius: float | None = None  # radius for formats without one (tck, trk, polylines)


@dataclass(frozen=True)
class GridSpec:
    resolution: int = 256
    block_size: int = 32
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    levels: tuple[int, ...] = ()  # extra resolutions (overview-then-detail); level 0 is `resolution`


@dataclass(frozen=True)
class Resources:
    memory_cap: int = 1 << 30
    max_open_files: int = 256
    workers: int = 2
    skip_invalid: bool = False


@dataclass(frozen=True)
class JobSpec:
    name: str
    inputs: tuple[InputFile, ...]
    output: str
    workdir: str
    grid: GridSpec = field(default_factory=GridSpec)
    scene: Scene = field(default_factory=Scene)
    resources: Resources = field(default_factory=Resources)
    preset: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def all_paths(self) -> list[str]:
        """Every path the job reads or writes (for data-root checks)."""
        return [i.path for i in self.inputs] + [self.output, self.workdir]


def _table(d: dict[str, Any], key: str) -> dict[str, Any]:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise SceneError(f"[{key}] must be a table, got {type(v).__name__}")
    return v


def _reject_unknown(section: str, got: dict[str, Any], allowed: set[str]) -> None:
    extra = set(got) - allowed
    if extra:
        raise SceneError(f"[{section}]: unknown key(s) {sorted(extra)}; allowed: {sorted(allowed)}")


def _int(v: Any, what: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float) or (isinstance(v, float) and not v.is_integer()):
        raise SceneError(f"{what} must be an integer, got {v!r}")
    v = int(v)
    if not lo <= v <= hi:
        raise SceneError(f"{what} must be in {lo}..{hi}, got {v}")
    return v


def scene_from_dict(d: dict[str, Any], line_types: tuple[str, ...], preset_scene: Scene | None = None) -> Scene:
    """A Scene from a [scene] table (materials, lights) merged over a preset."""
    _reject_unknown("scene", d, {"preset", "materials", "lights", "precision", "kernel_dtype",
                                 "specular_table_size"})
    base = preset_scene or Scene(materials=tuple(Material() for _ in line_types), line_types=line_types)
    materials = base.materials
    if "materials" in d:
        try:
            materials = tuple(Material(**m) for m in d["materials"])
        except TypeError as exc:
            raise SceneError(f"[[scene.materials]]: {exc}") from exc
    lights = base.lights
    if "lights" in d:
        try:
            lights = tuple(Light(**lt) for lt in d["lights"])
        except TypeError as exc:
            raise SceneError(f"[[scene.lights]]: {exc}") from exc
    if len(materials) < len(line_types):
        raise SceneError(f"{len(line_types)} line types but only {len(materials)} materials")
    return Scene(
        materials=materials,
        lights=lights,
        line_types=line_types,
        sh=base.sh,
        precision=d.get("precision", base.precision),
        kernel_dtype=d.get("kernel_dtype", base.kernel_dtype),
        specular_table_size=int(d.get("specular_table_size", base.specular_table_size)),
    )


def job_from_dict(d: dict[str, Any], base_dir: str | Path = ".", *, limits: dict[str, int] | None = None) -> JobSpec:
    """Validate a job table (from TOML or JSON) into a JobSpec; raises SceneError."""
    try:
        return _job_from_dict(d, base_dir, limits=limits)
    except SceneError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:
        # A value of the wrong type deep in a table (text where a number belongs, a table
        # where a path belongs): the user's mistake, so the project's error, with the reason.
        raise SceneError(f"invalid job table: {type(exc).__name__}: {exc}") from exc


def _job_from_dict(d: dict[str, Any], base_dir: str | Path = ".", *, limits: dict[str, int] | None = None) -> JobSpec:
    if not isinstance(d, dict):
        raise SceneError("a job must be a table")
    _reject_unknown("job file", d, {"job", "inputs", "grid", "scene", "sh", "resources"})
    base = Path(base_dir)
    job = _table(d, "job")
    _reject_unknown("job", job, {"name", "output", "workdir"})
    raw_inputs = d.get("inputs")
    if not isinstance(raw_inputs, list) or not raw_inputs:
        raise SceneError("a job needs at least one [[inputs]] entry with a path")
    inputs = []
    for n, item in enumerate(raw_inputs):
        if not isinstance(item, dict) or not isinstance(item.get("path"), str) or not item["path"]:
            raise SceneError(f"[[inputs]] entry {n}: needs a 'path' string")
        _reject_unknown(f"inputs {n}", item, {"path", "type", "radius"})
        radius = item.get("radius")
        if radius is not None and (not isinstance(radius, int | float) or not math.isfinite(radius) or radius <= 0):
            raise SceneError(f"[[inputs]] entry {n}: radius must be a positive number, got {radius!r}")
        inputs.append(InputFile(str(_resolve(base, item["path"])), item.get("type"),
                                None if radius is None else float(radius)))
    name = str(job.get("name") or Path(inputs[0].path).stem)
    output = str(_resolve(base, job.get("output") or f"{name}.avr"))
    workdir = str(_resolve(base, job.get("workdir") or f"{output}.parts"))

    g = _table(d, "grid")
    _reject_unknown("grid", g, {"resolution", "block_size", "bounds", "levels"})
    lim = {"max_resolution": 2048, "max_block_size": 128, **(limits or {})}
    resolution = _int(g.get("resolution", 256), "grid.resolution", 1, lim["max_resolution"])
    block_size = _int(g.get("block_size", 32), "grid.block_size", 1, lim["max_block_size"])
    levels = tuple(_int(v, "grid.levels entry", 1, lim["max_resolution"]) for v in g.get("levels", []))
    bounds = None
    if "bounds" in g:
        try:
            lo, hi = (tuple(float(x) for x in c) for c in g["bounds"])
            assert len(lo) == 3 and len(hi) == 3
        except (TypeError, ValueError, AssertionError) as exc:
            raise SceneError("grid.bounds must be [[x0, y0, z0], [x1, y1, z1]]") from exc
        if not all(math.isfinite(v) for v in lo + hi) or not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise SceneError(f"grid.bounds must be finite with min < max, got {g['bounds']}")
        bounds = (lo, hi)

    line_types = tuple(dict.fromkeys(i.type or Path(i.path).stem for i in inputs))
    s = _table(d, "scene")
    preset = s.get("preset")
    preset_scene = None
    if preset is not None:
        from .generate import suggested_scene

        preset_scene = suggested_scene(str(preset))
        if len(inputs) == 1 and inputs[0].type is None:
            line_types = preset_scene.line_types
    scene = scene_from_dict(s, line_types, preset_scene)
    sh_d = _table(d, "sh")
    _reject_unknown("sh", sh_d, set(SHSettings.__dataclass_fields__))
    try:
        sh = SHSettings(**{**asdict(scene.sh), **sh_d})
    except TypeError as exc:
        raise SceneError(f"[sh]: {exc}") from exc
    if sh.order > lim.get("max_order", 64):
        raise SceneError(f"sh.order {sh.order} exceeds the limit {lim['max_order']}")
    scene = scene.with_(sh=sh)

    r = _table(d, "resources")
    _reject_unknown("resources", r, {"memory_cap", "max_open_files", "workers", "skip_invalid"})
    res = Resources(
        memory_cap=parse_size(r.get("memory_cap", 1 << 30), "resources.memory_cap"),
        max_open_files=_int(r.get("max_open_files", 256), "resources.max_open_files", 4, 1 << 16),
        workers=_int(r.get("workers", 2), "resources.workers", 1, 4096),
        skip_invalid=bool(r.get("skip_invalid", False)),
    )
    return JobSpec(name, tuple(inputs), output, workdir, GridSpec(resolution, block_size, bounds, levels),
                   scene, res, None if preset is None else str(preset))


def _resolve(base: Path, p: str) -> Path:
    path = Path(p).expanduser()
    return path if path.is_absolute() else (base / path)


def load_job(path: str | Path, *, limits: dict[str, int] | None = None) -> JobSpec:
    """Read and validate a TOML job file; errors name the file."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            d = tomllib.load(f)
    except FileNotFoundError as exc:
        raise SceneError(f"{path}: job file not found") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise SceneError(f"{path}: cannot read the job file: {exc}") from exc
    try:
        return job_from_dict(d, path.parent, limits=limits)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from exc


def light_from_text(text: str) -> dict[str, object]:
    """``headlight``, ``sun:X,Y,Z[:R,G,B]``, ``eye:X,Y,Z[:R,G,B]``, ``ambient:R,G,B``."""
    kind, _, rest = text.partition(":")
    parts = [p for p in rest.split(":") if p]

    def vec(s: str) -> list[float]:
        try:
            v = [float(x) for x in s.split(",")]
        except ValueError as exc:
            raise SceneError(f"--light {text!r}: {s!r} is not three numbers") from exc
        if len(v) == 1:
            v = v * 3
        if len(v) != 3:
            raise SceneError(f"--light {text!r}: {s!r} is not three numbers")
        return v

    if kind == "headlight":
        return {"kind": "directional", "frame": "eye", "direction": [0, 0, 1],
                "color": vec(parts[0]) if parts else [1, 1, 1]}
    if kind in ("sun", "eye") and parts:
        return {"kind": "directional", "frame": "world" if kind == "sun" else "eye",
                "direction": vec(parts[0]), "color": vec(parts[1]) if len(parts) > 1 else [1, 1, 1]}
    if kind == "ambient":
        return {"kind": "ambient", "color": vec(parts[0]) if parts else [0.2, 0.2, 0.2]}
    raise SceneError(f"--light {text!r}: expected headlight, sun:X,Y,Z, eye:X,Y,Z or ambient:R,G,B")
