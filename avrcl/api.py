"""The Python API: ``avrcl.preprocess``, ``avrcl.open_store``, ``avrcl.render``.

The same path the command line takes: :func:`preprocess` maps its keywords onto a job
with :func:`avrcl.jobs.jobfile.job_from_settings` (the mapping of ``avrcl preprocess``'s
flags) and runs :func:`avrcl.jobs.pipeline.run_job`; :func:`render` is
:func:`avrcl.render.options.render_view`, the whole of ``avrcl render``. Setting names are the
job file's keys (``resolution`` is ``[grid] resolution``: :data:`avrcl.jobs.jobfile.SETTINGS`)
and the flags' names with ``_`` for ``-``. Reference and example: ``docs/python-api.md``.
"""

from __future__ import annotations

import difflib
import logging
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .render.keywords import render
    from .store import Store

__all__ = ["PreprocessReport", "open_store", "preprocess", "render"]

log = logging.getLogger(__name__)

#: The command line's names for two job-file keys: ``--scene`` is ``[scene] preset``,
#: ``--light`` is ``[scene] lights``; both spellings are keywords of :func:`preprocess`.
ALIASES = {"scene": "preset", "light": "lights"}

Input = str | os.PathLike[str] | Any  # a path, or a SEGMENT_DTYPE array
Inputs = Input | Sequence[Input] | Mapping[str, Input]

#: The folder, beside the job's partition folder, that in-memory inputs are written to.
ARRAYS_SUFFIX = ".arrays"


@dataclass(frozen=True)
class PreprocessReport:
    """What :func:`preprocess` made.

    Attributes
    ----------
    output : str
        The store folder.
    blocks : int
        Blocks of the job (every level), each voxelized and committed.
    segments : int
        Segments partitioned (level 0), after any skipped invalid ones.
    seconds : float
        Wall time of the job: ``seconds_partition + seconds_voxelize``.
    seconds_partition, seconds_voxelize : float
        Wall time of each stage (a resumed job's partition may be reused: ~0 s).
    partition : dict
        The partitioner's report (bounds, segments per level, skipped records ...).
    target : dict or None
        With ``target_psnr``: the pilot's table and choice
        (:meth:`avrcl.analysis.autotune.Choice.to_dict`), else None.
    """

    output: str
    blocks: int
    segments: int
    seconds: float
    seconds_partition: float = field(repr=False)
    seconds_voxelize: float = field(repr=False)
    partition: dict[str, Any] = field(repr=False, default_factory=dict)
    target: dict[str, Any] | None = field(repr=False, default=None)

    def __repr__(self) -> str:
        return (f"PreprocessReport(output={self.output!r}, blocks={self.blocks}, segments={self.segments}, "
                f"seconds={self.seconds:.2f})")

    @property
    def segments_per_second(self) -> float:
        """Segments over the job's wall time (0 when it took no time)."""
        return self.segments / self.seconds if self.seconds > 0 else 0.0

    @property
    def store(self) -> Store:
        """The store, opened for reading (:func:`open_store`; reads its manifest)."""
        return open_store(self.output)


# ------------------------------------------------------------------------------ preprocess


