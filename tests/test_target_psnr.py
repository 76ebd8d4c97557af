"""``avrcl preprocess --target-psnr``: the pilot's locality claim, its estimator, the ladder, the
command line against ``avrcl reference`` + ``avrcl compare``, and the refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from avrcl.analysis import pilot as P
from avrcl.analysis.autotune import DEFAULT, FAST, RESOLUTIONS, ladder
from avrcl.analysis.compare import composite
from avrcl.analysis.reference import data_bounds, load_segments
from avrcl.core.errors import SceneError
from avrcl.io.generate import generate
from avrcl.jobs.jobfile import load_job


def avrcl(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run([sys.executable, "-m", "avrcl", *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    if check and p.returncode != 0:
        raise AssertionError(f"avrcl {' '.join(args)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return p


@pytest.fixture(scope="module")
def spirals(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate("spirals", 3000, 1, tmp_path_factory.mktemp("tp") / "spirals.npy")


# ------------------------------------------------------------------------- the ladder


def test_ladder_cheapest_first_and_fixed_settings_kept() -> None:
    free = ladder({})
    assert [c.as_dict["resolution"] for c in free] == [r for r in RESOLUTIONS for _ in (FAST, DEFAULT)]
    assert [c.as_dict["order"] for c in free[:2]] == [FAST["order"], DEFAULT["order"]]
    fixed = ladder({"resolution": 200, "order": 5})
    # only the tolerance is left to vary, at the fixed resolution and order
    assert [c.as_dict for c in fixed] == [{"order": 5, "resolution": 200, "tolerance": FAST["tolerance"]},
                                          {"order": 5, "resolution": 200, "tolerance": DEFAULT["tolerance"]}]
    assert len(ladder({"resolution": 64, "order": 5, "tolerance": 0.0})) == 1  # all fixed: one candidate


# ---------------------------------------------------------------- the estimator, by hand


def test_stratified_estimate_exact_when_every_tile_is_drawn() -> None:
    """Brute force: drawing every occupied tile, the estimate is the image's own MSE, SE 0."""
    from avrcl.core.camera import Camera

    rng = np.random.default_rng(3)
    s = P.PilotSample(64, Camera(eye=(0.0, -5.0, 0.0), target=(0.0, 0.0, 0.0), width=64, height=32), 16, [(0, 0), (1, 0), (3, 1), (2, 1)], [0, 0, 1, 1], [2, 2],
                      4, np.zeros(0), 1)
    ref = rng.random((32, 64, 4)) * 0.5
    img = ref.copy()
    for tx, ty in s.tiles:  # errors only in the drawn (occupied) tiles; the rest agree exactly
        img[ty * 16:(ty + 1) * 16, tx * 16:(tx + 1) * 16, :3] += rng.normal(0, 0.05, (16, 16, 3))
    s.reference = ref
    mse, psnr, se = P.estimate(s, P.tile_errors(s, img))
    a, b = np.clip(composite(ref), 0, 1), np.clip(composite(img), 0, 1)
    exact = float(np.mean((a - b) ** 2))
    assert mse == pytest.approx(exact, rel=1e-12)
    assert psnr == pytest.approx(-10 * np.log10(exact), rel=1e-12)
    assert se == 0.0  # finite-population correction: nothing left unsampled


# --------------------------------------------------- locality: the pilot's tiles are exact


@pytest.mark.slow
def test_pilot_tiles_equal_the_full_images(spirals: Path, tmp_path: Path, rt) -> None:  # noqa: ANN001
    """A drawn tile's pixels in the pilot (AVR of the sample's segments, their tube
    reference) are those of the full scene's images, bit for bit: the claim that makes the
    prediction a sampling estimate only."""
    from avrcl.jobs.pipeline import run_job
    from avrcl.render import Renderer, RenderSettings
    from avrcl.store import open_store

    job = load_job(None, inputs=[{"path": str(spirals)}],
                   settings={"preset": "spirals", "output": str(tmp_path / "full.avr"), "resolution": 48,
                             "block_size": 8, "workers": 1})
    segs = load_segments(job.input_specs())
    bounds = data_bounds(segs)
    s = P.draw_sample(job, segs, bounds, 48, 96, 96, tiles=4, tile_px=16, seed=2)
    assert 0 < len(s.segments) < len(segs)
    P.render_reference(s, job.scene, rt, 2)
    settings = {"resolution": 48, "order": 4, "tolerance": 1e-2}
    sub = P.sample_job(job, s, settings, bounds, tmp_path / "pilot")  # what run_candidate preprocesses
    run_job(sub, executor="serial")
    pilot_img = Renderer(open_store(sub.output), rt).render(s.camera, RenderSettings()).image

    from dataclasses import replace

    from avrcl.analysis.reference import render_tubes

    full_job = replace(job, scene=replace(job.scene, sh=replace(job.scene.sh, order=4, tolerance=1e-2)))
    run_job(full_job, executor="serial")
    full_img = Renderer(open_store(full_job.output), rt).render(s.camera, RenderSettings()).image
    full_ref = render_tubes(segs, job.scene, s.camera, 2, rt=rt).image
    p = s.tile_px
    for tx, ty in s.tiles:
        sl = (slice(ty * p, (ty + 1) * p), slice(tx * p, (tx + 1) * p))
        np.testing.assert_array_equal(pilot_img[sl], full_img[sl])
        np.testing.assert_array_equal(s.reference[sl], full_ref[sl])
    mse, psnr, se = P.estimate(s, P.tile_errors(s, pilot_img))
    assert mse > 0 and np.isfinite(psnr) and se >= 0


# ------------------------------------------------- the command line, predicted vs measured


