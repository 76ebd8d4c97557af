"""Settings from a target PSNR: ``avrcl preprocess --target-psnr DB``.

The user states the PSNR (dB) that ``avrcl compare`` should print for ``avrcl render
STORE`` (default view, ``--size``) against ``avrcl reference INPUTS --like`` that image
(the supersampled opaque tubes): the *full-resolution* PSNR, the first line of
``avrcl compare``. :func:`choose_settings` walks a ladder of candidates ordered by
cost, predicts each one's PSNR with the pilot (:mod:`avrcl.analysis.pilot`) and
returns the cheapest whose prediction reaches ``target + margin``, up to the ladder's
order and the walk (below).

The ladder (:func:`ladder`): the trade study (``docs/accuracy.md``) found that at a fixed
image size the grid resolution decides the full-resolution PSNR (128^3: 26.2 dB, 256^3:
28.2, 384^3: 30.3 on the 100k spirals at 512 px) and the SH knobs move it by at most
0.2-0.3 dB. So resolutions rise in :data:`RESOLUTIONS` and, at each, the cheap SH setting
(:data:`FAST`: order 4, tolerance 1e-2) comes before the defaults (order 6, tolerance
1e-3); the defaults at a resolution are tried only when the cheap one falls short by less
than :data:`SH_REACH_DB` (further short, no SH setting closes the gap, by the study).
Every rung keeps float16 values and 2 subdivisions (free knobs, the defaults). Settings
the user gave explicitly (flags or job file) are fixed: the ladder varies only the rest.

The walk: the pilot starts at the job's resolution and walks down while the target is
still met, or up until it is (the full PSNR rises with the resolution where a voxel is
about a pixel or larger; where it does not, the walk still returns a candidate that meets
the target, the lowest of an unbroken run of rungs that do).

Margin: a candidate is chosen when ``predicted - margin >= target``, with ``margin =
max(min_margin, 2 * standard error)`` of the pilot's stratified estimate (0.3 dB
unless told). If no rung reaches the target (or the pilot's time budget runs out first),
:class:`TargetUnreachable` names the best prediction; the command line then stops
without preprocessing (no ``--allow-lower``: a store below the target the user asked
for is not what they asked for; a target at the printed prediction minus its margin
gets that one).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..core.errors import SceneError
from .pilot import Prediction, draw_sample, render_reference, run_candidate, scratch_folder, warm_up

#: Grid resolutions of the ladder (voxels along the longest axis), cheapest first.
RESOLUTIONS = (96, 128, 192, 256, 320, 384, 512)
#: The cheap SH setting of a rung.
FAST = {"order": 4, "tolerance": 1e-2}
#: The default SH setting of a rung (the job defaults, docs/accuracy.md section 3).
DEFAULT = {"order": 6, "tolerance": 1e-3}
#: The defaults at a resolution are tried only when its cheap setting falls this short.
SH_REACH_DB = 0.5
#: The settings the ladder changes (flat job-setting names).
TUNED = ("resolution", "order", "tolerance")
#: Margin below which the pilot's prediction is not trusted, dB.
MIN_MARGIN_DB = 0.3

Say = Callable[[str], None]


class TargetUnreachable(SceneError):
    """No candidate's predicted PSNR reaches the target (the choice is attached)."""

    def __init__(self, message: str, choice: Choice) -> None:
        super().__init__(message)
        self.choice = choice


@dataclass(frozen=True)
class Candidate:
    """One rung: a name and its flat job settings."""

    name: str
    settings: tuple[tuple[str, Any], ...]

    @property
    def as_dict(self) -> dict[str, Any]:
        return dict(self.settings)


@dataclass
class Outcome:
    """A candidate and what the pilot predicted (None: not run)."""

    candidate: Candidate
    prediction: Prediction | None = None
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        p = self.prediction
        d: dict[str, Any] = {"name": self.candidate.name, "settings": self.candidate.as_dict, "note": self.note}
        if p is not None:
            d.update(predicted_psnr=_finite(p.psnr), psnr_se=p.psnr_se, predicted_preprocess_s=p.preprocess_s,
                     pilot_s=p.pilot_s)
        return d


