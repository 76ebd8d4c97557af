"""Built-in synthetic scenes, written as native ``.npy`` segment files of any size.

Scenes (``SCENES``):

* ``vortex-spirals``: the paper's red vortex spirals (Section 7): three interleaved
  helical vortex tubes along z, each made of many thin lines spiralling around the
  tube axis. One line type.
* ``dark-current``: particle paths in a 5-cell accelerating structure along z (cells
  of radius 1, irises of radius 0.45): type 0 primaries leave the iris walls and
  spiral down the beam axis; type 1 secondaries (eight per primary) hop along the
  cavity walls in cycloid-like curls.
* ``abc-flow``: dense streamlines of the ABC flow plus a uniform drift,
  ``u = (A sin z + C cos y, B sin x + A cos z, C sin y + B cos x) + (0, 0, W)`` on
  ``[0, 2 pi]^3``: type 0 velocity lines of ``u``, type 1 vorticity lines of
  ``curl u`` (the ABC part alone: the drift has no curl).

With ``scalars`` (``avrcl generate --scalars``) each segment also carries the scene's
scalar field (:data:`SCALAR_FIELDS`), the mean of its two ends, as an extra float32
field of the records (docs/colour.md: ``--color scalar:speed``):

* ``vortex-spirals``: ``speed``, the swirl speed ``2 pi turns rho`` of a line winding
  ``turns`` times at distance ``rho`` from its tube's axis (inner lines wind faster);
* ``dark-current``: ``energy``, a particle's kinetic energy (MeV, illustrative):
  primaries gain 2 MeV per unit of z travelled from 0.5 MeV, secondaries carry
  0.05 MeV plus 2 MeV per unit of height above the wall;
* ``abc-flow``: ``speed``, the magnitude of the field each line follows, ``|u|``
  (velocity lines) or ``|curl u|`` (vorticity lines), at its points.

Output is deterministic in ``(scene, n_segments, seed)``: lines are generated in
fixed groups, group ``g`` from ``numpy.random.default_rng([seed, g])``, and streamed
to the file group by group, so memory stays bounded at any size. Line geometry does
not depend on ``n_segments`` (a smaller file is a prefix of a larger one, up to the
radius); the radius does, so that the densest bundles keep an optical depth of about
one at 256^3 voxels (semi-transparent, as in the paper's figures) at any size.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ..core.errors import SceneError
from ..core.scene import Light, Material, Scene
from ..core.segments import SEGMENT_DTYPE
from .durable import replacing

SCENES = ("vortex-spirals", "dark-current", "abc-flow")
#: The scalar field each scene's segments carry with ``scalars`` (see the module's text).
SCALAR_FIELDS = {"vortex-spirals": "speed", "dark-current": "energy", "abc-flow": "speed"}
#: Short names accepted everywhere a scene name is.
ALIASES = {"spirals": "vortex-spirals", "streamlines": "abc-flow", "flow": "abc-flow"}


def canonical_name(name: str) -> str:
    """The scene's canonical name, resolving :data:`ALIASES`."""
    return ALIASES.get(name, name)


#: The names ``--help`` gives (the short ones), in the order it gives them.
SHORT_NAMES = ("spirals", "dark-current", "streamlines")


def unknown_scene(name: str) -> SceneError:
    """The error for a scene name that is none of the built-in ones: the names ``--help``
    gives, the closest first if one is close (``spiral``: ``spirals``)."""
    import difflib

    names = [*SHORT_NAMES, *SCENES, *ALIASES]
    close = difflib.get_close_matches(name, names, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return SceneError(f"unknown scene {name!r}; {hint}known: {', '.join(SHORT_NAMES)}")

# World bounds of each scene (every generated point lies inside).
BOUNDS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "vortex-spirals": ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
    "dark-current": ((-1.0, -1.0, 0.0), (1.0, 1.0, 5.75)),
    "abc-flow": ((0.0, 0.0, 0.0), (2 * math.pi, 2 * math.pi, 2 * math.pi)),
}

# Radius (world units) at n_REF segments; r(n) = R_REF * N_REF / n, clamped. Chosen
# from the optical depth tau ~ 2 r lambda D of a bundle of line length density lambda
# and depth D: tau ~ 1 in the densest tubes/columns (see tests/test_generate.py).
N_REF = 100_000
R_REF = {"vortex-spirals": 2e-3, "dark-current": 6e-3, "abc-flow": 3e-2}


