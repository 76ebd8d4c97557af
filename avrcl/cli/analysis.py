"""Commands that measure the AVR images: ``reference`` (the ground truth), ``compare``,
``tradeoff`` (the settings study)."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from . import Command
from .flags import (
    add_camera,
    add_job,
    add_json,
    add_timings,
    camera_options,
    device_from,
    job_from,
    numbers,
    runtime_from,
)

# ------------------------------------------------------------------------------------
# reference


def configure_reference(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl reference INPUT... -o OUT.exr|OUT.png``."""
    from ..analysis.reference import DEFAULT_MAX_ENTRIES, MAX_SUPERSAMPLE

    add_job(p)
    p.add_argument("-o", "--output", required=True, help="image file, .exr (linear float) or .png (8-bit sRGB)")
    p.add_argument("--supersample", "-N", type=int, default=10,
                   help=f"N: N x N rays per pixel, averaged (default 10, at most {MAX_SUPERSAMPLE})")
    p.add_argument("--resolution", type=int, default=None,
                   help="grid resolution of the store to frame like (default 256, as preprocess)")
    p.add_argument("--bounds", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="grid bounds of the store to frame like (default: from the data)")
    p.add_argument("--max-entries", type=int, default=DEFAULT_MAX_ENTRIES,
                   help="tile-list entries per band (memory cap, 4 bytes each)")
    p.add_argument("--like", metavar="IMAGE", help="reuse the camera and background recorded in IMAGE "
                                                   "(an avrcl render or reference image)")
    add_camera(p, "data's centre")
    p.add_argument("--background", type=numbers((3, 4), "--background"), help="r,g,b[,a] linear")
    add_timings(p)


#: What ``avrcl reference`` does not read of a preprocess job file: it frames the grid
#: of level 0 and draws the segments themselves.
REFERENCE_IGNORES = ("sh", "resources", "levels")


def reference_command(args: argparse.Namespace) -> int:
    """``avrcl reference``: the supersampled cylinder image of the inputs, with metadata."""
    from ..analysis.reference import TubeRenderer, load_segments, reference_camera, scene_from_store
    from ..io.imageio import image_format, read_metadata, write_image

    image_format(args.output)  # fail on a bad extension before any work
    like = read_metadata(args.like) if args.like else None
    settings: dict[str, Any] = {}
    if args.resolution is not None:
        settings["resolution"] = args.resolution
    if args.bounds:
        settings["bounds"] = [list(args.bounds[:3]), list(args.bounds[3:])]
    job = job_from(args, settings, ignore=REFERENCE_IGNORES)
    scene = job.scene
    if like and not (args.preset or args.light or args.job or args.color) and like.get("store"):
        scene = scene_from_store(like["store"]) or scene  # the AVR image's own materials and lights
        if scene.colours:
            # and its colouring: the segments take the store's palettes (docs/colour.md)
            job = replace(job, scene=scene)
    t0 = time.perf_counter()
    segments = load_segments(job.input_specs(), args.skip_invalid)
    read_ms = (time.perf_counter() - t0) * 1e3
    recorded = dict(like["camera"]) if like and "camera" in like else None
    camera = reference_camera(segments, recorded, resolution=job.grid.resolution, bounds=job.grid.bounds,
                              **camera_options(args))
    if args.background is not None:
        bg: Sequence[float] = args.background
    elif like and "background" in like.get("settings", {}):
        bg = like["settings"]["background"]
    else:
        bg = (0.0, 0.0, 0.0, 1.0)
    renderer = TubeRenderer(runtime_from(args), args.supersample, args.max_entries)
    result = renderer.render(segments, scene, camera, bg)
    result.timings["read_ms"] = read_ms
    result.inputs = [str(Path(i.path).resolve()) for i in job.inputs]
    write_image(args.output, result.image, result.metadata())
    if args.timings:
        print(json.dumps({k: round(v, 3) for k, v in result.timings.items()}))
    return 0


# ------------------------------------------------------------------------------------
# compare


def rgb(text: str) -> tuple[float, float, float]:
    """``R,G,B`` (or one grey value) -> three floats; argparse's type error otherwise."""
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected R,G,B, got {text!r}") from None
    if len(v) == 1:
        v = v * 3
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected R,G,B, got {text!r}")
    return v  # type: ignore[return-value]


