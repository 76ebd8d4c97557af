"""Every script in benchmarks/ runs in its ``--smoke`` mode, so a benchmark that breaks
(a renamed private attribute, a changed signature) fails the suite instead of rotting.

Scripts are found by glob: a new script without ``--smoke`` fails here. Each runs as a
user runs it (``python benchmarks/X.py --smoke --out-dir DIR``, the project's
interpreter, from the repository root); its results must land in DIR and nothing under
``benchmarks/results/`` may change. Numbers are not checked: smoke sizes measure nothing.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
RESULTS = BENCH / "results"
SCRIPTS = sorted(p.name for p in BENCH.glob("*.py") if not p.name.startswith("_"))
#: Smoke runs that took over ~20 s here, or near it with the 2 cores busy (a whole
#: suite run: bench_service 50 s; evaluation_modes and render 30 s under load 8).
SLOW = {"bench_before_after.py", "bench_evaluation_modes.py", "bench_peers.py", "bench_render.py",
        "bench_service.py", "bench_slurm.py", "store_throughput.py"}  # fmt: skip

pytestmark = pytest.mark.opencl


def _results_state() -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(RESULTS)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in RESULTS.rglob("*") if p.is_file()}  # fmt: skip


def test_every_script_is_covered():
    """The glob sees the scripts (a broken glob would make the smoke tests vacuous)."""
    assert {"bench_light.py", "bench_funk_hecke.py", "report.py"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", [pytest.param(s, marks=pytest.mark.slow) if s in SLOW else s for s in SCRIPTS])
def test_smoke(script, tmp_path):
    before = _results_state()
    env = os.environ.copy()
    env.pop("AVRCL_BENCH_DIR", None)  # the smoke run keeps its inputs under --out-dir
    run = subprocess.run([sys.executable, str(BENCH / script), "--smoke", "--out-dir", str(tmp_path)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=540)  # fmt: skip
    assert run.returncode == 0, f"{script} --smoke exited {run.returncode}:\n{run.stderr[-4000:]}"
    written = [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix in (".json", ".md")]
    assert written, f"{script} --smoke wrote no results under --out-dir:\n{run.stderr[-2000:]}"
    assert _results_state() == before, f"{script} --smoke changed benchmarks/results/"


@pytest.mark.slow
def test_peers_smoke_without_tckmap(tmp_path):
    """bench_peers.py on a machine without MRtrix3 (``--tckmap`` naming no program):
    tckmap is left out with the reason, in the JSON too, and avrcl is still measured, with
    ``--before HEAD``'s headlight job beside it. (``test_smoke`` covers the run with tckmap,
    where it is installed.)"""
    import json

    env = os.environ.copy()
    env.pop("AVRCL_BENCH_DIR", None)
    run = subprocess.run([sys.executable, str(BENCH / "bench_peers.py"), "--smoke", "--no-vtk", "--tckmap",
                          str(tmp_path / "no-such-tckmap"), "--before", "HEAD", "--out-dir", str(tmp_path)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=540)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    assert "left out: tckmap -tod" in run.stderr
    got = json.loads((tmp_path / "peers.json").read_text())
    assert "not found" in got["peers"]["tckmap"]["skipped"]
    assert {x["left_out"] for x in got["left_out"]} == {"tckmap -tod", "VTK lines"}
    row = got["results"][0]
    assert "skipped" in row["tckmap -tod"] and "skipped" in row["VTK lines"]
    assert row["avrcl headlight"]["wall_s"]["median"] > 0 and row["avrcl render"]["frame_ms"]["median"] > 0
    assert row["avrcl headlight, --before commit"]["wall_s"]["median"] > 0
    assert isinstance(row["same_store_as_before"], bool) and got["peers"]["before"]["commit"] == "HEAD"


@pytest.mark.parametrize("script", ["bench_truncate_pack.py",
                                    pytest.param("bench_before_after.py", marks=pytest.mark.slow)])
def test_smoke_under_a_world_light(script, tmp_path):
    """``--light sun:...`` reaches the job: the sampled path's full layout is what is timed
    (bench_truncate_pack says so from the voxelizer it captured with), and the stores of
    the two trees still agree."""
    import json

    env = os.environ.copy()
    env.pop("AVRCL_BENCH_DIR", None)
    run = subprocess.run([sys.executable, str(BENCH / script), "--smoke", "--light", "sun:0.3,-0.5,0.8",
                          "--out-dir", str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=540)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    got = json.loads(next(tmp_path.rglob("*.json")).read_text())
    if script == "bench_truncate_pack.py":
        row = got["results"][0]
        assert row["method"] == "sampled" and row["lights"] == ["sun:0.3,-0.5,0.8"] and row["same_stores"]
    else:
        assert got["lights"] == ["sun:0.3,-0.5,0.8"] and got["results"][0]["same_stores"]


# ------------------------------------------- the public accessors the benchmarks use


def test_bin_kernel_gather_switch_and_kernel_seconds(rt):
    """BinKernel(gather=) forces either threshold search (same keys); last_kernel_seconds
    is the kernel's profiled time of the last keys() call."""
    import numpy as np

    from avrcl.core.grid import Grid
    from avrcl.core.hostmem import aligned_empty
    from avrcl.core.segments import SEGMENT_DTYPE, make_segments
    from avrcl.partition.bin_kernel import BinKernel

    rng = np.random.default_rng(3)
    lo, hi = np.zeros(3), np.ones(3)
    grid = Grid.from_bounds(lo, hi, 64, 16)
    p0 = rng.uniform(0, 1, (1000, 3))
    recs = aligned_empty(1000, SEGMENT_DTYPE)
    recs[:] = make_segments(p0, np.clip(p0 + rng.normal(0, 0.02, (1000, 3)), 0, 1), 0.01)
    count, gather = BinKernel(rt, grid, lo, hi, gather=False), BinKernel(rt, grid, lo, hi, gather=True)
    assert (count.gather, gather.gather) == (False, True)
    assert count.last_kernel_seconds is None
    keys = [[k.copy() for k in b.keys(recs)] for b in (count, gather)]
    np.testing.assert_array_equal(keys[0][0], keys[1][0])
    np.testing.assert_array_equal(keys[0][1], keys[1][1])
    assert count.last_kernel_seconds > 0 and len(count.constant_args) == 5


