"""The whole job, and its scaling with the segment count (the paper's Figure 8 remade).

For each size: ``avrcl generate dark-current -n N --seed 1`` (made once, cached under
``$AVRCL_BENCH_DIR``, default /tmp/avrcl-bench), then
``avrcl preprocess IN --scene dark-current --resolution 256 --memory-cap 1GiB
--workers 2 --json`` in a child process: wall time, the partition and voxelize times
it reports, the peak RSS of its largest process and the sampled peak summed over its
process tree (the two workers included), and the store size from ``avrcl info``.
Default settings otherwise (since the trade study: order 6, 2 subdivisions, tolerance
1e-3, float16 values; the preset's headlights select the Funk-Hecke path). The partition folder is removed after each size; stores are
kept with ``--keep-stores`` for ``bench_render.py``. Heavy: each size runs once
unless ``--repeats`` says otherwise. Writes ``results/job.json`` and ``.md``.

    python benchmarks/bench_job.py [--sizes 100000 1000000 10000000] [--keep-stores]
    python benchmarks/bench_job.py --sizes 100000000 --out-name job_1e8   # if `df -h /tmp` allows
    python benchmarks/bench_job.py --smoke                                # 2000 segments, one worker
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time

import _common as C

TARGET_S = 180.0  # the 10M-segment job at 256^3 in under 3 minutes


def store_path(n: int) -> str:
    return str(C.SCRATCH / f"store-dark-current-{n}.avr")


def one(n: int, workers: int, cap: str) -> dict:
    t0 = time.perf_counter()
    inp = C.dataset("dark-current", n)
    gen_s = time.perf_counter() - t0
    out = store_path(n)
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(out + ".parts", ignore_errors=True)
    r = C.run_measured(C.avrcl_cmd("preprocess", str(inp), "--scene", "dark-current", "-o", out,
                                   "--resolution", "256", "--memory-cap", cap, "--workers", str(workers), "--json"))
    rep = json.loads(r["stdout"])
    info = json.loads(C.run_measured(C.avrcl_cmd("info", out, "--json"))["stdout"])
    shutil.rmtree(out + ".parts", ignore_errors=True)
    return {
        "segments": n,
        "input_bytes": inp.stat().st_size,
        "generate_s_if_new": gen_s,
        "wall_s": r["wall_s"],
        "seconds_partition": rep["seconds_partition"],
        "seconds_voxelize": rep["seconds_voxelize"],
        "blocks": rep["blocks"],
        "copies_written": rep["partition"]["copies_written"],
        "max_process_rss_bytes": r["max_process_rss_bytes"],
        "tree_rss_peak_bytes": r["tree_rss_peak_bytes"],
        "store_bytes": info["bytes"],
        "store_voxels": info["voxels"],
        "store_coeffs": info["coeffs"],
        "store_blocks": info["blocks"],
        "loadavg": C.loadavg(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 300_000, 1_000_000, 3_000_000, 10_000_000])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--memory-cap", default="1GiB")
    ap.add_argument("--keep-stores", action="store_true", help="keep the stores for bench_render.py")
    ap.add_argument("--keep-inputs", action="store_true", help="keep generated inputs over 10^7 segments")
    ap.add_argument("--out-name", default="job", help="results/<name>.json")
    a = C.parse_args(ap, {"sizes": [2000], "workers": 1})
    mach = C.machine()
    rows, md = [], []
    for n in a.sizes:
        runs = [one(n, a.workers, a.memory_cap) for _ in range(a.repeats)]
        if not a.keep_stores:
            shutil.rmtree(store_path(n), ignore_errors=True)
        if n > 10_000_000 and not a.keep_inputs:
            (C.SCRATCH / f"dark-current-{n}.npy").unlink(missing_ok=True)
        entry = dict(runs[-1])
        for k in ("wall_s", "seconds_partition", "seconds_voxelize"):
            entry[k] = C.stats([r[k] for r in runs])
        entry["segments_per_s"] = n / entry["wall_s"]["median"]
        entry["store_over_input"] = entry["store_bytes"] / entry["input_bytes"]
        rows.append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)
        md.append([C.n_label(n), entry["wall_s"]["median"], entry["seconds_partition"]["median"],
                   entry["seconds_voxelize"]["median"], entry["max_process_rss_bytes"] / 2**20,
                   entry["tree_rss_peak_bytes"] / 2**20, entry["input_bytes"] / 1e6, entry["store_bytes"] / 1e6,
                   entry["store_voxels"], entry["loadavg"][0]])
    text = C.md_table(["segments", "wall s", "partition s", "voxelize s", "peak RSS MiB (largest process)",
                       "peak RSS MiB (tree)", "input MB", "store MB", "voxels", "load 1 min"], md)
    ten = [r for r in rows if r["segments"] == 10_000_000]
    if ten:
        w = ten[0]["wall_s"]["median"]
        text += f"\n\n10M-segment job: {w:.1f} s wall against the {TARGET_S:.0f} s target: {'met' if w < TARGET_S else 'missed'}.\n"
    C.write_results(a.out_name, {"machine": mach, "scene": "dark-current", "resolution": 256,
                                 "workers": a.workers, "memory_cap": a.memory_cap, "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