def configure_compare(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl compare A B``."""
    p.add_argument("a", help="first image (.png or .exr), usually the reference")
    p.add_argument("b", help="second image, same size, usually the AVR render")
    p.add_argument("--background", type=rgb, default=None,
                   help="opaque linear R,G,B both images are composited over (default: from the metadata, else black)")
    p.add_argument("--footprint", type=float, default=None, metavar="PX",
                   help="blur sigma in pixels (default: the projected voxel edge from the AVR image's metadata)")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxel edge in world units, when the metadata's store is not at hand")
    p.add_argument("--no-blur", action="store_true", help="full-resolution metrics only")
    p.add_argument("--diff", metavar="PNG", help="write the signed luminance difference B - A as a PNG")
    add_json(p)


def compare_command(args: argparse.Namespace) -> int:
    """``avrcl compare``: print the metrics (a table, or JSON with ``--json``)."""
    from ..analysis.compare import compare_files, require_analysis

    require_analysis("compare", ("skimage", "matplotlib") if args.diff else ("skimage",))
    c = compare_files(args.a, args.b, background=args.background, footprint_px=args.footprint,
                      voxel_size=args.voxel_size, blur_images=not args.no_blur, diff_path=args.diff)
    if args.json:
        print(json.dumps(c.to_dict(), indent=2))
        return 0
    print(f"{args.a} vs {args.b}: {c.width}x{c.height} px, linear RGB over background {c.background}, "
          f"clipped to [0, 1]")
    rows = [("full resolution", c.full)]
    if c.blurred is not None:
        rows.append((f"blurred, sigma {c.sigma_px:.2f} px", c.blurred))
    for label, m in rows:
        print(f"  {label:<28} RMSE {m.rmse:.5f}  PSNR {m.psnr:6.2f} dB  SSIM {m.ssim:.4f}")
    if c.blurred is None and not args.no_blur:
        print("  (no voxel footprint in the metadata: give --footprint PX for the blurred metrics)")
    if args.diff:
        print(f"  difference image: {args.diff}")
    return 0


# ------------------------------------------------------------------------------------
# tradeoff


def configure_tradeoff(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl tradeoff INPUT -o DIR``."""
    from ..analysis.fronts import ERROR_COLUMNS

    p.add_argument("input", help="segment file (.npy), e.g. from avrcl generate spirals")
    p.add_argument("-o", "--output", required=True, help="output folder (tables, plot, images, cached references)")
    p.add_argument("--scene", dest="preset", default=None, help="scene preset for materials (e.g. spirals)")
    p.add_argument("--cases", default="headlight,world", help="light cases: headlight, world (comma-separated)")
    p.add_argument("--grid", default="default",
                   help="'default', 'tiny', 'none', or a JSON file with a list of settings "
                        "({name, knob, sh, grid, scene, render})")
    p.add_argument("--size", default="512x512", help="image size WxH")
    p.add_argument("--supersample", type=int, default=10, help="reference supersampling per axis (paper: 10)")
    p.add_argument("--error", choices=ERROR_COLUMNS, default="rmse_blur",
                   help="error of the fronts (default: RMSE after the default grid's voxel-footprint blur)")
    p.add_argument("--slack", type=float, default=0.05,
                   help="recommended: within this share of the best error and of the best full-resolution RMSE")
    p.add_argument("--resolution", type=int, default=None, help="base voxel resolution (default: the job default)")
    p.add_argument("--radius", type=float, default=None, help="line radius for formats without one (tck, trk)")
    p.add_argument("--workers", type=int, default=None, help="preprocess worker processes")
    p.add_argument("--keep-stores", action="store_true", help="keep every store under OUTPUT/work")
    p.add_argument("--figure4", nargs="*", metavar="INPUT", default=None,
                   help="also replicate the paper's Figure 4 on INPUT and these inputs (e.g. 1M spirals): AVR "
                        "against 10x10 and converged (32x32) references; '--grid none' skips the grid")
    add_json(p, "print the result as JSON")


def tradeoff_command(args: argparse.Namespace) -> int:
    """``avrcl tradeoff``: run the study, print where the outputs went and the recommendation."""
    from ..analysis.compare import require_analysis
    from ..analysis.figure4 import figure4
    from ..analysis.tradeoff_grid import CASES, Setting, check_input, default_grid, tiny_grid
    from ..analysis.tradeoff_result import json_default
    from ..analysis.tradeoff_run import run_study
    from ..core.errors import SceneError
    from ..core.progress import say

    require_analysis("tradeoff")
    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise SceneError(f"--size must be WxH, got {args.size!r}") from None
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in names if c not in CASES]
    if unknown or not names:
        raise SceneError(f"--cases: unknown {unknown}; known: {sorted(CASES)}")
    if args.grid == "none":
        grid = []
    elif args.grid == "default":
        grid = default_grid()
    elif args.grid == "tiny":
        grid = tiny_grid()
    else:
        try:
            grid = [Setting.from_dict(d) for d in json.loads(Path(args.grid).read_text())]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SceneError(f"--grid {args.grid}: {exc}") from exc
    base: dict[str, Any] = {}
    if args.resolution:
        base["grid"] = {"resolution": args.resolution}
    if args.radius is not None:
        base["input"] = {"radius": args.radius}
    check_input(args.input, args.preset, base)
    fig4 = None
    if args.figure4 is not None:
        fig4 = figure4([args.input, *args.figure4], Path(args.output) / "figure4", preset=args.preset, width=w,
                       height=h, supersample=args.supersample, base=base or None, workers=args.workers,
                       device=device_from(args), progress=say)
    if not grid:
        if fig4 is not None:
            print(json.dumps(fig4, indent=1, default=json_default) if args.json else f"figure 4: {fig4['plot']}")
        return 0
    result = run_study(args.input, args.output, preset=args.preset, cases=[CASES[c] for c in names], grid=grid,
                       width=w, height=h, supersample=args.supersample, base=base or None, workers=args.workers,
                       device=device_from(args), error=args.error, slack=args.slack,
                       keep_stores=args.keep_stores, progress=say)
    if args.json:
        print(json.dumps(result.to_dict(), indent=1, default=json_default))
    else:
        for k, v in result.outputs.items():
            print(f"{k}: {v}")
        print(f"recommended: {result.recommended}  ({result.seconds:.0f} s)")
    return 0


COMMANDS = (
    Command("reference", "render segments as supersampled opaque tubes: the ground truth", configure_reference,
            reference_command, device=True),
    Command("compare", "error metrics between two images (RMSE, PSNR, SSIM, blurred to the voxel size)",
            configure_compare, compare_command),
    Command("tradeoff", "run the pipeline over a grid of settings against the reference", configure_tradeoff,
            tradeoff_command, device=True),
)