def test_clipper_step_timings_change_nothing(rt):
    """clip_device(timings=) records each step and returns the same pieces."""
    import numpy as np

    from avrcl.core.segments import make_segments
    from avrcl.voxelize.clip import Clipper

    grid = {"origin": (0.0, 0.0, 0.0), "voxel_size": 0.1, "dims": (8, 8, 8), "block_size": 8}
    rng = np.random.default_rng(4)
    p0 = rng.uniform(0, 0.8, (500, 3))
    seg = make_segments(p0, np.clip(p0 + rng.normal(0, 0.1, (500, 3)), 0, 0.8), 0.01)
    c = Clipper(rt, grid)
    plain = c.clip(seg, (0, 0, 0))
    timings: dict[str, float] = {}
    timed = c.clip_device(seg, (0, 0, 0), timings=timings).get()
    assert set(timings) == {"upload", "build_lists", "sort", "gather_heads"} and min(timings.values()) >= 0
    for f in ("piece_voxel", "lengths", "tangents", "radii", "segments", "voxel_ids", "voxel_offsets"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(timed, f))


def test_funk_hecke_last_kernel_seconds(rt):
    import numpy as np

    from avrcl.core.scene import Light, Material, Scene
    from avrcl.voxelize.fh_kernel import FunkHeckeKernel

    scene = Scene(materials=(Material((0.1,) * 3, (0.8,) * 3, (0.0,) * 3, 16.0),), lights=(Light.headlight(),))
    fh = FunkHeckeKernel(rt, scene, 0.01)
    assert fh.last_kernel_seconds is None
    t = np.tile([[0.0, 0.6, 0.8]], (10, 1))
    fh.run([0, 10], t, np.full(10, 0.005), np.full(10, 1e-4), np.zeros(10, int))
    assert fh.last_kernel_seconds > 0
