"""The local pool's own costs: its workers' start, their first task and the pool's close,
spawned workers against workers forked by the preloading forkserver.

Each measurement is a fresh child process (``--child METHOD``) that makes a
``LocalExecutor(2, 1, cache_dir=None, start_method=METHOD)`` as ``avrcl preprocess``
does (``start()`` on a thread), then times, through public calls only: ``ready``, from
``start()`` until each worker has answered a first task that imports what a voxelizing
worker imports (``avrcl.jobs.pipeline``, the Funk-Hecke kernel module) and resolves the
OpenCL runtime (``get_runtime``, as ``_worker_init`` does); ``close`` (``close()``: the
workers told to stop and joined); and, measured by this parent, the child's whole
wall time (``process``, interpreter start to exit, the forkserver's teardown included)
and its CPU time with its descendants' (the workers are the forkserver's children: a
parent sees their time only when the child waits for its forkserver at exit). The
variants alternate child by child, after an untimed round that fills the caches.
Writes ``results/<out-name>.json`` and ``.md``.

    python benchmarks/bench_pool.py [--repeats 7]
    python benchmarks/bench_pool.py --smoke            # 1 repeat
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import _common as C

METHODS = ("spawn", "forkserver")
STEPS = ("ready", "close")


def _first_task() -> int:
    import avrcl.jobs.pipeline  # noqa: F401
    import avrcl.voxelize.fh_kernel  # noqa: F401
    from avrcl.ocl import get_runtime

    get_runtime(None)
    return os.getpid()


def child(method: str) -> None:
    from avrcl.jobs.executors import LocalExecutor

    ex = LocalExecutor(2, 1, cache_dir=None, start_method=method)
    t0 = time.perf_counter()
    ex.start()
    futs = [ex.submit(_first_task) for _ in range(2)]
    pids = {f.result(timeout=120) for f in futs}
    t1 = time.perf_counter()
    ex.close()
    t2 = time.perf_counter()
    assert len(pids) == 2, pids
    print(json.dumps({"ready": t1 - t0, "close": t2 - t1}))


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        child(sys.argv[2])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out-name", default="pool")
    a = C.parse_args(ap, {"repeats": 1, "out_name": "pool_smoke"})
    got: dict[str, dict[str, list[float]]] = {m: {k: [] for k in (*STEPS, "process", "cpu")} for m in METHODS}
    cwd = tempfile.gettempdir()
    for rep in range(a.repeats + 1):  # the first round fills the caches, untimed
        for method in METHODS if rep % 2 else METHODS[::-1]:
            cpu0 = _children_cpu()
            t0 = time.perf_counter()
            out = subprocess.run([C.PYTHON, os.path.abspath(__file__), "--child", method], cwd=cwd, check=True,
                                 capture_output=True, text=True).stdout
            steps = json.loads(out) | {"process": time.perf_counter() - t0, "cpu": _children_cpu() - cpu0}
            if rep:
                for k, v in steps.items():
                    got[method][k].append(v)
    rows = []
    for k in (*STEPS, "process", "cpu"):
        s, f = C.stats(got["spawn"][k]), C.stats(got["forkserver"][k])
        rows.append([{"cpu": "CPU of the process and its descendants"}.get(k, k),
                     f"{s['median'] * 1e3:.0f} ({s['min'] * 1e3:.0f}-{s['max'] * 1e3:.0f})",
                     f"{f['median'] * 1e3:.0f} ({f['min'] * 1e3:.0f}-{f['max'] * 1e3:.0f})",
                     f"{s['median'] / f['median']:.2f}" if f["median"] > 0 else "-"])
    text = C.md_table(["step", "spawn ms median (min-max)", "forkserver ms", "spawn/forkserver"], rows)
    text += (f"\n\nTwo workers, one PoCL thread each; {a.repeats} fresh processes per variant, alternating; "
             f"load average now {C.loadavg()}.\n")
    C.write_results(a.out_name, {"machine": C.machine(), "repeats": a.repeats,
                                 "results": {m: {k: C.stats(x) for k, x in g.items()} for m, g in got.items()}},
                    text)
    print(text)


if __name__ == "__main__":
    main()
