"""Error metrics between two rendered images: RMSE, PSNR, SSIM, at full and voxel resolution.

What is compared
----------------
Images are linear, premultiplied RGBA float (:mod:`avrcl.io.imageio`). Each is composited
over the *same* opaque background, ``rgb + (1 - alpha) * background`` (black unless told,
or the background recorded in the first image's metadata), and the composited linear RGB
is clipped to the displayable range [0, 1]. All metrics are computed on that (height,
width, 3) array with ``data_range = 1``:

* ``rmse``: root mean square over every pixel and channel.
* ``psnr``: ``20 log10(data_range / rmse)`` in dB (``inf`` for identical images).
* ``ssim``: :func:`skimage.metrics.structural_similarity` with ``channel_axis=-1``
  (the mean of the per-channel SSIMs), ``data_range=1`` and the settings of Wang et al.
  (2004): an 11-tap Gaussian window of sigma 1.5 px, population covariance.

The same three numbers are computed again after blurring both images with a Gaussian of
sigma = the projected voxel footprint in pixels (one voxel edge at the camera's target
distance). The blur removes what no voxel grid can hold, detail finer than a voxel, so
the blurred numbers measure lighting and opacity calibration apart from resolution.
The footprint is read from an avrcl render's metadata (its camera, its store's grid),
else given by the caller.

``avrcl compare A B [--diff D.png] [--json]`` prints both sets; the difference image maps
the signed luminance difference ``B - A`` to a diverging colour map (blue: B darker,
red: B brighter), symmetric about zero.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import AvrclError

#: Rec. 709 luminance weights of linear RGB, for the difference image.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])

#: Data range of the compared (clipped, linear) RGB values.
DATA_RANGE = 1.0


class ImageMismatchError(AvrclError):
    """Two images that cannot be compared (different sizes, not RGBA)."""


@dataclass(frozen=True)
class Metrics:
    """RMSE (linear RGB units), PSNR (dB) and SSIM (1 = identical) of one image pair."""

    rmse: float
    psnr: float
    ssim: float


@dataclass(frozen=True)
class Comparison:
    """Metrics at full resolution and after the voxel-footprint blur (None: no footprint)."""

    full: Metrics
    blurred: Metrics | None
    sigma_px: float | None
    background: tuple[float, float, float]
    width: int
    height: int
    data_range: float = DATA_RANGE

    def to_dict(self) -> dict[str, Any]:
        def clean(m: Metrics | None) -> dict[str, Any] | None:
            if m is None:
                return None
            # JSON has no infinity: identical images have psnr null.
            return {k: (v if math.isfinite(v) else None) for k, v in asdict(m).items()}

        return {
            "full": clean(self.full),
            "blurred": clean(self.blurred),
            "sigma_px": self.sigma_px,
            "background": list(self.background),
            "size": [self.width, self.height],
            "data_range": self.data_range,
            "space": "linear RGB composited over the background, clipped to [0, 1]",
            "ssim": "skimage structural_similarity, channel_axis=-1, gaussian window sigma 1.5, "
                    "population covariance",
        }


# ---------------------------------------------------------------------------- pieces


def composite(rgba: np.ndarray, background: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Premultiplied RGBA (h, w, 4) over an opaque linear RGB background: (h, w, 3) float64."""
    a = np.asarray(rgba, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 4:
        raise ImageMismatchError(f"expected (height, width, 4) RGBA pixels, got shape {a.shape}")
    bg = np.asarray(background, dtype=np.float64).reshape(3)
    alpha = np.clip(a[..., 3:4], 0.0, 1.0)
    return a[..., :3] + (1.0 - alpha) * bg


def blur(rgb: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of sigma ``sigma_px`` pixels over rows and columns, channels apart."""
    from scipy.ndimage import gaussian_filter

    if sigma_px <= 0:
        return np.asarray(rgb, dtype=np.float64)
    # "nearest": the border is background in every avrcl image; mirroring would also do.
    return gaussian_filter(np.asarray(rgb, dtype=np.float64), sigma=(sigma_px, sigma_px, 0.0), mode="nearest")


def metrics(a: np.ndarray, b: np.ndarray, data_range: float = DATA_RANGE) -> Metrics:
    """RMSE, PSNR and SSIM of two (h, w, 3) arrays of the same shape (values in [0, data_range])."""
    from skimage.metrics import structural_similarity

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ImageMismatchError(f"images differ in shape: {a.shape} and {b.shape}")
    rmse = float(np.sqrt(np.mean((a - b) ** 2)))
    psnr = math.inf if rmse == 0 else 20.0 * math.log10(data_range / rmse)
    if min(a.shape[:2]) < 11:
        raise ImageMismatchError(f"images of {a.shape[1]}x{a.shape[0]} pixels are too small for an 11-pixel SSIM window")
    ssim = float(structural_similarity(a, b, channel_axis=-1, data_range=data_range,
                                       gaussian_weights=True, sigma=1.5, use_sample_covariance=False))
    return Metrics(rmse, psnr, ssim)


def compare_images(a: np.ndarray, b: np.ndarray, *, background: tuple[float, float, float] = (0.0, 0.0, 0.0),
                   sigma_px: float | None = None) -> Comparison:
    """Compare two premultiplied RGBA images (h, w, 4) composited over ``background``.

    ``sigma_px``: blur for the second set of metrics (the projected voxel footprint in
    pixels); None skips it. Images of different sizes raise :class:`ImageMismatchError`.
    """
    a = np.asarray(a)
    b = np.asarray(b)
    if a.shape[:2] != b.shape[:2]:
        raise ImageMismatchError(f"images differ in size: {a.shape[1]}x{a.shape[0]} and {b.shape[1]}x{b.shape[0]} "
                                 "pixels; render both at the same size (avrcl render --like)")
    ca = np.clip(composite(a, background), 0.0, DATA_RANGE)
    cb = np.clip(composite(b, background), 0.0, DATA_RANGE)
    full = metrics(ca, cb)
    blurred = None
    if sigma_px is not None:
        if not (math.isfinite(sigma_px) and sigma_px >= 0):
            raise ImageMismatchError(f"blur sigma must be a finite number of pixels >= 0, got {sigma_px!r}")
        blurred = metrics(blur(ca, sigma_px), blur(cb, sigma_px))
    bg = tuple(float(x) for x in np.asarray(background, dtype=np.float64).reshape(3))
    return Comparison(full, blurred, None if sigma_px is None else float(sigma_px), bg,  # type: ignore[arg-type]
                      int(a.shape[1]), int(a.shape[0]))


def voxel_footprint_px(metadata: dict[str, Any], voxel_size: float | None = None) -> float | None:
    """Projected edge, in pixels, of one voxel at the camera's target, from render metadata.

    The voxel edge is ``voxel_size`` (world units), else ``metadata["voxel_size"]``, else
    the grid edge of the recorded store level (the store is opened, manifest only). None
    when the metadata has no camera or the voxel edge cannot be found.
    """
    from ..core.camera import Camera

    cam_d = metadata.get("camera")
    if not cam_d:
        return None
    camera = Camera.from_dict(cam_d)
    h = voxel_size if voxel_size is not None else metadata.get("voxel_size")
    if h is None and metadata.get("store"):
        try:
            from ..store import open_store

            h = open_store(metadata["store"]).grid(int(metadata.get("level") or 0)).h
        except (AvrclError, OSError, KeyError, ValueError):
            h = None
    if h is None:
        return None
    depth = float(np.dot(np.subtract(camera.target, camera.eye), camera.frame()[2]))
    return float(h) / float(camera.pixel_size(depth))


def background_of(metadata: dict[str, Any]) -> tuple[float, float, float] | None:
    """The opaque background an avrcl render was composited over (straight RGBA -> RGB)."""
    bg = (metadata.get("settings") or {}).get("background")
    if bg is None:
        return None
    rgba = [float(x) for x in bg] + [1.0] * (4 - len(bg))
    # A translucent background is premultiplied over black, as the renderer composites it.
    return (rgba[0] * rgba[3], rgba[1] * rgba[3], rgba[2] * rgba[3])


def difference_image(a: np.ndarray, b: np.ndarray, *, background: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     scale: float | None = None) -> tuple[np.ndarray, float]:
    """Signed luminance difference ``B - A`` as uint8 sRGB RGBA (h, w, 4) and its scale.

    Colour map ``RdBu_r`` (matplotlib), white at zero, saturated at +-``scale`` (linear
    luminance units; default the 99.5th percentile of ``|B - A|``, at least 1e-6).
    """
    from matplotlib import colormaps

    if np.shape(a)[:2] != np.shape(b)[:2]:
        raise ImageMismatchError(f"images differ in size: {np.shape(a)[:2]} and {np.shape(b)[:2]}")
    la = np.clip(composite(a, background), 0, DATA_RANGE) @ LUMINANCE
    lb = np.clip(composite(b, background), 0, DATA_RANGE) @ LUMINANCE
    d = lb - la
    if scale is None:
        scale = max(float(np.percentile(np.abs(d), 99.5)), 1e-6)
    rgba = colormaps["RdBu_r"](np.clip(0.5 + 0.5 * d / scale, 0.0, 1.0), bytes=True)
    return np.ascontiguousarray(rgba, dtype=np.uint8), float(scale)


def write_difference(path: str | os.PathLike[str], a: np.ndarray, b: np.ndarray, *,
                     background: tuple[float, float, float] = (0.0, 0.0, 0.0), scale: float | None = None,
                     metadata: dict[str, Any] | None = None) -> float:
    """Write :func:`difference_image` as a PNG; returns the scale used."""
    from ..io.imageio import write_png

    if Path(path).suffix.lower() != ".png":
        raise ImageMismatchError(f"{path}: the difference image is written as PNG; name it .png")
    px, s = difference_image(a, b, background=background, scale=scale)
    write_png(path, px, {"difference": {"of": "luminance B - A", "scale": s, "colormap": "RdBu_r"},
                         **(metadata or {})})
    return s


def compare_files(path_a: str | os.PathLike[str], path_b: str | os.PathLike[str], *,
                  background: tuple[float, float, float] | None = None, footprint_px: float | None = None,
                  voxel_size: float | None = None, blur_images: bool = True,
                  diff_path: str | os.PathLike[str] | None = None) -> Comparison:
    """Read two images (PNG or EXR) and compare them (see :func:`compare_images`).

    ``background``: default the one in A's metadata, else B's, else black.
    ``footprint_px``: blur sigma; default the voxel footprint from A's metadata, else
    B's (the AVR image is the one that has it); None there too: no blurred metrics.
    """
    from ..io.imageio import read_image

    a, meta_a = read_image(path_a)
    b, meta_b = read_image(path_b)
    if a.shape[:2] != b.shape[:2]:
        raise ImageMismatchError(f"{path_a} is {a.shape[1]}x{a.shape[0]} pixels but {path_b} is "
                                 f"{b.shape[1]}x{b.shape[0]}; render both at the same size (avrcl render --like)")
    bg = background or background_of(meta_a) or background_of(meta_b) or (0.0, 0.0, 0.0)
    sigma = footprint_px
    if sigma is None and blur_images:
        sigma = voxel_footprint_px(meta_a, voxel_size)
        if sigma is None:
            sigma = voxel_footprint_px(meta_b, voxel_size)
    if not blur_images:
        sigma = None
    result = compare_images(a, b, background=bg, sigma_px=sigma)
    if diff_path is not None:
        write_difference(diff_path, a, b, background=bg,
                         metadata={"a": str(path_a), "b": str(path_b)})
    return result


# ----------------------------------------------------------------------- the extra


#: What the ``analysis`` extra brings, by import name: SSIM and the colour maps.
ANALYSIS_MODULES = {"skimage": "scikit-image", "matplotlib": "matplotlib"}


def require_analysis(command: str, modules: tuple[str, ...] = tuple(ANALYSIS_MODULES)) -> None:
    """Stop with the fix when the ``analysis`` extra is not installed (instead of a raw
    ModuleNotFoundError halfway through the work)."""
    import importlib

    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(ANALYSIS_MODULES.get(name, name))
    if missing:
        raise AvrclError(f"avrcl {command} needs {' and '.join(missing)}, from the 'analysis' extra: "
                         "pip install 'avrcl[analysis]'")
