"""What the trade study runs: the light cases, the settings grid, and the job of each point.

The grid (:func:`default_grid`) moves one knob at a time around the default (SH order,
octahedron subdivisions, truncation tolerance, stored precision, voxel resolution,
specular table size, per-block vs per-voxel evaluation, float32 vs float64 kernels,
sampled vs Funk-Hecke accumulation) and adds a few combined points. A point that cannot
change a case's result is not run there (subdivisions and the specular table under the
Funk-Hecke path, Funk-Hecke under a world light): :func:`effective_key` says which
points give the same result.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..core.errors import SceneError

# ------------------------------------------------------------------------------ cases


@dataclass(frozen=True)
class LightCase:
    """A named set of lights in job-file form (``[[scene.lights]]`` tables)."""

    name: str
    lights: tuple[dict[str, Any], ...]


AMBIENT = {"kind": "ambient", "color": [0.3, 0.3, 0.3]}
#: Headlight plus ambient: the spirals preset's own lights (Funk-Hecke path under "auto").
HEADLIGHT = LightCase("headlight", (AMBIENT, {"kind": "directional", "frame": "eye", "direction": [0, 0, 1]}))
#: A light fixed in the world, above and in front of the default view (sampled path).
WORLD = LightCase("world", (AMBIENT, {"kind": "directional", "frame": "world", "direction": [0.3, -0.5, 0.8]}))
CASES = {c.name: c for c in (HEADLIGHT, WORLD)}


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Setting:
    """One point of the grid: changes from the defaults, by job-file section.

    ``sh``, ``grid``, ``scene``: keys of the job file's ``[sh]``, ``[grid]``, ``[scene]``
    tables; ``render``: :class:`avrcl.render.RenderSettings` fields. ``knob`` names what
    was moved (``"default"`` for the defaults, ``"combined"`` for several at once).
    """

    name: str
    knob: str
    sh: tuple[tuple[str, Any], ...] = ()
    grid: tuple[tuple[str, Any], ...] = ()
    scene: tuple[tuple[str, Any], ...] = ()
    render: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def make(cls, name: str, knob: str, *, sh: dict[str, Any] | None = None, grid: dict[str, Any] | None = None,
             scene: dict[str, Any] | None = None, render: dict[str, Any] | None = None) -> Setting:
        def t(d: dict[str, Any] | None) -> tuple[tuple[str, Any], ...]:
            return tuple(sorted((d or {}).items()))

        return cls(name, knob, t(sh), t(grid), t(scene), t(render))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "knob": self.knob, "sh": dict(self.sh), "grid": dict(self.grid),
                "scene": dict(self.scene), "render": dict(self.render)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Setting:
        return cls.make(str(d["name"]), str(d.get("knob", "custom")), sh=d.get("sh"), grid=d.get("grid"),
                        scene=d.get("scene"), render=d.get("render"))


def default_grid() -> list[Setting]:
    """One knob at a time around the defaults, then a few combined points."""
    S = Setting.make
    pts = [S("default", "default")]
    pts += [S(f"order {v}", "order", sh={"order": v}) for v in (4, 8, 12)]
    pts += [S(f"subdivisions {v}", "subdivisions", sh={"subdivisions": v}) for v in (3, 4)]
    pts += [S(f"tolerance {v:g}", "tolerance", sh={"tolerance": v}) for v in (1e-2, 3e-3, 3e-4, 1e-4)]
    pts += [S("float32 values", "precision", scene={"precision": "float32"})]
    pts += [S(f"resolution {v}", "resolution", grid={"resolution": v}) for v in (128, 384)]
    pts += [S(f"specular table {v}", "specular_table_size", scene={"specular_table_size": v}) for v in (64, 4096)]
    pts += [S("per-voxel evaluation", "evaluation", render={"evaluation": "voxel"})]
    pts += [S("float64 kernels", "kernel_dtype", scene={"kernel_dtype": "float64"})]
    pts += [S("sampled (headlight)", "method", sh={"method": "sampled"})]
    pts += [
        # the previous default (order 8, k 3, float32 values), and neighbours of the current one
        S("order 8, k 3, float32", "combined", sh={"order": 8, "subdivisions": 3}, scene={"precision": "float32"}),
        S("tol 3e-3", "combined", sh={"tolerance": 3e-3}),
        S("order 8, k 3, tol 3e-3", "combined", sh={"order": 8, "subdivisions": 3, "tolerance": 3e-3}),
        S("res 192", "combined", grid={"resolution": 192}),
    ]
    return pts


def tiny_grid() -> list[Setting]:
    """A handful of points for tests and smoke runs."""
    S = Setting.make
    return [S("default", "default"), S("order 4", "order", sh={"order": 4}),
            S("tolerance 1e-2", "tolerance", sh={"tolerance": 1e-2}),
            S("per-voxel evaluation", "evaluation", render={"evaluation": "voxel"})]


# ------------------------------------------------------------------------ job building


def job_dict(input_path: str, output: str, preset: str | None, case: LightCase, setting: Setting,
             base: dict[str, Any] | None = None, workers: int | None = None) -> dict[str, Any]:
    """The job-file table for one (case, setting): ``base`` sections, then the setting's changes."""
    base = base or {}
    d: dict[str, Any] = {
        "job": {"output": output, "name": Path(output).stem},
        "inputs": [{"path": str(input_path), **base.get("input", {})}],  # "input": e.g. the radius
        "grid": {**base.get("grid", {}), **dict(setting.grid)},
        "scene": {**base.get("scene", {}), "lights": [dict(lt) for lt in case.lights], **dict(setting.scene)},
        "sh": {**base.get("sh", {}), **dict(setting.sh)},
        "resources": {**base.get("resources", {})},
    }
    if preset:
        d["scene"]["preset"] = preset
    if workers is not None:
        d["resources"]["workers"] = workers
    return d


