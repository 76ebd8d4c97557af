"""The flag groups that several commands share, one function each to add them and one to
read them back: the device (:func:`add_device`, :func:`runtime_from`), the camera
(:func:`add_camera`, :func:`camera_options`), the job's inputs and scene
(:func:`add_job`, :func:`job_from`), output and ``--force``.

Cheap to import: argparse only; what a flag's value becomes is built where it is used.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..jobfile import JobSpec
    from ..ocl import Runtime

DEVICE_HELP = ("OpenCL device, PLATFORM[:DEVICE] substrings or indices (default: $AVRCL_DEVICE, else the "
               "newest PoCL CPU device)")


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


def add_camera(p: argparse.ArgumentParser, centre: str) -> None:
    """The camera flags of ``avrcl render`` and ``avrcl reference``
    (:func:`avrcl.camera.camera_from_options`); ``centre``: what the default framing
    looks at, in words."""
    p.add_argument("--size", default=None, help="image size WxH in pixels (default 512x512)")
    p.add_argument("--projection", choices=("perspective", "orthographic"), default=None)
    p.add_argument("--eye", type=numbers((3,), "--eye"), help="eye position x,y,z (world)")
    p.add_argument("--target", type=numbers((3,), "--target"), help=f"look-at point (default: {centre})")
    p.add_argument("--up", type=numbers((3,), "--up"), help="up vector (default 0,0,1)")
    p.add_argument("--view-dir", type=numbers((3,), "--view-dir"),
                   help=f"from the {centre} towards the eye, for the default framing")
    p.add_argument("--fov", type=float, default=None, help="vertical field of view, degrees (perspective)")
    p.add_argument("--ortho-height", type=float, default=None, help="world height of the image (orthographic)")


#: The keywords of :func:`avrcl.camera.camera_from_options` that :func:`add_camera` adds.
CAMERA_FLAGS = ("size", "projection", "eye", "target", "up", "view_dir", "fov", "ortho_height")


def camera_options(args: argparse.Namespace) -> dict[str, Any]:
    """The camera flags' values, as keywords of :func:`avrcl.camera.camera_from_options`."""
    return {k: getattr(args, k) for k in CAMERA_FLAGS}


# ------------------------------------------------------------------------------------
# job: inputs and scene


def add_job(p: argparse.ArgumentParser) -> None:
    """The inputs and scene of a job, as a job file or flags (``avrcl preprocess``,
    ``avrcl reference``); :func:`job_from` reads them back."""
    p.add_argument("inputs", nargs="*", help="line files (.npy, .npz polylines, .tck, .trk, .vtp/.vtk); "
                                             "one line type each, or TYPE=PATH")
    p.add_argument("--job", help="TOML job file; flags override its values")
    p.add_argument("--scene", dest="preset", help="scene preset for materials and lights "
                                                  "(spirals, dark-current, streamlines)")
    p.add_argument("--light", action="append", help="headlight | sun:X,Y,Z[:R,G,B] | eye:X,Y,Z[:R,G,B] | "
                                                    "ambient:R,G,B (repeat for several)")
    p.add_argument("--radius", type=float, help="line radius for formats without one (tck, trk)")
    p.add_argument("--skip-invalid", action="store_true", help="skip and count bad segments instead of failing")


def job_from(args: argparse.Namespace, settings: Mapping[str, Any], ignore: Sequence[str] = ()) -> JobSpec:
    """The JobSpec of :func:`add_job`'s flags and ``settings`` (flat names of
    :data:`avrcl.jobfile.SETTINGS`) over the ``--job`` file: :func:`avrcl.jobfile.load_job`.
    ``ignore``: job-file tables or settings the command does not use."""
    from ..jobfile import light_table, load_job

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
    return load_job(args.job, inputs=inputs, settings=given, ignore=ignore)


# ------------------------------------------------------------------------------------
# output


def add_json(p: argparse.ArgumentParser, help: str | None = "machine-readable output") -> None:  # noqa: A002
    """``--json``: print the command's result as JSON instead of text."""
    p.add_argument("--json", action="store_true", help=help)


def add_timings(p: argparse.ArgumentParser) -> None:
    """``--timings``: print the stage times of a render."""
    p.add_argument("--timings", action="store_true", help="print the stages' times (ms) as JSON")
