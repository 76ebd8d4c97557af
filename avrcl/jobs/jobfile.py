"""Job descriptions: the TOML file that `avrcl preprocess` and `avrcl submit` take.

A job names its inputs (one line type each), the grid, the scene (a preset and/or
explicit materials and lights), SH settings and resources. Paths are resolved
relative to the job file's folder. Every table is checked by the job model
(:mod:`avrcl.jobs.model`: strict types, bounded sizes), the one the command line and
the service's API use too. Example::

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
    preset = "spirals"      # materials per type and lights, see avrcl.io.generate
    color = "dec"           # or "scalar:FIELD[:CMAP[:LO,HI]]", or a [scene.color] table
                            # of line type = colour (docs/colour.md); default: by material

    [sh]
    order = 6
    subdivisions = 2
    tolerance = 1e-3

    [resources]
    memory_cap = "1GiB"
    workers = 2
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.colour import ColourSpec, colour_scene, parse_colour
from ..core.errors import SceneError
from ..core.scene import Light, Material, Scene, SHSettings
from .model import JobError, JobModel, parse_size, set_fields, validate_table

if TYPE_CHECKING:
    from ..io.inputs import InputSpec

__all__ = ["SETTINGS", "SETTING_TABLES", "GridSpec", "InputFile", "JobError", "JobSpec", "Resources",
           "job_from_dict", "job_from_settings", "light_from_text", "light_table", "load_job", "flag_table",
           "parse_size", "read_job_table"]

#: A job file is a few dozen lines; anything this large is a mistake (or an attack) and is
#: refused before the TOML parser sees it.
MAX_JOB_FILE_BYTES = 1 << 20
#: Tables and arrays nested deeper than this are refused (a job table is 3 deep).
MAX_JOB_DEPTH = 32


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
    #: ``[job] target_psnr`` (dB): settings to be chosen by the pilot before the job runs
    #: (:mod:`avrcl.analysis.autotune`); :func:`avrcl.jobs.pipeline.run_job` refuses a job
    #: that still has one, so that no front door ignores it.
    target_psnr: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def all_paths(self) -> list[str]:
        """Every path the job reads or writes (for data-root checks)."""
        return [i.path for i in self.inputs] + [self.output, self.workdir]

    def input_specs(self) -> list[InputSpec]:
        """The inputs as the readers take them: each file's line type is its index in the
        scene's ``line_types`` (None: the file's own type field), with the job's radius."""
        from ..io.colour import colour_inputs
        from ..io.inputs import InputSpec

        types = self.scene.line_types
        specs = [InputSpec(i.path, line_type=types.index(i.type) if i.type in types else None, radius=i.radius)
                 for i in self.inputs]
        # With a coloured scene, each input's palette; a scalar range not given is found
        # by reading the inputs once (avrcl.io.colour).
        return colour_inputs(specs, self.scene, self.resources.skip_invalid)


def job_from_dict(d: Any, base_dir: str | Path = ".", *, limits: dict[str, int] | None = None,
                  where: str = "") -> JobSpec:
    """Validate a job table (from TOML, flags or JSON) into a JobSpec; raises :class:`JobError`
    (a :class:`SceneError`) naming ``where``, the key path and the reason.

    ``d`` may be a validated :class:`~avrcl.jobs.model.JobModel`. Relative paths resolve
    against ``base_dir``; ``limits``: a service's lower bounds (see ``validate_table``).
    """
    m = validate_table(d, where=where, limits=limits)
    try:
        return _job_from_model(m, Path(base_dir))
    except JobError:
        raise
    except SceneError as exc:  # what needs more than one key: a preset, materials per line type
        raise JobError(where, [(getattr(exc, "loc", ("scene",)), str(exc))]) from None


class _At(SceneError):
    def __init__(self, loc: tuple[str | int, ...], msg: str) -> None:
        self.loc = loc
        super().__init__(msg)


