"""The inputs' colouring: which palette each input's segments take, and a scalar's range.

:func:`colour_inputs` gives each :class:`~avrcl.io.inputs.InputSpec` the
:class:`~avrcl.core.colour.Colouring` of a coloured scene (docs/colour.md). A scalar
colour without ``LO,HI`` is resolved over the data: every input holding a line type of
that colour setting is read once more, before the partition, for the field's minimum
and maximum (the same inputs give the same range, so the AVR store and the tube
reference of a job agree). The range is kept per file state (path, size, modification
time), so the passes of one job read each file once.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from ..core.colour import Colouring, ColourSpec, palette_offsets, scene_colour_specs
from ..core.errors import InputError
from ..core.scene import Scene
from .inputs import InputSpec
from .readers import read_chunks

_RANGES: dict[tuple[object, ...], tuple[float, float]] = {}


def colour_inputs(specs: Sequence[InputSpec], scene: Scene, skip_invalid: bool = False) -> list[InputSpec]:
    """``specs`` with the colouring of ``scene`` (unchanged when no line type is coloured);
    scalar ranges not given are found in the data (:func:`scalar_range`)."""
    colours = scene_colour_specs(scene)
    if not any(c is not None for c in colours):
        return list(specs)
    offsets = palette_offsets(scene)

    def colouring(spec: InputSpec, cs: Sequence[ColourSpec | None]) -> Colouring:
        mine = [c if spec.line_type is None or spec.line_type == t else None for t, c in enumerate(cs)]
        return Colouring(tuple(mine), offsets)

    staged = [replace(s, colouring=colouring(s, colours)) for s in specs]
    resolved = list(colours)
    for text in sorted({c.text for c in colours if c is not None and c.mode == "scalar" and c.lo is None}):
        types = {t for t, c in enumerate(colours) if c is not None and c.text == text}
        users = [s for s in staged if s.colouring is not None and any(s.colouring.specs[t] for t in types)]
        lo, hi = scalar_range(users, types, skip_invalid)
        for t in types:
            resolved[t] = colours[t].with_range(lo, hi)  # type: ignore[union-attr]
    return [replace(s, colouring=colouring(s, resolved)) for s in specs]


def scalar_range(specs: Sequence[InputSpec], types: set[int], skip_invalid: bool = False) -> tuple[float, float]:
    """Smallest and largest value of the inputs' scalar field over their segments of
    line types ``types`` (non-finite values: an InputError, or skipped with ``skip_invalid``)."""
    key: tuple[object, ...] = (tuple(sorted(types)), skip_invalid)
    for s in specs:
        st = os.stat(s.path)
        key += (os.path.abspath(s.path), st.st_size, st.st_mtime_ns, s.line_type, s.scalar_field, s.kind)
    if key in _RANGES:
        return _RANGES[key]
    lo, hi = np.inf, -np.inf
    for spec in specs:
        for chunk in read_chunks(spec, skip_invalid=skip_invalid, skipped=Counter(), colour=False):
            if chunk.scalar is None or not len(chunk.scalar):
                continue
            sel = np.isin(chunk.segments["type"], list(types))
            if sel.any():
                lo = min(lo, float(chunk.scalar[sel].min()))
                hi = max(hi, float(chunk.scalar[sel].max()))
    if not lo <= hi:
        where = ", ".join(str(s.path) for s in specs) or "no input"
        raise InputError(where, None, "no segment carries the scalar field to colour by, so it has no range: "
                                      "give one (scalar:FIELD:CMAP:LO,HI)")
    _RANGES[key] = (lo, hi)
    return lo, hi
