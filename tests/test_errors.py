"""The project's errors cross process boundaries intact, and whatever a worker raises
reaches the user as one of them with its message (a build log included), never as a
pickling error."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from avrcl.core.errors import (
    AvrclError,
    InputError,
    KernelBuildError,
    OpenCLUnavailable,
    SceneError,
    StoreError,
    portable,
)

BUILD_LOG = "<kernel>:1:27: error: use of undeclared identifier 'this_is_not_c'\n1 error generated."


def _pyopencl_build_error() -> Exception:
    """What pyopencl raises for a failed build: its _ErrorRecord does not pickle."""
    import pyopencl as cl

    return cl.RuntimeError(cl._cl._ErrorRecord(
        f"clBuildProgram failed: BUILD_PROGRAM_FAILURE\n\nBuild on <fake>:\n\n{BUILD_LOG}", -11, "clBuildProgram"))


@pytest.mark.parametrize("exc", [
    AvrclError("plain"),
    OpenCLUnavailable("no device; the fix"),
    KernelBuildError(f"OpenCL build failed:\n{BUILD_LOG}"),
    InputError("lines.npy", 17, "non_finite p0"),
    InputError("lines.tck", None, "truncated header"),
    SceneError("no such preset"),
    StoreError("bad version"),
], ids=lambda e: type(e).__name__)
def test_errors_survive_a_pickle_round_trip(exc):
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is type(exc)
    assert str(back) == str(exc) and back.args == exc.args
    assert back.__dict__ == exc.__dict__  # InputError's path, record, reason
    assert portable(exc) is exc


def test_portable_turns_pyopencl_errors_into_the_projects():
    raw = _pyopencl_build_error()
    with pytest.raises(TypeError, match="_ErrorRecord"):
        pickle.dumps(raw)
    out = portable(raw)
    assert isinstance(out, KernelBuildError)
    assert BUILD_LOG in str(out) and "pyopencl" in str(out)
    assert str(pickle.loads(pickle.dumps(out))) == str(out)

    class Unpicklable(Exception):  # local class: pickle cannot find it by name
        pass

    other = portable(Unpicklable("the device ran out of memory"))
    assert type(other) is AvrclError
    assert "Unpicklable: the device ran out of memory" in str(other)


# A pool worker's block fails with pyopencl's own error. The driver replaces the
# pipeline's voxelize_block at import, so the spawned workers (which import this file
# again as __mp_main__) run the replacement too.
_WORKER_FAILS = textwrap.dedent(
    """
    import json, sys
    import avrcl.jobs.pipeline as pipeline

    def voxelize_block(job, key, rt, level=0, durable=True):
        if sys.argv[2] == "real":  # a real build on the real device
            import pyopencl as cl
            cl.Program(rt.context, "__kernel void f() { this_is_not_c; }").build()
        import pyopencl as cl
        raise cl.RuntimeError(cl._cl._ErrorRecord(
            "clBuildProgram failed: BUILD_PROGRAM_FAILURE\\n\\n" + LOG, -11, "clBuildProgram"))

    LOG = %r
    pipeline.voxelize_block = voxelize_block

    if __name__ == "__main__":
        from avrcl.io.generate import generate
        from avrcl.jobs.jobfile import job_from_dict
        root = sys.argv[1]
        generate("spirals", 3000, 1, root + "/s.npy")
        job = job_from_dict({"job": {"name": "t", "output": root + "/s.avr"}, "inputs": [{"path": root + "/s.npy"}],
                             "grid": {"resolution": 16, "block_size": 8}, "scene": {"preset": "spirals"},
                             "sh": {"order": 2, "subdivisions": 1}, "resources": {"workers": 2}}, root)
        try:
            pipeline.run_job(job, workers=2)
        except BaseException as exc:
            print(json.dumps({"type": type(exc).__name__, "message": str(exc)}))
    """
) % BUILD_LOG


def _run_worker_failure(tmp_path: Path, how: str) -> dict[str, str]:
    driver = tmp_path / "worker_fails.py"
    driver.write_text(_WORKER_FAILS)
    env = dict(os.environ, POCL_CACHE_DIR=str(tmp_path / "pocl"), POCL_MAX_PTHREAD_COUNT="1")
    r = subprocess.run([sys.executable, str(driver), str(tmp_path), how], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.opencl  # run_job builds the kernels in the driver before the pool starts
def test_a_pool_workers_pyopencl_error_reaches_the_user_with_its_log(tmp_path):
    got = _run_worker_failure(tmp_path, "injected")
    assert got["type"] == "KernelBuildError", got  # not "TypeError: cannot pickle '_ErrorRecord' object"
    assert BUILD_LOG in got["message"]


@pytest.mark.opencl
def test_a_pool_workers_real_build_failure_reaches_the_user_with_its_log(tmp_path, rt):
    got = _run_worker_failure(tmp_path, "real")
    assert got["type"] == "KernelBuildError", got
    assert "this_is_not_c" in got["message"] and "BUILD_PROGRAM_FAILURE" in got["message"]


def test_a_service_workers_pyopencl_error_reaches_the_scheduler(tmp_path, monkeypatch):
    from avrcl.service.executors import LocalExecutor, run_block

    (tmp_path / "failing_pipeline.py").write_text(textwrap.dedent(
        f"""
        def voxelize_block(job, key):
            import pyopencl as cl
            raise cl.RuntimeError(cl._cl._ErrorRecord(
                "clBuildProgram failed: BUILD_PROGRAM_FAILURE\\n\\n" + {BUILD_LOG!r}, -11, "clBuildProgram"))
        """))
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers start with this sys.path
    ex = LocalExecutor(1, threads_per_worker=1, cache_dir=tmp_path / "pocl")
    try:
        exc = ex.submit(run_block, "failing_pipeline", None, (0, 0, 0)).exception(timeout=120)
    finally:
        ex.close()
    assert isinstance(exc, KernelBuildError), repr(exc)
    assert BUILD_LOG in str(exc)
