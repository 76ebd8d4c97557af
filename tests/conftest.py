"""Shared fixtures: the OpenCL runtime (honours AVRCL_DEVICE / PYOPENCL_CTX) and RNGs.

Tests that need an OpenCL device that can build kernels are found at collection:
those marked ``opencl``, those using the ``rt`` fixture, and the few listed in
:data:`DEVICE_MODULES` / :func:`_needs_device` that reach the device through the
pipeline without either. Where no device can build kernels here (only the PyPI
wheel's PoCL on a CPU its LLVM does not know), they are skipped with the reason and
the rest of the suite runs. ``AVRCL_REQUIRE_DEVICE=1`` (set by ``.ci/run``) makes a
missing device an error instead, so CI never passes by skipping.
"""

from __future__ import annotations

import os
from functools import cache

import numpy as np
import pytest

#: Modules that need a device without saying so by marker or fixture; the names are
#: their tests that do not (they run everywhere).
DEVICE_MODULES: dict[str, frozenset[str]] = {
    # BinKernel(...) makes its own runtime.
    "test_bin_kernel.py": frozenset({"test_thresholds_are_the_first_float32_of_each_block"}),
    "test_service_e2e.py": frozenset(),  # the real pipeline behind the service
    "test_viewer.py": frozenset(),  # every test opens a store the module preprocesses
    # The demo job runs in Slurm's worker jobs; the config and cache-slot tests need no device.
    "test_slurm.py": frozenset({"test_pocl_cache_slots_are_one_per_running_job", "test_cluster_config_keys_are_checked"}),
}


def _needs_device(item: pytest.Item) -> bool:
    if item.get_closest_marker("opencl") is not None or "rt" in getattr(item, "fixturenames", ()):
        return True
    # Tests run once per binning (test_partition's memory test, test_bin_kernel's
    # error naming): the "device" case needs one, the "host" case does not.
    params = getattr(getattr(item, "callspec", None), "params", {})
    for k in ("binning", "mode"):
        if params.get(k) in ("host", "device"):
            return params[k] == "device"
    host_only = DEVICE_MODULES.get(item.path.name)
    return host_only is not None and getattr(item, "originalname", item.name) not in host_only


@cache
def device_problem() -> str | None:
    """None when an OpenCL device can build kernels here, else why not (the selection's
    own message, naming the fix). Asked once per session, as the pipeline would."""
    from avrcl.core.errors import OpenCLUnavailable
    from avrcl.ocl import select_device

    try:
        select_device()
    except OpenCLUnavailable as exc:
        return str(exc)
    except ImportError as exc:  # pyopencl itself missing: the `pocl` extra not installed
        return f"pyopencl cannot be imported ({exc}). Fix: pip install -e '.[pocl,test]'"
    return None


@pytest.hookimpl(trylast=True)  # after -m/-k deselection: only the tests that will run count
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    needing = [it for it in items if _needs_device(it)]
    if not needing:
        return  # a host-only selection never touches OpenCL
    problem = device_problem()
    if problem is None:
        return
    if os.environ.get("AVRCL_REQUIRE_DEVICE", "") not in ("", "0"):
        raise pytest.UsageError(
            f"AVRCL_REQUIRE_DEVICE is set and {len(needing)} selected tests need an OpenCL device, "
            f"but {problem}")
    cause = problem.split(" Fix:", 1)[0].rstrip(".")  # the full message, fix included, ends the run's report
    skip = pytest.mark.skipif(True, reason=f"{cause}; AVRCL_REQUIRE_DEVICE=1 makes this an error")
    for it in needing:
        it.add_marker(skip)
    config.stash[_SKIPPED] = (len(needing), problem)


_SKIPPED = pytest.StashKey[tuple[int, str]]()


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:  # noqa: ANN001
    if _SKIPPED in config.stash:
        n, problem = config.stash[_SKIPPED]
        terminalreporter.write_sep("-", f"{n} tests skipped: no OpenCL device can build kernels here")
        terminalreporter.write_line(problem)


@pytest.fixture(scope="session")
def rt():
    """The process-wide OpenCL runtime the pipeline itself would use."""
    from avrcl.ocl import get_runtime

    return get_runtime()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20041010)


@pytest.fixture(scope="session")
def postgres():
    """A real PostgreSQL server for the session (tests/pg_server.py), stopped and removed
    after; the test is skipped, with the reason, where PostgreSQL or psycopg is not installed."""
    from pg_server import PostgresServer, unavailable

    why = unavailable()
    if why is not None:
        pytest.skip(why)
    server = PostgresServer()
    try:
        yield server.start()
    finally:
        server.stop()
