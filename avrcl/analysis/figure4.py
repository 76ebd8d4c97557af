"""The paper's Figure 4: AVR against the 10 x 10 supersampled tubes and a converged
reference, per input (:func:`figure4`)."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import SceneError
from .tradeoff_grid import HEADLIGHT, LightCase, Setting, build_job, job_dict
from .tradeoff_reference import (
    ReferenceFn,
    ReferenceRequest,
    cached_reference,
    fixed_camera,
    load_job_segments,
    supersampled_reference,
)
from .tradeoff_result import json_default
from .tradeoff_run import Progress, run_point, warm_up

# ------------------------------------------------------------------------------ Figure 4


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor`` x ``factor`` pixel blocks (H*f, W*f, C) -> (H, W, C), float64.

    A reference rendered at ``factor`` times the size with N x N subsamples per pixel,
    averaged down, is the N*factor x N*factor stratified supersampling of the small image
    (the subsample grid of the big pixels tiles the small ones exactly).
    """
    h, w, c = img.shape
    if h % factor or w % factor:
        raise SceneError(f"image of {w}x{h} pixels is not a multiple of {factor}")
    return np.asarray(img, np.float64).reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))


def densest_window(img: np.ndarray, size: int) -> tuple[int, int]:
    """Top-left (row, col) of the ``size`` x ``size`` window of greatest mean luminance (the
    images are composited over an opaque background, so alpha says nothing); ``size`` no
    larger than the image (:func:`figure4_plot` clamps it)."""
    from scipy.ndimage import uniform_filter

    from .compare import LUMINANCE

    if not 1 <= size <= min(img.shape[:2]):
        raise ValueError(f"window of {size} px in an image of {img.shape[1]}x{img.shape[0]}")
    a = uniform_filter(np.asarray(img[..., :3], np.float64) @ LUMINANCE, size=size, mode="constant")
    h, w = a.shape
    half = size // 2
    inner = a[half : h - size + half + 1, half : w - size + half + 1]
    r, c = np.unravel_index(int(np.argmax(inner)), inner.shape)
    return int(r), int(c)


