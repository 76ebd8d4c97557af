"""Device selection skips devices that cannot build kernels, says so, and otherwise stops
with the cause and the fix.

Two kinds of test: fake devices with an injected trial build (deterministic on every
machine, no OpenCL touched), and real processes that see only the PyPI wheel's PoCL
(``OCL_ICD_VENDORS`` pointing at a folder holding only its ICD), which cannot build
on CPUs its LLVM 14 does not know (AMD Zen 5 among them); those run in subprocesses
so that this process's OpenCL loader keeps its own platforms.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest

from avrcl.core.errors import OpenCLUnavailable
from avrcl.ocl import device as dev
from avrcl.ocl import probe
from avrcl.ocl.device import DeviceInfo

WHEEL_LOG = (
    "clBuildProgram failed: BUILD_PROGRAM_FAILURE - clBuildProgram failed: BUILD_PROGRAM_FAILURE\n\n"
    "Build on <pyopencl.Device 'pthread-AMD EPYC' on 'Portable Computing Language'>:\n\n"
    "error: unknown target CPU 'generic'\nDevice pthread-AMD EPYC failed to build the program\n\n"
    "(options: -I /site-packages/pyopencl/cl)"
)


def _info(pi: int, version: str, name: str, type_: str = "ALL | CPU", platform: str = "Portable Computing Language"
          ) -> DeviceInfo:
    return DeviceInfo(platform_index=pi, device_index=0, platform=platform,
                      platform_version=f"OpenCL 3.0 {version}  Linux, Release", name=name, type=type_,
                      version=f"OpenCL 3.0 {version}", fp64=True, compute_units=2, max_work_group_size=4096,
                      global_mem_bytes=1 << 30, preferred_vector_width_float=8,
                      driver_version=version.split()[-1])


WHEEL = _info(0, "PoCL 3.0-rc2", "pthread-fake-generic")
DEBIAN = _info(1, "PoCL 3.1+debian", "pthread-fake-skylake-avx512")


class FakeDevices:
    """``list_devices`` and the trial build replaced: ``broken`` names cannot build."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, infos: list[DeviceInfo],
                 broken: set[str]) -> None:
        self.infos, self.broken, self.trials = infos, broken, []
        self.cache = tmp_path / "pocl"
        monkeypatch.setenv("POCL_CACHE_DIR", str(self.cache))
        for var in ("AVRCL_DEVICE", "PYOPENCL_CTX"):
            monkeypatch.delenv(var, raising=False)
        probe.forget_verdicts()  # this process's, kept from other tests
        monkeypatch.setattr(dev, "list_devices", lambda: [(i, i.name) for i in self.infos])
        monkeypatch.setattr(probe, "trial_build", self._trial)

    def _trial(self, device: object) -> str | None:
        self.trials.append(device)
        return WHEEL_LOG if device in self.broken else None

    def forget(self) -> None:
        """A new process: nothing in memory, only the file."""
        probe.forget_verdicts()


def test_a_device_that_cannot_build_is_skipped_in_one_line(monkeypatch, tmp_path, caplog):
    # The newer PoCL ranks first; here it is the broken one, so the older is used.
    newer_broken = replace(DEBIAN, platform_index=0)
    older = replace(WHEEL, platform_index=1, name="pthread-fake-ok")
    fake = FakeDevices(monkeypatch, tmp_path, [older, newer_broken], broken={newer_broken.name})
    with caplog.at_level(logging.WARNING, logger="avrcl.ocl.device"):
        info, _ = dev.select_device()
    assert info == older
    lines = [r.getMessage() for r in caplog.records if r.name == "avrcl.ocl.device"]
    assert lines == ["skipping PoCL 3.1+debian 'pthread-fake-skylake-avx512': cannot build kernels here "
                     "(error: unknown target CPU 'generic'); using PoCL 3.0-rc2 'pthread-fake-ok'"]
    assert fake.trials == [newer_broken.name, older.name]


def test_the_first_device_that_builds_is_the_only_one_tried(monkeypatch, tmp_path, caplog):
    fake = FakeDevices(monkeypatch, tmp_path, [WHEEL, DEBIAN], broken={WHEEL.name})
    with caplog.at_level(logging.WARNING, logger="avrcl.ocl.device"):
        info, _ = dev.select_device()
    assert info == DEBIAN and fake.trials == [DEBIAN.name]  # the newest PoCL first, as before
    assert [r for r in caplog.records if r.name == "avrcl.ocl.device"] == []


