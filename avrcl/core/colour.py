"""Colouring lines the way their data ask: by material, by direction (DEC) or by a scalar.

The colour rides on a segment's material index (docs/colour.md). A line type coloured
by direction or by a scalar gets a *palette*: materials appended to the scene, copies
of the line type's own material whose ambient and diffuse colours are the palette's
colours. A reader then gives every segment the palette material of its colour, so the
voxelizer, which already averages material colour x lighting per voxel, and the tube
reference, which shades each tube with its segment's material, need no change.

* **DEC** (direction-encoded colour, the tractography convention of MRtrix and
  TrackVis): the displayed colour of a segment is ``(|t_x|, |t_y|, |t_z|)`` of its unit
  tangent ``t = (p1 - p0) / |p1 - p0|`` in the world frame (unit length, not scaled to
  the largest component). Each component is rounded to ``DEC_LEVELS`` levels
  ``k / (DEC_LEVELS - 1)``, so the error is at most ``1 / (2 (DEC_LEVELS - 1))`` per
  channel (1/32 for 17 levels) and exactly 0 on axis-aligned lines. The palette holds
  only the level triples a unit vector can round to (:func:`dec_cells`).
* **Scalar**: a per-segment value ``s`` (readers average per-point values over the
  segment's two ends) mapped through a named matplotlib colour map over ``[lo, hi]``:
  ``level = clip(floor((s - lo) / (hi - lo) * N), 0, N - 1)`` with ``N`` the map's
  table size (256 for matplotlib's named maps): exactly the index matplotlib's
  ``Colormap.__call__`` looks up, so the palette adds no error to the map itself.
  Values below ``lo`` or above ``hi`` take the end colours.

Palette colours are display (sRGB-encoded) values, as a colour map and the DEC
convention give them; the materials hold their linear values (:func:`srgb_to_linear`),
so that a fully lit line shows the colour itself in an sRGB PNG.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .errors import SceneError
from .scene import Material, Scene

#: Rounding levels per channel of the DEC colour: the error is <= 1/(2 (DEC_LEVELS - 1)) = 1/32.
DEC_LEVELS = 17
#: The default colour map of ``scalar:FIELD``.
DEFAULT_CMAP = "viridis"
#: Colours a palette may hold (a colour map's table, at most).
MAX_PALETTE = 4096

ColourMode = Literal["material", "dec", "scalar"]


@dataclass(frozen=True)
class ColourSpec:
    """How a line type is coloured: ``material`` (its material, the default), ``dec``, or
    ``scalar`` of ``field`` through the colour map ``cmap`` over ``[lo, hi]`` (``None``:
    the data's range, found by reading the inputs once more before the partition)."""

    mode: ColourMode = "material"
    field: str | None = None
    cmap: str = DEFAULT_CMAP
    lo: float | None = None
    hi: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("material", "dec", "scalar"):
            raise SceneError(f"colour mode must be material, dec or scalar, got {self.mode!r}")
        if self.mode == "scalar" and not self.field:
            raise SceneError("scalar colour needs a field name: scalar:FIELD[:CMAP[:LO,HI]]")
        if (self.lo is None) != (self.hi is None):
            raise SceneError("a colour range needs both LO and HI")
        if self.lo is not None:
            lo, hi = float(self.lo), float(self.hi)  # type: ignore[arg-type]
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise SceneError(f"colour range LO,HI must be finite with LO < HI, got {self.lo},{self.hi}")
            object.__setattr__(self, "lo", lo)
            object.__setattr__(self, "hi", hi)

    @property
    def text(self) -> str:
        """The canonical text (:func:`parse_colour` reads it back)."""
        if self.mode != "scalar":
            return self.mode
        rng = "" if self.lo is None else f":{self.lo!r},{self.hi!r}"
        return f"scalar:{self.field}:{self.cmap}{rng}"

    @property
    def has_palette(self) -> bool:
        return self.mode != "material"

    def with_range(self, lo: float, hi: float) -> ColourSpec:
        """This spec over ``[lo, hi]`` (a data range with ``lo == hi`` is widened by one unit
        of its own size, or by 1 around 0, so that the one value maps to the map's middle)."""
        if not hi > lo:
            w = abs(lo) if lo else 1.0
            lo, hi = lo - 0.5 * w, hi + 0.5 * w
        return ColourSpec(self.mode, self.field, self.cmap, lo, hi)


def parse_colour(text: str) -> ColourSpec:
    """``material``, ``dec`` or ``scalar:FIELD[:CMAP[:LO,HI]]``; SceneError naming the text."""
    if not isinstance(text, str):
        raise SceneError(f"colour: expected text such as 'dec' or 'scalar:speed', got {text!r}")
    parts = text.strip().split(":")
    mode = parts[0].lower()
    if mode in ("material", "dec") and len(parts) == 1:
        return ColourSpec(mode)  # type: ignore[arg-type]
    if mode != "scalar" or not 2 <= len(parts) <= 4 or not parts[1]:
        raise SceneError(f"colour {text!r}: expected material, dec or scalar:FIELD[:CMAP[:LO,HI]]")
    cmap = parts[2] if len(parts) > 2 and parts[2] else DEFAULT_CMAP
    lo = hi = None
    if len(parts) == 4:
        try:
            lo, hi = (float(x) for x in parts[3].split(","))
        except ValueError:
            raise SceneError(f"colour {text!r}: the range must be LO,HI (two numbers)") from None
    try:
        return ColourSpec("scalar", parts[1], cmap, lo, hi)
    except SceneError as exc:
        raise SceneError(f"colour {text!r}: {exc}") from None


# ------------------------------------------------------------------------------ colours


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """Linear RGB of sRGB-encoded values in [0, 1] (IEC 61966-2-1)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def colormap_table(name: str) -> np.ndarray:
    """(N, 3) sRGB colours of matplotlib's colour map ``name``, its own table (N = cmap.N).

    Needs matplotlib (``pip install avrcl[analysis]``); SceneError for an unknown name."""
    try:
        import matplotlib
    except ImportError:
        raise SceneError("scalar colour maps need matplotlib (pip install 'avrcl[analysis]')") from None
    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        known = ", ".join(sorted(n for n in matplotlib.colormaps if not n.endswith("_r"))[:40])
        raise SceneError(f"unknown colour map {name!r} (matplotlib's include {known}, ...)") from None
    n = int(cmap.N)
    if not 2 <= n <= MAX_PALETTE:
        raise SceneError(f"colour map {name!r} has {n} entries; at most {MAX_PALETTE} make a palette")
    # The table itself: the centre of entry k maps to entry k (matplotlib's lookup).
    return np.asarray(cmap((np.arange(n) + 0.5) / n), dtype=np.float64)[:, :3]


def dec_cells(levels: int = DEC_LEVELS) -> np.ndarray:
    """(m, 3) integer level triples that ``round(|t| (levels - 1))`` can give for a unit ``t``:
    the cells of the lattice that the unit sphere (radius ``levels - 1`` in level units)
    passes through, with a margin of 1e-3 for rounding in float32 tangents."""
    r = levels - 1
    k = np.arange(levels, dtype=np.float64)
    a, b, c = np.meshgrid(k, k, k, indexing="ij")
    cells = np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)
    lo = np.clip(cells - 0.5, 0.0, r)
    hi = np.clip(cells + 0.5, 0.0, r)
    near = np.sqrt((lo**2).sum(axis=1))
    far = np.sqrt((hi**2).sum(axis=1))
    keep = (near <= r * (1 + 1e-3)) & (far >= r * (1 - 1e-3))
    return cells[keep].astype(np.int64)


def dec_lookup(levels: int = DEC_LEVELS) -> np.ndarray:
    """(levels**3,) palette index of each level triple ``(a * levels + b) * levels + c``
    (-1 where no unit vector rounds to it), over :func:`dec_cells`' order."""
    cells = dec_cells(levels)
    out = np.full(levels**3, -1, dtype=np.int64)
    out[(cells[:, 0] * levels + cells[:, 1]) * levels + cells[:, 2]] = np.arange(len(cells))
    return out


def dec_colours(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Exact DEC colours (n, 3), float64: ``|p1 - p0| / ||p1 - p0||``; zero-length or
    non-finite segments (which validation refuses) get (0, 0, 0)."""
    d = np.asarray(p1, dtype=np.float64) - np.asarray(p0, dtype=np.float64)
    n = np.sqrt((d**2).sum(axis=-1, keepdims=True))
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.abs(d) / n
    return np.where(np.isfinite(t), t, 0.0)


def dec_index(p0: np.ndarray, p1: np.ndarray, levels: int = DEC_LEVELS,
              lookup: np.ndarray | None = None) -> np.ndarray:
    """Palette index (n,) of each segment's rounded DEC colour (:func:`dec_lookup`'s order)."""
    lookup = dec_lookup(levels) if lookup is None else lookup
    q = np.rint(dec_colours(p0, p1) * (levels - 1)).astype(np.int64)
    idx = lookup[(q[:, 0] * levels + q[:, 1]) * levels + q[:, 2]]
    # (0, 0, 0): a zero-length or non-finite segment, dropped by validation later; give it
    # the first cell rather than an invalid index.
    return np.where(idx < 0, 0, idx)


def scalar_index(values: np.ndarray, lo: float, hi: float, n: int) -> np.ndarray:
    """Colour-map entry (n,) of each value: matplotlib's ``floor((v - lo) / (hi - lo) * n)``,
    clipped to ``0 .. n - 1`` (the ends' colours beyond the range). Values must be finite."""
    x = (np.asarray(values, dtype=np.float64) - lo) / (hi - lo) * n
    return np.clip(np.floor(x), 0, n - 1).astype(np.int64)


def palette_colours(spec: ColourSpec) -> np.ndarray:
    """(m, 3) sRGB colours of ``spec``'s palette, in palette-index order; (0, 3) for ``material``."""
    if spec.mode == "dec":
        return dec_cells(DEC_LEVELS) / (DEC_LEVELS - 1.0)
    if spec.mode == "scalar":
        return colormap_table(spec.cmap)
    return np.zeros((0, 3))


@dataclass(frozen=True)
class Colouring:
    """How the segments of one input get their material: per line type index ``t``, the
    colour spec ``specs[t]`` (None: the file's or spec's material) and the first
    material ``offsets[t]`` of its palette in the scene. Built by the job
    (:meth:`avrcl.jobs.jobfile.JobSpec.input_specs`), applied by the readers."""

    specs: tuple[ColourSpec | None, ...]
    offsets: tuple[int, ...]

    @property
    def field(self) -> str | None:
        """The one scalar field the input's readers must carry (None: no scalar)."""
        fields = {s.field for s in self.specs if s is not None and s.mode == "scalar"}
        if len(fields) > 1:
            raise SceneError(f"one input can carry one scalar field, its line types ask {sorted(fields)}")  # type: ignore[type-var]
        return next(iter(fields), None)

    @property
    def text(self) -> list[str | None]:
        return [None if s is None else s.text for s in self.specs]

    def materials(self, segments: np.ndarray, scalar: np.ndarray | None) -> np.ndarray:
        """The material index (n,) of each segment (``SEGMENT_DTYPE``; ``type`` already set),
        ``scalar`` (n,) finite per-segment values where a line type is scalar-coloured."""
        types = np.asarray(segments["type"], dtype=np.int64)
        out = np.asarray(segments["material"], dtype=np.int64).copy()
        for t, spec in enumerate(self.specs):
            if spec is None or not spec.has_palette:
                continue
            sel = types == t
            if not sel.any():
                continue
            if spec.mode == "dec":
                idx = dec_index(segments["p0"][sel], segments["p1"][sel], DEC_LEVELS, _dec_lookup())
            else:
                if scalar is None or spec.lo is None:
                    raise SceneError(f"scalar colour {spec.text!r} needs its values and range")
                idx = scalar_index(scalar[sel], float(spec.lo), float(spec.hi), _table_size(spec.cmap))  # type: ignore[arg-type]
            out[sel] = self.offsets[t] + idx
        return out


_DEC_LOOKUP: np.ndarray | None = None
_TABLE_SIZES: dict[str, int] = {}


def _dec_lookup() -> np.ndarray:
    global _DEC_LOOKUP
    if _DEC_LOOKUP is None:
        _DEC_LOOKUP = dec_lookup(DEC_LEVELS)
    return _DEC_LOOKUP


def _table_size(cmap: str) -> int:
    if cmap not in _TABLE_SIZES:
        _TABLE_SIZES[cmap] = len(colormap_table(cmap))
    return _TABLE_SIZES[cmap]


# ------------------------------------------------------------------------------ scenes


def palette_materials(base: Material, colours: np.ndarray) -> tuple[Material, ...]:
    """Copies of ``base`` coloured ``colours`` (m, 3) sRGB: ambient ``lin(c) max(base.ambient)``,
    diffuse ``lin(c) max(base.diffuse)``, specular and shininess kept (the line type's
    brightness and highlights, the palette's hue)."""
    lin = srgb_to_linear(colours)
    a, d = max(base.ambient), max(base.diffuse)
    return tuple(Material(tuple(c * a), tuple(c * d), base.specular, base.shininess)  # type: ignore[arg-type]
                 for c in lin)


def colour_scene(scene: Scene, specs: Sequence[ColourSpec | None]) -> Scene:
    """``scene`` with a palette per line type ``t`` whose ``specs[t]`` asks for one,
    appended to its materials in line-type order, based on material ``t`` (the line
    type's default material); :attr:`Scene.colours` records the specs."""
    if len(specs) != len(scene.line_types):
        raise SceneError(f"{len(scene.line_types)} line types but {len(specs)} colour settings")
    if any(scene.colours):
        raise SceneError("the scene is coloured already")
    mats = list(scene.materials)
    for t, spec in enumerate(specs):
        if spec is not None and spec.has_palette:
            base = scene.materials[t] if t < len(scene.materials) else scene.materials[0]
            mats += palette_materials(base, palette_colours(spec))
    texts = tuple(spec.text if spec is not None and spec.has_palette else "" for spec in specs)
    return scene.with_(materials=tuple(mats), colours=texts if any(texts) else ())


def scene_colour_specs(scene: Scene) -> tuple[ColourSpec | None, ...]:
    """The colour spec of each line type (None: by material)."""
    cs = scene.colours or ("",) * len(scene.line_types)
    return tuple(parse_colour(c) if c else None for c in cs)


def palette_offsets(scene: Scene) -> tuple[int, ...]:
    """The first palette material of each line type in ``scene.materials`` (-1: none)."""
    specs = scene_colour_specs(scene)
    sizes = [0 if s is None else len(palette_colours(s)) for s in specs]
    first = len(scene.materials) - sum(sizes)
    if first < 1:
        raise SceneError(f"the scene's {len(scene.materials)} materials cannot hold its palettes of {sum(sizes)}")
    out = []
    for n in sizes:
        out.append(first if n else -1)
        first += n
    return tuple(out)