@dataclass
class Choice:
    """The pilot's table and the chosen candidate (None: the target is out of reach)."""

    target: float
    min_margin: float
    outcomes: list[Outcome]
    chosen: Candidate | None
    seconds: float
    size: tuple[int, int]
    samples: dict[int, dict[str, Any]] = field(default_factory=dict)

    def margin_of(self, p: Prediction) -> float:
        return max(self.min_margin, 2.0 * p.psnr_se)

    def table(self) -> str:
        """The pilot's table, as text (one line per candidate)."""
        lines = [f"target PSNR {self.target:.2f} dB (full resolution, {self.size[0]}x{self.size[1]} default view, "
                 f"vs the 10x10 tube reference); pilot {self.seconds:.1f} s",
                 f"  {'candidate':<34} {'predicted PSNR':>16} {'margin':>7} {'predicted pre s':>16}  "]
        for o in self.outcomes:
            p = o.prediction
            mark = "<- chosen" if self.chosen is not None and o.candidate == self.chosen else o.note
            if p is None:
                lines.append(f"  {o.candidate.name:<34} {'not run':>16} {'':>7} {'':>16}  {mark}")
            else:
                lines.append(f"  {o.candidate.name:<34} {p.psnr:9.2f} ± {p.psnr_se:4.2f} {self.margin_of(p):7.2f} "
                             f"{p.preprocess_s:16.1f}  {mark}")
        for res, s in sorted(self.samples.items()):
            lines.append(f"  (resolution {res}: {s['tiles']} of {s['occupied']} occupied {s['tile_px']}-px tiles, "
                         f"{s['segments']} of {s['total']} segments, reference {s['reference_s']:.1f} s)")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        best = self.best()
        return {"target_psnr": self.target, "min_margin": self.min_margin, "size": list(self.size),
                "chosen": None if self.chosen is None else {"name": self.chosen.name,
                                                            "settings": self.chosen.as_dict,
                                                            "predicted_psnr": _finite(best.prediction.psnr)
                                                            if best and best.prediction else None},
                "seconds": self.seconds, "candidates": [o.to_dict() for o in self.outcomes],
                "samples": {str(k): v for k, v in self.samples.items()}}

    def best(self) -> Outcome | None:
        """The chosen candidate's outcome, else the best predicted one."""
        run = [o for o in self.outcomes if o.prediction is not None]
        if self.chosen is not None:
            return next(o for o in run if o.candidate == self.chosen)
        return max(run, key=lambda o: o.prediction.psnr, default=None)  # type: ignore[union-attr]


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def ladder(fixed: Mapping[str, Any]) -> list[Candidate]:
    """The candidates, cheapest first, with the user's explicit ``fixed`` settings kept."""
    resolutions = (int(fixed["resolution"]),) if "resolution" in fixed else RESOLUTIONS
    out: list[Candidate] = []
    seen: set[tuple[tuple[str, Any], ...]] = set()
    for res in resolutions:
        for sh in (FAST, DEFAULT):
            s = {"resolution": res, **sh, **{k: v for k, v in fixed.items() if k in TUNED}}
            key = tuple(sorted(s.items()))
            if key in seen:
                continue
            seen.add(key)
            out.append(Candidate(f"res {s['resolution']}, order {s['order']}, tol {s['tolerance']:g}", key))
    return out


