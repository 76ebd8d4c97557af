"""Preprocessing from 10^7 to 10^9 segments: is the time linear, the memory bounded, the disk said?

Input: the dark-current scene written as an MRtrix ``.tck`` (``_common.tck_dataset``; 12
bytes a point, a third of the 32-byte ``.npy`` records: at 10^9 segments 12 GB instead
of 32), streamed so that no size is ever held in memory. Each size runs once, as a user would::

    avrcl preprocess X.tck --radius R --resolution 256 --memory-cap 1GiB --workers 2 --json

with R the scene's radius at that size (``avrcl.io.generate.radius_for``). Recorded per
size: wall and CPU seconds, the partition and voxelize stages (the job report), the
largest process's peak RSS and the process tree's, the working folder's peak size on
disk (``STORE.parts``, sampled every 0.5 s), the input's and the store's sizes, and the
seconds per million segments against the smallest size's (linearity: 1.0 is linear).
A size whose input, blocks and store would not fit in the free disk space (with 5 GB
to spare) is left out with that reason.

    python benchmarks/bench_scale.py                          # 10^7, 10^8, 10^9 (~30 min, ~50 GB)
    python benchmarks/bench_scale.py --sizes 10000000 100000000
    python benchmarks/bench_scale.py --smoke                  # seconds: the script still runs
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import _common as C

#: Disk per segment: the .tck (12 B a point, ~1 point a segment) and the block files
#: (32-byte records, plus the copies of segments that cross a block face: measured
#: 1.02-1.05 at 256^3 on this scene; 1.1 assumed).
TCK_BYTES, BLOCK_BYTES = 12.2, 32 * 1.1
SPARE = 5e9


class DiskPeak:
    """The largest total size of the files under ``root`` seen while running (bytes)."""

    def __init__(self, root: Path, every: float = 0.5) -> None:
        self.root, self.every, self.peak = root, every, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _size(self) -> int:
        total = 0
        for dirpath, _dirs, files in os.walk(self.root):
            for f in files:
                try:
                    total += os.stat(os.path.join(dirpath, f)).st_blocks * 512
                except FileNotFoundError:
                    pass
        return total

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            self.peak = max(self.peak, self._size())

    def __enter__(self) -> DiskPeak:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def tree_bytes(root: Path) -> int:
    return sum(os.stat(os.path.join(d, f)).st_blocks * 512 for d, _s, fs in os.walk(root) for f in fs)


def one_size(n: int, a: argparse.Namespace) -> dict:
    from avrcl.io.generate import radius_for

    C.SCRATCH.mkdir(parents=True, exist_ok=True)
    tck = C.SCRATCH / f"{a.scene}-{n}.tck"
    store = C.SCRATCH / f"scale-{n}.avr"
    parts = Path(str(store) + ".parts")
    for p in (store, parts):
        shutil.rmtree(p, ignore_errors=True)
    need = (0 if tck.exists() else TCK_BYTES * n) + BLOCK_BYTES * n + SPARE
    free = shutil.disk_usage(C.SCRATCH).free
    if need > free:
        return {"segments": n} | C.skipped(f"{C.n_label(n)} segments",
                                           f"needs ~{C.human_bytes(need)} of disk, {C.human_bytes(free)} free")
    made = None
    if not tck.exists():
        t0 = time.perf_counter()
        C.tck_dataset(a.scene, n, a.seed)
        made = {"seconds": time.perf_counter() - t0}
    radius = radius_for(a.scene, n)
    cmd = C.avrcl_cmd("preprocess", str(tck), "--radius", repr(radius), "--resolution", str(a.resolution),
                      "--memory-cap", a.memory_cap, "--workers", str(a.workers), "-o", str(store), "--json")
    with DiskPeak(parts) as disk:
        r = C.run_measured(cmd)
    rep = json.loads(r["stdout"])
    row = {
        "segments": n, "radius": radius, "input_bytes": tck.stat().st_size, "input_made": made,
        "wall_s": r["wall_s"], "cpu_s": r["cpu_s"],
        "seconds_partition": rep["seconds_partition"], "seconds_voxelize": rep["seconds_voxelize"],
        "blocks": rep["blocks"], "max_process_rss_bytes": r["max_process_rss_bytes"],
        "tree_rss_peak_bytes": r["tree_rss_peak_bytes"], "parts_peak_bytes": disk.peak,
        "store_bytes": tree_bytes(store), "loadavg": C.loadavg(),
    }
    print(f"{C.n_label(n)}: {row['wall_s']:.1f} s wall (partition {row['seconds_partition']:.1f}, voxelize "
          f"{row['seconds_voxelize']:.1f}), largest process {C.human_bytes(row['max_process_rss_bytes'])}, "
          f"parts {C.human_bytes(disk.peak)}", file=sys.stderr)
    shutil.rmtree(store, ignore_errors=True)
    if not a.keep_inputs and n > 10**7:
        tck.unlink(missing_ok=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10**7, 10**8, 10**9])
    ap.add_argument("--scene", default="dark-current")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--memory-cap", default="1GiB")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep-inputs", action="store_true", help="keep the .tck inputs over 10^7 segments")
    ap.add_argument("--out-name", default="scale", help="results/<name>.json")
    a = C.parse_args(ap, {"sizes": [20_000, 60_000], "resolution": 32, "out_name": "scale_smoke"}, argv)
    # Untimed: PoCL's kernel cache (a first build takes seconds) and the imports' pages.
    warm = argparse.Namespace(**(vars(a) | {"keep_inputs": True}))
    one_size(20_000, warm)
    rows = [one_size(n, a) for n in sorted(a.sizes)]
    ran = [r for r in rows if "wall_s" in r]
    base = ran[0]["wall_s"] / ran[0]["segments"] if ran else None
    for r in ran:
        r["seconds_per_million"] = r["wall_s"] / r["segments"] * 1e6
        r["per_segment_vs_smallest"] = r["wall_s"] / r["segments"] / base
    table = C.md_table(
        ["segments", "wall s", "partition s", "voxelize s", "s / 10^6", "vs smallest", "largest process",
         "tree", "input", "parts peak", "store"],
        [[C.n_label(r["segments"]), f"{r['wall_s']:.1f}", f"{r['seconds_partition']:.1f}",
          f"{r['seconds_voxelize']:.1f}", f"{r['seconds_per_million']:.3f}", f"{r['per_segment_vs_smallest']:.2f}",
          C.human_bytes(r["max_process_rss_bytes"]), C.human_bytes(r["tree_rss_peak_bytes"]),
          C.human_bytes(r["input_bytes"]), C.human_bytes(r["parts_peak_bytes"]), C.human_bytes(r["store_bytes"])]
         for r in ran])
    left = [r for r in rows if "left_out" in r]
    md = f"# {a.out_name}\n\n{table}\n" + "".join(f"\nLeft out: {r['left_out']} ({r['reason']})\n" for r in left)
    out = C.write_results(a.out_name, {"machine": C.machine(), "args": vars(a) | {"out_dir": str(a.out_dir)},
                                       "rows": rows}, md)
    print(md)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
