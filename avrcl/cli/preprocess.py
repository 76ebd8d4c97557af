"""Commands from line files to a store: ``devices``, ``info``, ``generate``, ``preprocess``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from ..core.errors import SceneError
from . import Command
from .flags import add_job, add_json, device_from, job_from, runtime_from

# ------------------------------------------------------------------------------------
# devices


def configure_devices(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl devices``."""
    add_json(p)
    p.add_argument("--compile", action="store_true",
                   help="also build a test kernel on the selected device and report time and cache use")


def devices_command(args: argparse.Namespace) -> int:
    """``avrcl devices``: the platforms and devices, the selected one marked; 3 when none."""
    from ..core.errors import OpenCLUnavailable
    from ..ocl import can_build, list_devices, select_device
    from ..ocl.device import NO_PLATFORM_FIX

    found = list_devices()
    if not found:
        print(NO_PLATFORM_FIX, file=sys.stderr)
        return 3
    verdicts = [can_build(info, d) for info, d in found]
    try:
        chosen, _ = select_device(device_from(args))
    except OpenCLUnavailable as exc:
        chosen, failure = None, exc  # the list still shows why each device was refused
    rows = [dict(info.as_dict(), selected=(info == chosen), can_build=v.ok, build_problem=v.cause or None)
            for (info, _), v in zip(found, verdicts, strict=True)]
    if chosen is None:
        if args.json:
            print(json.dumps({"devices": rows, "build": None, "error": str(failure)}, indent=2))
        else:
            _print_devices(rows)
        print(f"avrcl devices: error: {failure}", file=sys.stderr)
        return 3
    build_report = None
    if args.compile:
        build_report = _compile_report(args)
    if args.json:
        print(json.dumps({"devices": rows, "build": build_report}, indent=2))
        return 0
    _print_devices(rows)
    if build_report:
        for b in build_report:
            print(f"build {b['kernel']}: {b['seconds']:.3f} s, {b['how']}")
    return 0


def _print_devices(rows: list[dict]) -> None:
    for r in rows:
        mark = "*" if r["selected"] else " "
        print(f"{mark} [{r['platform_index']}:{r['device_index']}] {r['platform']} | {r['platform_version']}")
        print(f"      device: {r['name']} ({r['type']}, {r['version']})")
        print(f"      fp64: {'yes' if r['fp64'] else 'no'}  compute units: {r['compute_units']}  "
              f"max work-group size: {r['max_work_group_size']}  "
              f"global memory: {r['global_mem_bytes'] / 2**30:.1f} GiB")
        print(f"      builds kernels: {'yes' if r['can_build'] else 'no (' + str(r['build_problem']) + ')'}")
    print("(* = selected; choose with --device PLATFORM[:DEVICE] or AVRCL_DEVICE)")


def _compile_report(args: argparse.Namespace) -> list[dict[str, object]]:
    from ..ocl import build_kernels

    rt = runtime_from(args)
    out = []
    for fp64 in (False, True):
        if fp64 and not rt.info.fp64:
            continue
        b = build_kernels(rt, ("axpy.cl",), fp64=fp64)
        out.append({"kernel": f"axpy.cl fp64={int(fp64)}", "seconds": b.info.seconds,
                    "cache_hit": b.info.cache_hit, "how": b.info.how})
    return out


# ------------------------------------------------------------------------------------
# info


