"""The built wheel carries kernels/ and service/: a kernel runs from outside the source tree."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.opencl
def test_wheel_runs_a_kernel_outside_the_tree(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(wheels), str(ROOT)], check=True, capture_output=True)
    (wheel,) = wheels.glob("avrcl-*.whl")
    env_dir = tmp_path / "env"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # Dependencies come from this test environment; the wheel itself goes in fresh.
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "-q", str(wheel)], check=True,
                   capture_output=True)
    code = (
        "import numpy as np, pyopencl as cl, avrcl.service, importlib.resources as res\n"
        "assert (res.files('avrcl.service') / 'static' / 'index.html').is_file()\n"
        "from avrcl.ocl import get_runtime, build_kernels, kernel_dir\n"
        "rt = get_runtime(); assert str(kernel_dir()).startswith(%r), kernel_dir()\n"
        "prg = build_kernels(rt, ('axpy.cl',)).program\n"
        "x = np.arange(5, dtype=np.float32); y = np.ones(5, np.float32)\n"
        "mf = cl.mem_flags\n"
        "xb = cl.Buffer(rt.context, mf.COPY_HOST_PTR, hostbuf=x); yb = cl.Buffer(rt.context, mf.COPY_HOST_PTR, hostbuf=y)\n"
        "cl.Kernel(prg, 'axpy')(rt.queue, (5,), None, np.float32(3), xb, yb, np.uint32(5)); cl.enqueue_copy(rt.queue, y, yb)\n"
        "print(y.tolist())\n"
    ).replace("%r", repr(str(env_dir)))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(py), "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[1.0, 4.0, 7.0, 10.0, 13.0]"
    # The console script of the wheel: the one CLI registry, every command group installed.
    r = subprocess.run([str(env_dir / "bin" / "avrcl"), "--help"], cwd=tmp_path, env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    assert all(name in r.stdout for name in ("preprocess", "render", "serve", "reference", "tradeoff")), r.stdout
