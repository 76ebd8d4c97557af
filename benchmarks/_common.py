"""Shared helpers of the benchmarks: machine description, repeat timing, peak memory, output.

Every benchmark writes ``benchmarks/results/<name>.json`` (the numbers, the machine,
the load average before and after) and ``benchmarks/results/<name>.md`` (a short
Markdown table of the same numbers). Times are seconds unless a key says otherwise;
rates are per second. ``stats`` gives median, min and max over repeats: the median
is the figure to quote, min/max show the spread on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
PYTHON = sys.executable
# Last, not first: a PYTHONPATH naming another tree (bench_before_after.py) must win.
# (It was first until this round, so the "partition alone" rows of earlier
# before/after runs timed this tree's avrcl on both sides.)
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))


# ------------------------------------------------------------------------- machine


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor()


def _mem_total_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            kb = next(int(ln.split()[1]) for ln in f if ln.startswith("MemTotal"))
        return kb * 1024
    except (OSError, StopIteration):
        return None


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def opencl_description() -> dict[str, Any]:
    """The OpenCL platform and device avrcl picks, with the PoCL version (or the reason there is none)."""
    try:
        from avrcl.ocl import get_runtime

        info = get_runtime().info.as_dict()
    except Exception as exc:  # noqa: BLE001 - a benchmark still describes the machine without OpenCL
        return {"error": f"{type(exc).__name__}: {exc}"}
    m = re.search(r"PoCL\s+([0-9][\w.\-]*)", str(info.get("platform_version", "")))
    info["pocl_version"] = m.group(1) if m else None
    return info


def loadavg() -> list[float]:
    """1, 5 and 15 minute load averages (2 cores here: above 2 means others were running)."""
    return [round(x, 2) for x in os.getloadavg()]


def machine(opencl: bool = True) -> dict[str, Any]:
    """What the numbers were measured on."""
    import numpy as np

    blas = None
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg.get("Build Dependencies", {}).get("blas", {})
        blas = f"{b.get('name')} {b.get('version')}"
    except Exception:  # noqa: BLE001 - older numpy
        pass
    usage = shutil.disk_usage("/tmp")
    out: dict[str, Any] = {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "memory_bytes": _mem_total_bytes(),
        "tmp_disk_free_bytes": usage.free,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "blas": blas,
        "git_commit": _git_commit(),
        "loadavg": loadavg(),
    }
    if opencl:
        out["opencl"] = opencl_description()
    return out


# -------------------------------------------------------------------------- timing


def stats(values: Sequence[float]) -> dict[str, Any]:
    """Median, min, max and count of ``values``."""
    v = [float(x) for x in values]
    return {"median": statistics.median(v), "min": min(v), "max": max(v), "repeats": len(v)}


def rate_stats(seconds: Sequence[float], count: float) -> dict[str, Any]:
    """``count`` per second over the repeats (its median is ``count / median(seconds)``)."""
    return stats([count / s for s in seconds])


def repeat(fn: Callable[[], Any], repeats: int = 5, warmup: int = 1) -> tuple[list[float], Any]:
    """Wall seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones; and the last result."""
    result = None
    for _ in range(warmup):
        result = fn()
    secs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        secs.append(time.perf_counter() - t0)
    return secs, result


class TreeRSS:
    """Peak summed resident memory (bytes) of a process and all its descendants, sampled.

    Sampling every ``interval`` seconds can miss a short spike; the kernel's own
    per-process peak (``ru_maxrss`` of the waited child) is reported beside it.
    """

    def __init__(self, pid: int, interval: float = 0.05) -> None:
        import psutil

        self.proc = psutil.Process(pid)
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        while not self._stop.is_set():
            total = 0
            try:
                procs = [self.proc, *self.proc.children(recursive=True)]
            except psutil.Error:
                return
            for p in procs:
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)
            self._stop.wait(self.interval)

    def __enter__(self) -> TreeRSS:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


def run_measured(cmd: Sequence[str], cwd: str | os.PathLike[str] | None = None,
                 env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``cmd``; wall seconds, CPU seconds (user + system of the child and of the
    descendants it reaped: its threads, its worker processes), its stdout, the largest
    single process's peak RSS (the kernel's ``ru_maxrss`` of the child, which takes the
    max over its reaped descendants too) and the sampled peak summed over the process
    tree (bytes).

    ``ru_maxrss`` counts the memory the child had between fork and exec, i.e. this
    process's own peak RSS: keep the caller's peak small (no large memory maps) or
    read ``tree_rss_peak_bytes`` instead."""
    import tempfile

    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        t0 = time.perf_counter()
        p = subprocess.Popen(list(cmd), cwd=cwd, env=env, stdout=fo, stderr=fe, text=True)
        with TreeRSS(p.pid) as tree:
            _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        fo.seek(0)
        fe.seek(0)
        out, err = fo.read(), fe.read()
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{err[-4000:]}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "stdout": out, "stderr_tail": err[-2000:], "max_process_rss_bytes": ru.ru_maxrss * 1024,
            "tree_rss_peak_bytes": tree.peak}


