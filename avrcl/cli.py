"""The ``avrcl`` command line: thin wrappers over the pipeline stages.

Each sub-command imports its stage lazily so that ``avrcl --version`` starts fast and
needs no OpenCL runtime.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence

from . import __version__

Handler = Callable[[argparse.Namespace], int]
_COMMANDS: list[tuple[str, str, Callable[[argparse.ArgumentParser], None], Handler]] = []


def command(name: str, help: str):  # noqa: A002 - argparse's own word
    """Register a sub-command: decorate ``handler`` and pass its argument builder."""

    def wrap(configure: Callable[[argparse.ArgumentParser], None]):
        def register(handler: Handler) -> Handler:
            _COMMANDS.append((name, help, configure, handler))
            return handler

        return register

    return wrap


def _devices_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--compile", action="store_true",
                   help="also build a test kernel on the selected device and report time and cache use")


@command("devices", "list OpenCL platforms and devices")(_devices_args)
def _devices(args: argparse.Namespace) -> int:
    from .errors import OpenCLUnavailable
    from .ocl import can_build, list_devices, select_device
    from .ocl.device import NO_PLATFORM_FIX

    found = list_devices()
    if not found:
        print(NO_PLATFORM_FIX, file=sys.stderr)
        return 3
    verdicts = [can_build(info, d) for info, d in found]
    try:
        chosen, _ = select_device(args.device)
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
        build_report = _compile_report(args.device)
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


def _compile_report(spec: str | None) -> list[dict[str, object]]:
    from .ocl import build_kernels, get_runtime

    rt = get_runtime(spec)
    out = []
    for fp64 in (False, True):
        if fp64 and not rt.info.fp64:
            continue
        b = build_kernels(rt, ("axpy.cl",), fp64=fp64)
        out.append({"kernel": f"axpy.cl fp64={int(fp64)}", "seconds": b.info.seconds,
                    "cache_hit": b.info.cache_hit, "how": b.info.how})
    return out


from .info import configure_info  # noqa: E402 - cheap: argparse and json only


@command("info", "summarise a coefficient store: grid, types, blocks, voxels, coefficients, bytes")(configure_info)
def _info(args: argparse.Namespace) -> int:
    from .info import info_command

    return info_command(args)


DEVICE_HELP = ("OpenCL device, PLATFORM[:DEVICE] substrings or indices (default: $AVRCL_DEVICE, else the "
               "newest PoCL CPU device)")

#: Sub-commands that run OpenCL: they take ``--device`` after their name too, and say
#: when a first run compiles kernels.
DEVICE_COMMANDS = frozenset({"devices", "preprocess", "render", "reference", "tradeoff"})
#: Those taking ``--device`` after their name: the above and ``serve`` (its workers'
#: device; a server prints no compile notices).
DEVICE_FLAG_COMMANDS = DEVICE_COMMANDS | {"serve"}

#: Exit status after stdout's reader went away (``avrcl info | head``): 128 + SIGPIPE,
#: what the shell reports for a tool the signal ended.
EXIT_BROKEN_PIPE = 141


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avrcl",
        description="Anisotropic Volume Rendering of dense thin line data, on OpenCL.",
    )
    parser.add_argument("--version", action="version", version=f"avrcl {__version__}")
    parser.add_argument("--device", default=None, help=DEVICE_HELP)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_, configure, handler in _COMMANDS:
        p = sub.add_parser(name, help=help_, description=help_)
        configure(p)
        if name in DEVICE_FLAG_COMMANDS:
            # SUPPRESS: when not given here, the global option's value (before the
            # sub-command) stands.
            p.add_argument("--device", default=argparse.SUPPRESS, help=DEVICE_HELP)
        p.set_defaults(handler=handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The ``avrcl`` console script: the exit status (argparse's ``--help``, ``--version``
    and usage errors raise SystemExit, as ever)."""
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()  # here, so that a closed pipe is caught below, not at exit
    except BrokenPipeError:
        # The reader of stdout is gone (`| head`): nothing more to say to it. Python's
        # recipe (docs: signal, "Note on SIGPIPE"): point stdout at devnull, so that
        # the flush at exit does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