def _job_from_model(m: JobModel, base: Path) -> JobSpec:
    inputs = tuple(InputFile(str(_resolve(base, i.path)), i.type, i.radius) for i in m.inputs)
    name = m.job.name or Path(inputs[0].path).stem
    output = str(_resolve(base, m.job.output or f"{name}.avr"))
    workdir = str(_resolve(base, m.job.workdir or f"{output}.parts"))
    g = m.grid
    bounds = None if g.bounds is None else (tuple(g.bounds[0]), tuple(g.bounds[1]))
    grid = GridSpec(g.resolution, g.block_size, bounds, tuple(g.levels))  # type: ignore[arg-type]

    line_types = tuple(dict.fromkeys(i.type or Path(i.path).stem for i in inputs))
    s = m.scene
    given = set_fields(s)
    preset_scene = None
    if s.preset is not None:
        from ..io.generate import suggested_scene

        try:
            preset_scene = suggested_scene(s.preset)
        except SceneError as exc:
            raise _At(("scene", "preset"), str(exc)) from None
        if len(inputs) == 1 and inputs[0].type is None:
            line_types = preset_scene.line_types
    base_scene = preset_scene or Scene(materials=tuple(Material() for _ in line_types), line_types=line_types)
    materials = base_scene.materials
    if "materials" in given:
        materials = tuple(Material(**mt) for mt in given["materials"])
    lights = base_scene.lights
    if "lights" in given:
        lights = tuple(Light(**lt) for lt in given["lights"])
    if len(materials) < len(line_types):
        raise _At(("scene", "materials"), f"{len(line_types)} line types but only {len(materials)} materials")
    scene = Scene(
        materials=materials,
        lights=lights,
        line_types=line_types,
        sh=SHSettings(**{**asdict(base_scene.sh), **set_fields(m.sh)}),
        precision=given.get("precision", base_scene.precision),
        kernel_dtype=given.get("kernel_dtype", base_scene.kernel_dtype),
        specular_table_size=given.get("specular_table_size", base_scene.specular_table_size),
    )
    if s.color is not None:
        scene = colour_scene(scene, _colour_specs(s.color, line_types))
    r = m.resources
    res = Resources(memory_cap=r.memory_cap, max_open_files=r.max_open_files, workers=r.workers,
                    skip_invalid=r.skip_invalid)
    return JobSpec(name, inputs, output, workdir, grid, scene, res, s.preset, m.job.target_psnr)


def _colour_specs(color: str | dict[str, str], line_types: tuple[str, ...]) -> list[ColourSpec | None]:
    """``[scene] color``: one text for every line type, or a table by line type name."""
    if isinstance(color, str):
        return [parse_colour(color)] * len(line_types)
    for name in color:
        if name not in line_types:
            raise _At(("scene", "color", name), f"no line type {name!r} (the job's: {', '.join(line_types)})")
    return [parse_colour(color[t]) if t in color else None for t in line_types]


def _resolve(base: Path, p: str) -> Path:
    path = Path(p).expanduser()
    return path if path.is_absolute() else (base / path)