def radius_for(name: str, n_segments: int) -> float:
    """Segment radius (world units) of scene ``name`` at ``n_segments`` segments.

    Scales as 1/n so the projected line area per voxel, hence the image's opacity,
    does not depend on the size; clamped to [1e-3, 0.25] of a 256^3 voxel edge, since
    AVR assumes lines thinner than a voxel.
    """
    lo, hi = BOUNDS[name]
    h256 = max(b - a for a, b in zip(lo, hi, strict=True)) / 256
    r = R_REF[name] * N_REF / max(int(n_segments), 1)
    return float(min(max(r, 1e-3 * h256), 0.25 * h256))


# --------------------------------------------------------------------------- scenes


Lines = tuple[np.ndarray, np.ndarray, np.ndarray]  # points (n, K+1, 3), types (n,), scalar (n, K+1)


def _vortex_spirals(rng: np.random.Generator, n_lines: int, first_line: int) -> Lines:
    """Points, types and swirl speed of spiral lines around 3 helices."""
    k = 1000
    u = np.linspace(0.0, 1.0, k + 1)[None, :]
    tube = (first_line + np.arange(n_lines)) % 3
    a, m, tube_r = 0.55, 1.25, 0.13  # helix radius, turns, tube radius
    theta = 2 * np.pi * (m * u + tube[:, None] / 3.0)
    z = -0.85 + 1.7 * u
    centre = np.stack([a * np.cos(theta), a * np.sin(theta), np.broadcast_to(z, theta.shape)], -1)
    dtheta = 2 * np.pi * m
    tan = np.stack([-a * dtheta * np.sin(theta), a * dtheta * np.cos(theta), np.full(theta.shape, 1.7)], -1)
    tan /= np.linalg.norm(tan, axis=-1, keepdims=True)
    nrm = np.stack([-np.cos(theta), -np.sin(theta), np.zeros(theta.shape)], -1)  # towards the axis
    bin_ = np.cross(tan, nrm)
    # Denser core: rho ~ R * U**0.75; inner lines wind faster, as in a vortex.
    rho = tube_r * rng.random(n_lines) ** 0.75
    turns = 6.0 + 10.0 * (1.0 - rho / tube_r) + rng.normal(0, 0.5, n_lines)
    phase = rng.random(n_lines) * 2 * np.pi
    phi = phase[:, None] + 2 * np.pi * turns[:, None] * u
    wobble = 1.0 + 0.05 * np.sin(3 * phi + phase[:, None])
    off = (rho[:, None] * wobble)[..., None] * (np.cos(phi)[..., None] * nrm + np.sin(phi)[..., None] * bin_)
    speed = np.broadcast_to((2 * np.pi * turns * rho)[:, None], (n_lines, k + 1))
    return centre + off, np.zeros(n_lines, dtype=np.int64), speed


_CELL = 1.15  # cell length along z
_R_CELL, _R_IRIS = 1.0, 0.45


def _wall_radius(z: np.ndarray) -> np.ndarray:
    """Inner radius of the 5-cell structure at axial position z (irises at z = k * cell)."""
    return _R_IRIS + (_R_CELL - _R_IRIS) * np.sin(np.pi * np.clip(z, 0, 5 * _CELL) / _CELL) ** 2


