"""The ``avrcl`` command line: one registry of sub-commands, thin wrappers over the stages.

Each command group is one module of this package and lists its commands in
``COMMANDS`` (:class:`Command`): :mod:`.preprocess` (devices, info, generate,
preprocess), :mod:`.render` (render), :mod:`.export` (export), :mod:`.view` (view), :mod:`.service` (serve, submit, status, cancel,
jobs), :mod:`.analysis` (reference, compare, tradeoff). The flags that several commands
share are added by one function each in :mod:`.flags` (device, camera, job). The group
modules import the stages only when a command runs or its flags are built, and only
the named command's flags are built (:func:`command_named`), so that ``avrcl
--version`` needs no OpenCL runtime and ``avrcl info`` no renderer.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import importlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import NoReturn

from .. import __version__
from .flags import DEVICE_HELP, add_device, add_top_groups, merge_top_groups

__all__ = ["DEVICE_HELP", "EXIT_BROKEN_PIPE", "EXIT_TERMINATED", "Command", "Terminated", "build_parser", "commands", "console_main", "exit_now", "main", "quiet_blas_threads"]

Handler = Callable[[argparse.Namespace], int]


@dataclass(frozen=True)
class Command:
    """One sub-command: its name and one-line help, the function adding its flags, the one
    running it (returning the exit status); ``device``: it runs OpenCL, so it takes
    ``--device`` after its name too and says when a first run compiles kernels."""

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Handler
    device: bool = False


#: The command groups, modules of this package, in the order ``avrcl --help`` lists them.
GROUPS = ("preprocess", "render", "export", "view", "service", "analysis")


def commands(groups: Iterable[str] = GROUPS) -> list[Command]:
    """Every registered command, group by group."""
    return [c for g in groups for c in importlib.import_module(f"{__name__}.{g}").COMMANDS]


#: Exit status after stdout's reader went away (``avrcl info | head``): 128 + SIGPIPE,
#: what the shell reports for a tool the signal ended.
EXIT_BROKEN_PIPE = 141
#: Exit status after a SIGTERM (``timeout``, ``kill``, a batch system's time limit): 128 + 15.
EXIT_TERMINATED = 143


class Terminated(BaseException):
    """A SIGTERM reached the console script (:func:`console_main`): raised in the main
    thread, so that the command's ``finally`` blocks run (a job closes its pool, as on
    Ctrl-C) before it ends with :data:`EXIT_TERMINATED`."""


def _on_sigterm(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second one ends the process at once
    raise Terminated


def _top_options(parser: argparse.ArgumentParser) -> None:
    """The options of the top parser, before the command's name."""
    parser.add_argument("--version", action="version", version=f"avrcl {__version__}")
    add_device(parser, top=True)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    add_top_groups(parser)


