"""The trade study's records: one :class:`Row` per (light case, setting) and the
:class:`StudyResult` that ``tradeoff.json`` serialises."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..core.camera import Camera


@dataclass
class Row:
    """One (case, setting) result; times in seconds / milliseconds, sizes in bytes."""

    case: str
    name: str
    knob: str
    method: str
    order: int
    subdivisions: int
    tolerance: float
    precision: str
    kernel_dtype: str
    resolution: int
    specular_table_size: int
    evaluation: str
    preprocess_s: float
    render_ms: float
    load_ms: float
    store_bytes: int
    coeffs_per_voxel: float
    rmse: float
    psnr: float
    ssim: float
    rmse_blur: float
    psnr_blur: float
    ssim_blur: float
    sigma_px: float
    image: str = ""
    front_time: bool = False
    front_bytes: bool = False
    recommended: bool = False

    @property
    def cost_s(self) -> float:
        """Preprocess plus one render, seconds."""
        return self.preprocess_s + self.render_ms / 1000.0

    @property
    def dssim(self) -> float:
        return 1.0 - self.ssim

    @property
    def dssim_blur(self) -> float:
        return 1.0 - self.ssim_blur

    def error(self, column: str) -> float:
        return float(getattr(self, column))


@dataclass
class StudyResult:
    rows: list[Row]
    recommended: str | None
    references: dict[str, dict[str, Any]]
    seconds: float
    error: str
    slack: float
    camera: Camera
    outputs: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"rows": [{**asdict(r), "cost_s": r.cost_s} for r in self.rows], "recommended": self.recommended,
                "references": self.references, "seconds": self.seconds, "error": self.error, "slack": self.slack,
                "camera": self.camera.to_dict(), "outputs": self.outputs}


def json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
