"""A pool worker's fixed costs before its first block, this tree against an earlier commit.

Each measurement is a fresh child process (``--child``) that does what a local pool
worker of ``avrcl preprocess`` does before its first block, timing each step: the
imports (``avrcl.jobs.pipeline``, the voxelizer and the Funk-Hecke kernel module: what
unpickling the worker's initializer and its first task pulls in), the OpenCL runtime
(``get_runtime``: the device and its probe, from the probe's cache), the ``Voxelizer``
for the dark-current scene at 256^3 (the clipper and the lighting kernel, programs from
PoCL's cache, which an untimed warm-up child fills first), and a first one-segment
block. Variants alternate child by child: ``after`` is this tree (a copy in the wheel
layout, ``_common.copy_tree``, uncommitted changes included) and ``before`` the commit
given (``git archive``). Writes ``results/<out-name>.json`` and ``.md``.

    python benchmarks/bench_startup.py --before 716b079 [--repeats 7]
    python benchmarks/bench_startup.py --smoke            # against HEAD, 1 repeat
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as C

STEPS = ("imports", "runtime", "voxelizer", "first_block")


def child() -> None:
    t0 = time.perf_counter()
    import avrcl.jobs.pipeline  # noqa: F401
    import avrcl.voxelize.fh_kernel  # noqa: F401
    from avrcl.core.grid import Grid
    from avrcl.core.segments import make_segments
    from avrcl.io.generate import BOUNDS, suggested_scene
    from avrcl.ocl import get_runtime
    from avrcl.voxelize.voxelizer import Voxelizer

    t1 = time.perf_counter()
    rt = get_runtime(None)
    t2 = time.perf_counter()
    lo, hi = BOUNDS["dark-current"]
    grid = Grid.from_bounds(lo, hi, 256, 32)
    vox = Voxelizer(suggested_scene("dark-current"), grid, rt)
    t3 = time.perf_counter()
    seg = make_segments([grid.lo + 0.25 * grid.h], [grid.lo + 0.5 * grid.h], 0.01 * grid.h)
    vox.coefficients(seg, (0, 0, 0))
    t4 = time.perf_counter()
    print(json.dumps(dict(zip(STEPS, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True))))


def main() -> None:
    if len(sys.argv) == 2 and sys.argv[1] == "--child":
        child()
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", metavar="COMMIT", help="required (with --smoke: HEAD)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out-name", default="startup")
    a = C.parse_args(ap, {"before": "HEAD", "repeats": 1, "out_name": "startup_smoke"})
    if not a.before:
        ap.error("--before COMMIT is required")
    got: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory(prefix="avrcl-startup-") as tmp:
        (Path(tmp) / "before").mkdir()
        (Path(tmp) / "after").mkdir()
        trees = {"before": str(C.extract_commit(a.before, Path(tmp) / "before")),
                 "after": str(C.copy_tree(Path(tmp) / "after"))}
        cwd = tempfile.gettempdir()  # not the repository: PYTHONPATH decides which avrcl runs
        for rep in range(a.repeats + 1):  # the first round fills the caches, untimed
            for variant, tree in trees.items():
                env = {**os.environ, "PYTHONPATH": tree}
                t0 = time.perf_counter()
                out = subprocess.run([C.PYTHON, __file__, "--child"], cwd=cwd, env=env, check=True,
                                     capture_output=True, text=True).stdout
                steps = json.loads(out) | {"process": time.perf_counter() - t0}
                if rep:
                    for k, v in steps.items():
                        got.setdefault(variant, {}).setdefault(k, []).append(v)
    rows = []
    for k in (*STEPS, "process"):
        b, f = C.stats(got["before"][k]), C.stats(got["after"][k])
        rows.append([k, f"{b['median'] * 1e3:.0f} ({b['min'] * 1e3:.0f}-{b['max'] * 1e3:.0f})",
                     f"{f['median'] * 1e3:.0f} ({f['min'] * 1e3:.0f}-{f['max'] * 1e3:.0f})",
                     f"{b['median'] / f['median']:.2f}" if f["median"] > 0 else "-"])
    text = C.md_table(["step", f"before ({a.before}) ms median (min-max)", "after ms", "before/after"], rows)
    text += f"\n\nLoad average now {C.loadavg()}; {a.repeats} fresh processes per variant, alternating.\n"
    C.write_results(a.out_name, {"machine": C.machine(), "before": a.before, "repeats": a.repeats,
                                 "results": {v: {k: C.stats(x) for k, x in g.items()} for v, g in got.items()}},
                    text)
    print(text)


if __name__ == "__main__":
    main()