def preprocess(inputs: Inputs | None, output: str | os.PathLike[str] | None = None, *,
               resolution: int | None = None, job: str | os.PathLike[str] | None = None,
               radius: float | None = None, device: str | None = None, force: bool = False,
               keep_parts: bool = False, progress: bool | Callable[[dict[str, Any]], None] = False,
               **settings: Any) -> PreprocessReport:
    """Partition line data and voxelize it into a coefficient store (``avrcl preprocess``).

    Parameters
    ----------
    inputs : path, array, sequence of them, mapping of line type name to them, or None
        Line files (``.npy`` segments, ``.npz`` polylines, ``.tck``, ``.trk``,
        ``.vtp``/``.vtk``) and in-memory segment arrays (``SEGMENT_DTYPE``, as
        :func:`avrcl.core.segments.make_segments` returns). Each input is one line type,
        named by the mapping's key, else by the file's stem (an array: ``array0``,
        ``array1``, ... by its position), or the segments' own ``type`` field when a
        ``scene`` preset names the types of a single input. An array is written to a
        ``.npy`` in a folder beside the partition folder (``OUTPUT.parts.arrays``),
        removed when the job ends unless ``keep_parts``. None: the ``job`` file's
        ``[[inputs]]``.
    output : path, optional
        The store folder to write (``[job] output``); may be left out only with a
        ``job`` file.
    resolution : int, optional
        Voxels along the grid's longest axis (``[grid] resolution``, default 256).
    job : path, optional
        A TOML job file to start from (``avrcl preprocess --job``); the other
        arguments override its values, and its relative paths resolve against its
        folder unless ``inputs`` are given (then: the current folder).
    radius : float, optional
        Line radius, world units, for every input (``--radius``; the ``radius`` of
        each ``[[inputs]]``): needed by formats without one (``.tck``, ``.trk``).
    device : str, optional
        OpenCL device, ``PLATFORM[:DEVICE]`` substrings or indices (``--device``;
        default ``$AVRCL_DEVICE``, else the newest PoCL CPU device).
    force : bool
        Replace an existing store made with other settings or inputs (``--force``).
    keep_parts : bool
        Keep the partition folder (and the arrays' folder) after success
        (``--keep-parts``), so that a rerun with other SH settings skips partitioning.
    progress : bool or callable
        True: a progress bar on stderr, as the command line shows. A callable gets the
        pipeline's progress events (dicts with ``stage`` and counts).
    **settings
        Any other key of the job file's ``[job]``, ``[grid]``, ``[scene]``, ``[sh]``
        and ``[resources]`` tables by its name (``block_size``, ``bounds``, ``levels``,
        ``preset``, ``materials``, ``lights``, ``precision``, ``order``,
        ``subdivisions``, ``tolerance``, ``max_coeffs``, ``fit``, ``method``,
        ``memory_cap``, ``workers``, ``skip_invalid``, ...; see
        ``docs/python-api.md``), and the command line's ``scene`` (= ``preset``) and
        ``light`` (= ``lights``). ``lights`` take the ``--light`` texts
        (``"headlight"``, ``"sun:1,0,0"``), :class:`avrcl.core.scene.Light` or tables;
        ``bounds`` ``[[x0, y0, z0], [x1, y1, z1]]`` or six numbers. None is "not given".
        ``target_psnr`` (dB, ``[job] target_psnr``): run the pilot first and preprocess
        with the cheapest resolution, SH order and tolerance (those not given) predicted
        to reach it at ``avrcl render``'s default 512 x 512 view against the tube
        reference (:func:`avrcl.analysis.autotune.choose_settings`; docs/accuracy.md);
        :class:`avrcl.analysis.autotune.TargetUnreachable` when none does.

    Returns
    -------
    PreprocessReport
        Blocks, segments, seconds and the output; ``report.store`` opens the store.

    Raises
    ------
    TypeError
        An unknown keyword (naming the close matches) or an input that is neither a
        path nor a segment array.
    avrcl.jobs.jobfile.JobError
        An invalid value, in the job file's words: ``avrcl.preprocess: grid.resolution:
        Input should be less than or equal to 2048 (got 5000)``.
    avrcl.core.errors.AvrclError
        Bad line data (:class:`~avrcl.core.errors.InputError`), a store in the way
        (:class:`~avrcl.core.errors.StoreError`), no OpenCL device, ...

    Examples
    --------
    >>> import numpy as np, avrcl
    >>> from avrcl.core.segments import make_segments
    >>> t = np.linspace(0, 8 * np.pi, 2001)
    >>> pts = np.stack([np.cos(t), np.sin(t), t / 10], axis=1)
    >>> segs = make_segments(pts[:-1], pts[1:], radius=0.002)
    >>> report = avrcl.preprocess(segs, "helix.avr", resolution=32, order=4)  # doctest: +SKIP
    >>> report.segments  # doctest: +SKIP
    2000
    """
    from .jobs.jobfile import job_from_settings

    given = _settings({"resolution": resolution, **settings} if resolution is not None else settings)
    if output is not None:
        given["output"] = os.fspath(output)
    elif job is None:
        raise TypeError("preprocess() needs an output (the store folder), or a job file that names one")
    where = os.fspath(job) if job is not None else "avrcl.preprocess"
    items = _input_items(inputs, radius)
    if inputs is not None and not items:
        raise ValueError("preprocess(): no inputs given")
    # The arrays' file names wait for the job's working folder: a first pass with
    # their names alone finds it (and checks every setting before anything is written).
    entries = [{**e, "path": f"array{i}.npy"} if a is not None else e for i, (e, a) in enumerate(items)]
    spec = job_from_settings(entries or None, given, job_file=job, where=where)
    arrays = [(i, a) for i, (_, a) in enumerate(items) if a is not None]
    folder = Path(spec.workdir).with_name(Path(spec.workdir).name + ARRAYS_SUFFIX)
    if arrays:
        for i, _ in arrays:
            entries[i]["path"] = str(folder.resolve() / f"array{i}.npy")
        spec = job_from_settings(entries, given, job_file=job, where=where)
    fixed = None
    if spec.target_psnr is not None:
        from .analysis.autotune import fixed_settings

        fixed = fixed_settings(given, job)
    return _run(spec, arrays, folder, device=device, force=force, keep_parts=keep_parts, progress=progress,
                fixed=fixed)


