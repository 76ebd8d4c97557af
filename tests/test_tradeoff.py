"""avrcl.analysis (the trade study): Pareto fronts, the recommendation, the grid, and a tiny end-to-end study."""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np
import pytest

from avrcl.analysis.fronts import mark_fronts, pareto_front, recommend
from avrcl.analysis.tradeoff_grid import (
    HEADLIGHT,
    WORLD,
    Setting,
    default_grid,
    effective_key,
    job_dict,
    tiny_grid,
)
from avrcl.analysis.tradeoff_result import Row
from avrcl.analysis.tradeoff_run import run_study
from avrcl.cli.analysis import configure_tradeoff
from avrcl.jobs.jobfile import job_from_dict


def _brute_front(cost, err):
    """O(n^2) definition, written independently of the implementation's vector form."""
    out = []
    for i in range(len(cost)):
        dominated = False
        for j in range(len(cost)):
            if j != i and cost[j] <= cost[i] and err[j] <= err[i] and (cost[j] < cost[i] or err[j] < err[i]):
                dominated = True
        out.append(not dominated)
    return np.array(out)


@pytest.mark.parametrize("n", [0, 1, 2, 7, 59])
def test_pareto_front_matches_brute_force(n):
    rng = np.random.default_rng(n)
    # Integer-valued costs and errors: ties happen, and ties must not dominate.
    cost = rng.integers(0, 6, n).astype(float)
    err = rng.integers(0, 6, n).astype(float)
    np.testing.assert_array_equal(pareto_front(cost, err), _brute_front(cost, err))


def test_pareto_front_known_case():
    # (1, 5) (2, 3) (3, 3) (4, 1) (5, 2): (3, 3) is dominated by (2, 3), (5, 2) by (4, 1).
    np.testing.assert_array_equal(pareto_front([1, 2, 3, 4, 5], [5, 3, 3, 1, 2]),
                                  [True, True, False, True, False])
    # Exact duplicates are both kept (neither is strictly better).
    np.testing.assert_array_equal(pareto_front([1, 1], [2, 2]), [True, True])


def _row(case, name, pre, err, nbytes=1000):
    return Row(case=case, name=name, knob="k", method="m", order=8, subdivisions=3, tolerance=1e-3,
               precision="float32", kernel_dtype="float32", resolution=256, specular_table_size=1024,
               evaluation="block", preprocess_s=pre, render_ms=0.0, load_ms=0.0, store_bytes=nbytes,
               coeffs_per_voxel=1.0, rmse=err, psnr=0.0, ssim=1 - err, rmse_blur=err, psnr_blur=0.0,
               ssim_blur=1 - err, sigma_px=1.0)


def test_recommend_cheapest_within_slack_in_every_case():
    rows = [
        _row("h", "slow best", 10.0, 0.100), _row("w", "slow best", 20.0, 0.200),
        _row("h", "cheap", 1.0, 0.104), _row("w", "cheap", 2.0, 0.230),  # 15 % worse in w: out
        _row("h", "middle", 3.0, 0.103), _row("w", "middle", 6.0, 0.208),  # within 5 % in both
        _row("h", "only h", 0.5, 0.200),  # did not run in w: out
    ]
    mark_fronts(rows, "rmse")
    assert recommend(rows, "rmse", 0.05, also=()) == "middle"
    assert [r.name for r in rows if r.recommended] == ["middle", "middle"]
    assert recommend(rows, "rmse", 0.20, also=()) == "cheap"
    assert {r.name for r in rows if r.case == "h" and r.front_time} == {"only h", "cheap", "middle", "slow best"}
    # A point that another beats on both cost and error is off the front.
    worse = [_row("h", "a", 1.0, 0.1), _row("h", "b", 2.0, 0.1)]
    mark_fronts(worse, "rmse")
    assert [r.front_time for r in worse] == [True, False]
    assert {r.name for r in rows if r.case == "w" and r.front_time} == {"slow best", "middle", "cheap"}


def test_grid_skips_what_cannot_change_the_result(tmp_path):
    seen = {}
    for case in (HEADLIGHT, WORLD):
        keys = []
        for s in default_grid():
            job = job_from_dict(job_dict(str(tmp_path / "x.npy"), str(tmp_path / "x.avr"), "spirals", case, s), ".")
            keys.append((s.name, effective_key(job, s)))
        seen[case.name] = dict(keys)
    h, w = seen["headlight"], seen["world"]
    # Funk-Hecke reads neither the view samples nor the specular table.
    assert h["subdivisions 3"] == h["default"] and h["specular table 64"] == h["default"]
    assert w["subdivisions 3"] != w["default"] and w["specular table 64"] != w["default"]
    # "sampled" is what a world light runs anyway; under the headlight it is its own point.
    assert w["sampled (headlight)"] == w["default"] and h["sampled (headlight)"] != h["default"]
    # A render-only knob keeps its own key (its store is reused, not its image).
    assert h["per-voxel evaluation"] != h["default"]
    # Underdetermined fits are refused by the voxelizer: the harness does not run them.
    s = Setting.make("bad", "combined", sh={"order": 16, "subdivisions": 2})
    job = job_from_dict(job_dict(str(tmp_path / "x.npy"), str(tmp_path / "x.avr"), "spirals", WORLD, s), ".")
    assert effective_key(job, s) is None


def test_setting_round_trip():
    for s in default_grid():
        assert Setting.from_dict(json.loads(json.dumps(s.to_dict()))) == s