def _dark_current(rng: np.random.Generator, n_lines: int, first_line: int) -> Lines:
    """Paths of primaries (every 9th line, type 0) and secondaries (type 1), with energy."""
    k = 400
    u = np.linspace(0.0, 1.0, k + 1)[None, :]
    idx = first_line + np.arange(n_lines)
    primary = idx % 9 == 0
    pts = np.empty((n_lines, k + 1, 3))
    energy = np.empty((n_lines, k + 1))
    # Primaries: from an iris edge, drawn in towards the axis, spiralling along z.
    n_p = int(primary.sum())
    if n_p:
        iris = rng.integers(0, 6, n_p)
        z0 = iris * _CELL
        direction = np.where(iris == 5, -1.0, np.where(iris == 0, 1.0, rng.choice([-1.0, 1.0], n_p)))
        length = rng.uniform(1.5, 4.0, n_p)
        zz = z0[:, None] + direction[:, None] * length[:, None] * u**1.3  # accelerating
        zz = np.clip(zz, 0.0, 5 * _CELL)
        r0 = 0.97 * _R_IRIS
        rr = r0 * (0.25 + 0.75 * np.exp(-4.0 * u)) * (1 + 0.1 * np.sin(2 * np.pi * 3 * u))
        phi0 = rng.random(n_p) * 2 * np.pi
        phi = phi0[:, None] + rng.normal(0, 1.0, n_p)[:, None] * 2 * np.pi * u
        pts[primary] = np.stack([rr * np.cos(phi), rr * np.sin(phi), zz], -1)
        energy[primary] = 0.5 + 2.0 * np.abs(zz - z0[:, None])
    # Secondaries: cycloid hops along the wall, curling back to it.
    n_s = n_lines - n_p
    if n_s:
        z0 = rng.uniform(0.0, 5 * _CELL, n_s)
        hops = rng.integers(2, 7, n_s)
        height = rng.uniform(0.03, 0.15, n_s)  # how far a curl leaves the wall
        drift = rng.uniform(0.05, 0.3, n_s) * rng.choice([-1.0, 1.0], n_s)
        w = 2 * np.pi * hops[:, None] * u
        along = drift[:, None] * (w - np.sin(w)) / (2 * np.pi)  # cycloid, arc per hop
        off = height[:, None] * (1 - np.cos(w)) * 0.5
        zz = np.clip(z0[:, None] + along, 0.0, 5 * _CELL)
        rr = _wall_radius(zz) * 0.995 - off
        phi0 = rng.random(n_s) * 2 * np.pi
        phi = phi0[:, None] + rng.normal(0, 0.3, n_s)[:, None] * u + 0.15 * np.sin(w)
        pts[~primary] = np.stack([rr * np.cos(phi), rr * np.sin(phi), zz], -1)
        energy[~primary] = 0.05 + 2.0 * off
    return pts, np.where(primary, 0, 1), energy


_ABC = (math.sqrt(3.0), math.sqrt(2.0), 1.0)
_DRIFT = 0.6


def _abc_field(x: np.ndarray, vorticity: np.ndarray, unit: bool = True) -> np.ndarray:
    """Unit direction (``unit``; else the vector) of u (velocity) or curl u (vorticity lines) at points x (n, 3)."""
    a, b, c = _ABC
    f = np.stack(
        [
            a * np.sin(x[:, 2]) + c * np.cos(x[:, 1]),
            b * np.sin(x[:, 0]) + a * np.cos(x[:, 2]),
            c * np.sin(x[:, 1]) + b * np.cos(x[:, 0]),
        ],
        -1,
    )
    f[:, 2] += np.where(vorticity, 0.0, _DRIFT)  # the ABC field is its own curl
    if not unit:
        return f
    return f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)


def _abc_flow(rng: np.random.Generator, n_lines: int, first_line: int) -> Lines:
    """Arc-length RK4 streamlines: even lines velocity (type 0), odd vorticity (type 1)."""
    k, ds = 400, 0.015
    vort = (first_line + np.arange(n_lines)) % 2 == 1
    x = rng.uniform(0.0, 2 * math.pi, (n_lines, 3))
    pts = np.empty((n_lines, k + 1, 3))
    pts[:, 0] = x
    for i in range(k):
        k1 = _abc_field(x, vort)
        k2 = _abc_field(x + 0.5 * ds * k1, vort)
        k3 = _abc_field(x + 0.5 * ds * k2, vort)
        k4 = _abc_field(x + ds * k3, vort)
        x = x + ds / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        pts[:, i + 1] = x
    speed = np.linalg.norm(_abc_field(pts.reshape(-1, 3), np.repeat(vort, k + 1), unit=False), axis=-1)
    return pts, vort.astype(np.int64), speed.reshape(n_lines, k + 1)


_GENERATORS: dict[str, tuple[Callable[..., Lines], int, int]] = {
    # name: (generator, segments per line, lines per group); the RK4 integration
    # of abc-flow steps all lines of a group at once, so its groups are larger.
    "vortex-spirals": (_vortex_spirals, 1000, 64),
    "dark-current": (_dark_current, 400, 160),
    "abc-flow": (_abc_flow, 400, 1024),
}


def scalar_dtype(name: str) -> np.dtype:
    """The records of ``generate(..., scalars=True)``: ``SEGMENT_DTYPE``'s fields and the
    scene's scalar field (float32), 36 bytes."""
    return np.dtype(SEGMENT_DTYPE.descr + [(SCALAR_FIELDS[canonical_name(name)], "<f4")])