def test_no_device_that_builds_names_the_cause_and_the_fix(monkeypatch, tmp_path):
    FakeDevices(monkeypatch, tmp_path, [WHEEL, replace(WHEEL, platform_index=1)], broken={WHEEL.name})
    with pytest.raises(OpenCLUnavailable) as e:
        dev.select_device()
    msg = str(e.value)
    assert msg.startswith("no OpenCL device here can build kernels (PoCL 3.0-rc2 'pthread-fake-generic': "
                          "error: unknown target CPU 'generic').")
    assert msg.count("pthread-fake-generic") == 1  # the wheel listed twice is named once
    assert "sudo apt-get install pocl-opencl-icd" in msg and "make sysdeps" in msg  # root
    assert "conda-forge" in msg and "OCL_ICD_VENDORS" in msg  # no root
    assert str(tmp_path / "pocl" / probe.VERDICTS_FILE) in msg


@pytest.mark.parametrize("how", ["argument", "AVRCL_DEVICE", "PYOPENCL_CTX"])
def test_an_explicit_choice_that_cannot_build_is_refused_not_replaced(monkeypatch, tmp_path, how):
    FakeDevices(monkeypatch, tmp_path, [DEBIAN, WHEEL], broken={WHEEL.name})
    spec = "3.0-rc2" if how != "PYOPENCL_CTX" else "0:0"  # PYOPENCL_CTX takes indices
    if how != "argument":
        monkeypatch.setenv(how, spec)
    with pytest.raises(OpenCLUnavailable, match=r"no OpenCL device matching '(3\.0-rc2|0:0)' .* can build "
                                                r"kernels \(PoCL 3\.0-rc2 .*unknown target CPU 'generic'.*Fix:"):
        dev.select_device(spec if how == "argument" else None)


def test_the_verdict_is_kept_per_device_and_version(monkeypatch, tmp_path):
    fake = FakeDevices(monkeypatch, tmp_path, [WHEEL, DEBIAN], broken={WHEEL.name})
    assert not dev.can_build(WHEEL, WHEEL.name).ok
    assert dev.can_build(DEBIAN, DEBIAN.name).ok
    assert fake.trials == [WHEEL.name, DEBIAN.name]
    kept = json.loads((fake.cache / probe.VERDICTS_FILE).read_text())["devices"]
    assert sorted(v["ok"] for v in kept.values()) == [False, True]
    assert any("pthread-fake-generic" in k and "3.0-rc2" in k for k in kept)

    fake.forget()  # a later process reads the file: no trial build
    v = dev.can_build(WHEEL, WHEEL.name)
    assert (v.ok, v.cause, v.cached) == (False, "error: unknown target CPU 'generic'", True)
    assert dev.select_device()[0] == DEBIAN
    assert len(fake.trials) == 2

    fake.forget()  # a new PoCL (driver version) is asked again
    newer = replace(WHEEL, driver_version="3.0-rc3")
    assert not dev.can_build(newer, WHEEL.name).cached and len(fake.trials) == 3

    fake.forget()  # a damaged file only costs a trial build, and is written whole again
    (fake.cache / probe.VERDICTS_FILE).write_text('{"format": 1, "devi')
    assert dev.can_build(DEBIAN, DEBIAN.name).ok and len(fake.trials) == 4
    assert json.loads((fake.cache / probe.VERDICTS_FILE).read_text())["format"] == 1
    assert [p.name for p in fake.cache.iterdir()] == [probe.VERDICTS_FILE]  # no temporaries left


def test_cause_is_the_build_logs_error_line():
    assert probe.cause_of(WHEEL_LOG) == "error: unknown target CPU 'generic'"
    assert probe.cause_of("<kernel>:1:3: error: use of undeclared identifier 'x'\n1 error generated.") == \
        "error: use of undeclared identifier 'x'"
    assert probe.cause_of("something went wrong\n\nclBuildProgram failed\n") == "clBuildProgram failed"
    assert probe.cause_of("") == "the build failed without a log"


def test_short_names_tell_platforms_apart():
    assert WHEEL.short() == "PoCL 3.0-rc2 'pthread-fake-generic'"
    assert _info(0, "CUDA 12.4", "NVIDIA H100", "GPU", platform="NVIDIA CUDA").short() == "NVIDIA CUDA 'NVIDIA H100'"


# ------------------------------------------------------------------------------------
# Real processes: the CLI as a user runs it.