@pytest.mark.slow  # ~10-18 s on the shared 2-core machine
@pytest.mark.opencl
def test_tiny_study_end_to_end(tmp_path):
    """5k spirals at 32^3, 4 settings x 2 light cases, 96x96 px, 4x4 reference: < 30 s here."""
    from avrcl.io.generate import generate
    from avrcl.io.imageio import read_image

    seg = generate("spirals", 5000, 1, tmp_path / "s.npy")
    calls = []

    def counted_reference(req):
        from avrcl.analysis.tradeoff_reference import supersampled_reference

        calls.append(req.supersample)
        return supersampled_reference(req)

    kw = dict(preset="spirals", grid=tiny_grid(), width=96, height=96, supersample=4,
              base={"grid": {"resolution": 32}}, workers=1, reference_fn=counted_reference)
    res = run_study(str(seg), tmp_path / "out", **kw)
    assert calls == [4, 4]  # one reference per light case
    names = {(r.case, r.name) for r in res.rows}
    assert names == {(c, s.name) for c in ("headlight", "world") for s in tiny_grid()}
    for r in res.rows:
        assert r.preprocess_s > 0 and r.render_ms > 0 and r.store_bytes > 0
        # AVR at 32^3 against a 4x4 reference of thin red tubes: close but not equal.
        # (at 96 px a voxel is ~1.5 px; measured RMSE ~0.012, SSIM ~0.94)
        assert 0 < r.rmse < 0.05 and 0.8 < r.ssim < 1.0
        # The voxel-footprint blur removes most of the sub-voxel difference.
        assert r.rmse_blur < r.rmse
        assert 1.0 < r.sigma_px < 2.5
    # A render-only knob reuses the default's store (same bytes), not its image.
    by = {(r.case, r.name): r for r in res.rows}
    d, v = by[("world", "default")], by[("world", "per-voxel evaluation")]
    assert v.store_bytes == d.store_bytes and v.evaluation == "voxel"
    # A larger tolerance keeps fewer coefficients.
    assert by[("world", "tolerance 1e-2")].coeffs_per_voxel < d.coeffs_per_voxel
    assert res.recommended in {s.name for s in tiny_grid()}
    assert sum(r.recommended for r in res.rows) == 2
    for case in ("headlight", "world"):
        assert any(r.front_time for r in res.rows if r.case == case)
    out = tmp_path / "out"
    with open(out / "tradeoff.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(res.rows) and "front_time" in table[0]
    assert "| **" in (out / "tradeoff.md").read_text()
    assert (out / "tradeoff.png").stat().st_size > 10_000
    assert json.loads((out / "tradeoff.json").read_text())["recommended"] == res.recommended
    img, meta = read_image(out / "images" / "world-default.png")
    assert img.shape == (96, 96, 4) and "camera" in meta
    # Second run: the references come from the cache.
    calls.clear()
    res2 = run_study(str(seg), tmp_path / "out", **{**kw, "grid": tiny_grid()[:1]})
    assert calls == [] and all(v["cached"] for v in res2.references.values())


def test_cli_arguments():
    p = argparse.ArgumentParser()
    configure_tradeoff(p)
    a = p.parse_args(["s.npy", "-o", "d", "--cases", "world", "--grid", "tiny", "--supersample", "4"])
    assert a.cases == "world" and a.grid == "tiny" and a.supersample == 4 and a.error == "rmse_blur"


def test_recommend_holds_the_resolution_and_prefers_the_front():
    fine_h, fine_w = _row("h", "fine", 5.0, 0.05), _row("w", "fine", 5.0, 0.05)
    fine_h.resolution = fine_w.resolution = 384  # much better, but at another resolution
    rows = [fine_h, fine_w,
            _row("h", "default", 2.0, 0.100), _row("w", "default", 2.0, 0.100),
            _row("h", "lean", 1.0, 0.102), _row("w", "lean", 1.0, 0.103)]
    mark_fronts(rows, "rmse")
    # All resolutions: nothing at 256 is within 5 % of the 384 point, and 384 is the only choice.
    assert recommend(rows, "rmse", 0.05, also=()) == "fine"
    # At 256: "lean" is cheapest and within 5 % of the best at 256 in both cases.
    assert recommend(rows, "rmse", 0.05, also=(), resolution=256) == "lean"
    assert not fine_h.recommended and rows[4].recommended


@pytest.mark.parametrize("shape, size", [((9, 7), 3), ((5, 5), 5), ((6, 11), 1), ((8, 8), 4)])
def testdensest_window_is_the_brightest_window(shape, size):
    """Figure 4's crop: the window of greatest mean luminance, by brute force over every
    position (ties: the first in row-major order)."""
    from avrcl.analysis.compare import LUMINANCE
    from avrcl.analysis.figure4 import densest_window

    rng = np.random.default_rng(sum(shape) * 10 + size)
    img = rng.random((*shape, 4))
    lum = img[..., :3] @ LUMINANCE
    h, w = shape
    sums = np.array([[lum[r : r + size, c : c + size].sum() for c in range(w - size + 1)] for r in range(h - size + 1)])
    assert densest_window(img, size) == tuple(int(x) for x in np.unravel_index(np.argmax(sums), sums.shape))
    with pytest.raises(ValueError, match="window"):
        densest_window(img, min(shape) + 1)


def testfigure4_plot_of_images_smaller_than_the_crop(tmp_path):
    """`avrcl tradeoff --figure4 --size 48x48` crashed: its images are smaller than the 96 px crop.
    Now the crop is the whole image."""
    from avrcl.analysis.figure4 import figure4_plot
    from avrcl.io.imageio import read_png

    rng = np.random.default_rng(3)
    imgs = {k: rng.random((48, 40, 4)).astype(np.float32) for k in ("AVR", "10x10", "32x32")}
    figure4_plot(tmp_path / "f.png", [("1,000 segments", imgs)], crop=96)
    png, _ = read_png(tmp_path / "f.png")
    assert png.ndim == 3 and png.shape[0] > 100