def read_job_table(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML job file, unvalidated; :class:`JobError` naming the file when it
    cannot be read, is not UTF-8 (with the byte offset), not TOML, too large or nested too deep."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = f.read(MAX_JOB_FILE_BYTES + 1)
    except FileNotFoundError:
        raise _plain(path, "job file not found") from None
    except IsADirectoryError:
        raise _plain(path, "is a folder, not a job file") from None
    except OSError as exc:
        raise _plain(path, f"cannot read the job file: {exc.strerror or exc}") from None
    if len(data) > MAX_JOB_FILE_BYTES:
        raise _plain(path, f"larger than {MAX_JOB_FILE_BYTES} bytes; a job file is a few lines of TOML")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _plain(path, f"not UTF-8 text: byte {exc.start} (0x{data[exc.start]:02x}) {exc.reason}; "
                           "save the job file as UTF-8") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _plain(path, f"not valid TOML: {exc}") from None
    except RecursionError:
        raise _plain(path, f"not a job file: tables or arrays nested too deeply (a job is at most "
                           f"{MAX_JOB_DEPTH} deep)") from None
    if _depth(table) > MAX_JOB_DEPTH:
        raise _plain(path, f"not a job file: tables or arrays nested more than {MAX_JOB_DEPTH} deep")
    return table


def _plain(path: Path, msg: str) -> SceneError:
    return SceneError(f"{path}: {msg}")


def _depth(value: Any) -> int:
    """How deeply tables and arrays nest in ``value`` (iteratively: no recursion limit)."""
    deepest = 0
    stack = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict | list):
            deepest = max(deepest, d + 1)
            if deepest > MAX_JOB_DEPTH:
                break
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def flag_table(d: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    """``d[key]`` (created empty when missing), for command-line flags to be merged into;
    :class:`JobError` when the job file holds something other than a table there."""
    table = d.setdefault(key, {})
    if not isinstance(table, dict):
        raise JobError(where, [((key,), f"must be a table (got {table!r:.60})")])
    return table


#: The tables of a job file that hold settings (every table but ``[[inputs]]``), in order.
SETTING_TABLES = ("job", "grid", "scene", "sh", "resources")


def _setting_names() -> dict[str, str]:
    names: dict[str, str] = {}
    for table in SETTING_TABLES:
        for key in JobModel.model_fields[table].annotation.model_fields:  # type: ignore[union-attr]
            assert key not in names, f"{key} is in two job tables: a flat name would not say which"
            names[key] = table
    return names


#: Every setting's flat name and the job file's table holding it: ``resolution`` is
#: ``[grid] resolution``, ``order`` is ``[sh] order``. The flags of ``avrcl preprocess``
#: (``--block-size``: ``block_size``) and the keywords of :func:`avrcl.preprocess` use
#: these names; a key the job model gains becomes one of them.
SETTINGS: dict[str, str] = _setting_names()


def job_from_settings(inputs: Sequence[Mapping[str, Any]] | None, settings: Mapping[str, Any], *,
                      job_file: str | Path | None = None, where: str | None = None) -> JobSpec:
    """A JobSpec from flat settings over an optional job file: the one mapping of
    ``avrcl preprocess``'s flags and :func:`avrcl.preprocess`'s keywords onto a job;
    :func:`load_job` with ``inputs`` and ``settings``."""
    return load_job(job_file, inputs=inputs, settings=settings, where=where)


def light_table(light: str | Light | Mapping[str, Any]) -> Any:
    """A ``[[scene.lights]]`` entry from the ``--light`` text (:func:`light_from_text`), a
    :class:`~avrcl.core.scene.Light` or a table (returned as it is, for the job model to check)."""
    if isinstance(light, str):
        return light_from_text(light)
    if isinstance(light, Light):
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(light).items()}
    return light


def load_job(path: str | Path | None, *, inputs: Sequence[Mapping[str, Any]] | None = None,
             settings: Mapping[str, Any] | None = None, ignore: Sequence[str] = (),
             limits: dict[str, int] | None = None, where: str | None = None) -> JobSpec:
    """Read and validate a TOML job file (or none), with command-line values over it: the one
    loader of job files (``avrcl preprocess``, ``avrcl reference``, :func:`avrcl.preprocess`).

    Without ``inputs`` and ``settings``, the file as it is; errors name the file. With
    them (the command line's values; ``path`` may then be None): ``inputs``:
    ``[[inputs]]`` entries (``path``, ``type``, ``radius``), replacing the job file's, or
    None to keep them. ``settings``: flat name (a key of :data:`SETTINGS`) to value, each
    put into its table over the job file's value. Relative paths resolve against the job
    file's folder, or the current folder when ``inputs`` are given. ``ignore``: tables
    (``sh``) or flat settings (``levels``) of the job file that the caller does not use,
    dropped before validation. ``where`` names the source in errors (default: the job
    file, else ``command line``). ``limits``: a service's lower bounds (see
    ``validate_table``). Raises :class:`JobError` (a :class:`SceneError`) as
    :func:`job_from_dict`; :class:`KeyError` for a name not in :data:`SETTINGS`.
    """
    base = Path(".")
    d: dict[str, Any] = {}
    where = where if where is not None else (str(path) if path else "command line")
    if path:
        d = read_job_table(path)
        base = Path(path).parent
    for name in ignore:
        table = d if name in SETTING_TABLES else d.get(SETTINGS[name])
        if isinstance(table, dict):
            table.pop(name, None)
    if inputs is None and settings is None:
        return job_from_dict(d, base, limits=limits, where=where)
    if inputs:
        d["inputs"] = [dict(i) for i in inputs]
        base = Path(".")
    tables = {t: flag_table(d, t, where) for t in SETTING_TABLES}
    for name, value in (settings or {}).items():
        tables[SETTINGS[name]][name] = value
    if not d.get("inputs"):
        raise SceneError("no inputs: give line files or a --job file with [[inputs]]")
    return job_from_dict(d, base, limits=limits, where=where)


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
