"""The job model: one validation of a job for the TOML file, the command line and the REST API.

A job table (the TOML file's tables, the flags of ``avrcl preprocess`` merged into one,
or the ``spec`` of ``POST /jobs``) is checked here by pydantic, with strict types (no
text or float where an integer is meant, no text where a boolean is) and a bound on
every size a job can ask for, before anything is allocated. The service exposes the
same model in ``/openapi.json``. Errors become :class:`JobError`, which names where
the job came from (a file, ``request body``, ``command line``), the key path
(``scene.specular_table_size``, ``inputs[0].path``) and the reason.

Bounds (also in the schema, ``Field(le=...)``):

* sizes that allocate: ``grid.resolution`` <= 2048, ``grid.block_size`` <= 128, at most 8
  ``grid.levels``, ``scene.specular_table_size`` <= 65536 (avrcl.core.scene says why),
  ``sh.order`` <= 32, ``sh.subdivisions`` <= 5, ``resources.memory_cap`` 4 MiB to 1 TiB;
* counts: 256 inputs, 256 materials, 64 lights, 1024 workers, 65536 open files;
* text: paths 16384 characters (whether they fit the file system is :mod:`avrcl.jobs.paths`'
  check), job names and line types 255 (NAME_MAX).
"""

from __future__ import annotations

import math
import re
import reprlib
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainValidator,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
)
from pydantic_core import PydanticCustomError

from ..core.colour import parse_colour
from ..core.errors import SceneError
from ..core.scene import (
    MAX_LIGHTS,
    MAX_MATERIALS,
    MAX_SH_ORDER,
    MAX_SPECULAR_TABLE_SIZE,
    MAX_SUBDIVISIONS,
    MIN_SPECULAR_TABLE_SIZE,
    Scene,
    SHSettings,
)

MAX_RESOLUTION = 2048  # voxels along the longest grid axis
MAX_BLOCK_SIZE = 128  # voxels per block edge
MAX_LEVELS = 8  # extra resolutions besides level 0
MAX_INPUTS = 256  # input files per job (each a line type, each with a material)
MAX_WORKERS = 1024  # worker processes
MAX_OPEN_FILES = 1 << 16  # block files the partitioner keeps open
MIN_MEMORY_CAP = 4 << 20  # the partitioner's working memory (bytes): its own floor (avrcl.partition)
MAX_MEMORY_CAP = 1 << 40
#: A bound on the text only: whether a path fits the file system (PATH_MAX, NAME_MAX, asked
#: of the folder it goes to) is avrcl.jobs.paths' check, with its own words.
MAX_PATH_CHARS = 16384
MAX_NAME_CHARS = 255  # NAME_MAX: a job name and a line type become file and field names
MAX_ORDER_COEFFS = (MAX_SH_ORDER + 1) ** 2


class JobError(SceneError):
    """An invalid job: where it came from and, per problem, the key path and the reason."""

    def __init__(self, where: str, problems: Sequence[tuple[tuple[str | int, ...], str]]) -> None:
        self.where = where
        self.problems = list(problems)
        shown = "; ".join(f"{key_path(loc) or 'the job table'}: {msg}" for loc, msg in self.problems[:5])
        more = f" (and {len(self.problems) - 5} more)" if len(self.problems) > 5 else ""
        super().__init__(f"{where}: {shown}{more}" if where else shown + more)