@pytest.mark.slow
@pytest.mark.opencl
def test_cli_prediction_within_tolerance_of_reference_and_compare(spirals: Path, tmp_path: Path) -> None:
    """``--target-psnr`` then ``avrcl render`` + ``reference --like`` + ``compare``: measured
    within 2 dB of predicted. 2 dB: the pilot's only error is sampling (the tiles are
    exact, test above), and here 8 of the ~10 occupied tiles are drawn, so the estimate is
    nearly a census (stated standard error ~0.3-0.5 dB): 2 dB is over 4 of them; the
    100k-segment runs of docs/accuracy.md section 6 land within 0.25 dB with 16 tiles."""
    out = tmp_path / "t.avr"
    p = avrcl("preprocess", str(spirals), "--scene", "spirals", "-o", str(out), "--target-psnr", "30",
              "--target-size", "128x128", "--pilot-tiles", "8", "--resolution", "128", "--order", "4",
              "--workers", "1", "--json",
              cwd=tmp_path)
    summary = json.loads(p.stdout)
    chosen = summary["target"]["chosen"]
    assert "pilot" in p.stderr and "predicted PSNR" in p.stderr  # progress and the table
    predicted = chosen["predicted_psnr"]
    assert predicted >= 30
    avrcl("render", str(out), "-o", str(tmp_path / "a.exr"), "--size", "128x128", cwd=tmp_path)
    assert [c["settings"] for c in summary["target"]["candidates"]] == [  # given: fixed on every rung
        {"order": 4, "resolution": 128, "tolerance": 0.01}, {"order": 4, "resolution": 128, "tolerance": 0.001}]
    avrcl("reference", str(spirals), "--scene", "spirals", "--like", str(tmp_path / "a.exr"),
          "-o", str(tmp_path / "r.exr"), cwd=tmp_path)
    c = json.loads(avrcl("compare", str(tmp_path / "r.exr"), str(tmp_path / "a.exr"), "--json", cwd=tmp_path).stdout)
    assert abs(c["full"]["psnr"] - predicted) <= 2.0, (c["full"]["psnr"], predicted)
    info = json.loads(avrcl("info", str(out), "--json", cwd=tmp_path).stdout)
    assert max(info["levels"][0]["grid"]["shape"]) == chosen["settings"]["resolution"]  # the chosen grid


# ------------------------------------------------------------------------------- refusals


@pytest.mark.opencl
def test_unreachable_target_stops_before_preprocessing(spirals: Path, tmp_path: Path) -> None:
    out = tmp_path / "no.avr"
    p = avrcl("preprocess", str(spirals), "--scene", "spirals", "-o", str(out), "--target-psnr", "90",
              "--resolution", "16", "--order", "4", "--tolerance", "0.01", "--target-size", "64x64",
              "--pilot-tiles", "2", "--block-size", "8", cwd=tmp_path, check=False)
    assert p.returncode != 0
    assert "--target-psnr 90: no candidate reaches the target" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


def test_pilot_flags_need_a_target_and_bad_values_are_named(spirals: Path, tmp_path: Path) -> None:
    p = avrcl("preprocess", str(spirals), "-o", str(tmp_path / "x.avr"), "--psnr-margin", "1", cwd=tmp_path,
              check=False)
    assert p.returncode != 0 and "--psnr-margin is for --target-psnr" in p.stderr
    p = avrcl("preprocess", str(spirals), "-o", str(tmp_path / "x.avr"), "--target-psnr", "30",
              "--target-size", "big", cwd=tmp_path, check=False)
    assert p.returncode != 0 and "--target-size must be WxH" in p.stderr
    p = avrcl("preprocess", str(spirals), "-o", str(tmp_path / "x.avr"), "--target-psnr", "-3", cwd=tmp_path,
              check=False)
    assert p.returncode != 0 and "target_psnr" in p.stderr and "greater than 0" in p.stderr
    assert not (tmp_path / "x.avr").exists()


def test_job_file_target_is_read_and_run_job_refuses_it(spirals: Path, tmp_path: Path) -> None:
    """``[job] target_psnr`` is the one job model's; a front door that does not run the
    pilot (the pipeline itself, hence the service) refuses it rather than ignoring it."""
    from avrcl.jobs.pipeline import run_job

    jf = tmp_path / "j.toml"
    jf.write_text(f'[job]\ntarget_psnr = 27.5\noutput = "o.avr"\n[[inputs]]\npath = "{spirals}"\n')
    job = load_job(jf)
    assert job.target_psnr == 27.5
    with pytest.raises(SceneError, match="target_psnr 27.5 dB asks for settings chosen by a pilot"):
        run_job(job)
    assert not (tmp_path / "o.avr").exists()
    bad = tmp_path / "b.toml"
    bad.write_text(f'[job]\ntarget_psnr = "high"\n[[inputs]]\npath = "{spirals}"\n')
    with pytest.raises(SceneError, match=r"job\.target_psnr"):
        load_job(bad)


@pytest.mark.opencl
def test_python_api_runs_the_pilot_and_keeps_given_settings(spirals: Path, tmp_path: Path) -> None:
    import avrcl

    r = avrcl.preprocess(str(spirals), tmp_path / "p.avr", resolution=24, block_size=8, order=4, target_psnr=10,
                         workers=1)
    assert r.target is not None and r.target["target_psnr"] == 10
    # resolution and order were given: only the tolerance was the pilot's, and its cheap one meets 10 dB
    assert r.target["chosen"]["settings"] == {"order": 4, "resolution": 24, "tolerance": 0.01}
    assert r.target["chosen"]["predicted_psnr"] >= 10.3  # the target plus the least margin
    assert r.store.summary()["voxels"] > 0
