"""Open a store -> first 512x512 image (issue 8), in a fresh process and warm, before vs after.

Every measurement runs in a child process (``--child STORE``), one at a time: the child
imports avrcl and creates the OpenCL runtime (``import_ms``), then times
``open_store`` -> ``Renderer(...).render(None, RenderSettings())`` -> image in hand
``1 + --warm`` times, each with a new store object and renderer. The first is the
*fresh* figure (first in the process: kernels fetched from PoCL's cache, fresh memory;
the store's files are in the page cache from earlier runs), the others are *warm*.
``process_s`` is the child's whole wall time, interpreter start to exit, which is about
what ``avrcl render STORE -o x.png`` costs. Stage times are the renderer's own
(``load_ms``: read, verify, tables, upload; ``evaluate_ms``; ``raycast_ms``).

Variants: ``after`` is this source tree (run from a copy in the wheel layout,
``_common.copy_tree``, uncommitted changes included, so that its own kernels are built
whatever editable install the interpreter has); ``before`` (with ``--before COMMIT``) is the
avrcl package of that commit, extracted with ``git archive`` into a temporary folder
(its ``kernels/`` placed as ``avrcl/kernels``, so that nothing of this tree is imported)
and run the same way, alternating with ``after``. The first image of each child is hashed:
``identical_images`` says whether both variants drew the same bytes. ``--no-verify``
also measures without the blocks' sha256 check. ``--cold`` gives every child a fresh,
empty ``POCL_CACHE_DIR`` (PoCL's kernel cache, and avrcl's program binaries under it),
so that its first image includes building every kernel: the cold-cache figure (issue 18);
there a warm image can be drawn by the scalar ray caster while the packets still compile
(``Renderer.compile_behind``). ``--frames N``: after its last image each child waits for
any such compile (``Renderer.finish_compiling``) and renders N frames more from the same
renderer, the view turning through ``bench_render.DIRECTIONS``: the frame time once the
region is loaded, per stage, and with ``--before`` the ratio before/after frame by frame
(the two children of a pair seeing the same directions) and whether the frames of both
variants are the same bytes.

Build the stores first, e.g. ``avrcl generate spirals -n 1000000 --seed 1 -o s.npy``
then ``avrcl preprocess s.npy --scene spirals --workers 2 -o s1m.avr`` (and likewise
dark-current). Writes ``results/render_load.json`` and ``.md``::

    python benchmarks/bench_render_load.py STORE... [--repeats 5] [--warm 3] [--before 72ce41b] [--cold] [--frames 10]
    python benchmarks/bench_render_load.py --smoke     # makes a 2000-segment store; no STORE needed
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


def child(store: str, warm: int, verify: bool, frames: int = 0) -> None:
    """One process: import, then open -> first image ``1 + warm`` times, then ``frames``
    frames of the last renderer from bench_render's view directions; prints JSON."""
    import hashlib

    t0 = time.perf_counter()
    import avrcl.render as render_mod
    from avrcl.ocl import get_runtime
    from avrcl.render import Renderer, RenderSettings
    from avrcl.store import open_store

    rt = get_runtime()
    import_ms = (time.perf_counter() - t0) * 1e3
    runs, digest = [], None
    for i in range(1 + warm):
        t = time.perf_counter()
        r = Renderer(open_store(store), rt, verify=verify)
        res = r.render(None, RenderSettings())
        runs.append({"open_to_image_ms": (time.perf_counter() - t) * 1e3, **res.timings})
        if i == 0:
            digest = hashlib.sha256(res.image.tobytes()).hexdigest()
        if i < warm:
            del r, res
    from bench_render import DIRECTIONS

    settings, shown, frame_digests = RenderSettings(), [], []
    if frames and hasattr(r, "finish_compiling"):  # the frames' kernels, not a cold cache's first ones
        r.finish_compiling()  # (Renderer.compile_behind; a "before" commit may have neither)
    for i in range(frames):  # the region loaded: what turning the view costs
        cam = r.default_camera(settings, 512, 512, direction=DIRECTIONS[(i + 1) % len(DIRECTIONS)])
        t = time.perf_counter()
        res = r.render(cam, settings)
        shown.append({"frame_ms": (time.perf_counter() - t) * 1e3, **res.timings})
        if i < len(DIRECTIONS):
            frame_digests.append(hashlib.sha256(res.image.tobytes()).hexdigest())
    print(json.dumps({"import_ms": import_ms, "runs": runs, "image_sha256": digest, "frames": shown,
                      "frame_sha256": frame_digests, "render_module": render_mod.__file__}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stores", nargs="*")
    ap.add_argument("--repeats", type=int, default=5, help="child processes per store and variant")
    ap.add_argument("--warm", type=int, default=3, help="warm renders per child after the first")
    ap.add_argument("--before", metavar="COMMIT", help="also measure the avrcl of this commit")
    ap.add_argument("--no-verify", action="store_true", help="also measure without sha256 verification")
    ap.add_argument("--cold", action="store_true", help="a fresh, empty POCL_CACHE_DIR for every child")
    ap.add_argument("--frames", type=int, default=0,
                    help="also time this many frames per child after its last image (the view turning)")
    ap.add_argument("--out-name", default="render_load")
    ap.add_argument("--child", metavar="STORE", help=argparse.SUPPRESS)
    ap.add_argument("--child-no-verify", action="store_true", help=argparse.SUPPRESS)
    import _common as C  # after PYTHONPATH: its tree is appended last, so a child's --before tree wins

    a = C.parse_args(ap, {"repeats": 1, "warm": 1, "frames": 2})
    if a.child:
        child(a.child, a.warm, not a.child_no_verify, a.frames)
        return
    if C.SMOKE and not a.stores:
        from bench_job import one, store_path

        one(2000, 1, "1GiB")
        a.stores = [store_path(2000)]
    if not a.stores:
        ap.error("name at least one store")

    mach = C.machine()
    with tempfile.TemporaryDirectory(prefix="avrcl-before-") as tmp:
        trees = {"after": str(C.copy_tree(Path(tmp) / "after"))}
        if a.before:
            (Path(tmp) / "before").mkdir()
            C.extract_commit(a.before, Path(tmp) / "before")
            trees = {"before": str(Path(tmp) / "before"), **trees}
        verifies = [True, False] if a.no_verify else [True]
        results, rows, frame_rows = [], [], []
        for store in a.stores:
            for verify in verifies:
                got: dict[str, list[dict]] = {v: [] for v in trees}
                for _ in range(a.repeats):
                    for variant, tree in trees.items():  # alternate, so drifts in load hit both
                        env = {**os.environ, "PYTHONPATH": tree}
                        if a.cold:
                            env["POCL_CACHE_DIR"] = tempfile.mkdtemp(prefix="pocl-cold-", dir=tmp)
                        cmd = [C.PYTHON, __file__, "--child", store, "--warm", str(a.warm),
                               "--frames", str(a.frames)]
                        if not verify:
                            cmd.append("--child-no-verify")
                        r = C.run_measured(cmd, cwd=tempfile.gettempdir(), env=env)
                        out = json.loads(r["stdout"].strip().splitlines()[-1])
                        assert Path(out["render_module"]).resolve().is_relative_to(Path(tree).resolve()), out
                        got[variant].append({**out, "process_s": r["wall_s"],
                                             "peak_rss_bytes": r["max_process_rss_bytes"]})
                for variant, children in got.items():
                    fresh = [c["runs"][0] for c in children]
                    warm = [w for c in children for w in c["runs"][1:]]

                    def st(runs: list[dict], key: str) -> dict | None:
                        vals = [x[key] for x in runs if key in x]
                        return C.stats(vals) if vals else None

                    entry = {
                        "store": store, "variant": variant, "verify": verify,
                        "fresh_open_to_image_ms": st(fresh, "open_to_image_ms"),
                        "warm_open_to_image_ms": st(warm, "open_to_image_ms"),
                        "fresh_stages_ms": {k: st(fresh, k) for k in ("load_ms", "evaluate_ms", "raycast_ms")},
                        "warm_stages_ms": {k: st(warm, k) for k in ("load_ms", "evaluate_ms", "raycast_ms")},
                        "import_ms": C.stats([c["import_ms"] for c in children]),
                        "process_s": C.stats([c["process_s"] for c in children]),
                        "peak_rss_bytes": max(c["peak_rss_bytes"] for c in children),
                        "image_sha256": sorted({c["image_sha256"] for c in children}),
                        "frame_ms": st([f for c in children for f in c["frames"]], "frame_ms"),
                        "frame_stages_ms": {k: st([f for c in children for f in c["frames"]], k)
                                            for k in ("evaluate_ms", "raycast_ms", "evaluate_kernel_ms",
                                                      "raycast_kernel_ms")},
                        "frame_sha256": sorted({"/".join(c["frame_sha256"]) for c in children}),
                        "loadavg": C.loadavg(),
                    }
                    results.append(entry)
                    f, w = entry["fresh_open_to_image_ms"], entry["warm_open_to_image_ms"]
                    rows.append([Path(store).name, variant, "sha256" if verify else "no",
                                 f"{f['median']:.0f} ({f['min']:.0f}-{f['max']:.0f})",
                                 f"{w['median']:.0f} ({w['min']:.0f}-{w['max']:.0f})" if w else "-",
                                 entry["fresh_stages_ms"]["load_ms"]["median"],
                                 entry["fresh_stages_ms"]["evaluate_ms"]["median"],
                                 entry["fresh_stages_ms"]["raycast_ms"]["median"],
                                 entry["process_s"]["median"], entry["peak_rss_bytes"] / 2**20])
                    if entry["frame_ms"]:
                        fr, rc = entry["frame_ms"], entry["frame_stages_ms"]["raycast_kernel_ms"]
                        frame_rows.append([Path(store).name, variant, f"{fr['median']:.1f} ({fr['min']:.1f}-{fr['max']:.1f})",
                                           entry["frame_stages_ms"]["evaluate_ms"]["median"],
                                           f"{rc['median']:.1f} ({rc['min']:.1f}-{rc['max']:.1f})"])
                    print(json.dumps(entry), file=sys.stderr, flush=True)
                if a.before:
                    same = got["before"][0]["image_sha256"] == got["after"][0]["image_sha256"]
                    same_frames = got["before"][0]["frame_sha256"] == got["after"][0]["frame_sha256"]
                    results.append({"store": store, "verify": verify, "identical_images": same,
                                    "identical_frames": same_frames})
                    if a.frames:
                        ratios = [b["frame_ms"] / f["frame_ms"] for cb, ca in zip(got["before"], got["after"], strict=True)
                                  for b, f in zip(cb["frames"], ca["frames"], strict=True)]
                        kr = [b["raycast_kernel_ms"] / f["raycast_kernel_ms"]
                              for cb, ca in zip(got["before"], got["after"], strict=True)
                              for b, f in zip(cb["frames"], ca["frames"], strict=True)]
                        results[-1] |= {"frame_before_over_after": C.stats(ratios),
                                        "raycast_kernel_before_over_after": C.stats(kr)}
                        frame_rows.append([Path(store).name, "before / after, frame by frame",
                                           f"{C.stats(ratios)['median']:.2f}", "",
                                           f"{C.stats(kr)['median']:.2f} (identical frames: {same_frames})"])
    text = C.md_table(["store", "variant", "verify", "fresh open->image ms median (min-max)",
                       "warm open->image ms median (min-max)", "fresh load ms", "fresh evaluate ms",
                       "fresh raycast ms", "process s", "peak RSS MiB"], rows)
    same = [f"{Path(r['store']).name}: {'identical' if r['identical_images'] else 'DIFFERENT'}"
            for r in results if "identical_images" in r]
    if same:
        text += "\n\nFirst image, before vs after: " + ", ".join(same) + "\n"
    if frame_rows:
        text += f"\n\n{a.frames} frames a child after its last image, the view turning:\n\n" + C.md_table(
            ["store", "variant", "frame ms median (min-max)", "evaluate ms", "ray-cast kernel ms median (min-max)"],
            frame_rows)
    before = a.before and subprocess.run(["git", "-C", str(C.ROOT), "rev-parse", "--short", a.before],
                                         capture_output=True, text=True).stdout.strip() or a.before
    C.write_results(a.out_name, {"machine": mach, "before": before, "repeats": a.repeats, "warm": a.warm,
                                 "cold_kernel_cache": a.cold,
                                 "image": [512, 512], "results": results}, text)
    print(text)


if __name__ == "__main__":
    main()