def key_path(loc: Sequence[str | int]) -> str:
    """``("inputs", 0, "path")`` -> ``"inputs[0].path"``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


# ------------------------------------------------------------------------------ sizes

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
    if not isinstance(value, str):
        raise SceneError(f"{what}: expected a size (an integer or text like '1GiB'), got {_short(value)}")
    m = _SIZE.match(value)
    if not m or (m.group(2) or "").lower() not in _UNITS:
        raise SceneError(f"{what}: cannot read {value[:40]!r} as a size (try '1GiB')")
    x = float(m.group(1)) * _UNITS[(m.group(2) or "").lower()]
    if not math.isfinite(x) or x >= 2**63:
        raise SceneError(f"{what}: {value[:40]!r} is too large")
    n = int(x)
    if n <= 0:
        raise SceneError(f"{what} must be positive, got {value!r}")
    return n


def _size(v: Any) -> Any:
    if isinstance(v, int | str) and not isinstance(v, bool):
        try:
            return parse_size(v, "size")
        except SceneError as exc:
            raise PydanticCustomError("size", str(exc).removeprefix("size: ").removeprefix("size ")) from None
    raise PydanticCustomError("size", "Input should be an integer (bytes) or text like '1GiB'")


# ------------------------------------------------------------------------------ field types

Float = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Colour = Annotated[list[Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]],
                   Field(min_length=3, max_length=3, description="linear RGB, each >= 0")]
Vec3 = Annotated[list[Float], Field(min_length=3, max_length=3)]
PathText = Annotated[str, Field(strict=True, min_length=1, max_length=MAX_PATH_CHARS)]
Name = Annotated[str, Field(strict=True, max_length=MAX_NAME_CHARS)]  # "": the default
MAX_COLOUR_CHARS = 512  # "scalar:FIELD:CMAP:LO,HI"


def _colour_text(v: Any, where: str = "") -> str:
    if not isinstance(v, str) or len(v) > MAX_COLOUR_CHARS:
        raise PydanticCustomError("colour", "{where}expected text such as 'dec' or 'scalar:speed' "
                                  "(at most {n} characters), got {got}", {"where": where, "n": MAX_COLOUR_CHARS,
                                                                          "got": _short(v)})
    try:
        parse_colour(v)
    except SceneError as exc:
        raise PydanticCustomError("colour", "{where}{msg}", {"where": where, "msg": str(exc)}) from None
    return v


def _colour_setting(v: Any) -> str | dict[str, str]:
    """``[scene] color``: one colour text, or a table of line type name to colour text."""
    if isinstance(v, dict):
        if len(v) > MAX_INPUTS:
            raise PydanticCustomError("colour", "at most {n} line types", {"n": MAX_INPUTS})
        for k in v:
            if not isinstance(k, str) or len(k) > MAX_NAME_CHARS:
                raise PydanticCustomError("colour", "line type names are text of at most {n} characters",
                                          {"n": MAX_NAME_CHARS})
        return {k: _colour_text(x, f"line type {k!r}: ") for k, x in v.items()}
    return _colour_text(v)


_COLOUR_TEXT_SCHEMA = {"type": "string", "maxLength": 512}
ColourSetting = Annotated[Any, PlainValidator(_colour_setting), WithJsonSchema(
    {"anyOf": [_COLOUR_TEXT_SCHEMA, {"type": "object", "additionalProperties": _COLOUR_TEXT_SCHEMA,
                                     "maxProperties": MAX_INPUTS}]})]
OptionalPath = Annotated[str, Field(strict=True, max_length=MAX_PATH_CHARS)]  # "": the default
Size = Annotated[int, BeforeValidator(_size), Field(ge=MIN_MEMORY_CAP, le=MAX_MEMORY_CAP),
                 WithJsonSchema({"anyOf": [{"type": "integer", "minimum": MIN_MEMORY_CAP, "maximum": MAX_MEMORY_CAP},
                                           {"type": "string", "examples": ["1GiB", "512 MB"]}]})]


def _tolerance(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise PydanticCustomError("number", "Input should be a valid number (got {v})", {"v": _short(v)})
    if not (math.isfinite(v) and 0 <= v < 1):
        raise PydanticCustomError("range", "Input should be in [0, 1) (got {v})", {"v": _short(v)})
    return v  # an integer 0 stays one: the store's manifest records the value as given


Tolerance = Annotated[float, PlainValidator(_tolerance),
                      WithJsonSchema({"type": "number", "minimum": 0, "exclusiveMaximum": 1,
                                      "description": "share of energy truncation may discard"})]


def _int(lo: int, hi: int, description: str) -> Any:
    return Annotated[int, Field(strict=True, ge=lo, le=hi, description=description)]


Resolution = _int(1, MAX_RESOLUTION, "voxels along the longest axis")
BlockSize = _int(1, MAX_BLOCK_SIZE, "voxels per block edge")
TableSize = _int(MIN_SPECULAR_TABLE_SIZE, MAX_SPECULAR_TABLE_SIZE, "entries of each shininess's specular table")
Order = _int(0, MAX_SH_ORDER, "highest SH order kept")
Subdivisions = _int(0, MAX_SUBDIVISIONS, "octahedron subdivisions k: 8*4**k view samples")
MaxCoeffs = _int(1, MAX_ORDER_COEFFS, "cap on coefficients per voxel and channel")
OpenFiles = _int(4, MAX_OPEN_FILES, "block files open at once")
Workers = _int(1, MAX_WORKERS, "worker processes")


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class JobTable(_Table):
    """``[job]``: the job's name and where it writes."""

    name: Name | None = Field(None, description="default: the first input's file name stem")
    output: OptionalPath | None = Field(None, description="store folder; default NAME.avr")
    workdir: OptionalPath | None = Field(None, description="partition folder; default OUTPUT.parts")
    target_psnr: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, le=200)] | None = Field(
        None, description="dB: choose resolution, SH order and tolerance by a pilot so that avrcl render's "
                          "default view has this full-resolution PSNR against the tube reference "
                          "(avrcl preprocess and avrcl.preprocess run the pilot; docs/accuracy.md)")