def build_parser(registered: Sequence[Command] | None = None, prog: str = "avrcl",
                 only: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``avrcl`` (or of ``registered`` commands only, under ``prog``).

    ``only``: the one command whose flags are built (the others are listed by name and
    help, which is all a command's own parse needs of them): a group module imports the
    stages its flags need (``avrcl render``'s, the renderer) when they are built, so a
    command then imports only its own (:func:`main` names the command the arguments give).
    """
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Anisotropic Volume Rendering of dense thin line data, on OpenCL.",
    )
    _top_options(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    grouped = False
    for c in commands() if registered is None else registered:
        p = sub.add_parser(c.name, help=c.help, description=c.help)
        if only is None or c.name == only:
            c.configure(p)
            if c.device:
                add_device(p)
        p.set_defaults(handler=c.run, device_command=c.device)
        grouped = grouped or bool(p.get_default("flag_groups"))
    if grouped:
        parser.epilog = ("The job options (--job, --scene, --light, --radius, --skip-invalid) and the camera options "
                         "(--size, --projection, --eye, --target, --up, --view-dir, --fov, --ortho-height) of the "
                         "commands that take them may come before the command's name too.")
    return parser


class _NotParsed(Exception):
    """The probe of :func:`command_named` could not read the arguments."""


class _Probe(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise _NotParsed(message)


def command_named(argv: Sequence[str] | None, registered: Sequence[Command] | None = None) -> str | None:
    """The command the arguments name, read by a parser of the top-level options and the
    commands' names alone (no command's flags, no help); None when there is none or the
    probe cannot tell (then every command's flags are built, and the full parser reports
    whatever is wrong with the arguments, as ever)."""
    probe = _Probe(add_help=False)
    _top_options(probe)
    sub = probe.add_subparsers(dest="command")
    for c in commands() if registered is None else registered:
        sub.add_parser(c.name, add_help=False)
    try:
        ns, _ = probe.parse_known_args(argv)
    except _NotParsed:
        return None
    return getattr(ns, "command", None)


def main(argv: Sequence[str] | None = None, registered: Sequence[Command] | None = None,
         prog: str = "avrcl") -> int:
    """The ``avrcl`` console script: the exit status (argparse's ``--help``, ``--version``
    and usage errors raise SystemExit, as ever): 0 done, 1 failed (an
    :class:`~avrcl.core.errors.AvrclError`, one line), 2 usage, 3 no OpenCL device, 130
    interrupted, 141 stdout closed, 143 terminated (SIGTERM). ``registered`` and ``prog``: another program over
    some of the commands (``python -m avrcl.service``)."""
    try:
        try:
            return _main(argv, registered, prog)
        finally:
            sys.stdout.flush()  # here, so that a closed pipe is caught below, not at exit
    except Terminated:  # before the command started (or after it ended)
        return EXIT_TERMINATED
    except BrokenPipeError:
        # The reader of stdout is gone (`| head`): nothing more to say to it. Python's
        # recipe (docs: signal, "Note on SIGPIPE"): point stdout at devnull, so that
        # the flush at exit does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


def console_main() -> NoReturn:
    """The ``avrcl`` console script and ``python -m avrcl``: :func:`main`, whose status
    ends the process (:func:`exit_now`). A SIGTERM ends the command as Ctrl-C does, with
    its clean-up and one line (:class:`Terminated`), not with the process killed mid-way
    (which left multiprocessing's semaphores for its resource tracker to report)."""
    signal.signal(signal.SIGTERM, _on_sigterm)
    quiet_blas_threads()
    exit_now(main())


def quiet_blas_threads() -> None:
    """Before numpy is imported: OpenBLAS's idle threads sleep at once instead of spinning
    for 2^28 cycles (~0.1 s) after its start and after each threaded call, which took one
    of two cores from the start of every command (~80 ms of CPU a process; a thread per
    core on a cluster node). Its threaded products stay: they wake the threads. A user's
    own ``OPENBLAS_THREAD_TIMEOUT`` is kept."""
    os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")


def exit_now(code: int) -> NoReturn:
    """End the process with ``code``: what an ordinary exit runs first (the ``atexit``
    handlers: logging's flush, the program binaries kept for later, multiprocessing's
    joins) and the streams' flush, but not the interpreter's teardown, which frees every
    module and object one by one (with an OpenCL runtime, a Voxelizer and 400 MB of
    arrays alive: 63 against 19 ms, ``benchmarks/bench_exit.py``; docs/performance.md). When another
    non-daemon thread is still running, the ordinary exit (which waits for it) instead."""
    if any(t is not threading.main_thread() and not t.daemon and t.is_alive() for t in threading.enumerate()):
        sys.exit(code)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a reader gone: nothing more to tell it
            stream.flush()
    os._exit(code)


def _main(argv: Sequence[str] | None, registered: Sequence[Command] | None, prog: str) -> int:
    from ..core.errors import AvrclError

    parser = build_parser(registered, prog, only=command_named(argv, registered))
    args = parser.parse_args(argv)
    merge_top_groups(parser, args)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    t0 = time.perf_counter()
    try:
        with _build_notice(args.device_command):
            return int(args.handler(args) or 0)
    except AvrclError as exc:
        print(f"avrcl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"avrcl {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"avrcl {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_TERMINATED
    finally:
        logging.getLogger(__name__).info("%s took %.2f s", args.command, time.perf_counter() - t0)


def _build_notice(device_command: bool):
    """Say when a device command compiles kernels (:data:`avrcl.core.progress.NOTICE`)."""
    from contextlib import nullcontext

    if not device_command:
        return nullcontext()
    from ..core.progress import NOTICE

    return NOTICE.listening()