#: preprocess()'s own keywords besides the settings (for naming close matches).
_PREPROCESS_OPTIONS = ("job", "radius", "device", "force", "keep_parts", "progress")


def _settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The flat job settings given (None left out, the CLI's names made the job file's,
    values made plain: lists, Python numbers, tables)."""
    from .jobs.jobfile import SETTINGS, light_table

    out: dict[str, Any] = {}
    for name, value in settings.items():
        key = ALIASES.get(name, name)
        if key not in SETTINGS or key == "output":
            known = sorted({*SETTINGS, *ALIASES} - {"output"})
            close = difflib.get_close_matches(name, [*known, *_PREPROCESS_OPTIONS], n=3, cutoff=0.6)
            hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
            raise TypeError(f"preprocess() got an unexpected keyword argument {name!r}{hint} "
                            f"(settings: {', '.join(known)})")
        if key in out:
            raise TypeError(f"preprocess() got {key!r} twice (as {key!r} and as {name!r})")
        if value is None:
            continue
        if key == "lights":
            value = [light_table(x) for x in ([value] if isinstance(value, str) else value)]
        elif key == "bounds":
            value = _bounds(value)
        out[key] = _plain(value)
    return out


def _plain(value: Any) -> Any:
    """Tuples as lists and numpy scalars and arrays as Python values: what a TOML table holds."""
    if hasattr(value, "tolist") and not isinstance(value, str | bytes):
        return value.tolist()
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "__dataclass_fields__"):
        from dataclasses import asdict

        return _plain(asdict(value))
    return value


def _bounds(value: Any) -> Any:
    flat = _plain(value)
    if isinstance(flat, list) and len(flat) == 6 and not any(isinstance(x, list) for x in flat):
        return [flat[:3], flat[3:]]
    return flat


def _input_items(inputs: Inputs | None, radius: float | None) -> list[tuple[dict[str, Any], Any]]:
    """``([[inputs]] entry, array or None)`` per input, in order."""
    if inputs is None:
        return []
    if isinstance(inputs, Mapping):
        pairs: Iterable[tuple[str | None, Any]] = inputs.items()
    elif _is_one(inputs):
        pairs = [(None, inputs)]
    else:
        pairs = [(None, x) for x in inputs]
    out = []
    for i, (line_type, item) in enumerate(pairs):
        entry: dict[str, Any] = {}
        array = None
        if isinstance(item, str | os.PathLike):
            entry["path"] = os.fspath(item)
        elif _is_array(item):
            array = _segment_array(item, i)
        else:
            raise TypeError(f"preprocess(): input {i} is a {type(item).__name__}, neither a path nor a segment "
                            "array (avrcl.make_segments)")
        if line_type is not None:
            entry["type"] = line_type
        if radius is not None:
            entry["radius"] = radius
        out.append((entry, array))
    return out


def _is_one(x: Any) -> bool:
    return isinstance(x, str | os.PathLike) or _is_array(x)


def _is_array(x: Any) -> bool:
    import numpy as np

    return isinstance(x, np.ndarray)


def _segment_array(a: Any, i: int) -> Any:
    import numpy as np

    from .core.segments import SEGMENT_DTYPE

    if a.dtype != SEGMENT_DTYPE:
        if a.dtype.names is None or set(a.dtype.names) != set(SEGMENT_DTYPE.names or ()):
            raise TypeError(f"preprocess(): input {i} is an array of {a.dtype}, not of segments: pack them with "
                            f"avrcl.make_segments (fields {', '.join(SEGMENT_DTYPE.names or ())})")
        a = a.astype(SEGMENT_DTYPE)
    if a.ndim != 1:
        raise ValueError(f"preprocess(): input {i} has shape {a.shape}; segments are a 1-D array")
    return np.ascontiguousarray(a)


def _run(spec: Any, arrays: list[tuple[int, Any]], folder: Path, *, device: str | None, force: bool,
         keep_parts: bool, progress: bool | Callable[[dict[str, Any]], None],
         fixed: Mapping[str, Any] | None = None) -> PreprocessReport:
    from .jobs.pipeline import run_job

    written: list[Path] = []
    target = None
    try:
        if arrays:
            written = _write_arrays(folder, [(Path(spec.inputs[i].path), a) for i, a in arrays])
        if spec.target_psnr is not None:
            from .analysis.autotune import apply_choice, choose_settings
            from .core.progress import say

            choice = choose_settings(spec, spec.target_psnr, fixed=fixed, device=device,
                                     say=say if progress is True else None)
            target = choice.to_dict()
            spec = apply_choice(spec, choice.chosen)
        with ExitStack() as stack:
            emit: Callable[[dict[str, Any]], None] | None = None
            if progress is True:
                from .core.progress import NOTICE, ProgressPrinter

                stack.enter_context(NOTICE.listening())
                emit = stack.enter_context(ProgressPrinter(spec.name))
            elif callable(progress):
                emit = progress
            report = run_job(spec, progress=emit, device=device, force=force, keep_parts=keep_parts)
    finally:
        if written and not keep_parts:
            _remove_arrays(folder, written)
    return PreprocessReport(
        output=spec.output, blocks=report.blocks, segments=report.segments,
        seconds=report.seconds_partition + report.seconds_voxelize, seconds_partition=report.seconds_partition,
        seconds_voxelize=report.seconds_voxelize, partition=dict(report.partition_report), target=target)


def _write_arrays(folder: Path, arrays: list[tuple[Path, Any]]) -> list[Path]:
    """Each array as a ``.npy`` (written whole, then renamed into place); the files written."""
    import numpy as np

    from .core.errors import SceneError

    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise SceneError(f"{folder}: exists and is not a folder; the in-memory inputs are written there")
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for path, a in arrays:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                np.save(f, a, allow_pickle=False)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        written.append(path)
    return written


def _remove_arrays(folder: Path, written: list[Path]) -> None:
    """Delete the arrays' files this call wrote and their folder (never a tree walk: a
    file someone added stays, and so does the folder)."""
    for p in written:
        p.unlink(missing_ok=True)
    try:
        folder.rmdir()
    except OSError as exc:
        log.warning("%s was not removed (%s): it holds files avrcl did not write", folder, exc.strerror or exc)


# ------------------------------------------------------------------------------ store and render


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a coefficient store for reading (``avrcl info``'s view of it).

    Parameters
    ----------
    path : path
        The store folder (``STORE.avr``), as :func:`preprocess` or ``avrcl preprocess``
        wrote it.

    Returns
    -------
    avrcl.store.Store
        A read-only, lazy view: the manifest now (``types``, ``grid(level)``,
        ``levels``, ``sh_order``, ``scene``, ``summary()``), block files on demand
        (``blocks()``, ``read_block()``, ``region()``, ``check()``).

    Raises
    ------
    avrcl.core.errors.StoreError
        No store there, an unknown format version or a corrupt manifest.

    Examples
    --------
    >>> store = avrcl.open_store("helix.avr")  # doctest: +SKIP
    >>> store.types, max(store.grid().shape)  # doctest: +SKIP
    (['array0'], 32)
    """
    from .store import open_store as _open

    return _open(path)


def __getattr__(name: str) -> Any:
    # render (avrcl/render/keywords.py) on first use: importing this module stays free
    # of numpy and the render stack, as `import avrcl` is.
    if name == "render":
        from .render.keywords import render

        return render
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