def build_job(d: dict[str, Any]) -> Any:
    """The :class:`avrcl.jobs.jobfile.JobSpec` of a job-file table (relative paths from the
    current directory), validated as ``avrcl preprocess --job`` validates it."""
    from ..jobs.jobfile import job_from_dict

    return job_from_dict(d, ".")


def effective_key(job: Any, setting: Setting) -> str | None:
    """What decides the result of a (job, render settings) pair; None when it cannot run.

    The Funk-Hecke path reads neither the view samples nor the specular table, so those
    knobs are dropped from its key (a point equal to another is not run twice).
    """
    from ..core.sh import n_coeffs
    from ..voxelize.voxelizer import resolve_method

    scene = job.scene
    try:
        method = resolve_method(scene)
    except SceneError:
        return None
    sh = asdict(scene.sh)
    sh["method"] = method
    spec: Any = scene.specular_table_size
    if method == "funk-hecke":
        sh.pop("subdivisions")
        spec = None
    else:
        from ..core.scene import features

        n_samples = 8 * 4 ** scene.sh.subdivisions // (2 if features(scene).colour_even else 1)
        fitted = (scene.sh.order + 1) * (scene.sh.order + 2) // 2 if features(scene).colour_even else n_coeffs(scene.sh.order)
        if fitted > n_samples:  # refused by the voxelizer: underdetermined fit
            return None
    key = {"sh": sh, "grid": [job.grid.resolution, job.grid.block_size], "precision": scene.precision,
           "kernel_dtype": scene.kernel_dtype, "specular": spec, "render": dict(setting.render)}
    return json.dumps(key, sort_keys=True, default=str)


# ------------------------------------------------------------------------ input check


def check_input(input_path: str, preset: str | None, base: dict[str, Any]) -> None:
    """Read the input's first records, so that a bad input (missing, no radius, wrong
    format) fails at once with its reason, before any output folder is made."""
    from collections import Counter

    from ..io.readers import read_chunks

    job = build_job(job_dict(input_path, "check.avr", preset, HEADLIGHT, Setting.make("", ""), base))
    chunks = read_chunks(job.input_specs()[0], 1024, False, Counter())
    try:
        next(iter(chunks), None)
    finally:
        close = getattr(chunks, "close", None)
        if close is not None:
            close()
