"""The OpenCL layer: device choice, source loading, builds, caching, a kernel's result."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from avrcl.core.errors import KernelBuildError, OpenCLUnavailable
from avrcl.ocl import build, build_kernels, build_options, kernel_dir, load_source, select_device
from avrcl.ocl.program import BINARY_CACHE, PYOPENCL_CACHE

pytestmark = pytest.mark.opencl


def _axpy(rt, x: np.ndarray, y: np.ndarray, a: float, fp64: bool) -> np.ndarray:
    import pyopencl as cl

    prg = build_kernels(rt, ("axpy.cl",), fp64=fp64).program
    mf = cl.mem_flags
    n = len(x)
    if n == 0:
        return y.copy()
    xb = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    yb = cl.Buffer(rt.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=y)
    real = np.float64 if fp64 else np.float32
    cl.Kernel(prg, "axpy")(rt.queue, (n,), None, real(a), xb, yb, np.uint32(n))
    out = np.empty_like(y)
    cl.enqueue_copy(rt.queue, out, yb)
    return out


@pytest.mark.parametrize("n", [0, 1, 2, 2**10 - 5, 2**10 + 5, 100_003])
@pytest.mark.parametrize("fp64", [False, True])
def test_axpy_matches_numpy(rt, rng, n, fp64):
    if fp64 and not rt.info.fp64:
        pytest.xfail(f"{rt.info.describe()} has no fp64")
    dt = np.float64 if fp64 else np.float32
    x = rng.standard_normal(n).astype(dt)
    y = rng.standard_normal(n).astype(dt)
    got = _axpy(rt, x, y, 2.5, fp64)
    # Fused or unfused multiply-add: the error is at most one rounding of each of the
    # two terms, so bound it by 2 ulp of their magnitudes (not of the possibly cancelled sum).
    want = 2.5 * x.astype(np.longdouble) + y.astype(np.longdouble)
    bound = 2 * np.finfo(dt).eps * (np.abs(2.5 * x.astype(np.longdouble)) + np.abs(y))
    assert np.all(np.abs(got - want) <= bound)


def test_second_build_hits_cache(rt):
    # A source unique to this run, so that the first build really compiles.
    tag = f"{os.getpid()}_{np.random.default_rng().integers(1 << 62)}"
    src = load_source("axpy.cl") + f"\n__kernel void tag_{tag}(__global float *a) {{ a[0] = 1.0f; }}\n"
    opts = build_options({"AVR_TEST": 1})
    first = build(rt, src, opts)
    assert not first.info.cache_hit
    again = build(rt, src, opts)
    assert again.info.cache_hit and again.info.how == "in-process"
    assert again.program is first.program


def test_cache_is_shared_across_processes(rt, tmp_path):
    """A second process building the same program is served from a cache: on PoCL, the
    program's binary kept under $POCL_CACHE_DIR; a damaged or missing binary falls back
    to PoCL's own cache and is written again. Each process runs the kernel it got."""
    tag = f"x{os.getpid()}_{np.random.default_rng().integers(1 << 62)}"
    code = (
        "import numpy as np, pyopencl as cl\n"
        "from avrcl.ocl import get_runtime, build, load_source, build_options\n"
        f"src = load_source('axpy.cl') + '\\n__kernel void {tag}(__global float *a) {{ a[0] = 2.0f; }}\\n'\n"
        "rt = get_runtime()\n"
        "b = build(rt, src, build_options({}))\n"
        "y = np.arange(5, dtype=np.float32)\n"
        "yb = cl.Buffer(rt.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=y)\n"
        "xb = cl.Buffer(rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=np.ones(5, np.float32))\n"
        "cl.Kernel(b.program, 'axpy')(rt.queue, (5,), None, np.float32(3), xb, yb, np.uint32(5))\n"
        "cl.enqueue_copy(rt.queue, y, yb)\n"
        "assert y.tolist() == [3, 4, 5, 6, 7], y\n"
        "print(b.info.cache_hit, b.info.how, b.info.seconds, sep='|')\n"
    )
    env = dict(os.environ)
    env["POCL_CACHE_DIR"] = str(tmp_path / "pocl")

    def run() -> list[str]:
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip().splitlines()[-1].split("|")

    first, second = run(), run()
    if not rt.info.is_pocl:
        pytest.xfail("cross-process cache detection is checked on PoCL only")
    assert first[:2] == ["False", "pocl compile"]
    assert second[:2] == ["True", "binary cache"]
    binaries = list((tmp_path / "pocl" / BINARY_CACHE).glob("*.bin"))
    assert len(binaries) == 1
    kept = binaries[0].read_bytes()
    # Damaged copies are rebuilt and written again, never handed to the ICD (PoCL 3.0
    # segfaults on a binary cut short): not a binary, cut short, one byte flipped.
    flipped = bytearray(kept)
    flipped[len(kept) // 2] ^= 0xFF
    for damaged in (b"not a program binary", kept[: len(kept) - 100], kept[:40], bytes(flipped)):
        binaries[0].write_bytes(damaged)
        assert run()[:2] == ["True", "pocl cache"]
        assert binaries[0].read_bytes() != damaged  # written again
        assert run()[:2] == ["True", "binary cache"]
    shutil.rmtree(tmp_path / "pocl" / BINARY_CACHE)
    assert run()[:2] == ["True", "pocl cache"]
    assert run()[:2] == ["True", "binary cache"]
    assert [p.name for p in (tmp_path / "pocl" / BINARY_CACHE).iterdir()] == [binaries[0].name]  # no temporaries


def test_pyopencl_cache_hits_are_told_on_icds_without_a_cache_of_their_own(rt, tmp_path):
    """Where pyopencl keeps the binary cache (an ICD that keeps none itself), a second
    process is told it was served from it. Played on this device by making it look like
    such an ICD to avrcl and to pyopencl (its public has_src_build_cache)."""
    tag = f"y{os.getpid()}_{np.random.default_rng().integers(1 << 62)}"
    code = (
        "import dataclasses, pyopencl.characterize as ch\n"
        "from avrcl.ocl import Runtime, get_runtime, build, build_options\n"
        "ch.has_src_build_cache = lambda dev: None\n"
        "rt = get_runtime()\n"
        "other = Runtime(dataclasses.replace(rt.info, platform='Other', platform_version='OpenCL 3.0'), "
        "rt.context, rt.queue)\n"
        f"b = build(other, '__kernel void {tag}(__global float *a) {{ a[0] = 3.0f; }}', build_options({{}}))\n"
        "print(b.info.cache_hit, b.info.how, sep='|')\n"
    )
    env = {**os.environ, "POCL_CACHE_DIR": str(tmp_path / "pocl")}
    env.pop("PYOPENCL_NO_CACHE", None)

    def run() -> list[str]:
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip().splitlines()[-1].split("|")

    assert run() == ["False", "compile"]
    assert run() == ["True", "pyopencl cache"]
    assert any((tmp_path / "pocl" / PYOPENCL_CACHE).iterdir())


def test_build_error_carries_log(rt):
    with pytest.raises(KernelBuildError, match="this_is_not_c"):
        build(rt, "__kernel void f() { this_is_not_c; }", build_options({}))


def test_build_options_are_sorted_defines():
    assert build_options({"B": 2, "A": 1}, fp64=True) == ["-DA=1", "-DB=2", "-DAVR_FP64=1"]


def test_kernel_sources_are_found():
    assert (kernel_dir() / "axpy.cl").is_file()
    with pytest.raises(KernelBuildError, match="not found"):
        load_source("no_such_kernel.cl")


def test_unknown_device_spec_names_what_exists():
    with pytest.raises(OpenCLUnavailable, match="available:"):
        select_device("no-such-platform-anywhere")


def test_select_by_name_and_index(rt):
    info, _ = select_device(f"{rt.info.platform_index}:{rt.info.device_index}")
    assert info == rt.info
    info2, _ = select_device(rt.info.platform.split()[0])
    assert info2.platform == rt.info.platform


def test_no_platform_message_names_the_fix(monkeypatch):
    from avrcl.ocl import device

    monkeypatch.setattr(device, "list_devices", lambda: [])
    with pytest.raises(OpenCLUnavailable, match=r"pyopencl\[pocl\]"):
        device.select_device(None)


def test_the_selected_device_passed_the_trial_build_and_its_verdict_is_kept(rt):
    from avrcl.ocl import can_build, ensure_pocl_cache_dir
    from avrcl.ocl.probe import VERDICTS_FILE, device_key

    assert rt.info.driver_version  # part of the verdict's key
    v = can_build(rt.info, rt.device)
    assert v.ok and v.cause == ""
    kept = json.loads((ensure_pocl_cache_dir() / VERDICTS_FILE).read_text())["devices"]
    assert kept[device_key(rt.info)]["ok"] is True


def test_opencl_processing_base_builds_once_reuses_buffers_and_times_its_launches(rt):
    """The base of the kernel wrappers (avrcl.ocl.processing): one kernel object per
    instance and options, named buffers reused and grown, the last launch timed."""
    import pyopencl as cl

    from avrcl.ocl import OpenclProcessing

    class Axpy(OpenclProcessing):
        kernel_files = ("axpy.cl",)

        def run(self, a: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
            k = self.get_kernel("axpy")
            xb = self.constant(x)
            yb = self.buffer("y", y.nbytes)
            cl.enqueue_copy(self.rt.queue, yb, y)
            wg = self.work_group_size(k)
            n = len(x)
            k.set_args(np.float32(a), xb, yb, np.uint32(n))
            ev = self.profile(cl.enqueue_nd_range_kernel(self.rt.queue, k, (-(-n // wg) * wg,), (wg,)))
            out = np.empty_like(y)
            cl.enqueue_copy(self.rt.queue, out, yb, wait_for=[ev])
            return out

    one, two = Axpy(rt), Axpy(rt)
    assert one.last_kernel_seconds is None
    x, y = np.arange(1000, dtype=np.float32), np.ones(1000, np.float32)
    np.testing.assert_array_equal(one.run(2.0, x, y), 2 * x + 1)  # exact: small integers
    assert one.last_kernel_seconds is not None and one.last_kernel_seconds > 0
    assert one.get_kernel("axpy") is one.get_kernel("axpy")  # built once per instance
    assert one.get_kernel("axpy") is not two.get_kernel("axpy")  # arguments are per object
    assert one.compile().program is two.compile().program  # the process memo: one build
    first = one.buffer("y", 10)
    assert one.buffer("y", 4000) is first  # reused while large enough
    grown = one.buffer("y", 8000)
    assert grown is not first and one.buffer("y", 10) is grown  # grown, then kept
    assert one.work_group_size(one.get_kernel("axpy"), 7) == 7  # an override wins


@pytest.mark.parametrize("remove_cache", [False, True])
def test_binaries_kept_at_exit_go_only_into_a_cache_that_is_still_there(tmp_path, remove_cache):
    """keep_binaries_at_exit writes at interpreter exit, whole (header and bytes); into a
    POCL_CACHE_DIR removed before then it writes nothing and makes no folder again."""
    root = tmp_path / "cache"
    code = (
        "import shutil\n"
        "from pathlib import Path\n"
        "from avrcl.ocl.program import keep_binaries_at_exit\n"
        f"root = Path({str(root)!r}); root.mkdir()\n"
        "class Program:\n"
        "    binaries = [b'binary bytes']\n"
        "keep_binaries_at_exit([(Program(), root / 'pyopencl-binaries' / 'k.bin')])\n"
        + ("shutil.rmtree(root)\n" if remove_cache else "")
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "could not keep" not in r.stderr, r.stderr
    kept = root / "pyopencl-binaries" / "k.bin"
    if remove_cache:
        assert not root.exists()
    else:
        assert kept.is_file() and kept.read_bytes().endswith(b"binary bytes")
