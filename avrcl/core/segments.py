"""The in-memory and on-disk record of one line segment, shared by every stage.

A segment is a cylinder from ``p0`` to ``p1`` (world frame) of radius ``radius``
(world units), of line type ``type`` (index into ``Scene.line_types``) and material
``material`` (index into ``Scene.materials``). 32 bytes, little-endian, no padding.
"""

from __future__ import annotations

import numpy as np

SEGMENT_DTYPE = np.dtype(
    [
        ("p0", "<f4", (3,)),
        ("p1", "<f4", (3,)),
        ("radius", "<f4"),
        ("type", "<u2"),
        ("material", "<u2"),
    ]
)
assert SEGMENT_DTYPE.itemsize == 32


def make_segments(
    p0: np.ndarray,
    p1: np.ndarray,
    radius: np.ndarray | float,
    type_: np.ndarray | int = 0,
    material: np.ndarray | int | None = None,
) -> np.ndarray:
    """Pack arrays into a ``SEGMENT_DTYPE`` array; ``material`` defaults to ``type_``."""
    p0 = np.asarray(p0, dtype=np.float32).reshape(-1, 3)
    p1 = np.asarray(p1, dtype=np.float32).reshape(-1, 3)
    out = np.empty(len(p0), dtype=SEGMENT_DTYPE)
    out["p0"] = p0
    out["p1"] = p1
    out["radius"] = radius
    out["type"] = type_
    out["material"] = type_ if material is None else material
    return out
