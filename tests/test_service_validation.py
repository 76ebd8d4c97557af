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
