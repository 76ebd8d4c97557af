"""The command from a store to NIfTI or VTK image files: ``export``."""

from __future__ import annotations

import argparse
import json

from . import Command
from .flags import add_json, numbers


def parse_what(text: str) -> tuple[str, ...]:
    """``density,opacity,color,sh`` (any of them; ``all``) -> the quantities."""
    from ..export import QUANTITIES

    items = tuple(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    if items == ("all",):
        return QUANTITIES
    bad = [x for x in items if x not in QUANTITIES]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"--what: unknown {bad or text!r}; choose from {','.join(QUANTITIES)} or all")
    return items


def configure_export(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl export STORE -o OUT.nii.gz|OUT.vti``."""
    p.add_argument("store", help="coefficient store directory (STORE.avr)")
    p.add_argument("-o", "--output", required=True,
                   help="OUT.nii.gz / OUT.nii (NIfTI, one file per quantity: OUT_density.nii.gz, ... when "
                        "several) or OUT.vti (VTK image data, every quantity a cell array)")
    p.add_argument("--what", type=parse_what, default=None, metavar="density,opacity,color,sh",
                   help="quantities to export (default all)")
    p.add_argument("--view-dir", type=numbers((3,), "--view-dir"), metavar="X,Y,Z",
                   help="view vector V, from the data towards the eye (world), the same for every voxel, "
                        "as avrcl render's --view-dir (default 1,-1.4,0.9)")
    p.add_argument("--eye", type=numbers((3,), "--eye"), metavar="X,Y,Z",
                   help="eye position (world): V from each voxel towards it (a perspective camera's view)")
    p.add_argument("--sh", dest="sh_kind", choices=("area", "tod"), default="area",
                   help="sh: the area channel as stored (peaks across the lines), or tod: deconvolved to "
                        "the lines' orientation distribution (peaks along them, as tckmap -tod)")
    p.add_argument("--lmax", type=int, default=None, help="even SH order of sh (default the store's largest even)")
    p.add_argument("--level", type=int, default=None, help="store level (default 0, the finest)")
    p.add_argument("--roi", type=numbers((6,), "--roi"), metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="export only the voxels covering this world box")
    p.add_argument("--type", dest="types", action="append", default=None, metavar="NAME",
                   help="line type to include (repeatable; default all)")
    p.add_argument("--force", action="store_true",
                   help="replace existing outputs (only files that avrcl export wrote)")
    p.add_argument("--no-verify", action="store_true", help="skip the block files' sha256 check")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="export a store whose job has not finished (missing blocks are empty)")
    add_json(p, "print what was written as JSON")


def export_command(args: argparse.Namespace) -> int:
    """``avrcl export``: :func:`avrcl.export.export_store`; prints the files written."""
    import sys
    import time

    from ..export import QUANTITIES, export_store

    t0 = time.perf_counter()

    def progress(text: str) -> None:
        print(f"[export] {text} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)

    roi = None if args.roi is None else (args.roi[:3], args.roi[3:])
    volumes, paths = export_store(
        args.store, args.output, args.what or QUANTITIES, force=args.force, level=args.level,
        view_dir=args.view_dir, eye=args.eye, roi=roi, types=args.types, sh_kind=args.sh_kind, lmax=args.lmax,
        verify=not args.no_verify, allow_incomplete=args.allow_incomplete, progress=progress)
    if args.json:
        print(json.dumps({"files": [str(p) for p in paths], **volumes.info}, indent=1))
        return 0
    dims = "x".join(str(int(x)) for x in volumes.dims)
    print(f"exported {', '.join(volumes.arrays)} of level {volumes.level} ({dims} voxels of h={volumes.h:g}):")
    for p in paths:
        print(f"  {p}")
    sh = volumes.info.get("sh")
    if sh:
        print(f"  sh: {sh['kind']}, lmax {sh['lmax']}, MRtrix3 layout; dropped: odd orders "
              f"{100 * sh['odd_energy_dropped']:.2g}% of the energy, even orders above lmax "
              f"{100 * sh['even_energy_above_lmax_dropped']:.2g}%")
    return 0


COMMANDS = (
    Command("export", "export a store's density, opacity, colour and SH to NIfTI (MRtrix3, FSLeyes) or VTK "
                      "image data (ParaView)", configure_export, export_command),
)