class InputTable(_Table):
    """One ``[[inputs]]`` entry: a line file and its line type."""

    path: PathText = Field(description="line file (.npy, .npz, .tck, .trk, .vtp, .vtk)")
    type: Name | None = Field(None, description="line type name; default the file's stem")
    radius: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)] | None = Field(
        None, description="line radius (world units) for formats without one")


class GridTable(_Table):
    """``[grid]``: the voxel grid."""

    resolution: Resolution = 256
    block_size: BlockSize = 32
    bounds: Annotated[list[Vec3], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[[x0, y0, z0], [x1, y1, z1]], world units; default: from the data")
    levels: Annotated[list[Resolution], Field(max_length=MAX_LEVELS)] = Field(
        default_factory=list, description="extra resolutions (overview-then-detail)")

    @field_validator("bounds")
    @classmethod
    def _min_below_max(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None and not all(a < b for a, b in zip(*v, strict=True)):
            raise PydanticCustomError("bounds", "min must be below max on every axis, got {bounds}", {"bounds": v})
        return v


class MaterialTable(_Table):
    """One ``[[scene.materials]]`` entry (OpenGL-style Phong)."""

    ambient: Colour = [0.1, 0.1, 0.1]
    diffuse: Colour = [0.8, 0.8, 0.8]
    specular: Colour = [0.0, 0.0, 0.0]
    shininess: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)] = 16.0


class LightTable(_Table):
    """One ``[[scene.lights]]`` entry: ambient, or directional in the world or the eye frame."""

    kind: Literal["ambient", "directional"] = "directional"
    color: Colour = [1.0, 1.0, 1.0]
    direction: Vec3 = Field([0.0, 0.0, 1.0], description="towards the light")
    frame: Literal["world", "eye"] = "eye"

    @field_validator("direction")
    @classmethod
    def _direction(cls, v: list[float], info: ValidationInfo) -> list[float]:
        if info.data.get("kind", "directional") == "directional" and math.hypot(*v) < 1e-12:
            raise PydanticCustomError("direction", "a directional light needs a non-zero direction")
        return v


class SceneTable(_Table):
    """``[scene]``: a preset and/or explicit materials and lights; value types."""

    preset: Annotated[str, Field(strict=True, max_length=64)] | None = Field(
        None, description="spirals, dark-current or streamlines: materials and lights of the demo scenes")
    materials: Annotated[list[MaterialTable], Field(max_length=MAX_MATERIALS)] = Field(
        default_factory=list, description="one per line type, in the inputs' order; default: the preset's")
    lights: Annotated[list[LightTable], Field(max_length=MAX_LIGHTS)] = Field(
        default_factory=list, description="default: the preset's, else ambient + headlight")
    color: ColourSetting | None = Field(
        None, description="how lines are coloured (docs/colour.md): material, dec or scalar:FIELD[:CMAP[:LO,HI]], "
                          "for every line type, or a table of line type name to that text")
    # The defaults are avrcl.core.scene's, stated once (the schema shows them).
    precision: Literal["float32", "float16"] = Scene.precision
    kernel_dtype: Literal["float32", "float64"] = Scene.kernel_dtype
    specular_table_size: TableSize = Scene.specular_table_size


class SHTable(_Table):
    """``[sh]``: the Laplace series; the defaults are :class:`avrcl.core.scene.SHSettings`'s."""

    order: Order = SHSettings.order
    subdivisions: Subdivisions = SHSettings.subdivisions
    tolerance: Tolerance = SHSettings.tolerance
    max_coeffs: MaxCoeffs | None = SHSettings.max_coeffs
    fit: Literal["project", "lstsq"] = SHSettings.fit
    method: Literal["auto", "sampled", "funk-hecke"] = SHSettings.method


class ResourcesTable(_Table):
    """``[resources]``: memory, files and processes."""

    memory_cap: Size = Field(1 << 30, description="partitioner memory, bytes or text like '1GiB'")
    max_open_files: OpenFiles = 256
    workers: Workers = 2
    skip_invalid: Annotated[bool, Field(strict=True)] = Field(
        False, description="skip and count bad segments instead of failing")


