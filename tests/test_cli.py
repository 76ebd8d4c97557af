"""The console script: --version and devices, run as a user would."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import avrcl


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "avrcl", *args], capture_output=True, text=True, timeout=300)


def test_version():
    r = _run("--version")
    assert r.returncode == 0
    assert r.stdout.strip() == f"avrcl {avrcl.__version__}"
    assert avrcl.__version__ != "0.0.0+unknown"


@pytest.mark.opencl
def test_devices_lists_pocl_cpu():
    r = _run("devices", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["devices"]
    assert any("pocl" in (d["platform"] + d["platform_version"]).lower() and "CPU" in d["type"] for d in rows)
    assert sum(d["selected"] for d in rows) == 1
    for d in rows:
        assert d["compute_units"] >= 1 and d["max_work_group_size"] >= 1
        assert isinstance(d["fp64"], bool)


@pytest.mark.opencl
def test_devices_text_and_compile_report():
    r = _run("devices", "--compile")
    assert r.returncode == 0, r.stderr
    assert "fp64:" in r.stdout and "max work-group size:" in r.stdout
    assert "build axpy.cl fp64=0:" in r.stdout


def test_bad_device_spec_is_a_clear_error():
    r = _run("--device", "no-such-platform", "devices")
    assert r.returncode != 0
    assert "no OpenCL device matches" in r.stderr


def test_no_command_prints_help():
    r = _run()
    assert r.returncode == 2
    assert "usage: avrcl" in r.stdout
