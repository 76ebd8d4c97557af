"""The ``avrcl`` command line: thin wrappers over the pipeline stages.

Each sub-command imports its stage lazily so that ``avrcl --version`` starts fast and
needs no OpenCL runtime.
"""

from __future__ import annotations

import argparse
import json
import logging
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
    from .ocl import list_devices, select_device
    from .ocl.device import NO_PLATFORM_FIX

    found = list_devices()
    if not found:
        print(NO_PLATFORM_FIX, file=sys.stderr)
        return 3
    try:
        chosen, _ = select_device(args.device)
    except OpenCLUnavailable as exc:
        print(exc, file=sys.stderr)
        return 3
    rows = [dict(info.as_dict(), selected=(info == chosen)) for info, _ in found]
    build_report = None
    if args.compile:
        build_report = _compile_report(args.device)
    if args.json:
        print(json.dumps({"devices": rows, "build": build_report}, indent=2))
        return 0
    for r in rows:
        mark = "*" if r["selected"] else " "
        print(f"{mark} [{r['platform_index']}:{r['device_index']}] {r['platform']} | {r['platform_version']}")
        print(f"      device: {r['name']} ({r['type']}, {r['version']})")
        print(f"      fp64: {'yes' if r['fp64'] else 'no'}  compute units: {r['compute_units']}  "
              f"max work-group size: {r['max_work_group_size']}  "
              f"global memory: {r['global_mem_bytes'] / 2**30:.1f} GiB")
    print("(* = selected; choose with --device PLATFORM[:DEVICE] or AVRCL_DEVICE)")
    if build_report:
        for b in build_report:
            print(f"build {b['kernel']}: {b['seconds']:.3f} s, {b['how']}")
    return 0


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avrcl",
        description="Anisotropic Volume Rendering of dense thin line data, on OpenCL.",
    )
    parser.add_argument("--version", action="version", version=f"avrcl {__version__}")
    parser.add_argument("--device", default=None,
                        help="OpenCL device, PLATFORM[:DEVICE] substrings or indices (default: "
                             "$AVRCL_DEVICE, else the newest PoCL CPU device)")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_, configure, handler in _COMMANDS:
        p = sub.add_parser(name, help=help_, description=help_)
        configure(p)
        p.set_defaults(handler=handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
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
        return int(args.handler(args) or 0)
    except AvrclError as exc:
        print(f"avrcl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        logging.getLogger(__name__).info("%s took %.2f s", args.command, time.perf_counter() - t0)
