"""avrcl against its peers on one tractogram: MRtrix3's ``tckmap -tod`` and VTK line rendering.

Input: the dark-current scene (``_common.dataset``) written as an MRtrix ``.tck``
(one streamline per generated line: consecutive segments sharing an end point are
one polyline; float32 points, the world frame; written once with nibabel and kept
under ``$AVRCL_BENCH_DIR``). The same file goes to every program, and the segment
count each reports is recorded.

Preprocessing, each in a child process (wall, CPU = user + system of the process
and every process it reaped, the largest process's peak RSS, the sampled peak
summed over the process tree):

* ``avrcl preprocess X.tck --radius R --resolution 256 --json`` (R the scene's radius
  at that size; the default headlight: the Funk-Hecke path; 2 workers);
* the same with ``--light sun:0.3,-0.5,0.8`` (``--light``): a world-fixed sun, the
  sampled path;
* ``tckmap -tod 6 -template T -nthreads 2 X.tck OUT.mif``: T is a NIfTI template
  written from the grid of avrcl's store (origin, voxel size ``h`` = 256 voxels on
  the long axis of the data's bounding box, shape), so the two grids are the same
  voxel for voxel. ``-vox h`` alone pads the box by 3 voxels a side; ``-vox`` with
  ``-template`` adds a voxel to each axis; the template alone reproduces avrcl's
  shape and origin exactly (checked with ``mrinfo`` here; the output's dimensions
  are recorded).

Rendering, 512x512, each in a child process: avrcl's store (``bench_render.avr_case``:
open, load, first frame, then ``--frames`` frames from other directions, evaluation
and ray casting inside) against VTK (the ``.tck``'s streamlines as vtkPolyData
polylines, vtkPolyDataMapper, offscreen through the window VTK picks here: see
``vtk_backend``; ``build_s`` from the file to the polydata, then the first frame,
then ``--frames`` frames, the camera moved each time, each read back).

Variants alternate repeat by repeat (the order rotated each repeat), so drifts in
the machine's load hit all of them; medians with min and max over ``--repeats``; a
render variant's figure per repeat is its frames' median. A missing ``tckmap`` (MRtrix3
is optional: ``tools/system-deps.sh`` installs it where it can) or a VTK without a
working offscreen window is left out with the reason, on stderr and in the JSON
(``left_out``, and ``{"skipped": reason}`` in place of its numbers). ``--before COMMIT`` adds
that commit's headlight job (``git archive``, run through ``PYTHONPATH`` from outside the
repository, as ``bench_before_after.py`` runs it) to the alternation, and says whether its
store is the same bytes. Writes
``results/peers.json`` and ``.md``.

    python benchmarks/bench_peers.py [--sizes 1000000 10000000] [--repeats 3]
    python benchmarks/bench_peers.py --smoke                  # 2000 segments, seconds
    python benchmarks/bench_peers.py --smoke --tckmap none    # as on a machine without MRtrix3
    python benchmarks/bench_peers.py --sizes 10000000 --no-vtk --before 101854b   # and that commit's headlight job
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as C
import numpy as np
from bench_render import time_vtk_frames

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # as bench_render.py: no libOSMesa here
SUN = "sun:0.3,-0.5,0.8"
PREPROCESS = ("avrcl headlight", "avrcl sun (sampled)", "tckmap -tod")
BEFORE = "avrcl headlight, --before commit"
RENDER = ("avrcl render", "VTK lines")


# ------------------------------------------------------------------------ children


def write_tck(npy: str, tck: str) -> None:
    """The segments of ``npy`` as streamlines in ``tck`` (a child: keeps the parent small)."""
    import nibabel as nib

    s = np.load(npy, mmap_mode="r")
    p0, p1 = np.asarray(s["p0"]), np.asarray(s["p1"])
    breaks = np.flatnonzero((p1[:-1] != p0[1:]).any(axis=1)) + 1
    starts, ends = np.r_[0, breaks], np.r_[breaks, len(s)]
    lines = [np.concatenate([p0[a:b], p1[b - 1:b]]) for a, b in zip(starts, ends, strict=True)]
    tmp = tck + ".part.tck"
    nib.streamlines.save(nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4)), tmp)
    os.replace(tmp, tck)
    print(json.dumps({"streamlines": len(lines), "segments": int(len(s))}))


def write_template(grid: dict, path: str) -> None:
    """A NIfTI image on avrcl's grid (``avrcl info`` level 0): voxel (i, j, k)'s centre at
    ``origin + (i + 1/2, j + 1/2, k + 1/2) h``, as MRtrix places voxel centres."""
    import nibabel as nib

    h = float(grid["h"])
    affine = np.diag([h, h, h, 1.0])
    affine[:3, 3] = np.asarray(grid["origin"], float) + h / 2
    nib.save(nib.Nifti1Image(np.zeros(tuple(grid["shape"]), np.uint8), affine), path)


def vtk_child(tck: str, frames: int) -> None:
    """Render the ``.tck``'s streamlines as polylines with VTK, offscreen at 512x512; prints JSON."""
    import nibabel as nib
    import vtk
    from vtk.util import numpy_support as ns

    t0 = time.perf_counter()
    sl = nib.streamlines.load(tck).streamlines
    pts = np.ascontiguousarray(sl.get_data(), dtype=np.float32)
    counts = np.fromiter((len(s) for s in sl), dtype=np.int64, count=len(sl))
    offs = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offs[1:])
    points = vtk.vtkPoints()
    points.SetData(ns.numpy_to_vtk(pts, deep=False))
    cells = vtk.vtkCellArray()
    cells.SetData(ns.numpy_to_vtkIdTypeArray(offs, deep=True),
                  ns.numpy_to_vtkIdTypeArray(np.arange(len(pts), dtype=np.int64), deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(points)
    poly.SetLines(cells)
    build_s = time.perf_counter() - t0
    first_s, ms, win = time_vtk_frames(vtk, poly, frames)
    print(json.dumps({"segments": int(len(pts) - len(counts)), "streamlines": len(counts), "build_s": build_s,
                      "first_render_s": first_s, "frame_ms": C.stats(ms), "window_class": type(win).__name__}))


def avr_child(store: str, frames: int) -> None:
    from bench_render import avr_case

    print(json.dumps(avr_case(Path(store), frames)))


# -------------------------------------------------------------------------- parent


def tool_version(cmd: list[str]) -> str | None:
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return (out.stdout or out.stderr).strip().splitlines()[0] if (out.stdout or out.stderr).strip() else None


def measured(cmd: list[str], tree: str | None = None) -> dict:
    """``cmd`` timed; ``tree``: run with that avrcl (``PYTHONPATH``, from outside the repository)."""
    env = None if tree is None else {**os.environ, "PYTHONPATH": tree}
    r = C.run_measured(cmd, cwd=None if tree is None else tempfile.gettempdir(), env=env)
    return {"wall_s": r["wall_s"], "cpu_s": r["cpu_s"], "max_process_rss_bytes": r["max_process_rss_bytes"],
            "tree_rss_peak_bytes": r["tree_rss_peak_bytes"], "stdout": r["stdout"], "loadavg": C.loadavg()}


def preprocess_cmd(tck: Path, radius: float, store: Path, light: str | None) -> list[str]:
    cmd = C.avrcl_cmd("preprocess", str(tck), "--radius", repr(radius), "--resolution", "256", "-o", str(store),
                      "--json", "--force")
    return cmd + (["--light", light] if light else [])


def run_avrcl(tck: Path, radius: float, store: Path, light: str | None, tree: str | None = None) -> dict:
    shutil.rmtree(store, ignore_errors=True)
    shutil.rmtree(str(store) + ".parts", ignore_errors=True)
    r = measured(preprocess_cmd(tck, radius, store, light), tree)
    rep = json.loads(r.pop("stdout"))
    return r | {"segments": rep["segments"], "blocks": rep["blocks"], "seconds_partition": rep["seconds_partition"],
                "seconds_voxelize": rep["seconds_voxelize"]}


def run_tckmap(tckmap: str, tck: Path, template: Path, out: Path) -> dict:
    out.unlink(missing_ok=True)
    r = measured([tckmap, "-quiet", "-force", "-tod", "6", "-template", str(template), "-nthreads", "2",
                  str(tck), str(out)])
    r.pop("stdout")
    r["output_bytes"] = out.stat().st_size
    out.unlink(missing_ok=True)
    return r


def run_render_child(flag: str, path: Path, frames: int) -> dict:
    r = measured([C.PYTHON, __file__, "--frames", str(frames), flag, str(path)])
    got = json.loads(r.pop("stdout").strip().splitlines()[-1])
    return {"frame_ms": got["frame_ms"]["median"], "frames": got["frame_ms"], "process": r,
            **{k: v for k, v in got.items() if k not in ("frame_ms",)}}


def summarise(runs: list[dict], keys: tuple[str, ...]) -> dict:
    out = {k: C.stats([r[k] for r in runs]) for k in keys}
    out["runs"] = runs
    return out


def one_size(n: int, a: argparse.Namespace, tckmap: str | None, use_vtk: bool, before: str | None = None) -> dict:
    npy = C.dataset("dark-current", n)
    tck = C.SCRATCH / f"dark-current-{n}.tck"
    t0 = time.perf_counter()
    # A .tck from an earlier run is reused only if it is newer than its .npy (a dataset
    # made again makes it again).
    if not tck.exists() or tck.stat().st_mtime < npy.stat().st_mtime:
        conv = json.loads(subprocess.run([C.PYTHON, __file__, "--write-tck", str(npy), str(tck)], check=True,
                                         capture_output=True, text=True).stdout.strip().splitlines()[-1])
    else:
        conv = None
    write_s = time.perf_counter() - t0
    radius = float(np.load(npy, mmap_mode="r")["radius"][0])
    store, store_sun = C.SCRATCH / f"peers-{n}.avr", C.SCRATCH / f"peers-sun-{n}.avr"
    # Untimed warm-up: PoCL's kernel cache, the page cache, and the grid for tckmap's template.
    run_avrcl(tck, radius, store, None)
    run_avrcl(tck, radius, store_sun, SUN)
    store_before = C.SCRATCH / f"peers-before-{n}.avr"
    if before is not None:
        run_avrcl(tck, radius, store_before, None, before)
    info = json.loads(C.run_measured(C.avrcl_cmd("info", str(store), "--json"))["stdout"])
    grid = info["levels"][0]["grid"]
    template = C.SCRATCH / f"peers-template-{n}.nii"
    subprocess.run([C.PYTHON, __file__, "--write-template", json.dumps(grid), str(template)], check=True)
    mif = C.SCRATCH / f"peers-tod-{n}.mif"
    tck_grid, left_out = None, []
    if tckmap:  # warm-up, and the grid check; a tckmap that fails is left out, said why
        warm = subprocess.run([tckmap, "-quiet", "-force", "-tod", "6", "-template", str(template), "-nthreads", "2",
                               str(tck), str(mif)], capture_output=True, text=True)
        if warm.returncode != 0:
            left_out.append(C.skipped("tckmap -tod", f"exit {warm.returncode}: {warm.stderr.strip()[-300:]}"))
            tckmap = None
    if tckmap:
        if shutil.which("mrinfo"):
            dims = subprocess.run(["mrinfo", "-size", str(mif)], capture_output=True, text=True).stdout.split()
            vox = subprocess.run(["mrinfo", "-spacing", str(mif)], capture_output=True, text=True).stdout.split()
            tck_grid = {"size": [int(x) for x in dims], "spacing": vox[:3]}
        mif.unlink(missing_ok=True)
    variants: dict = {
        "avrcl headlight": lambda: run_avrcl(tck, radius, store, None),
        "avrcl sun (sampled)": lambda: run_avrcl(tck, radius, store_sun, SUN),
    }
    if before is not None:
        variants[BEFORE] = lambda: run_avrcl(tck, radius, store_before, None, before)
    if tckmap:
        variants["tckmap -tod"] = lambda: run_tckmap(tckmap, tck, template, mif)
    variants["avrcl render"] = lambda: run_render_child("--avr-child", store, a.frames)
    if use_vtk:
        variants["VTK lines"] = lambda: run_render_child("--vtk-child", tck, a.frames)
    names = list(variants)
    runs: dict[str, list[dict]] = {k: [] for k in names}
    for rep in range(a.repeats):
        order = names[rep % len(names):] + names[:rep % len(names)]
        for name in order:
            runs[name].append(variants[name]())
            print(f"{C.n_label(n)} repeat {rep + 1}/{a.repeats} {name}: {json.dumps(runs[name][-1])[:300]}",
                  file=sys.stderr, flush=True)
    entry: dict = {"segments": n, "radius": radius, "tck": {"path": str(tck), "bytes": tck.stat().st_size,
                                                              "written_s_if_new": write_s, "conversion": conv},
                   "grid": grid, "tckmap_output_grid": tck_grid, "left_out": left_out}
    for name in (*PREPROCESS, BEFORE):
        if name in runs:
            entry[name] = summarise(runs[name], ("wall_s", "cpu_s", "max_process_rss_bytes", "tree_rss_peak_bytes"))
    for name in RENDER:
        if name in runs:
            entry[name] = summarise(runs[name], ("frame_ms",))
            entry[name]["first_frame_ms" if name == "avrcl render" else "first_render_s"] = C.stats(
                [r["first_frame_ms" if name == "avrcl render" else "first_render_s"] for r in runs[name]])
    if before is not None:
        entry["same_store_as_before"] = C.store_digest(store) == C.store_digest(store_before)
    if not a.keep_stores:
        for s in (store, store_sun, store_before):
            shutil.rmtree(s, ignore_errors=True)
    return entry


def fmt(s: dict | None, scale: float = 1.0, digits: int = 3) -> str:
    if not s or "median" not in s:
        return "skipped"
    g = f"{{:.{digits}g}}"
    return f"{g.format(s['median'] * scale)} ({g.format(s['min'] * scale)}-{g.format(s['max'] * scale)})"


def ratio(a: dict | None, b: dict | None, key: str) -> str:
    if not a or not b or key not in a or key not in b:
        return "-"
    return f"{a[key]['median'] / b[key]['median']:.2f}"


def markdown(rows: list[dict], repeats: int) -> str:
    pre, ren = [], []
    for e in rows:
        tm = e.get("tckmap -tod")
        for name in (*PREPROCESS, BEFORE):
            v = e.get(name)
            if name == BEFORE and v is None:
                continue  # no --before
            if v is None or "wall_s" not in v:
                pre.append([C.n_label(e["segments"]), name, "skipped", "", "", "", "-", "-"])
                continue
            pre.append([C.n_label(e["segments"]), name, fmt(v["wall_s"]), fmt(v["cpu_s"]),
                        fmt(v["max_process_rss_bytes"], 2**-20), fmt(v["tree_rss_peak_bytes"], 2**-20),
                        ratio(v, tm, "wall_s"), ratio(v, tm, "cpu_s")])
        vt = e.get("VTK lines")
        for name in RENDER:
            v = e.get(name)
            if v is None or "frame_ms" not in v:
                ren.append([C.n_label(e["segments"]), name, "skipped", "", "-"])
                continue
            first = v.get("first_frame_ms") or (
                {k: x * 1e3 if k != "repeats" else x for k, x in v["first_render_s"].items()})
            ren.append([C.n_label(e["segments"]), name, fmt(v["frame_ms"]), fmt(first),
                        ratio(v, vt, "frame_ms")])
    text = (f"Preprocessing (medians over {repeats} alternating repeats, min-max in brackets):\n\n"
            + C.md_table(["segments", "program", "wall s", "CPU s", "peak RSS MiB (largest process)",
                          "peak RSS MiB (tree)", "wall / tckmap", "CPU / tckmap"], pre)
            + "\n\nRendering 512x512 (per repeat the median of its frames; then median, min-max over repeats):\n\n"
            + C.md_table(["segments", "renderer", "frame ms", "first frame ms", "frame / VTK"], ren))
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--tckmap", default="tckmap", help="MRtrix3's tckmap (a name on PATH or a path; 'none': leave out)")
    ap.add_argument("--no-vtk", action="store_true")
    ap.add_argument("--keep-stores", action="store_true")
    ap.add_argument("--keep-inputs", action="store_true", help="keep generated inputs over 10^7 segments")
    ap.add_argument("--out-name", default="peers")
    ap.add_argument("--before", metavar="COMMIT",
                    help="also the headlight job of this commit's avrcl (git archive), alternating with the rest")
    ap.add_argument("--write-tck", nargs=2, metavar=("NPY", "TCK"), help=argparse.SUPPRESS)
    ap.add_argument("--write-template", nargs=2, metavar=("GRID", "NII"), help=argparse.SUPPRESS)
    ap.add_argument("--vtk-child", metavar="TCK", help=argparse.SUPPRESS)
    ap.add_argument("--avr-child", metavar="STORE", help=argparse.SUPPRESS)
    ap.add_argument("--vtk-probe", action="store_true", help=argparse.SUPPRESS)
    a = C.parse_args(ap, {"sizes": [2000], "repeats": 1, "frames": 2})
    if a.write_tck:
        return write_tck(*a.write_tck)
    if a.write_template:
        return write_template(json.loads(a.write_template[0]), a.write_template[1])
    if a.vtk_child:
        return vtk_child(a.vtk_child, a.frames)
    if a.avr_child:
        return avr_child(a.avr_child, a.frames)
    if a.vtk_probe:
        from bench_render import vtk_backend

        print(json.dumps(vtk_backend()))
        return None
    mach = C.machine()
    left_out = []
    tckmap = shutil.which(a.tckmap) if a.tckmap != "none" else None
    peers: dict = {}
    if tckmap:
        peers["tckmap"] = {"path": tckmap, "version": tool_version([tckmap, "-version"])}
    else:
        why = "--tckmap none" if a.tckmap == "none" else f"{a.tckmap!r} not found on PATH (MRtrix3: apt-get install mrtrix3)"
        left_out.append(C.skipped("tckmap -tod", why))
        peers["tckmap"] = {"skipped": why}
    use_vtk = not a.no_vtk
    if use_vtk:
        # In a child: a missing VTK, or an offscreen GL that crashes, must not end the run.
        probe = subprocess.run([C.PYTHON, __file__, "--vtk-probe"], capture_output=True, text=True)
        if probe.returncode == 0:
            peers["vtk"] = json.loads(probe.stdout.strip().splitlines()[-1])
        else:
            why = f"no working VTK offscreen window: {probe.stderr.strip()[-300:]}"
            left_out.append(C.skipped("VTK lines", why))
            peers["vtk"] = {"skipped": why}
            use_vtk = False
    else:
        left_out.append(C.skipped("VTK lines", "--no-vtk"))
        peers["vtk"] = {"skipped": "--no-vtk"}
    try:
        import nibabel

        peers["nibabel"] = nibabel.__version__
    except ImportError:
        pass
    rows = []
    tmp = tempfile.TemporaryDirectory(prefix="avrcl-peers-")
    before = None
    if a.before:
        (Path(tmp.name) / "before").mkdir()
        before = str(C.extract_commit(a.before, Path(tmp.name) / "before"))
    if a.before:
        peers["before"] = {"commit": a.before, "variant": BEFORE}
    for n in a.sizes:
        entry = one_size(n, a, tckmap, use_vtk, before)
        if not tckmap:
            entry["tckmap -tod"] = {"skipped": peers["tckmap"]["skipped"]}
        if not use_vtk:
            entry["VTK lines"] = {"skipped": peers["vtk"]["skipped"]}
        entry["loadavg"] = C.loadavg()
        rows.append(entry)
        if n > 10_000_000 and not a.keep_inputs:
            (C.SCRATCH / f"dark-current-{n}.npy").unlink(missing_ok=True)
            (C.SCRATCH / f"dark-current-{n}.tck").unlink(missing_ok=True)
    tmp.cleanup()
    text = markdown(rows, a.repeats)
    C.write_results(a.out_name, {"machine": mach, "peers": peers, "scene": "dark-current", "resolution": 256,
                                 "sun": SUN, "image": [512, 512], "repeats": a.repeats, "frames": a.frames,
                                 "results": rows, "left_out": left_out}, text)
    print(text)
    return None


if __name__ == "__main__":
    main()