class JobModel(_Table):
    """A job: the tables of a TOML job file, or the ``spec`` of ``POST /jobs``."""

    job: JobTable = Field(default_factory=JobTable)
    inputs: Annotated[list[InputTable], Field(min_length=1, max_length=MAX_INPUTS)] = Field(
        description="line files, one line type each")
    grid: GridTable = Field(default_factory=GridTable)
    scene: SceneTable = Field(default_factory=SceneTable)
    sh: SHTable = Field(default_factory=SHTable)
    resources: ResourcesTable = Field(default_factory=ResourcesTable)


# ------------------------------------------------------------------------------ validation

_repr = reprlib.Repr()  # bounded depth and length: an input may be huge or nested deep
_repr.maxlevel, _repr.maxstring, _repr.maxother, _repr.maxlist, _repr.maxdict = 2, 60, 60, 4, 4


def _short(v: Any) -> str:
    return _repr.repr(v)


def _allowed_keys(loc: Sequence[str | int]) -> list[str] | None:
    """The keys of the table at ``loc`` (None where ``loc`` is not a table of the model)."""
    model: Any = JobModel
    for part in loc:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) if isinstance(model, type) else None
        if field is None:
            return None
        ann = field.annotation
        model = next((a for a in _walk(ann) if isinstance(a, type) and issubclass(a, BaseModel)), None)
        if model is None:
            return None
    return sorted(model.model_fields)


def _walk(ann: Any) -> list[Any]:
    """``ann`` and the types inside it (list[X], X | None, Annotated[X, ...])."""
    out = [ann]
    for a in getattr(ann, "__args__", ()) or ():
        out += _walk(a)
    origin = getattr(ann, "__origin__", None)
    if origin is not None and origin is not list:
        out += _walk(origin)
    return out


_SAYS_WHAT_IT_GOT = ("bounds", "direction", "size", "number", "range")


def problems_of(exc: ValidationError) -> list[tuple[tuple[str | int, ...], str]]:
    """(key path, reason) of each error pydantic found, in the project's words."""
    return [(tuple(e["loc"]), describe_error(e, tuple(e["loc"]))) for e in exc.errors(include_url=False)]


def describe_error(e: Mapping[str, Any], loc: tuple[str | int, ...]) -> str:
    """The reason of one pydantic error (``e`` as in ``ValidationError.errors()``) at ``loc``,
    a key path in the job table: the words the CLI and the API both use."""
    kind = e.get("type", "")
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc[:-1])
        return "unknown key" + (f"; allowed: {', '.join(allowed)}" if allowed else "")
    if kind == "missing":
        return "required"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"must be a table (got {_short(e.get('input'))})"
    msg = str(e.get("msg", ""))
    if "input" in e and kind not in _SAYS_WHAT_IT_GOT:
        msg += f" (got {_short(e['input'])})"
    return msg


def validate_table(d: Any, *, where: str = "", limits: Mapping[str, int] | None = None) -> JobModel:
    """The job model of a job table, checked; raises :class:`JobError`.

    ``where`` names the table's source in messages (a file, "request body"). ``limits``:
    lower bounds a service configures (``max_resolution``, ``max_block_size``,
    ``max_order``, ``max_inputs``), checked after the model's own.
    """
    try:
        m = d if isinstance(d, JobModel) else JobModel.model_validate(d)
    except ValidationError as exc:
        raise JobError(where, problems_of(exc)) from None
    except RecursionError:
        raise JobError(where, [((), "nested too deeply")]) from None
    problems = _over_limits(m, limits or {})
    if problems:
        raise JobError(where, problems)
    return m


def _over_limits(m: JobModel, limits: Mapping[str, int]) -> list[tuple[tuple[str | int, ...], str]]:
    def over(loc: tuple[str | int, ...], value: int, key: str) -> list[tuple[tuple[str | int, ...], str]]:
        lim = limits.get(key)
        if lim is None or value <= lim:
            return []
        return [(loc, f"Input should be less than or equal to {lim}, this service's {key} (got {value})")]

    out = over(("grid", "resolution"), m.grid.resolution, "max_resolution")
    out += [p for i, lv in enumerate(m.grid.levels) for p in over(("grid", "levels", i), lv, "max_resolution")]
    out += over(("grid", "block_size"), m.grid.block_size, "max_block_size")
    out += over(("sh", "order"), m.sh.order, "max_order")
    out += over(("inputs",), len(m.inputs), "max_inputs")
    return out


def set_fields(table: BaseModel) -> dict[str, Any]:
    """The keys a table gave (its defaults left out), as plain values."""
    return table.model_dump(exclude_unset=True)


__all__ = ["MAX_BLOCK_SIZE", "MAX_INPUTS", "MAX_PATH_CHARS", "MAX_RESOLUTION", "JobError", "JobModel",
           "describe_error", "key_path", "parse_size", "problems_of", "set_fields", "validate_table"]
