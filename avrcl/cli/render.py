"""The command from a store to an image: ``render``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from . import Command
from .flags import add_camera, add_timings, camera_options, device_from, numbers


def parse_style(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME:scale=2,tint=1:0.5:0,visible=0`` -> (name, TypeStyle kwargs)."""
    name, _, rest = text.partition(":")
    if not name:
        raise argparse.ArgumentTypeError(f"--type needs NAME[:key=value,...], got {text!r}")
    kw: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        if k == "scale":
            kw["scale"] = float(v)
        elif k == "tint":
            kw["tint"] = tuple(float(x) for x in v.split(":"))
        elif k == "visible":
            kw["visible"] = v.lower() not in ("0", "false", "no", "off")
        else:
            raise argparse.ArgumentTypeError(f"--type {name}: unknown key {k!r} (scale, tint, visible)")
    return name, kw


def parse_curve(text: str) -> tuple[tuple[float, float], ...]:
    """``IN:OUT,IN:OUT,...`` -> the opacity curve's nodes."""
    try:
        return tuple((float(a), float(b)) for a, b in (p.split(":") for p in text.split(",")))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--opacity-curve: expected IN:OUT,IN:OUT,..., got {text!r}") from None


def configure_render(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl render STORE -o OUT.png|OUT.exr``."""
    from ..render import OPACITY_PATHS

    p.add_argument("store", help="coefficient store directory (STORE.avr)")
    p.add_argument("-o", "--output", required=True, help="image file, .png (8-bit sRGB) or .exr (linear float)")
    p.add_argument("--like", metavar="IMAGE", help="start from the camera and settings recorded in IMAGE")
    add_camera(p, "region centre")
    p.add_argument("--background", type=numbers((3, 4), "--background"), help="r,g,b[,a] linear")
    p.add_argument("--evaluation", choices=("block", "voxel"), default=None,
                   help="SH basis once per block (paper, default) or per voxel (exact)")
    p.add_argument("--type", dest="styles", action="append", type=parse_style, default=None,
                   metavar="NAME:scale=S,tint=R:G:B,visible=0|1", help="style of one line type (repeatable)")
    p.add_argument("--opacity-scale", type=float, default=None, help="global scale of the optical depth")
    p.add_argument("--opacity-curve", type=parse_curve, default=None, metavar="IN:OUT,...",
                   help="piecewise-linear opacity curve nodes")
    p.add_argument("--step", type=float, default=None, help="sample spacing in voxel edges (default 0.5)")
    p.add_argument("--opacity-path", choices=sorted(OPACITY_PATHS), default=None,
                   help="path for which voxel opacity is defined: chord (2h/3, default) or edge (h)")
    p.add_argument("--roi", type=numbers((6,), "--roi"), metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="render only this world box")
    p.add_argument("--level", type=int, default=None, help="store level (default: finest that fits --max-voxels)")
    p.add_argument("--max-voxels", type=int, default=None, help="voxel budget for the automatic level choice")
    p.add_argument("--volume-dtype", choices=("float16", "float32"), default=None,
                   help="precision of the evaluated RGBA volume (default float16: half the memory traffic)")
    p.add_argument("--no-verify", action="store_true", help="skip the block files' sha256 check")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="render a store whose job has not finished (missing blocks are empty space)")
    add_timings(p)


def render_command(args: argparse.Namespace) -> int:
    """``avrcl render``: one image with metadata (:func:`avrcl.render.options.render_view`, as
    :func:`avrcl.render` from Python); ``--timings`` prints the stage times."""
    from ..render.options import STYLE_OPTIONS, render_view

    result = render_view(args.store, args.output, like=args.like, verify=not args.no_verify,
                         allow_incomplete=args.allow_incomplete, device=device_from(args),
                         **{k: getattr(args, k) for k in STYLE_OPTIONS}, **camera_options(args))
    if args.timings:
        print(json.dumps({k: round(v, 3) for k, v in result.timings.items()}))
    return 0


COMMANDS = (
    Command("render", "render a preview image (PNG or OpenEXR) from a coefficient store", configure_render,
            render_command, device=True),
)
