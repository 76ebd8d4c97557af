"""One rendered frame and the metadata that reproduces it (``avrcl render --like``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import __version__
from ..core.camera import Camera
from .settings import RenderSettings


@dataclass(eq=False)
class RenderResult:
    """An image (H, W, 4) float32, linear premultiplied RGBA, row 0 at the top, and how it was made.

    ``timings`` (milliseconds): ``load_ms`` (reading and uploading the region; 0 when
    reused), ``evaluate_ms`` (basis, uploads and evaluation kernel, wall), ``raycast_ms``
    (ray casting and image download, wall), and the kernels' own device times
    ``evaluate_kernel_ms``, ``raycast_kernel_ms``.
    """

    image: np.ndarray
    camera: Camera
    settings: RenderSettings
    level: int
    region_lo: tuple[int, int, int]
    region_dims: tuple[int, int, int]
    timings: dict[str, float]
    store_path: str | None = None
    device: str = ""

    def metadata(self) -> dict[str, Any]:
        """JSON-ready description that reproduces this image (``avrcl render --like``)."""
        return {
            "avrcl_version": __version__,
            "store": self.store_path,
            "camera": self.camera.to_dict(),
            "settings": self.settings.to_dict(),
            "level": self.level,
            "region_voxels": {"lo": list(self.region_lo), "dims": list(self.region_dims)},
            "timings_ms": {k: (round(v, 3) if math.isfinite(v) else None) for k, v in self.timings.items()},
            "device": self.device,
        }