def _wheel_icd() -> Path | None:
    spec = importlib.util.find_spec("pyopencl")  # not imported: this process's loader stays as it is
    for loc in (spec.submodule_search_locations or []) if spec else []:
        icd = Path(loc) / ".libs" / "pocl.icd"
        if icd.is_file():
            return icd
    return None


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    # AVRCL_REQUIRE_DEVICE (.ci/run sets it) is the outer run's rule, not the inner one's.
    env = {k: v for k, v in os.environ.items() if k not in ("AVRCL_DEVICE", "PYOPENCL_CTX", "AVRCL_REQUIRE_DEVICE")}
    env.update(POCL_CACHE_DIR=str(tmp_path / "pocl"), POCL_MAX_PTHREAD_COUNT="1", **extra)
    return env


def _avrcl(env: dict[str, str], *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "avrcl", *args], capture_output=True, text=True, env=env,
                          timeout=300, cwd=cwd)


def _wheel_only(tmp_path: Path) -> dict[str, str]:
    icd = _wheel_icd()
    assert icd is not None
    vendors = tmp_path / "vendors"
    vendors.mkdir()
    (vendors / "pocl.icd").write_bytes(icd.read_bytes())
    return _env(tmp_path, OCL_ICD_VENDORS=str(vendors))


def _assert_clear_refusal(r: subprocess.CompletedProcess[str], command: str) -> None:
    assert r.returncode != 0, r.stdout
    assert "Traceback" not in r.stderr, r.stderr
    assert f"avrcl {command}: error: no OpenCL device here can build kernels (" in r.stderr, r.stderr
    assert "pocl-opencl-icd" in r.stderr and "OCL_ICD_VENDORS" in r.stderr


@pytest.mark.skipif(_wheel_icd() is None, reason="pyopencl here is not the PyPI wheel with its own PoCL")
def test_only_the_wheels_pocl_lists_devices_and_says_whether_they_build(tmp_path):
    env = _wheel_only(tmp_path)
    r = _avrcl(env, "devices", "--json")
    rows = json.loads(r.stdout)["devices"]
    assert rows and all("3.0" in d["platform_version"] for d in rows)
    if all(d["can_build"] for d in rows):  # a CPU the wheel's LLVM knows
        assert r.returncode == 0, r.stderr
        return
    # This project's Zen 5 machines: every build fails with the wheel's LLVM 14.
    assert {d["build_problem"] for d in rows} == {"error: unknown target CPU 'generic'"}
    assert r.returncode == 3 and "Traceback" not in r.stderr
    text = _avrcl(env, "devices")
    _assert_clear_refusal(text, "devices")
    assert "builds kernels: no (error: unknown target CPU 'generic')" in text.stdout  # the list still shown
    kept = json.loads((tmp_path / "pocl" / probe.VERDICTS_FILE).read_text())["devices"]
    assert [v["ok"] for v in kept.values()] == [False]  # the wheel listed twice: one device, one verdict


@pytest.mark.slow
@pytest.mark.skipif(_wheel_icd() is None, reason="pyopencl here is not the PyPI wheel with its own PoCL")
def test_preprocess_with_only_the_wheel_stops_at_once_with_the_message(tmp_path):
    env = _wheel_only(tmp_path)
    assert _avrcl(env, "generate", "spirals", "-n", "2000", "-o", "s.npy", cwd=tmp_path).returncode == 0
    r = _avrcl(env, "preprocess", "s.npy", "--scene", "spirals", "-o", "s.avr", cwd=tmp_path)
    builds = json.loads(_avrcl(env, "devices", "--json").stdout)["devices"][0]["can_build"]
    if builds:  # a CPU the wheel's LLVM knows: the demo simply runs
        assert r.returncode == 0, r.stderr
    else:
        _assert_clear_refusal(r, "preprocess")


# The injected failure: every device's trial build fails, in the CLI's process and in
# its spawned pool workers (which import this file again as __mp_main__).
_NOTHING_BUILDS = textwrap.dedent(
    """
    import sys
    from avrcl.ocl import probe
    probe.trial_build = lambda device: "Build on fake:\\n\\nerror: unknown target CPU 'generic'\\n"
    if __name__ == "__main__":
        from avrcl.cli import main
        sys.exit(main(sys.argv[1:]))
    """
)