def _main(argv: Sequence[str] | None) -> int:
    from .errors import AvrclError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    t0 = time.perf_counter()
    try:
        with _build_notice(args.command):
            return int(args.handler(args) or 0)
    except AvrclError as exc:
        print(f"avrcl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"avrcl {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        logging.getLogger(__name__).info("%s took %.2f s", args.command, time.perf_counter() - t0)


def _build_notice(command: str):
    """Say when a device command compiles kernels (:data:`avrcl.progress.NOTICE`)."""
    from contextlib import nullcontext

    if command not in DEVICE_COMMANDS:
        return nullcontext()
    from .progress import NOTICE

    return NOTICE.listening()


# ------------------------------------------------------------------------------------
# generate, preprocess


def _generate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="built-in scene: spirals, dark-current or streamlines")
    p.add_argument("-n", "--segments", type=int, default=100_000, help="number of segments")
    p.add_argument("--seed", type=int, default=1, help="random seed (output is deterministic)")
    p.add_argument("-o", "--output", required=True, help="output .npy segment file")


@command("generate", "write a built-in demo scene as a native .npy segment file")(_generate_args)
def _generate(args: argparse.Namespace) -> int:
    from .generate import generate

    t0 = time.perf_counter()
    path = generate(args.scene, args.segments, args.seed, args.output)
    print(f"wrote {args.segments} segments of {args.scene!r} to {path} in {time.perf_counter() - t0:.1f} s")
    return 0


def _preprocess_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="*", help="line files (.npy, .npz polylines, .tck, .trk, .vtp/.vtk); "
                                             "one line type each, or TYPE=PATH")
    p.add_argument("--job", help="TOML job file; flags override its values")
    p.add_argument("-o", "--output", help="output store folder (STORE.avr)")
    p.add_argument("--scene", dest="preset", help="scene preset for materials and lights "
                                                  "(spirals, dark-current, streamlines)")
    p.add_argument("--resolution", type=int, help="voxels along the longest axis (default 256)")
    p.add_argument("--block-size", type=int, help="voxels per block edge (default 32)")
    p.add_argument("--bounds", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="grid bounds (default: from the data)")
    p.add_argument("--light", action="append", help="headlight | sun:X,Y,Z[:R,G,B] | eye:X,Y,Z[:R,G,B] | "
                                                    "ambient:R,G,B (repeat for several)")
    p.add_argument("--order", type=int, help="highest SH order")
    p.add_argument("--subdivisions", type=int, help="octahedron subdivisions (8*4^k view samples)")
    p.add_argument("--tolerance", type=float, help="share of energy truncation may discard")
    p.add_argument("--max-coeffs", type=int, help="cap on coefficients per voxel and channel")
    p.add_argument("--fit", choices=["project", "lstsq"])
    p.add_argument("--method", choices=["auto", "sampled", "funk-hecke"])
    p.add_argument("--precision", choices=["float32", "float16"], help="stored value type")
    p.add_argument("--kernel-dtype", choices=["float32", "float64"])
    p.add_argument("--radius", type=float, help="line radius for formats without one (tck, trk)")
    p.add_argument("--memory-cap", help="partitioner memory cap, e.g. 1GiB")
    p.add_argument("--max-open-files", type=int)
    p.add_argument("--workers", type=int, help="worker processes (default 2)")
    p.add_argument("--skip-invalid", action="store_true", help="skip and count bad segments instead of failing")
    p.add_argument("--json", action="store_true", help="print the job report as JSON")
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


def job_from_args(args: argparse.Namespace):
    """A JobSpec from a job file and/or flags (flags win): :func:`avrcl.jobfile.job_from_settings`,
    the mapping :func:`avrcl.preprocess` uses too."""
    from .jobfile import job_from_settings, light_table

    inputs = None
    if args.inputs:
        inputs = []
        for text in args.inputs:
            name, eq, path = text.partition("=")
            item: dict = {"path": path} if eq else {"path": text}
            if eq:
                item["type"] = name
            if args.radius:
                item["radius"] = args.radius
            inputs.append(item)
    settings: dict = {}
    if args.output:
        settings["output"] = args.output
    for flag in ("resolution", "block_size", "order", "subdivisions", "tolerance", "max_coeffs", "fit", "method",
                 "memory_cap", "max_open_files", "workers"):
        if getattr(args, flag) is not None:
            settings[flag] = getattr(args, flag)
    if args.bounds:
        settings["bounds"] = [args.bounds[:3], args.bounds[3:]]
    if args.preset:
        settings["preset"] = args.preset
    if args.light:
        settings["lights"] = [light_table(t) for t in args.light]
    for flag in ("precision", "kernel_dtype"):
        if getattr(args, flag):
            settings[flag] = getattr(args, flag)
    if args.skip_invalid:
        settings["skip_invalid"] = True
    return job_from_settings(inputs, settings, job_file=args.job)


from .progress import ProgressPrinter  # noqa: E402 - re-exported; cheap (no tqdm until a bar is drawn)


@command("preprocess", "partition line files and voxelize them into a coefficient store")(_preprocess_args)
def _preprocess(args: argparse.Namespace) -> int:
    from .pipeline import run_job

    job = job_from_args(args)
    with ProgressPrinter(job.name) as progress:
        report = run_job(job, progress=progress, device=args.device, force=args.force,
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


def _render_args(p: argparse.ArgumentParser) -> None:
    from .render import configure_render

    configure_render(p)


@command("render", "render a preview image (PNG or OpenEXR) from a coefficient store")(_render_args)
def _render(args: argparse.Namespace) -> int:
    from .render import render_command

    return render_command(args)


def _lazy(module: str, name: str) -> tuple[Callable[[argparse.ArgumentParser], None], Handler]:
    """configure/handler pair of a stage module, imported only when used."""
    import importlib

    def configure(p: argparse.ArgumentParser) -> None:
        getattr(importlib.import_module(module), f"configure_{name}")(p)

    def handler(args: argparse.Namespace) -> int:
        return int(getattr(importlib.import_module(module), f"{name}_command")(args) or 0)

    return configure, handler


for _name, _module, _help in (
    ("serve", "avrcl.service.cli", "run the preprocessing service: REST API, job queue and scheduler"),
    ("submit", "avrcl.service.cli", "submit a job file to the service"),
    ("status", "avrcl.service.cli", "show a job's (or every job's) state and progress"),
    ("cancel", "avrcl.service.cli", "cancel a queued or running job"),
    ("jobs", "avrcl.service.cli", "list the service's jobs"),
):
    _configure, _handler = _lazy(_module, _name)
    command(_name, _help)(_configure)(_handler)

for _name, _module, _help in (
    ("reference", "avrcl.reference", "render segments as supersampled opaque tubes: the ground truth"),
    ("compare", "avrcl.compare", "error metrics between two images (RMSE, PSNR, SSIM, blurred to the voxel size)"),
    ("tradeoff", "avrcl.tradeoff", "run the pipeline over a grid of settings against the reference"),
):
    _configure, _handler = _lazy(_module, _name)
    command(_name, _help)(_configure)(_handler)