def store_digest(store: Path) -> str:
    """One sha256 over the store's block files, in path order (the manifest's timestamps aside)."""
    import hashlib

    h = hashlib.sha256()
    for p in sorted(store.rglob("*.npz")):
        h.update(str(p.relative_to(store)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def avrcl_cmd(*args: str) -> list[str]:
    """``avrcl ARGS`` run with this interpreter (the venv's)."""
    return [PYTHON, "-m", "avrcl", *args]


# -------------------------------------------------------------------------- output


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(x: Any) -> str:
        if isinstance(x, float):
            return f"{x:.4g}"
        return str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def write_results(name: str, payload: dict[str, Any], markdown: str, out_dir: Path | None = None) -> Path:
    """Write ``<name>.json`` (payload plus the load average at the end) and ``<name>.md``
    under ``out_dir`` (default :data:`OUT`: ``results/``, or the smoke run's folder)."""
    d = out_dir or OUT
    d.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, **payload, "loadavg_end": loadavg(), "written_unix": time.time()}
    path = d / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    load = payload.get("machine", {}).get("loadavg")
    head = f"# {name}\n\nLoad average (1, 5, 15 min) at start {load}, at end {payload['loadavg_end']}; 2 cores.\n\n"
    (d / f"{name}.md").write_text(head + markdown.rstrip() + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return path


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return str(n)


# ----------------------------------------------------------------------- smoke mode

#: Where :func:`write_results` writes: ``results/`` unless :func:`parse_args` chose
#: another folder (``--out-dir``, or a new temporary one for ``--smoke``).
OUT = RESULTS
#: Whether this run is a ``--smoke`` run (set by :func:`parse_args`).
SMOKE = False


def parse_args(ap: argparse.ArgumentParser, smoke: dict[str, Any], argv: Sequence[str] | None = None) -> argparse.Namespace:
    """``ap.parse_args`` with the options every benchmark has: ``--smoke`` (the
    defaults in ``smoke``: tiny sizes, a few seconds, to check that the script still
    runs; flags given explicitly still win) and ``--out-dir`` (where the JSON and
    Markdown go; default ``results/``, with ``--smoke`` a new temporary folder, so a
    smoke run never overwrites a measurement). A smoke run also keeps its generated
    inputs under that folder instead of :data:`SCRATCH`."""
    global OUT, SCRATCH, SMOKE
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes, seconds: checks the script runs; writes to --out-dir or a temporary folder")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="folder for the JSON/MD results (default benchmarks/results; with --smoke a temporary one)")
    pre, _ = ap.parse_known_args(argv)
    if pre.smoke:
        ap.set_defaults(**smoke)
    args = ap.parse_args(argv)
    SMOKE = bool(args.smoke)
    if args.out_dir is not None:
        OUT = Path(args.out_dir)
    elif SMOKE:
        import tempfile

        OUT = Path(tempfile.mkdtemp(prefix="avrcl-bench-smoke-"))
    if SMOKE:
        SCRATCH = OUT / "scratch"
        os.environ["AVRCL_BENCH_DIR"] = str(SCRATCH)  # child processes of this script follow
        print(f"smoke run: results and inputs under {OUT}", file=sys.stderr)
    return args


def skipped(what: str, why: str) -> dict[str, str]:
    """Say (on stderr, and in the JSON by the returned record) what a run left out."""
    print(f"left out: {what} ({why})", file=sys.stderr)
    return {"left_out": what, "reason": why}


# ---------------------------------------------------------------------------- data

#: Scratch folder for generated inputs and stores (big: remove with ``--clean``).
SCRATCH = Path(os.environ.get("AVRCL_BENCH_DIR", "/tmp/avrcl-bench"))


def dataset(scene: str, n: int, seed: int = 1) -> Path:
    """``SCRATCH/<scene>-<n>.npy``: ``avrcl generate`` output, made once and reused."""
    SCRATCH.mkdir(parents=True, exist_ok=True)
    path = SCRATCH / f"{scene}-{n}.npy"
    if not path.exists():
        tmp = path.with_suffix(".part.npy")
        subprocess.run(avrcl_cmd("generate", scene, "-n", str(n), "--seed", str(seed), "-o", str(tmp)),
                       check=True, capture_output=True)
        tmp.rename(path)
    return path


def tck_dataset(scene: str, n: int, seed: int = 1) -> Path:
    """``SCRATCH/<scene>-<n>.tck``: the scene's segments as MRtrix streamlines, streamed
    from ``avrcl.io.generate.iter_segments`` through nibabel's lazy writer in a child
    process (no size is held in memory), made once and reused."""
    SCRATCH.mkdir(parents=True, exist_ok=True)
    path = SCRATCH / f"{scene}-{n}.tck"
    if not path.exists():
        subprocess.run([PYTHON, str(HERE / "_common.py"), "--write-tck", scene, str(n), str(seed), str(path)],
                       check=True, capture_output=True)
    return path


def write_tck(scene: str, n: int, seed: int, path: Path) -> dict[str, int]:
    """Write :func:`tck_dataset`'s file (in this process); returns the counts written."""
    import nibabel as nib
    import numpy as np

    from avrcl.io.generate import iter_segments

    count = {"streamlines": 0, "segments": 0}

    def lines() -> Iterator[Any]:
        for chunk in iter_segments(scene, n, seed):
            p0, p1 = chunk["p0"], chunk["p1"]
            # A chunk holds whole lines of the scene, except where a zero-length segment
            # was dropped or the count cut the last line: break where p1 != next p0.
            breaks = np.flatnonzero((p1[:-1] != p0[1:]).any(axis=1)) + 1
            for a, b in zip(np.r_[0, breaks], np.r_[breaks, len(chunk)], strict=True):
                count["streamlines"] += 1
                count["segments"] += int(b - a)
                yield np.concatenate([p0[a:b], p1[b - 1:b]])

    tmp = path.with_suffix(".part.tck")
    lazy = nib.streamlines.LazyTractogram(lambda: lines(), affine_to_rasmm=np.eye(4))
    nib.streamlines.save(lazy, str(tmp))
    os.replace(tmp, path)
    return count


def preset_job(inp: str, out: str, lights: Sequence[str] = (), workdir: str | None = None,
               preset: str = "dark-current", resolution: int = 256) -> Any:
    """The JobSpec of ``avrcl preprocess INP --scene PRESET --resolution R -o OUT``, with
    ``lights`` as ``--light`` takes them (default: the preset's) and ``workdir`` the
    partition's folder (default: beside the output)."""
    from avrcl.jobs.jobfile import job_from_dict, light_table

    scene: dict[str, Any] = {"preset": preset}
    if lights:
        scene["lights"] = [light_table(t) for t in lights]
    job: dict[str, Any] = {"output": out, **({"workdir": workdir} if workdir else {})}
    return job_from_dict({"job": job, "inputs": [{"path": inp}], "scene": scene, "grid": {"resolution": resolution}})


def n_label(n: int) -> str:
    """1000000 -> '1e6'."""
    e = len(str(n)) - 1
    return f"1e{e}" if n == 10**e else f"{n:.3g}"


def copy_tree(dest: Path, parts: Sequence[str] = ("kernels", "service")) -> Path:
    """This working tree's avrcl package under ``dest``, laid out as :func:`extract_commit`
    lays out a commit's (``kernels`` and ``service`` moved into it), uncommitted changes
    included; returns ``dest``. Importing this tree through ``PYTHONPATH=ROOT`` instead
    finds ``avrcl.kernels`` and ``avrcl.service`` through an editable install of another
    checkout, whose kernels then run with this tree's Python."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "avrcl", dest / "avrcl", ignore=ignore)
    for part in parts:
        shutil.copytree(ROOT / part, dest / "avrcl" / part, ignore=ignore)
    return compiled(dest)


def compiled(dest: Path) -> Path:
    """``dest``'s package with its bytecode written, as an installed package has it (pip
    compiles a wheel's modules; ``make`` compiles the editable tree): where
    PYTHONDONTWRITEBYTECODE is set, a tree without it compiles ~90 modules in every
    process of every repeat, ~0.2 s each, which no user's install pays. Returns ``dest``."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(dest / "avrcl")], check=True,
                   stdout=subprocess.DEVNULL)
    return dest


def extract_commit(commit: str, dest: Path, parts: Sequence[str] = ("kernels", "service")) -> Path:
    """The avrcl package of ``commit`` under ``dest``, with the top-level ``parts``
    (``kernels``, ``service``) moved into it as the wheel installs them, importable with
    ``PYTHONPATH=dest`` run from a directory outside the repository; returns ``dest``.
    Both parts by default: that commit's command line registers its service commands,
    and without its own ``avrcl/service`` the editable install's would answer."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "avrcl", *parts], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    for part in parts:
        shutil.move(str(dest / part), str(dest / "avrcl" / part))
    return compiled(dest)


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "--write-tck":
    print(json.dumps(write_tck(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5]))))