def configure_info(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl info``."""
    p.add_argument("store", help="coefficient store directory (the one holding manifest.json)")
    add_json(p)
    p.add_argument(
        "--verify",
        action="store_true",
        help="also check every block file's sha256; exit status 1 if any is missing or corrupt",
    )


def info_command(args: argparse.Namespace) -> int:
    """``avrcl info``: print the store's summary; 1 if ``--verify`` found bad blocks."""
    from ..store.info import format_summary, info_summary

    s = info_summary(args.store, verify=bool(getattr(args, "verify", False)))
    print(json.dumps(s, indent=2) if args.json else format_summary(s))
    chk = s.get("check")
    return 1 if chk and (chk["missing"] or chk["corrupt"]) else 0


# ------------------------------------------------------------------------------------
# generate


def configure_generate(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl generate``."""
    p.add_argument("scene", help="built-in scene: spirals, dark-current or streamlines")
    p.add_argument("-n", "--segments", type=int, default=100_000, help="number of segments")
    p.add_argument("--seed", type=int, default=1, help="random seed (output is deterministic)")
    p.add_argument("-o", "--output", required=True, help="output .npy segment file")
    p.add_argument("--scalars", action="store_true",
                   help="also write the scene's scalar field per segment (speed, or energy for dark-current), "
                        "for --color scalar:FIELD (docs/colour.md)")


def generate_command(args: argparse.Namespace) -> int:
    """``avrcl generate``: write a demo scene's segments."""
    from ..io.generate import generate

    t0 = time.perf_counter()
    path = generate(args.scene, args.segments, args.seed, args.output, scalars=args.scalars)
    print(f"wrote {args.segments} segments of {args.scene!r} to {path} in {time.perf_counter() - t0:.1f} s")
    return 0


# ------------------------------------------------------------------------------------
# preprocess


def configure_preprocess(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl preprocess``: the job group, then the settings by their flat names."""
    add_job(p)
    p.add_argument("-o", "--output", help="output store folder (STORE.avr)")
    p.add_argument("--resolution", type=int, help="voxels along the longest axis (default 256)")
    p.add_argument("--block-size", type=int, help="voxels per block edge (default 32)")
    p.add_argument("--bounds", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="grid bounds (default: from the data)")
    p.add_argument("--order", type=int, help="highest SH order")
    p.add_argument("--subdivisions", type=int, help="octahedron subdivisions (8*4^k view samples)")
    p.add_argument("--tolerance", type=float, help="share of energy truncation may discard")
    p.add_argument("--max-coeffs", type=int, help="cap on coefficients per voxel and channel")
    p.add_argument("--fit", choices=["project", "lstsq"])
    p.add_argument("--method", choices=["auto", "sampled", "funk-hecke"])
    p.add_argument("--precision", choices=["float32", "float16"], help="stored value type")
    p.add_argument("--kernel-dtype", choices=["float32", "float64"])
    p.add_argument("--memory-cap", help="partitioner memory cap, e.g. 1GiB")
    p.add_argument("--max-open-files", type=int)
    p.add_argument("--workers", type=int, help="worker processes (default 2)")
    tune = p.add_argument_group("settings from a target PSNR (docs/accuracy.md, section 6)")
    tune.add_argument("--target-psnr", type=float, metavar="DB",
                      help="choose --resolution, --order and --tolerance (those not given) by a pilot so that "
                           "avrcl render's default view has this full-resolution PSNR against avrcl reference")
    tune.add_argument("--target-size", default="512x512", metavar="WxH",
                      help="the image size the target is for (avrcl render --size; default 512x512)")
    tune.add_argument("--pilot-tiles", type=int, default=16, help="image tiles the pilot draws (default 16)")
    tune.add_argument("--pilot-seed", type=int, default=0, help="seed of the pilot's draw (default 0)")
    tune.add_argument("--pilot-seconds", type=float, default=600.0,
                      help="the pilot's time budget: no candidate starts after it (default 600)")
    tune.add_argument("--psnr-margin", type=float, default=None, metavar="DB",
                      help="least margin over the target a prediction needs (default 0.3; twice the "
                           "prediction's standard error when larger)")
    add_json(p, "print the job report as JSON")
    p.add_argument("--force", action="store_true",
                   help="replace an existing store made with other settings or inputs (an avrcl store only)")
    p.add_argument("--keep-parts", action="store_true",
                   help="keep the partition folder (STORE.avr.parts) after success")
    p.epilog = ("The partition folder: the inputs are first split into one file of segments per block in "
                "a working folder beside the output, STORE.avr.parts (the job file's workdir), about as large "
                "as the inputs. It is removed once the store is complete, unless --keep-parts; after a "
                "failure it stays, so that a rerun resumes without reading the inputs again. An existing "
                "store made with the same settings and inputs is resumed (or left as it is when complete); "
                "one made otherwise is refused, naming the differences, unless --force.")


#: The flags of ``avrcl preprocess`` that are job settings under their flat names
#: (:data:`avrcl.jobs.jobfile.SETTINGS`), beyond the job group's.
SETTING_FLAGS = ("resolution", "block_size", "order", "subdivisions", "tolerance", "max_coeffs", "fit",
                 "method", "memory_cap", "max_open_files", "workers", "precision", "kernel_dtype", "target_psnr")


def job_from_args(args: argparse.Namespace) -> Any:
    """The JobSpec of ``avrcl preprocess``'s job file and flags (flags win)."""
    settings: dict[str, Any] = {k: getattr(args, k) for k in SETTING_FLAGS if getattr(args, k) is not None}
    if args.output:
        settings["output"] = args.output
    if args.bounds:
        settings["bounds"] = [args.bounds[:3], args.bounds[3:]]
    return job_from(args, settings)


def preprocess_command(args: argparse.Namespace) -> int:
    """``avrcl preprocess``: run the job, print its report."""
    from ..core.progress import ProgressPrinter

    if args.target_psnr is None and (args.workers is None or args.workers > 1):
        # A pool is likely (the default is two workers): its forkserver's imports then run
        # beside this process's own, not during the partition. A job file asking for one
        # worker leaves it unused (its imports cost the other core a few tenths of a second).
        from ..jobs.executors import start_forkserver

        start_forkserver()
    job = job_from_args(args)
    from ..jobs.pipeline import run_job

    choice = None
    if job.target_psnr is not None:
        choice = tuned_choice(args, job)
        job = apply_choice_of(job, choice)
    elif any(getattr(args, k) is not None for k in PILOT_ONLY):
        raise SceneError("--psnr-margin is for --target-psnr (give one, or drop it)")
    with ProgressPrinter(job.name) as progress:
        report = run_job(job, progress=progress, device=device_from(args), force=args.force,
                         keep_parts=args.keep_parts)
    summary = {
        "store": job.output,
        "blocks": report.blocks,
        "segments": report.segments,
        "seconds_partition": round(report.seconds_partition, 3),
        "seconds_voxelize": round(report.seconds_voxelize, 3),
        "segments_per_second": round(report.segments_per_second, 1),
        "partition": report.partition_report,
    }
    if choice is not None:
        summary["target"] = choice.to_dict()
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"preprocessed {report.segments} segments into {report.blocks} blocks of {job.output} in "
              f"{report.seconds_partition + report.seconds_voxelize:.1f} s "
              f"(partition {report.seconds_partition:.1f} s, voxelize {report.seconds_voxelize:.1f} s, "
              f"{report.segments_per_second:,.0f} segments/s)")
        skipped = report.partition_report.get("skipped") or {}
        if skipped:
            print(f"skipped invalid segments: {skipped}")
    return 0


#: Pilot flags that mean nothing without ``--target-psnr`` (the others have defaults).
PILOT_ONLY = ("psnr_margin",)


def tuned_choice(args: argparse.Namespace, job: Any) -> Any:
    """Run the pilot for ``job.target_psnr`` and print its table; the choice."""
    from ..analysis.autotune import MIN_MARGIN_DB, TUNED, TargetUnreachable, choose_settings, fixed_settings
    from ..core.progress import say

    try:
        w, h = (int(x) for x in str(args.target_size).lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
    except ValueError:
        raise SceneError(f"--target-size must be WxH, each at least 16 pixels, got {args.target_size!r}") from None
    if args.pilot_tiles < 1:
        raise SceneError(f"--pilot-tiles must be at least 1, got {args.pilot_tiles}")
    margin = MIN_MARGIN_DB if args.psnr_margin is None else args.psnr_margin
    if not margin >= 0:
        raise SceneError(f"--psnr-margin must be >= 0 dB, got {args.psnr_margin}")
    say(f"{job.name}: pilot for a target PSNR of {job.target_psnr:g} dB at {w}x{h}")
    try:
        choice = choose_settings(job, job.target_psnr, fixed=fixed_settings({k: getattr(args, k, None) for k in TUNED}, args.job), size=(w, h),
                                 tiles=args.pilot_tiles, seed=args.pilot_seed, max_seconds=args.pilot_seconds,
                                 min_margin=margin, device=device_from(args), say=say)
    except TargetUnreachable as exc:
        print(exc.choice.table(), file=sys.stderr)
        raise
    print(choice.table(), file=sys.stderr if args.json else sys.stdout)
    return choice


def apply_choice_of(job: Any, choice: Any) -> Any:
    """``job`` with the chosen candidate's settings."""
    from ..analysis.autotune import apply_choice

    return apply_choice(job, choice.chosen)


COMMANDS = (
    Command("devices", "list OpenCL platforms and devices", configure_devices, devices_command, device=True),
    Command("info", "summarise a coefficient store: grid, types, blocks, voxels, coefficients, bytes",
            configure_info, info_command),
    Command("generate", "write a built-in demo scene as a native .npy segment file", configure_generate,
            generate_command),
    Command("preprocess", "partition line files and voxelize them into a coefficient store", configure_preprocess,
            preprocess_command, device=True),
)
