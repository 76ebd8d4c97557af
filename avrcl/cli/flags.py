"""The flag groups that several commands share, one function each to add them and one to
read them back: the device (:func:`add_device`, :func:`runtime_from`), the camera
(:func:`add_camera`, :func:`camera_options`), the job's inputs and scene
(:func:`add_job`, :func:`job_from`), and ``--json``, ``--timings``.

Every group works before or after the command's name: ``avrcl --size 64x64 render S -o
X`` is ``avrcl render S -o X --size 64x64``. ``--device`` is an option of the top parser
too (for every command, as ever); the camera and job options are added to it hidden
(:func:`add_top_groups`) under a prefixed name and moved onto the command's own by
:func:`merge_top_groups`, which refuses them before a command that does not take them.

Cheap to import: argparse only; what a flag's value becomes is built where it is used.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..jobs.jobfile import JobSpec
    from ..ocl import Runtime

DEVICE_HELP = ("OpenCL device, PLATFORM[:DEVICE] substrings or indices (default: $AVRCL_DEVICE, else the "
               "newest PoCL CPU device)")


#: The prefix of a group option's name on the top parser.
TOP = "top_"
#: Each group option on the top parser: its prefixed name -> (group, ``--flag``).
TOP_OPTIONS: dict[str, tuple[str, str]] = {}


def _adder(p: argparse.ArgumentParser, group: str, top: bool) -> Any:
    """``p.add_argument`` for a group's options: on a command's parser, as given (and the
    group recorded in the ``flag_groups`` default); on the top parser (``top``), options
    only, hidden, default None, their destination prefixed with :data:`TOP`."""
    if not top:
        p.set_defaults(flag_groups=(*(p.get_default("flag_groups") or ()), group))
        return p.add_argument

    def add(*names: str, **kw: Any) -> None:
        if not names[0].startswith("-"):
            return  # a positional comes after the command's name
        flag = next(n for n in names if n.startswith("--"))
        dest = TOP + (kw.get("dest") or flag[2:].replace("-", "_"))
        TOP_OPTIONS[dest] = (group, flag)
        kw.update(dest=dest, default=None, help=argparse.SUPPRESS)
        p.add_argument(*names, **kw)

    return add


# ------------------------------------------------------------------------------------
# values


def floats(text: str, n: Sequence[int], what: str) -> tuple[float, ...]:
    """Comma-separated numbers, as many as one of ``n``; argparse's type error otherwise."""
    try:
        vals = tuple(float(x) for x in text.replace(" ", "").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if len(vals) not in n:
        raise argparse.ArgumentTypeError(f"{what}: expected {' or '.join(map(str, n))} numbers, got {text!r}")
    return vals


def numbers(n: Sequence[int], what: str) -> Any:
    """The argparse ``type`` of :func:`floats`."""
    return lambda s: floats(s, n, what)


# ------------------------------------------------------------------------------------
# device


def add_device(p: argparse.ArgumentParser, *, top: bool = False) -> None:
    """``--device``, on the top parser (``top``: default None) and after a sub-command's
    name (default SUPPRESS: when not given there, the top parser's value stands), so that
    ``avrcl --device X render`` and ``avrcl render --device X`` mean the same."""
    p.add_argument("--device", default=None if top else argparse.SUPPRESS, help=DEVICE_HELP)


def device_from(args: argparse.Namespace) -> str | None:
    """The ``--device`` text of the command line (None: the default choice)."""
    return getattr(args, "device", None)


def runtime_from(args: argparse.Namespace) -> Runtime:
    """The OpenCL runtime that ``--device`` names: the device is resolved here, once."""
    from ..ocl import get_runtime

    return get_runtime(device_from(args))


# ------------------------------------------------------------------------------------
# camera


def add_camera(p: argparse.ArgumentParser, centre: str = "", *, top: bool = False) -> None:
    """The camera flags of ``avrcl render`` and ``avrcl reference``
    (:func:`avrcl.core.camera.camera_from_options`); ``centre``: what the default framing
    looks at, in words; ``top``: on the top parser (see :func:`_adder`)."""
    add = _adder(p, "camera", top)
    add("--size", default=None, help="image size WxH in pixels (default 512x512)")
    add("--projection", choices=("perspective", "orthographic"), default=None)
    add("--eye", type=numbers((3,), "--eye"), help="eye position x,y,z (world)")
    add("--target", type=numbers((3,), "--target"), help=f"look-at point (default: {centre})")
    add("--up", type=numbers((3,), "--up"), help="up vector (default 0,0,1)")
    add("--view-dir", type=numbers((3,), "--view-dir"),
        help=f"from the {centre} towards the eye, for the default framing")
    add("--fov", type=float, default=None, help="vertical field of view, degrees (perspective)")
    add("--ortho-height", type=float, default=None, help="world height of the image (orthographic)")


#: The keywords of :func:`avrcl.core.camera.camera_from_options` that :func:`add_camera` adds.
CAMERA_FLAGS = ("size", "projection", "eye", "target", "up", "view_dir", "fov", "ortho_height")


def camera_options(args: argparse.Namespace) -> dict[str, Any]:
    """The camera flags' values, as keywords of :func:`avrcl.core.camera.camera_from_options`."""
    return {k: getattr(args, k) for k in CAMERA_FLAGS}


# ------------------------------------------------------------------------------------
# job: inputs and scene


def add_job(p: argparse.ArgumentParser, *, top: bool = False) -> None:
    """The inputs and scene of a job, as a job file or flags (``avrcl preprocess``,
    ``avrcl reference``); :func:`job_from` reads them back. ``top``: on the top parser
    (see :func:`_adder`)."""
    add = _adder(p, "job", top)
    add("inputs", nargs="*", help="line files (.npy, .npz polylines, .tck, .trk, .vtp/.vtk); "
                                  "one line type each, or TYPE=PATH")
    add("--job", help="TOML job file; flags override its values")
    add("--scene", dest="preset", help="scene preset for materials and lights "
                                       "(spirals, dark-current, streamlines)")
    add("--light", action="append", help="headlight | sun:X,Y,Z[:R,G,B] | eye:X,Y,Z[:R,G,B] | "
                                         "ambient:R,G,B (repeat for several)")
    add("--radius", type=float, help="line radius for formats without one (tck, trk)")
    add("--color", "--colour", dest="color", metavar="HOW",
        help="colour lines by: material (default), dec (direction: |x| red, |y| green, |z| blue) or "
             "scalar:FIELD[:CMAP[:LO,HI]] (a field of the files through a matplotlib colour map; "
             "default viridis over the data's range); docs/colour.md")
    add("--skip-invalid", action="store_true", help="skip and count bad segments instead of failing")


def job_from(args: argparse.Namespace, settings: Mapping[str, Any], ignore: Sequence[str] = ()) -> JobSpec:
    """The JobSpec of :func:`add_job`'s flags and ``settings`` (flat names of
    :data:`avrcl.jobs.jobfile.SETTINGS`) over the ``--job`` file: :func:`avrcl.jobs.jobfile.load_job`.
    ``ignore``: job-file tables or settings the command does not use."""
    from ..jobs.jobfile import light_table, load_job

    inputs = None
    if args.inputs:
        inputs = []
        for text in args.inputs:
            name, eq, path = text.partition("=")
            item: dict[str, Any] = {"path": path, "type": name} if eq else {"path": text}
            if args.radius:
                item["radius"] = args.radius
            inputs.append(item)
    given = dict(settings)
    if args.preset:
        given["preset"] = args.preset
    if args.light:
        given["lights"] = [light_table(t) for t in args.light]
    if args.skip_invalid:
        given["skip_invalid"] = True
    if getattr(args, "color", None):
        given["color"] = args.color
    return load_job(args.job, inputs=inputs, settings=given, ignore=ignore)


# ------------------------------------------------------------------------------------
# before or after the command


#: The groups that may come before the command's name, by name.
TOP_GROUPS = {"camera": add_camera, "job": add_job}


def add_top_groups(p: argparse.ArgumentParser) -> None:
    """The camera and job options on the top parser, hidden (:func:`_adder`)."""
    for add in TOP_GROUPS.values():
        add(p, top=True)


def merge_top_groups(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Move the group options given before the command's name onto the command's own (the
    value after the name wins); a usage error (exit 2) for a command that does not take
    that group."""
    taken = getattr(args, "flag_groups", None) or ()
    for key in [k for k in vars(args) if k.startswith(TOP)]:
        value = getattr(args, key)
        delattr(args, key)
        if value is None:
            continue
        group, flag = TOP_OPTIONS[key]
        if args.command is None:
            continue  # no command: the help is printed
        if group not in taken:
            parser.error(f"{flag} before the command: avrcl {args.command} takes no {group} options")
        dest = key[len(TOP):]
        now = getattr(args, dest, None)
        if now is None or now is False:  # not given after the command's name
            setattr(args, dest, value)
    if hasattr(args, "flag_groups"):
        del args.flag_groups


# ------------------------------------------------------------------------------------
# output


def add_json(p: argparse.ArgumentParser, help: str | None = "machine-readable output") -> None:  # noqa: A002
    """``--json``: print the command's result as JSON instead of text."""
    p.add_argument("--json", action="store_true", help=help)


def add_timings(p: argparse.ArgumentParser) -> None:
    """``--timings``: print the stage times of a render."""
    p.add_argument("--timings", action="store_true", help="print the stages' times (ms) as JSON")
