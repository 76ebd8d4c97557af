"""The partitioner's block test per record: the OpenCL kernel against numpy, same run.

On chunks of 2^19 records of the dark-current scene (256^3 and 1024^3 grids, 32^3
blocks: 3 x 3 x 8 and 12 x 12 x 32 blocks), ns per record of:

* ``kernel_count``, ``kernel_gather``: ``kernels/bin.cl`` as built (``AVR_GATHER`` 0 or 1:
  how block_of searches the per-axis thresholds), kernel time from the profiling
  queue, and ``keys()`` as the binner calls it (launch, wait, both keys back);
* ``kernel_fp64_divide``: the rejected alternative, the same kernel deciding in double
  as ``assign_blocks_exact`` does (a vector of double divisions per coordinate);
* ``numpy_assign_blocks``: the host path, :func:`avrcl.partition.assign_blocks_cols`
  (its float32 test, and the float64 path for the few segments near a face). Results
  before 2026-12-20 timed the float32 test alone (a private method), so their
  ``numpy_over_kernel_count`` is a little lower than today's.

Each figure is the median over ``--repeats`` alternating runs, with min and max.
Writes ``results/bin_kernel.json`` and ``.md``.

    python benchmarks/bench_bin_kernel.py [--repeats 15]
    python benchmarks/bench_bin_kernel.py --smoke
"""

from __future__ import annotations

import argparse
import time

import _common as C
import numpy as np

# block_of deciding in double, as the host does: the variant measured and not kept.
_FP64_BLOCK_OF = """
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
inline int8 block_of(float8 x, double org, float inv, int nb, __global const float *t) {
    const double8 q = (convert_double8(x) - org) / EDGE;
    return convert_int8(fmin(fmax(q, 0.0), (double)(nb - 1)));
}
"""


def fp64_source(src: str, grid) -> str:  # type: ignore[no-untyped-def]
    """bin.cl with block_of replaced by the double version: the grid's float64 origin
    and block edge as double literals (the kernel's float32 ones are not exact)."""
    a = src.index("inline int8 block_of(")
    b = src.index("__kernel void block_keys")
    out = src[:a] + _FP64_BLOCK_OF.replace("EDGE", repr(float(grid.block_edge))) + src[b:]
    for k in range(3):
        out = out.replace(f"params[{6 + k}], inv", f"{float(grid.lo[k])!r}, inv")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--segments", type=int, default=10_000_000, help="dataset size the chunk is read from")
    ap.add_argument("--resolutions", type=int, nargs="+", default=[256, 1024],
                    help="grids (32^3 blocks): 3x3x8 and 12x12x32 blocks for the dark-current box")
    a = C.parse_args(ap, {"repeats": 2, "segments": 20000, "resolutions": [64]})

    from bench_partition import input_bounds

    from avrcl.core.grid import Grid
    from avrcl.core.hostmem import aligned_empty

    inp = C.dataset("dark-current", a.segments)
    lo, hi = (np.asarray(x, float) for x in input_bounds(inp))
    # whole work-groups of 64 items x 8 lanes: the raw launches below neither pad nor mask
    n = min(1 << 19, a.segments) // 512 * 512
    src_all = np.load(inp, mmap_mode="r")
    segs = aligned_empty(n, src_all.dtype)
    segs[:] = src_all[:n]
    del src_all
    results, rows = [], []
    for res in a.resolutions:
        grid = Grid.from_bounds(lo, hi, res, 32)
        r = measure(grid, lo, hi, segs, a.repeats)
        r["resolution"] = res
        results.append(r)
        rows += [[res, "x".join(map(str, r["grid_blocks"])), name, s["median"], s["min"], s["max"]]
                 for name, s in r["ns_per_record"].items()]
    out = {"machine": C.machine(), "device": results[0]["device"], "records_per_chunk": n,
           "results": results, "loadavg": C.loadavg()}
    text = C.md_table(["resolution", "blocks", "variant", "ns/record median", "min", "max"], rows)
    C.write_results("bin_kernel", out, text)
    print(text)


def measure(grid, lo: np.ndarray, hi: np.ndarray, segs: np.ndarray, repeats: int) -> dict:  # type: ignore[no-untyped-def]
    """Every variant on one grid, alternating, ``repeats`` times."""
    import pyopencl as cl

    from avrcl.ocl import build, build_options, get_runtime, load_source
    from avrcl.partition import assign_blocks_cols
    from avrcl.partition.bin_kernel import BinKernel

    n = len(segs)
    rt = get_runtime()
    default = BinKernel(rt, grid, lo, hi)
    kernels = {name: BinKernel(rt, grid, lo, hi, gather=gather) for name, gather in (("kernel_count", False),
                                                                                 ("kernel_gather", True))}
    base = kernels["kernel_count"]
    rt = base.rt
    fp64 = None
    if rt.info.fp64 and not base.key64:
        prg = build(rt, fp64_source(load_source("bin.cl"), grid), build_options({"AVR_KEY64": 0, "AVR_GATHER": 0}))
        fp64 = cl.Kernel(prg.program, "block_keys")
    kb = base.key_dtype.itemsize
    buf = cl.Buffer(rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=segs)
    o1 = cl.Buffer(rt.context, cl.mem_flags.WRITE_ONLY, n * kb)
    o2 = cl.Buffer(rt.context, cl.mem_flags.WRITE_ONLY, n * kb)
    glob = -(-(n // 8) // 64) * 64

    def kernel_time(kern) -> float:  # type: ignore[no-untyped-def]
        kern.set_args(buf, np.uint32(n), *base.constant_args, o1, o2)
        ev = cl.enqueue_nd_range_kernel(rt.queue, kern, (glob,), (64,))
        ev.wait()
        return (ev.profile.end - ev.profile.start) * 1e-9

    f = segs.view(np.float32).reshape(n, 8)
    c0, c1 = np.ascontiguousarray(f[:, 0:3].T), np.ascontiguousarray(f[:, 3:6].T)

    def host_time() -> float:
        t0 = time.perf_counter()
        assign_blocks_cols(c0, c1, grid)
        return time.perf_counter() - t0

    def keys_time(k: BinKernel) -> tuple[float, float]:
        t0 = time.perf_counter()
        k.keys(segs)
        return time.perf_counter() - t0, k.last_kernel_seconds

    want = [x.copy() for x in base.keys(segs)]
    for k in kernels.values():
        assert all(np.array_equal(x, y) for x, y in zip(k.keys(segs), want, strict=True))
    if fp64 is not None:
        kernel_time(fp64)
        h = np.empty(n, base.key_dtype)
        cl.enqueue_copy(rt.queue, h, o1)
        assert np.array_equal(h, want[0]), "the fp64 variant must give the same keys"
    times: dict[str, list[float]] = {}
    for _ in range(repeats):
        for name, k in kernels.items():
            call, kern = keys_time(k)
            times.setdefault(name, []).append(kern)
            times.setdefault(name + "_keys_call", []).append(call)
        if fp64 is not None:
            times.setdefault("kernel_fp64_divide", []).append(kernel_time(fp64))
        times.setdefault("numpy_assign_blocks", []).append(host_time())
    res = {name: C.stats([t / n * 1e9 for t in v]) for name, v in times.items()}
    return {"device": rt.info.describe(), "grid_blocks": [int(x) for x in grid.n_blocks], "ns_per_record": res,
            "numpy_over_kernel_count": res["numpy_assign_blocks"]["median"] / res["kernel_count"]["median"],
            "built_variant": "gather" if default.gather else "count"}


if __name__ == "__main__":
    main()
