"""Truncation, packing and store writes of every block of a job, this tree against an earlier commit.

The voxelize stage's host steps after the lighting kernel: ``truncate_block`` and
``pack_coefficients`` (this tree: ``truncate_pack``, the two fused chunk by chunk) and
``write_block``. Once, with this tree, the dark-current input (``_common.dataset``,
default scene: headlights, Funk-Hecke, float16 store) is partitioned at 256^3 and every
block's summed coefficients are computed as ``write_block_files`` computes them and
saved under the scratch folder. Then a child process of each variant (this tree from a
copy in the wheel layout, ``--before COMMIT`` extracted with ``git archive``; as in
``bench_before_after.py``) loads them all and runs the three steps over every block
``--passes`` times, timing each step (wall, summed over the blocks); the variants
alternate round by round so that drifts in the machine's load hit both. Each pass
writes a fresh store folder (a tree with ``truncate_pack`` reports it as ``pack_s``, ``truncate_s`` 0;
``truncate_pack_s`` compares); the block files' sha256 (in path order) must agree
between the variants. Writes ``results/<--out-name>.json`` and ``.md``.

    python benchmarks/bench_truncate_pack.py --before c5f873e [--segments 10000000] [--rounds 4] [--passes 2]
    python benchmarks/bench_truncate_pack.py --before c5f873e --light sun:0.3,-0.5,0.8   # the sampled path's layout
    python benchmarks/bench_truncate_pack.py --smoke      # 3000 segments against HEAD, seconds
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import _common as C

HERE = Path(__file__).resolve().parent


def capture(inp: str, folder: str, lights: list[str]) -> None:
    """Child: every block's (ids, coefficients) per line type, as write_block_files sums them."""
    import numpy as np

    from avrcl.jobs.pipeline import partition_job
    from avrcl.ocl import get_runtime
    from avrcl.partition import open_partition
    from avrcl.voxelize.block import VOXELIZE_CHUNK, BlockSums
    from avrcl.voxelize.voxelizer import voxelizer_for

    d = Path(folder)
    job = C.preset_job(inp, str(d / "unused.avr"), lights)
    partition_job(job)
    man = open_partition(job.workdir)
    vox = voxelizer_for(job.scene, man.grid, get_runtime())
    cols = np.array([] if vox.coeff_cols is None else vox.coeff_cols, dtype=np.int64)
    np.save(d / "columns.npy", cols)
    ntypes = len(job.scene.line_types)
    for info in man.blocks:
        sums = [BlockSums() for _ in range(ntypes)]
        wanted = [t for t in range(ntypes) if info.counts_by_type.get(t, 0) > 0]
        for chunk in man.iter_block(info, VOXELIZE_CHUNK):
            for t in wanted:
                mine = chunk[chunk["type"] == t]
                if len(mine):
                    sums[t].add(*vox.coefficients(mine, info.key))
        for t in wanted:
            if sums[t].ids is not None:
                x, y, z = info.key
                np.savez(d / f"blk_{t}_{x}_{y}_{z}.npz", ids=sums[t].ids, coeffs=sums[t].total)
    print(json.dumps({"method": vox.method, "nch": vox.nch, "precision": job.scene.precision}))


