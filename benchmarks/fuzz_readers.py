"""Coverage-guided fuzzing (atheris/libFuzzer) of the native readers, for a bounded time.

Targets: ``npy`` (native segment files, :func:`avrcl.io.npy.read_npy_segments`) and
``npz`` (native polylines, :func:`avrcl.io.polylines.read_npz_polylines`), each read through
:func:`read_chunks` and :func:`validate`, strict or ``skip_invalid`` (the input's first
byte chooses). The oracle is the one of tests/test_fuzz_readers.py: an input loads or
raises :class:`~avrcl.core.errors.InputError` naming the file; anything else is a finding,
and so is an input that takes over ``--per-input-timeout`` s (libFuzzer's -timeout)
or makes the reader trace more than 8 MiB + 16 x its size (tracemalloc, sampled on
every ``--alloc-every``-th input, as tracing slows the fuzzer threefold).

Each target runs in its own process (libFuzzer exits the process when its time is up)
from a seed corpus of valid files; findings are counted by signature (exception type
and the innermost avrcl frame) and continue the run, so one bug does not hide the
next. Output: ``results/fuzz.json`` (per target: executions, libFuzzer's coverage and
feature counts, corpus size, findings with a base64 example) and ``results/fuzz.md``.

    .venv/bin/python benchmarks/fuzz_readers.py --seconds 60    # ~2 min for both targets
    .venv/bin/python benchmarks/fuzz_readers.py --smoke         # 2 s a target

Without atheris (the ``fuzz`` extra) it writes a JSON saying so and exits 0.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402
from _common import ROOT, loadavg, machine, md_table, write_results  # noqa: E402

TARGETS = ("npy", "npz")


# --------------------------------------------------------------------------- child


def _seeds(corpus: Path, target: str) -> None:
    """Small valid files of every flavour the reader accepts, plus one of each refusal."""
    import numpy as np

    from avrcl.core.segments import make_segments
    from avrcl.io.polylines import write_npz_polylines

    rng = np.random.default_rng(1)
    corpus.mkdir(parents=True, exist_ok=True)
    if target == "npy":
        segs = make_segments(rng.random((5, 3)), rng.random((5, 3)), 0.01, rng.integers(0, 3, 5))

        def like(dt: list[tuple[Any, ...]]) -> np.ndarray:
            out = np.zeros(len(segs), dt)
            for name in out.dtype.names:
                out[name] = segs[name]
            return out

        variants = {
            "native": segs,
            "f8": like([("p0", "<f8", 3), ("p1", "<f8", 3), ("radius", "<f8"), ("type", "<i4")]),
            "be": like([("p0", ">f4", 3), ("p1", ">f4", 3), ("radius", ">f4")]),
            "empty": segs[:0],
            "plain": np.zeros(4, np.float32),
        }
        for name, arr in variants.items():
            buf = io.BytesIO()
            np.save(buf, arr)
            (corpus / f"seed-{name}").write_bytes(buf.getvalue())
    else:
        pts = rng.random((9, 3)).astype(np.float32)
        for name, kw in {"scalar": {"radius": 0.1}, "point": {"radius": rng.random(9) + 0.01},
                         "line": {"radius": [0.1, 0.2, 0.3], "type_": np.array([0, 1, 2])},
                         "none": {}}.items():
            off = [0, 4, 9] if name != "line" else [0, 2, 5, 9]
            p = corpus / f"seed-{name}.npz"
            write_npz_polylines(p, pts, off, **kw)
            (corpus / f"seed-{name}").write_bytes(p.read_bytes())
            p.unlink()


def _signature(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "/avrcl/" in f.filename] or frames
    f = ours[-1]
    return f"{type(exc).__name__} at {Path(f.filename).name}:{f.name}:{f.lineno}"


def child(target: str, seconds: int, per_input_timeout: int, alloc_every: int, findings_path: Path,
          corpus: Path) -> None:
    import atheris

    with atheris.instrument_imports(include=["avrcl"]):
        from avrcl.core.errors import InputError
        from avrcl.io.inputs import InputSpec
        from avrcl.io.readers import read_chunks
        from avrcl.io.validate import validate
    import collections
    import tracemalloc
    import warnings

    scratch = Path(tempfile.mkdtemp(prefix=f"fuzz-{target}-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    path = str(scratch / f"input.{target}")
    found: dict[str, dict[str, Any]] = {}
    counter = collections.Counter()
    last_flush = [time.monotonic()]

    def record(sig: str, data: bytes, detail: str) -> None:
        f = found.setdefault(sig, {"signature": sig, "count": 0, "detail": detail,
                                   "example_b64": base64.b64encode(data[:4096]).decode()})
        f["count"] += 1
        if len(data) < len(base64.b64decode(f["example_b64"])):
            f["example_b64"] = base64.b64encode(data).decode()

    def flush() -> None:
        findings_path.write_text(json.dumps({"inputs": counter["inputs"], "loaded": counter["loaded"],
                                             "refused": counter["refused"], "traced": counter["traced"],
                                             "findings": list(found.values())}, indent=1))
        last_flush[0] = time.monotonic()

    def one_input(data: bytes) -> None:
        counter["inputs"] += 1
        with open(path, "wb") as f:
            f.write(data)
        skip = bool(data[:1]) and data[0] & 1 == 1
        trace = counter["inputs"] % alloc_every == 0
        if trace:
            tracemalloc.start()
            counter["traced"] += 1
        try:
            skipped: collections.Counter[str] = collections.Counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for c in read_chunks(InputSpec(path), 64, skip, skipped):
                    validate(c, path, skip_invalid=skip, skipped=skipped)
            counter["loaded"] += 1
        except InputError as exc:
            counter["refused"] += 1
            if not (exc.path == path or exc.path.startswith(path + "[")) or path not in str(exc):
                record("InputError not naming the file", data, str(exc)[:200])
        except Exception as exc:  # a finding: not the project's error type
            record(_signature(exc), data, f"{type(exc).__name__}: {str(exc)[:200]}")
        finally:
            if trace:
                peak = tracemalloc.get_traced_memory()[1]
                tracemalloc.stop()
                if peak > (8 << 20) + 16 * len(data):
                    record("unbounded allocation (traced peak over 8 MiB + 16 x size)", data,
                           f"{peak} bytes traced for {len(data)} bytes of input")
        if time.monotonic() - last_flush[0] > 1.0:
            flush()

    flush()
    atheris.Setup([sys.argv[0], f"-max_total_time={seconds}", f"-timeout={per_input_timeout}",
                   "-rss_limit_mb=4096", "-print_final_stats=1", "-max_len=4096", str(corpus)], one_input)
    import atexit

    atexit.register(flush)
    atheris.Fuzz()


# --------------------------------------------------------------------------- parent


def run_target(target: str, seconds: int, per_input_timeout: int, alloc_every: int) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix=f"fuzz-{target}-"))
    corpus = work / "corpus"
    findings = work / "findings.json"
    _seeds(corpus, target)
    n_seeds = len(list(corpus.iterdir()))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, __file__, "--child", target, "--seconds", str(seconds),
                        "--per-input-timeout", str(per_input_timeout), "--alloc-every", str(alloc_every),
                        "--findings", str(findings), "--corpus", str(corpus)],
                       capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=seconds + 300)
    wall = time.perf_counter() - t0
    log = r.stderr
    cov = re.findall(r"cov: (\d+) ft: (\d+) corp: (\d+)", log)
    execs = re.findall(r"stat::number_of_executed_units: (\d+)", log)
    f = json.loads(findings.read_text()) if findings.exists() else {"findings": []}
    crashed = r.returncode != 0 and not execs
    out = {
        "seconds": seconds,
        "wall_seconds": round(wall, 1),
        "exit_code": r.returncode,
        "executions": int(execs[-1]) if execs else f.get("inputs"),
        "inputs_seen_by_oracle": f.get("inputs"),
        "loaded": f.get("loaded"),
        "refused_with_input_error": f.get("refused"),
        "allocation_checked": f.get("traced"),
        "coverage_edges": int(cov[-1][0]) if cov else None,
        "features": int(cov[-1][1]) if cov else None,
        "corpus_files": int(cov[-1][2]) if cov else None,
        "seed_files": n_seeds,
        "findings": f.get("findings", []),
        # libFuzzer itself stopped on a crash, timeout or OOM (not a Python exception we caught)
        "libfuzzer_abort": crashed or bool(re.search(r"==\d+== ERROR: libFuzzer|Timeout|out-of-memory", log)),
        "log_tail": log[-1500:],
    }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=int, default=60, help="fuzzing time per target")
    p.add_argument("--targets", nargs="+", default=list(TARGETS), choices=TARGETS)
    p.add_argument("--per-input-timeout", type=int, default=10, help="a slower input is a hang")
    p.add_argument("--alloc-every", type=int, default=5, help="trace allocations of every n-th input")
    p.add_argument("--child", choices=TARGETS, help=argparse.SUPPRESS)
    p.add_argument("--findings", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--corpus", type=Path, help=argparse.SUPPRESS)
    a = C.parse_args(p, {"seconds": 2}, argv)
    if a.child:
        child(a.child, a.seconds, a.per_input_timeout, a.alloc_every, a.findings, a.corpus)
        return 0
    try:
        import atheris
    except ImportError as exc:
        why = C.skipped("fuzzing (every target)", f"atheris is not installed ({exc}); pip install atheris")
        write_results("fuzz", {"machine": machine(opencl=False), "targets": {}, "left_out": [why]},
                      "# Fuzzing the native readers (atheris)\n\nLeft out: atheris is not installed.\n")
        return 0

    load0 = loadavg()
    results = {t: run_target(t, a.seconds, a.per_input_timeout, a.alloc_every) for t in a.targets}
    payload = {"benchmark": "fuzz_readers", "atheris": getattr(atheris, "__version__", "?"),
               "machine": machine(opencl=False), "load_before": load0, "load_after": loadavg(),
               "targets": results}
    rows = [[t, r["seconds"], r["executions"], r["coverage_edges"], r["corpus_files"],
             r["refused_with_input_error"], r["loaded"], len(r["findings"]),
             "; ".join(f"{x['signature']} (x{x['count']})" for x in r["findings"]) or "none"]
            for t, r in results.items()]
    md = "# Fuzzing the native readers (atheris)\n\n" + md_table(
        ["target", "s", "executions", "cov edges", "corpus", "InputError", "loaded", "findings", "signatures"],
        rows) + "\n"
    write_results("fuzz", payload, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
