"""How long a process takes to end after its work: the ordinary exit (``sys.exit``)
against :func:`avrcl.cli.exit_now`, which the ``avrcl`` console script ends with.

Each measurement is a fresh child process (``--child HOW``) holding what a command
holds at its end: the OpenCL runtime, a Voxelizer for the dark-current scene at 256^3
(its programs, from the caches an untimed first round fills) and ``--megabytes`` of
numpy arrays; it prints the time, flushes, and ends through ``HOW``. This parent reads
that line as soon as it is written and times from it to the child's end (``wait``).
Variants alternate child by child. Writes ``results/<out-name>.json`` and ``.md``.

    python benchmarks/bench_exit.py [--repeats 7] [--megabytes 400]
    python benchmarks/bench_exit.py --smoke            # 1 repeat, 40 MB
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import _common as C

HOWS = ("sys.exit", "exit_now")


def child(how: str, megabytes: int) -> None:
    import numpy as np

    from avrcl.cli import exit_now
    from avrcl.core.grid import Grid
    from avrcl.io.generate import BOUNDS, suggested_scene
    from avrcl.ocl import get_runtime
    from avrcl.voxelize.voxelizer import Voxelizer

    rt = get_runtime(None)
    lo, hi = BOUNDS["dark-current"]
    vox = Voxelizer(suggested_scene("dark-current"), Grid.from_bounds(lo, hi, 256, 32), rt)
    held = [np.ones(megabytes * (1 << 20) // 8 // 16) for _ in range(16)]  # noqa: F841  (held to the end)
    print("done", vox.nch, flush=True)
    if how == "exit_now":
        exit_now(0)
    sys.exit(0)


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        child(sys.argv[2], int(sys.argv[3]))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--megabytes", type=int, default=400)
    ap.add_argument("--out-name", default="exit")
    a = C.parse_args(ap, {"repeats": 1, "megabytes": 40, "out_name": "exit_smoke"})
    got: dict[str, list[float]] = {h: [] for h in HOWS}
    for rep in range(a.repeats + 1):  # the first round fills the caches, untimed
        for how in HOWS if rep % 2 else HOWS[::-1]:
            p = subprocess.Popen([C.PYTHON, os.path.abspath(__file__), "--child", how, str(a.megabytes)],
                                 cwd=tempfile.gettempdir(), stdout=subprocess.PIPE, text=True)
            assert p.stdout is not None
            line = p.stdout.readline()
            t0 = time.perf_counter()
            rest = p.stdout.read()
            rc = p.wait()
            dt = time.perf_counter() - t0
            if rc != 0 or not line.startswith("done") or rest:
                raise SystemExit(f"child {how} ended with {rc}: {line!r} {rest!r}")
            if rep:
                got[how].append(dt)
    s, f = C.stats(got["sys.exit"]), C.stats(got["exit_now"])
    rows = [["end of the work to the end of the process",
             f"{s['median'] * 1e3:.0f} ({s['min'] * 1e3:.0f}-{s['max'] * 1e3:.0f})",
             f"{f['median'] * 1e3:.0f} ({f['min'] * 1e3:.0f}-{f['max'] * 1e3:.0f})",
             f"{s['median'] / f['median']:.1f}" if f["median"] > 0 else "-"]]
    text = C.md_table(["", "sys.exit ms median (min-max)", "exit_now ms", "sys.exit/exit_now"], rows)
    text += (f"\n\nA process holding the OpenCL runtime, a Voxelizer and {a.megabytes} MB of arrays; "
             f"{a.repeats} fresh processes per variant, alternating; load average now {C.loadavg()}.\n")
    C.write_results(a.out_name, {"machine": C.machine(), "repeats": a.repeats, "megabytes": a.megabytes,
                                 "results": {h: C.stats(v) for h, v in got.items()}}, text)
    print(text)


if __name__ == "__main__":
    main()
