"""Shared fixtures: the OpenCL runtime (honours AVRCL_DEVICE / PYOPENCL_CTX) and RNGs."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def rt():
    """The process-wide OpenCL runtime the pipeline itself would use."""
    from avrcl.ocl import get_runtime

    return get_runtime()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20041010)