def time_steps(inp: str, folder: str, passes: int, lights: list[str]) -> None:
    """Child: the three steps over every captured block, ``passes`` times."""
    import numpy as np

    from avrcl.store import pack_coefficients, write_block
    from avrcl.voxelize import block as B

    d = Path(folder)
    scene = C.preset_job(inp, str(d / "unused.avr"), lights).scene
    cols = np.load(d / "columns.npy")
    cols = None if len(cols) == 0 else cols
    blocks = []
    for p in sorted(d.glob("blk_*.npz")):
        t, x, y, z = (int(v) for v in p.stem.split("_")[1:])
        with np.load(p) as f:
            blocks.append((t, (x, y, z), f["ids"], f["coeffs"]))
    fused = hasattr(B, "truncate_pack")
    got: dict[str, list] = {"truncate_s": [], "pack_s": [], "truncate_pack_s": [], "write_s": [], "all_s": [],
                            "digest": []}
    for _ in range(passes):
        out = d / "store"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        tr = pk = wr = 0.0
        for t, key, ids, coeffs in blocks:
            t0 = time.perf_counter()
            if fused:
                packed = B.truncate_pack(ids, coeffs, scene, cols)
                t1 = t0
            else:
                mask = B.truncate_block(coeffs, scene)
                t1 = time.perf_counter()
                packed = pack_coefficients(ids, coeffs, mask, cols)
            t2 = time.perf_counter()
            write_block(out, 0, t, key, ids, *packed, scene.precision, durable=False)
            t3 = time.perf_counter()
            tr, pk, wr = tr + (t1 - t0), pk + (t2 - t1), wr + (t3 - t2)
        h = hashlib.sha256()
        for p in sorted(out.rglob("*.npz")):
            h.update(str(p.relative_to(out)).encode())
            h.update(p.read_bytes())
        for k, v in (("truncate_s", tr), ("pack_s", pk), ("truncate_pack_s", tr + pk), ("write_s", wr),
                     ("all_s", tr + pk + wr)):
            got[k].append(v)
        got["digest"].append(h.hexdigest())
    shutil.rmtree(d / "store", ignore_errors=True)
    print(json.dumps({"fused": fused, "blocks": len(blocks), "voxels": int(sum(len(b[2]) for b in blocks)), **got}))


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--capture-child":
        return capture(sys.argv[2], sys.argv[3], json.loads(sys.argv[4]))
    if len(sys.argv) > 1 and sys.argv[1] == "--time-child":
        return time_steps(sys.argv[2], sys.argv[3], int(sys.argv[4]), json.loads(sys.argv[5]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", metavar="COMMIT", help="required (with --smoke: HEAD)")
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--rounds", type=int, default=4, help="alternating rounds (one child per variant each)")
    ap.add_argument("--passes", type=int, default=2, help="passes over every block per child")
    ap.add_argument("--light", action="append", default=[], metavar="TEXT",
                    help="the scene's lights as `avrcl preprocess --light` takes them (default: the preset's "
                         "headlight); sun:X,Y,Z gives the full layout of the sampled path")
    ap.add_argument("--out-name", default="truncate_pack")
    a = C.parse_args(ap, {"before": "HEAD", "segments": 3000, "rounds": 1, "passes": 1})
    if not a.before:
        ap.error("--before COMMIT is required")
    mach = C.machine()
    inp = str(C.dataset("dark-current", a.segments))
    C.SCRATCH.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="avrcl-tp-") as tmp, \
            tempfile.TemporaryDirectory(prefix="tp-blocks-", dir=C.SCRATCH) as blocks:
        (Path(tmp) / "before").mkdir()
        trees = {"before": str(C.extract_commit(a.before, Path(tmp) / "before")),
                 "after": str(C.copy_tree(Path(tmp) / "after"))}
        cwd = tempfile.gettempdir()  # not the repository: PYTHONPATH decides which avrcl runs
        env = {**os.environ, "PYTHONPATH": trees["after"]}
        info = json.loads(C.run_measured([C.PYTHON, str(Path(__file__).resolve()), "--capture-child", inp, blocks,
                                          json.dumps(a.light)],
                                         cwd=cwd, env=env)["stdout"])
        got: dict[str, dict[str, list]] = {v: {} for v in trees}
        counts = {}
        for _ in range(a.rounds):
            for variant, tree in trees.items():
                env = {**os.environ, "PYTHONPATH": tree}
                r = json.loads(C.run_measured([C.PYTHON, str(Path(__file__).resolve()), "--time-child", inp, blocks,
                                               str(a.passes), json.dumps(a.light)], cwd=cwd, env=env)["stdout"])
                counts = {"blocks": r["blocks"], "voxels": r["voxels"]}
                for k, v in r.items():
                    if isinstance(v, list):
                        got[variant].setdefault(k, []).extend(v)
    entry: dict = {"segments": a.segments, "lights": a.light, **info, **counts, "loadavg": C.loadavg()}
    for variant, g in got.items():
        entry[variant] = {k: C.stats(v) for k, v in g.items() if k != "digest"}
        entry[variant]["store_sha256"] = sorted(set(g["digest"]))
    entry["same_stores"] = entry["before"]["store_sha256"] == entry["after"]["store_sha256"]
    for k in ("truncate_pack_s", "write_s", "all_s"):
        entry[f"speedup_{k}"] = entry["before"][k]["median"] / entry["after"][k]["median"]
    print(json.dumps(entry), file=sys.stderr, flush=True)

    def cell(variant: str, k: str) -> str:
        s = entry[variant][k]
        return f"{s['median']:.3f} ({s['min']:.3f}-{s['max']:.3f})"

    md = [[label, cell("before", k), cell("after", k), f"{entry[f'speedup_{k}']:.2f}x"]
          for k, label in (("truncate_pack_s", "truncate + pack"), ("write_s", "store writes"),
                           ("all_s", "all three"))]
    lit = f" under {', '.join(a.light)} ({info['method']}, {info['nch']} channels)" if a.light else ""
    text = (f"{a.segments} dark-current segments{lit}, {counts.get('blocks')} block files, {counts.get('voxels')} voxels; "
            f"before {a.before}; {a.rounds} alternating rounds x {a.passes} passes; seconds summed over the blocks, "
            f"median (min-max). Stores byte-identical: {entry['same_stores']}.\n\n"
            + C.md_table(["step", "before s", "after s", "speedup"], md))
    C.write_results(a.out_name, {"machine": mach, "before": a.before, "rounds": a.rounds, "passes": a.passes,
                                 "results": [entry]}, text)
    print(text)


if __name__ == "__main__":
    main()