def iter_segments(name: str, n_segments: int, seed: int, scalars: bool = False) -> Iterator[np.ndarray]:
    """The scene's segments (``SEGMENT_DTYPE``, world frame) in chunks, in file order;
    with ``scalars``, records of :func:`scalar_dtype` (the same segments)."""
    name = canonical_name(name)
    if name not in _GENERATORS:
        raise unknown_scene(name)
    n = int(n_segments)
    if n < 0:
        raise SceneError(f"n_segments must be >= 0, got {n_segments!r}")
    gen, per_line, lines_per_group = _GENERATORS[name]
    radius = radius_for(name, n)
    lo, hi = (np.asarray(b, dtype=np.float32) for b in BOUNDS[name])
    done = 0
    group = 0
    while done < n:
        rng = np.random.default_rng([int(seed), group])
        pts, types, values = gen(rng, lines_per_group, group * lines_per_group)
        p0 = pts[:, :-1].reshape(-1, 3)
        p1 = pts[:, 1:].reshape(-1, 3)
        t = np.repeat(types, per_line)
        v = (0.5 * (values[:, :-1] + values[:, 1:])).reshape(-1)
        if name == "abc-flow":
            # Streamlines leave the box: keep the segments inside it.
            inside = ((p0 >= lo) & (p0 <= hi) & (p1 >= lo) & (p1 <= hi)).all(axis=1)
            p0, p1, t, v = p0[inside], p1[inside], t[inside], v[inside]
        take = min(len(p0), n - done)
        out = np.empty(take, dtype=scalar_dtype(name) if scalars else SEGMENT_DTYPE)
        if scalars:
            out[SCALAR_FIELDS[name]] = v[:take]
        out["p0"] = np.clip(p0[:take], lo, hi)
        out["p1"] = np.clip(p1[:take], lo, hi)
        out["radius"] = radius
        out["type"] = t[:take]
        out["material"] = t[:take]
        # Clamping at the walls or float32 rounding can merge two points: drop such
        # zero-length segments (the readers reject them); later groups make up the count.
        same = (out["p0"] == out["p1"]).all(axis=1)
        if same.any():
            out = out[~same]
        yield out
        done += len(out)
        group += 1


def generate(scene_name: str, n_segments: int, seed: int, out_path: str | os.PathLike[str],
             scalars: bool = False) -> Path:
    """Write ``n_segments`` segments of a built-in scene to ``out_path`` (.npy, SEGMENT_DTYPE;
    with ``scalars``, :func:`scalar_dtype`'s records, the scene's scalar field included).

    The header is written first with the final count and the data appended group by
    group (bounded memory at any size); the file appears under its name only when
    complete (written to a temporary name, then renamed).
    """
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = int(n_segments)
    name = canonical_name(scene_name)
    if name not in _GENERATORS:
        raise unknown_scene(name)
    dt = scalar_dtype(name) if scalars else SEGMENT_DTYPE
    header = {"descr": np.lib.format.dtype_to_descr(dt), "fortran_order": False, "shape": (n,)}
    written = 0
    # Not fsynced: the same call makes the same file again (it is a function of the seed).
    with replacing(out, durable=False) as tmp, open(tmp, "wb") as f:
        np.lib.format.write_array_header_2_0(f, header)
        for chunk in iter_segments(scene_name, n, seed, scalars):
            f.write(chunk.tobytes())
            written += len(chunk)
        if written != n:  # cannot happen unless a generator is broken
            raise SceneError(f"generator {scene_name!r} produced {written} of {n} segments")
    return out


def suggested_scene(name: str) -> Scene:
    """Materials and line types matching the paper's images of a built-in scene."""
    name = canonical_name(name)
    def mat(rgb: tuple[float, float, float]) -> Material:
        return Material(
            ambient=tuple(0.25 * c for c in rgb),  # type: ignore[arg-type]
            diffuse=rgb,
            specular=(0.35, 0.35, 0.35),
            shininess=24.0,
        )

    red, green = (0.85, 0.12, 0.1), (0.15, 0.75, 0.2)
    blue, orange = (0.15, 0.35, 0.9), (0.95, 0.55, 0.1)
    lights = (Light.ambient_light((0.3, 0.3, 0.3)), Light.headlight())
    if name == "vortex-spirals":
        return Scene(materials=(mat(red),), lights=lights, line_types=("spirals",))
    if name == "dark-current":
        return Scene(materials=(mat(red), mat(green)), lights=lights, line_types=("primaries", "secondaries"))
    if name == "abc-flow":
        return Scene(materials=(mat(blue), mat(orange)), lights=lights, line_types=("velocity", "vorticity"))
    raise unknown_scene(name)