def choose_settings(job: Any, target: float, *, fixed: Mapping[str, Any] | None = None,
                    size: tuple[int, int] = (512, 512), supersample: int = 10, tiles: int = 16, tile_px: int = 32,
                    seed: int = 0, max_seconds: float = 600.0, min_margin: float = MIN_MARGIN_DB,
                    background: Sequence[float] = (0.0, 0.0, 0.0, 1.0), device: str | None = None,
                    say: Say | None = None) -> Choice:
    """Run the pilot up the ladder; the :class:`Choice` (raises :class:`TargetUnreachable`).

    ``job``: the :class:`avrcl.jobs.jobfile.JobSpec` to be run (its inputs, scene, grid
    bounds and block size). ``fixed``: the settings the user gave (kept on every rung).
    ``size``: the image the target is for (``avrcl render --size``). ``tiles``, ``tile_px``,
    ``seed``: the sample (:func:`avrcl.analysis.pilot.draw_sample`). ``max_seconds``:
    the pilot's budget; no rung starts after it.
    """
    from ..ocl import get_runtime
    from .reference import data_bounds, load_segments

    if not (math.isfinite(target) and 0 < target < 200):
        raise SceneError(f"--target-psnr must be a number of dB between 0 and 200, got {target!r}")
    say = say or (lambda text: None)
    t0 = time.perf_counter()
    rt = get_runtime(device)
    segments = load_segments(job.input_specs(), job.resources.skip_invalid)
    if len(segments) == 0:
        raise SceneError("the inputs hold no segments: nothing to tune settings for")
    bounds = ((np.asarray(job.grid.bounds[0], np.float64), np.asarray(job.grid.bounds[1], np.float64))
              if job.grid.bounds is not None else data_bounds(segments))
    bg = tuple(float(x) for x in background)
    if len(bg) == 3:
        bg = (*bg, 1.0)
    choice = Choice(float(target), float(min_margin), [Outcome(c) for c in ladder(fixed or {})],
                    None, 0.0, size)
    samples: dict[int, Any] = {}
    folder = scratch_folder(job.output)
    rungs: dict[int, list[Outcome]] = {}
    for o in choice.outcomes:
        rungs.setdefault(int(o.candidate.as_dict["resolution"]), []).append(o)
    order = sorted(rungs)

    def run(o: Outcome) -> bool:
        """Predict one candidate; whether it meets the target with its margin."""
        s = o.candidate.as_dict
        res = int(s["resolution"])
        if res not in samples:
            sample = draw_sample(job, segments, bounds, res, size[0], size[1], tiles=tiles, tile_px=tile_px,
                                 seed=seed, background=bg)  # type: ignore[arg-type]
            render_reference(sample, job.scene, rt, supersample)
            samples[res] = sample
            choice.samples[res] = {"tiles": len(sample.tiles), "occupied": int(sum(sample.stratum_tiles)),
                                   "tile_px": tile_px, "segments": int(len(sample.segments)),
                                   "total": sample.total_segments, "reference_s": round(sample.reference_s, 2)}
            say(f"[pilot {time.perf_counter() - t0:6.1f} s] resolution {res}: {len(sample.tiles)} tiles, "
                f"{len(sample.segments)} of {sample.total_segments} segments ({sample.share:.1%}), "
                f"tube reference {sample.reference_s:.1f} s")
            if not warm:
                warm_up(job, sample, s, bounds, rt, folder / "warm", device)
                warm.append(True)
        sub = folder / f"r{res}"
        sub.mkdir(exist_ok=True)
        p = run_candidate(job, samples[res], s, bounds, rt, sub, device)
        o.prediction = p
        ok = p.psnr - choice.margin_of(p) >= target
        say(f"[pilot {time.perf_counter() - t0:6.1f} s] {o.candidate.name}: predicted PSNR {p.psnr:.2f} "
            f"± {p.psnr_se:.2f} dB, preprocess ~{p.preprocess_s:.1f} s{'  meets the target' if ok else ''}")
        return ok

    def rung(res: int) -> Outcome | None:
        """The cheapest candidate at ``res`` that meets the target (None: none, or out of time)."""
        first: Prediction | None = None
        for o in rungs[res]:
            if time.perf_counter() - t0 > max_seconds:
                o.note = "not run: pilot time budget spent"
                return None
            if first is not None and first.psnr < target + choice.margin_of(first) - SH_REACH_DB:
                o.note = f"not run: the cheap SH setting fell > {SH_REACH_DB} dB short"
                return None
            if run(o):
                return o
            first = first or o.prediction
        return None

    warm: list[bool] = []
    try:
        # PSNR rises with the resolution (the trade study): start at the job's resolution,
        # then walk down while the target is still met, or up until it is.
        start = min(range(len(order)), key=lambda i: abs(order[i] - job.grid.resolution))
        met = rung(order[start])
        if met is not None:
            for i in range(start - 1, -1, -1):
                lower = rung(order[i])
                if lower is None:
                    break
                met = lower
        else:
            for i in range(start + 1, len(order)):
                met = rung(order[i])
                if met is not None:
                    break
        choice.chosen = met.candidate if met is not None else None
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    choice.seconds = time.perf_counter() - t0
    ran = sorted({int(o.candidate.as_dict["resolution"]) for o in choice.outcomes if o.prediction is not None})
    for o in choice.outcomes:
        if o.prediction is None and not o.note:
            res = int(o.candidate.as_dict["resolution"])
            o.note = ("not run" if choice.chosen is None or not ran else
                      f"not run: resolution {ran[0]} falls short" if res < ran[0] else
                      "not run: a cheaper one meets the target")
    if choice.chosen is None:
        best = choice.best()
        got = (f"the best prediction is {best.prediction.psnr:.2f} ± {best.prediction.psnr_se:.2f} dB "
               f"({best.candidate.name})" if best is not None and best.prediction is not None else "no candidate ran")
        raise TargetUnreachable(f"--target-psnr {target:g}: no candidate reaches the target with its margin; {got}. "
                                f"Lower the target, free a fixed setting, or raise the pilot's time budget", choice)
    return choice


def fixed_settings(given: Mapping[str, Any], job_file: str | os.PathLike[str] | None) -> dict[str, Any]:
    """The :data:`TUNED` settings the user fixed: the job file's keys, then ``given`` (flat
    names: the command line's flags, :func:`avrcl.preprocess`'s keywords) over them."""
    from ..jobs.jobfile import SETTINGS, read_job_table

    fixed: dict[str, Any] = {}
    if job_file:
        table = read_job_table(job_file)
        for name in TUNED:
            part = table.get(SETTINGS[name])
            if isinstance(part, dict) and name in part:
                fixed[name] = part[name]
    fixed.update({k: given[k] for k in TUNED if given.get(k) is not None})
    return fixed


def apply_choice(job: Any, candidate: Candidate) -> Any:
    """``job`` with the candidate's settings (grid resolution, SH order and tolerance)."""
    s = candidate.as_dict
    sh = replace(job.scene.sh, order=int(s["order"]), tolerance=float(s["tolerance"]))
    return replace(job, grid=replace(job.grid, resolution=int(s["resolution"])), scene=replace(job.scene, sh=sh),
                   target_psnr=None)


def choice_json(choice: Choice) -> str:
    """The choice as JSON text."""
    return json.dumps(choice.to_dict(), indent=2, default=str)
