"""Submission checks that need no server: what the service refuses before allocating anything."""

from __future__ import annotations

import numpy as np
import pytest
from avrcl.service.config import ServiceConfig
from avrcl.service.validation import JobInvalid, validate_job

from avrcl.core.segments import make_segments


def test_extra_levels_are_refused_not_dropped(tmp_path):
    np.save(tmp_path / "l.npy", make_segments([[0, 0, 0]], [[1, 1, 1]], 0.01))
    cfg = ServiceConfig(data_roots=(str(tmp_path),))
    spec = {"inputs": [{"path": "l.npy"}], "job": {"output": "o.avr"}, "grid": {"resolution": 16}}
    job, _ = validate_job(spec, str(tmp_path), cfg)
    assert job.grid.levels == ()
    with pytest.raises(JobInvalid, match="level 0 only"):
        validate_job({**spec, "grid": {"resolution": 16, "levels": [32]}}, str(tmp_path), cfg)


def test_a_target_psnr_is_refused_at_submission(tmp_path):
    """The pilot of --target-psnr runs in `avrcl preprocess`: the service says so when the
    job is submitted instead of accepting a job that fails when scheduled."""
    np.save(tmp_path / "l.npy", make_segments([[0, 0, 0]], [[1, 1, 1]], 0.01))
    cfg = ServiceConfig(data_roots=(str(tmp_path),))
    spec = {"inputs": [{"path": "l.npy"}], "job": {"output": "o.avr", "target_psnr": 28.0},
            "grid": {"resolution": 16}}
    with pytest.raises(JobInvalid, match="target-psnr"):
        validate_job(spec, str(tmp_path), cfg)