def figure4(inputs: Sequence[str], out_dir: str | os.PathLike[str], *, preset: str | None = "spirals",
            case: LightCase = HEADLIGHT, setting: Setting | None = None, width: int = 512, height: int = 512,
            supersample: int = 10, fine_supersample: int = 16, fine_factor: int = 2, crop: int = 96,
            base: dict[str, Any] | None = None, workers: int | None = None, device: str | None = None,
            reference_fn: ReferenceFn = supersampled_reference, progress: Progress | None = None,
            ) -> dict[str, Any]:
    """The paper's Figure 4: AVR against the 10x10 supersampled tubes, per input (100k, 1M).

    Besides the paper's 10 x 10 reference, a converged one is rendered: ``fine_factor``
    times the image size at ``fine_supersample`` per axis, averaged down
    (:func:`box_downsample`; 32 x 32 by default). The distance of the 10 x 10 reference
    from the converged one says whether supersampling itself breaks down; AVR is compared
    with both. Writes ``DIR/figure4.png`` (rows: AVR, 10 x 10, converged; columns per
    input: whole image and the densest ``crop``-pixel window) and ``DIR/figure4.json``.
    """
    from ..render import RenderSettings
    from .compare import compare_images

    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    setting = setting or Setting.make("default", "default")
    bg = RenderSettings().background
    results: list[dict[str, Any]] = []
    panels: list[tuple[str, dict[str, np.ndarray]]] = []
    for path in inputs:
        stem = Path(path).stem
        work = out / "work" / stem
        work.mkdir(parents=True, exist_ok=True)
        job = build_job(job_dict(path, str(work / "ref.avr"), preset, case, setting, base, workers))
        n = int(len(load_job_segments(job)))
        camera = fixed_camera(job, width, height)
        ref, ref_s, _ = cached_reference(out / "references", ReferenceRequest(path, job, camera, bg, supersample),
                                         case, reference_fn)
        fine_req = ReferenceRequest(path, job, camera.with_(width=width * fine_factor, height=height * fine_factor),
                                    bg, fine_supersample)
        fine, fine_s, _ = cached_reference(out / "references", fine_req, case, reference_fn)
        conv = box_downsample(fine, fine_factor).astype(np.float32)
        say(f"[{time.perf_counter() - t0:6.1f} s] {stem}: {n} segments; references {supersample}x in {ref_s:.1f} s, "
            f"{fine_supersample * fine_factor}x in {fine_s:.1f} s")
        warm_up(path, work, preset, case, base, workers, device)
        pix: dict[tuple[str, str], np.ndarray] = {}
        row = run_point(path, work, preset, case, setting, camera, ref, base=base, workers=workers, device=device,
                        images=pix)
        assert row is not None
        avr = pix[(case.name, setting.name)]
        sigma = row.sigma_px
        cmp = {
            "avr_vs_ref": compare_images(ref, avr, sigma_px=sigma).to_dict(),
            "avr_vs_converged": compare_images(conv, avr, sigma_px=sigma).to_dict(),
            "ref_vs_converged": compare_images(conv, ref, sigma_px=sigma).to_dict(),
        }
        # A coarser reference too, to see how the reference's own error falls with N.
        half = max(1, supersample // 2)
        coarse, _, _ = cached_reference(out / "references", ReferenceRequest(path, job, camera, bg, half), case,
                                        reference_fn)
        cmp["half_ref_vs_converged"] = compare_images(conv, coarse, sigma_px=sigma).to_dict()
        results.append({"input": str(path), "segments": n, "radius": float(np.median(load_job_segments(job)["radius"])),
                        "supersample": supersample, "converged_supersample": fine_supersample * fine_factor,
                        "half_supersample": half, "preprocess_s": row.preprocess_s, "render_ms": row.render_ms,
                        "reference_s": ref_s, "converged_reference_s": fine_s, "sigma_px": sigma, **cmp})
        panels.append((f"{n:,} segments", {"AVR": avr, f"{supersample}x{supersample}": ref,
                                           f"{fine_supersample * fine_factor}x{fine_supersample * fine_factor}": conv}))
        say(f"[{time.perf_counter() - t0:6.1f} s] {stem}: AVR vs {supersample}x: PSNR "
            f"{cmp['avr_vs_ref']['full']['psnr']:.2f} dB; {supersample}x vs converged: PSNR "
            f"{cmp['ref_vs_converged']['full']['psnr']:.2f} dB; AVR vs converged: PSNR "
            f"{cmp['avr_vs_converged']['full']['psnr']:.2f} dB")
        shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out / "work", ignore_errors=True)
    figure4_plot(out / "figure4.png", panels, crop)
    doc = {"results": results, "seconds": time.perf_counter() - t0, "case": case.name, "setting": setting.to_dict(),
           "plot": str(out / "figure4.png")}
    (out / "figure4.json").write_text(json.dumps(doc, indent=1, default=json_default))
    return doc


def figure4_plot(path: Path, panels: list[tuple[str, dict[str, np.ndarray]]], crop: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.imageio import srgb_encode
    from .compare import composite

    if not panels:
        return
    kinds = list(panels[0][1])
    fig, axes = plt.subplots(len(kinds), 2 * len(panels), figsize=(3.6 * 2 * len(panels), 3.7 * len(kinds)),
                             squeeze=False)
    for j, (title, imgs) in enumerate(panels):
        last = imgs[kinds[-1]]
        crop = min(crop, *last.shape[:2])  # an image smaller than the crop is shown whole
        r0, c0 = densest_window(last, crop)
        for i, kind in enumerate(kinds):
            shown = srgb_encode(np.clip(composite(imgs[kind]), 0, 1))
            ax = axes[i][2 * j]
            ax.imshow(shown, interpolation="nearest")
            ax.add_patch(plt.Rectangle((c0, r0), crop, crop, fill=False, edgecolor="yellow", lw=0.8))
            ax.set_title(f"{title}: {kind}", fontsize=9)
            ax.axis("off")
            ax = axes[i][2 * j + 1]
            ax.imshow(shown[r0 : r0 + crop, c0 : c0 + crop], interpolation="nearest")
            ax.set_title(f"{title}: {kind}, {crop} px crop", fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