@pytest.mark.parametrize("command", ["devices", "preprocess", pytest.param("render", marks=pytest.mark.opencl)])
def test_every_command_refuses_clearly_where_nothing_builds(tmp_path, command):
    env = _env(tmp_path)
    driver = tmp_path / "nothing_builds.py"
    driver.write_text(_NOTHING_BUILDS)
    gen = _avrcl(env, "generate", "spirals", "-n", "2000", "-o", "s.npy", cwd=tmp_path)
    assert gen.returncode == 0, gen.stderr
    pre = ["preprocess", "s.npy", "--scene", "spirals", "--resolution", "32", "-o", "s.avr"]
    args = {"devices": ["devices"], "preprocess": pre, "render": ["render", "s.avr", "-o", "s.png"]}[command]
    if command == "render":  # a store made where a device builds, rendered where none does
        # (with this session's kernel cache: a cold one costs ~30 s of compiling here)
        made = _avrcl(dict(env, POCL_CACHE_DIR=os.environ.get("POCL_CACHE_DIR", env["POCL_CACHE_DIR"])), *pre,
                      cwd=tmp_path)
        assert made.returncode == 0, made.stderr
    # Its own verdicts file: the injected failure is never read from an earlier run's.
    nothing = dict(env, POCL_CACHE_DIR=str(tmp_path / "pocl-nothing-builds"))
    r = subprocess.run([sys.executable, str(driver), *args], capture_output=True, text=True, env=nothing,
                       timeout=300, cwd=tmp_path)
    _assert_clear_refusal(r, command)
    assert "unknown target CPU 'generic'" in r.stderr


# ------------------------------------------------------------------------------------
# The suite itself (tests/conftest.py): skips what needs a device, with the reason, or
# under AVRCL_REQUIRE_DEVICE=1 (as .ci/run sets it) fails the run.

def _pytest_where_nothing_builds(tmp_path: Path, **extra: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "nothing_builds_plugin.py").write_text(
        "from avrcl.ocl import probe\n"
        "probe.trial_build = lambda device: \"error: unknown target CPU 'generic'\"\n")
    env = _env(tmp_path, **extra)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(tmp_path), env.get("PYTHONPATH")]))
    here = Path(__file__).resolve().parent
    ids = ["tests/test_ocl.py::test_build_error_carries_log",  # needs a device (`rt`)
           "tests/test_device_probe.py::test_cause_is_the_build_logs_error_line"]  # does not
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "nothing_builds_plugin", "-p", "no:cacheprovider",
                           "-q", *ids], capture_output=True, text=True, env=env, timeout=300, cwd=here.parent)


def test_the_suite_skips_device_tests_with_the_reason_where_nothing_builds(tmp_path):
    r = _pytest_where_nothing_builds(tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 passed, 1 skipped" in r.stdout
    assert ("SKIPPED [1] tests/test_ocl.py:" in r.stdout and "no OpenCL device here can build kernels "
            "(PoCL" in r.stdout and "AVRCL_REQUIRE_DEVICE=1 makes this an error" in r.stdout), r.stdout
    assert "1 tests skipped: no OpenCL device can build kernels here" in r.stdout
    assert "sudo apt-get install pocl-opencl-icd" in r.stdout  # the fix, once, at the end


def test_the_suite_fails_where_nothing_builds_when_a_device_is_required(tmp_path):
    r = _pytest_where_nothing_builds(tmp_path, AVRCL_REQUIRE_DEVICE="1")
    assert r.returncode == pytest.ExitCode.USAGE_ERROR, r.stdout + r.stderr
    assert "AVRCL_REQUIRE_DEVICE is set and 1 selected tests need an OpenCL device, but no OpenCL device " \
           "here can build kernels" in r.stderr
    assert "passed" not in r.stdout


def test_the_runtime_takes_the_context_its_device_passed_the_trial_in(rt, monkeypatch, tmp_path):
    """PoCL drops its compiler's state with its last context, and the first build of a new
    one loaded it again (0.45 s of a cold first image): a trial that passes keeps its
    context, and the runtime made next takes that very context, once."""
    import pyopencl as cl

    monkeypatch.setenv("POCL_CACHE_DIR", str(tmp_path))  # no verdict kept: the trial runs
    probe.forget_verdicts()
    made = []

    class Recorded(cl.Context):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(cl, "Context", Recorded)
    runtime = dev.new_runtime(rt.spec)
    assert len(made) == 1 and runtime.context is made[0]  # the trial's, and no other
    assert runtime.device == rt.device
    assert probe.take_context(rt.device) is None  # taken once
    probe.forget_verdicts()
