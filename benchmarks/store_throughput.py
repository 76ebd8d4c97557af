"""Store throughput on a synthetic 256^3 grid (512 blocks of 32^3).

Usage: python benchmarks/store_throughput.py [DIR] [--occupancy 0.125] [--keep 12] [--repeats 3] [--smoke]
Each block: occupancy * 32^3 non-empty voxels, 3 channels, SH order 8 (81 coefficients),
``keep`` kept coefficients per (voxel, channel) on average. Reads are warm-cache (the
files were just written), since dropping the page cache needs root. Each precision is
written, committed, read and verified ``repeats`` times into a fresh store; every rate
is reported as median, min and max over the repeats. Writes ``results/store.json`` and
``.md`` (benchmarks/_common.py's form).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import _common as C
import numpy as np

from avrcl.core.grid import Grid
from avrcl.store import StoreWriter, open_store, write_block

RATES = ("write_MB_s", "write_blocks_s", "read_verify_dense_MB_s", "read_verify_dense_blocks_s",
         "open_mmap_blocks_s", "verify_all_MB_s")


def run(root: Path, precision: str, occupancy: float, keep: int) -> dict:
    grid = Grid((0.0, 0.0, 0.0), 1.0 / 256, (256, 256, 256), 32)
    nch, order = 3, 8
    nc = (order + 1) ** 2
    rng = np.random.default_rng(1)
    n = int(occupancy * 32**3)
    vox = np.sort(rng.choice(32**3, n, replace=False)).astype(np.uint32)
    counts = rng.integers(1, 2 * keep, size=n * nch)
    offsets = np.zeros(n * nch + 1, np.uint32)
    np.cumsum(counts, out=offsets[1:])
    lm = np.concatenate([np.sort(rng.choice(nc, c, replace=False)) for c in counts]).astype(np.uint16)
    base = rng.normal(size=len(lm)).astype(np.float32)
    w = StoreWriter.create(root, [grid], ["lines"], ["area", "colour_area", "optical_depth"], order, precision)
    keys = [(i, j, k) for k in range(8) for j in range(8) for i in range(8)]
    t0 = time.perf_counter()
    recs = [write_block(root, 0, 0, b, vox, offsets, lm, base + np.float32(bi), precision, nch=nch)
            for bi, b in enumerate(keys)]
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    w.commit(recs)
    t_commit = time.perf_counter() - t0
    nbytes = sum(r.bytes for r in recs)
    s = open_store(root)
    t0 = time.perf_counter()
    for r in recs:
        s.read_block(r, verify=True).dense()
    t_read_dense = time.perf_counter() - t0
    t0 = time.perf_counter()
    for r in recs:
        b = s.read_block(r, verify=False)
        float(np.asarray(b.value[-1]))  # touch: mapping only, the rest stays on disk
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    chk = s.check("sha256")
    t_verify = time.perf_counter() - t0
    assert chk.clean
    got = s.read_block(recs[5]).values_float32()
    ref = base + np.float32(5)
    rel = np.abs(got.astype(np.float64) - ref) / np.abs(ref)
    mb = nbytes / 1e6
    return {
        "precision": precision,
        "blocks": len(recs),
        "voxels_per_block": n,
        "coeffs_per_block": len(lm),
        "store_MB": round(mb, 1),
        "write_s": round(t_write, 3),
        "write_MB_s": round(mb / t_write, 1),
        "write_blocks_s": round(len(recs) / t_write, 1),
        "commit_s": round(t_commit, 3),
        "read_verify_dense_MB_s": round(mb / t_read_dense, 1),
        "read_verify_dense_blocks_s": round(len(recs) / t_read_dense, 1),
        "open_mmap_blocks_s": round(len(recs) / t_open, 1),
        "verify_all_MB_s": round(mb / t_verify, 1),
        "value_rel_err_rms": float(np.sqrt(np.mean(rel**2))),
        "value_rel_err_max": float(rel.max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", nargs="?", default=None)
    ap.add_argument("--occupancy", type=float, default=0.125)
    ap.add_argument("--keep", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    a = C.parse_args(ap, {"repeats": 1, "keep": 2, "occupancy": 0.01})
    mach = C.machine(opencl=False)
    base = Path(a.dir or tempfile.mkdtemp(prefix="avrcl-bench-"))
    out, md = [], []
    for precision in ("float32", "float16"):
        runs = []
        for _ in range(a.repeats):
            root = base / f"bench-{precision}.avr"
            shutil.rmtree(root, ignore_errors=True)
            runs.append(run(root, precision, a.occupancy, a.keep))
            shutil.rmtree(root, ignore_errors=True)
        entry = {k: v for k, v in runs[0].items() if k not in RATES and not k.endswith("_s")}
        entry.update({k: C.stats([r[k] for r in runs]) for k in RATES})
        entry["commit_s"] = C.stats([r["commit_s"] for r in runs])
        entry["loadavg"] = C.loadavg()
        out.append(entry)
        md.append([precision, entry["store_MB"], *(entry[k]["median"] for k in RATES)])
    if a.dir is None:
        shutil.rmtree(base, ignore_errors=True)
    text = C.md_table(["precision", "store MB", *RATES], md)
    C.write_results("store", {"machine": mach, "grid": "256^3, 512 blocks of 32^3", "occupancy": a.occupancy,
                              "keep": a.keep, "results": out}, text)
    print(text)


if __name__ == "__main__":
    main()
