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
SLOW = {"bench_before_after.py", "bench_evaluation_modes.py", "bench_render.py", "bench_service.py",
        "load_service.py", "store_throughput.py"}  # fmt: skip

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
