"""``avrcl view``: its HTTP endpoints and security on a real server, the coefficient encoding
against the store's reader, and the page in headless Chromium (WebGL2 on SwiftShader, and
with WebGL off) against ``avrcl render`` at the same cameras and controls."""

from __future__ import annotations

import base64
import json
import os
import shlex
import subprocess
import sys
import urllib.parse
from pathlib import Path

import httpx
import numpy as np
import pytest
from headless_page import open_page

#: WebGL2 without a GPU: ANGLE on SwiftShader, Chromium's software renderer.
SWIFTSHADER = ("--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
NO_WEBGL = ("--disable-gpu", "--disable-webgl")
#: The issue's bar: the page's frames agree with `avrcl render` to within this PSNR (dB).
MIN_PSNR = 35.0


def _avrcl(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "avrcl", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two line types (two seeds of the spirals scene) on a grid of about 24x24x32 in eight 16^3 blocks,
    so the per-block basis differs between blocks."""
    d = tmp_path_factory.mktemp("viewer")
    for seed in ("1", "2"):
        r = _avrcl("generate", "spirals", "-n", "1500", "--seed", seed, "-o", f"s{seed}.npy", cwd=d)
        assert r.returncode == 0, r.stderr
    # one worker: a pool's start-up and its kernel builds cost more than these 8 blocks
    r = _avrcl("preprocess", "a=s1.npy", "b=s2.npy", "-o", "v.avr", "--resolution", "32", "--block-size", "16",
               "--workers", "1", cwd=d)
    assert r.returncode == 0, r.stderr
    return d / "v.avr"


class Viewer:
    """``avrcl view STORE --port 0`` as a person starts it; ``url`` from what it prints."""

    def __init__(self, store: Path, *args: str, env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "avrcl", "view", str(store), "--port", "0", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("avrcl view: http://"):
            self.proc.kill()
            raise AssertionError(f"no URL printed: {line!r} {self.proc.stderr.read() if self.proc.stderr else ''}")
        self.url = line.split(": ", 1)[1].strip()

    def close(self) -> None:
        self.proc.terminate()
        self.proc.communicate(timeout=20)


@pytest.fixture(scope="module")
def viewer(store: Path):
    v = Viewer(store)
    yield v
    v.close()


def page_frames(url: str, views: list[dict], profile: Path, flags: tuple[str, ...], out: Path,
                sh_dirs: list[list[float]] | None = None) -> tuple[str, list[str], list[list[float]] | None]:
    """Open the page in headless Chromium and have it draw ``views`` in turn; write frame i
    (the canvas as PNG, what "save PNG" saves) to ``out/page{i}.png``; (mode, command lines,
    the shaders' SH basis at ``sh_dirs``, (ndirs, nc), when asked)."""
    full = f"{url}?test=1&views={urllib.parse.quote(json.dumps(views))}"
    if sh_dirs is not None:
        full += f"&shdirs={urllib.parse.quote(json.dumps(sh_dirs))}"
    data, _ = open_page(full, profile, flags)
    assert data.get("loaded") == "1", data.get("error")
    prefix = "data:image/png;base64,"
    for i in range(len(views)):
        assert data[f"frame{i}"].startswith(prefix)
        (out / f"page{i}.png").write_bytes(base64.b64decode(data[f"frame{i}"][len(prefix):]))
    sh = json.loads(data["sh"]) if sh_dirs is not None else None
    return data["mode"], [data[f"command{i}"] for i in range(len(views))], sh


def render_command_line(command: str, cwd: Path, subprocess_run: bool = False) -> Path:
    """Run the page's ``avrcl render`` command line (its ``-o`` file in ``cwd``): through the
    console's parser in this process (a child's start-up and OpenCL set-up cost seconds),
    or as a child process when ``subprocess_run``."""
    from avrcl.cli import main

    argv = shlex.split(command)
    assert argv[:2] == ["avrcl", "render"] and "-o" in argv, argv
    at = argv.index("-o") + 1
    out = cwd / argv[at]
    argv[at] = str(out)
    if subprocess_run:
        r = _avrcl(*argv[1:], cwd=cwd)
        assert r.returncode == 0, r.stderr
    else:
        assert main(argv[1:]) == 0
    return out


def psnr(a: Path, b: Path) -> float:
    from avrcl.analysis.compare import compare_files

    return compare_files(a, b, blur_images=False).full.psnr


# ------------------------------------------------------------------------------ HTTP


def test_endpoints(viewer: Viewer, store: Path) -> None:
    from avrcl.store import open_store
    from avrcl.view.encoding import TEXTURE_WIDTH, load_texture

    with httpx.Client(base_url=viewer.url, timeout=30) as http:
        page = http.get("/")
        assert page.status_code == 200 and "viewer.js" in page.text
        assert "WebGL2" in http.get("/viewer.js").text and "avr_raycast" in http.get("/shaders.js").text
        assert http.get("/other.js").status_code == 404
        m = http.get("/manifest").json()
        assert m["types"] == ["a", "b"] and m["channels"][0] == "area" and m["sh_order"] >= 2
        shape = [int(x) for x in open_store(store).grid(0).shape]
        assert m["levels"][0]["shape"] == shape and m["default_level"] == 0
        meta = http.get("/region", params={"level": 0}).json()
        assert meta["dims"] == shape and meta["texture_width"] == TEXTURE_WIDTH
        body = http.get("/region.bin", params={"level": 0}).content
        assert len(body) == meta["rows"] * TEXTURE_WIDTH * 16 == meta["bytes"]
        # what the page receives is the encoding, byte for byte
        tex = load_texture(open_store(store), 0, None)
        assert body == tex.data.astype("<f4").tobytes()
        roi = http.get("/region", params={"level": 0, "roi": "-0.2,-0.2,-0.2,0.3,0.3,0.3"}).json()
        assert all(0 < n < full for n, full in zip(roi["dims"], meta["dims"], strict=True)), roi["dims"]
        view = {"camera": m["default_camera"], "styles": {"b": {"visible": False}}}
        cmd = http.get("/command", params={"view": json.dumps(view)}).json()["command"]
        assert cmd.startswith(f"avrcl render {store.resolve()} -o view.png --size=512x512") and "--type=b:visible=0" in cmd
        # bad input: 400 with the reason, never a traceback
        for path, params, words in (("/region", {"level": 7}, "level 7"),
                                    ("/region", {"level": 0, "roi": "1,2"}, "six"),
                                    ("/command", {"view": "{"}, "not JSON"),
                                    ("/command", {"view": json.dumps({**view, "styles": {"zz": {}}})}, "'zz'"),
                                    ("/frame.png", {"view": json.dumps({"camera": {"eye": [0, 0, 0]}})}, "camera")):
            r = http.get(path, params=params)
            assert r.status_code == 400 and words in r.json()["detail"], (path, r.text)


def test_a_region_too_large_is_refused(store: Path) -> None:
    from avrcl.core.errors import SceneError
    from avrcl.view.app import ViewStore

    vs = ViewStore(store, max_bytes=1 << 20)
    with pytest.raises(SceneError, match="coarser level or a region"):
        vs.region(0, None)
    assert vs.region(0, ((-0.1, -0.1, -0.1), (0.1, 0.1, 0.1))).meta["bytes"] <= 1 << 20


def test_host_header_is_refused(viewer: Viewer) -> None:
    r = httpx.get(viewer.url + "manifest", headers={"Host": "evil.example"})
    assert r.status_code == 400 and "evil.example" in r.json()["detail"]
    assert httpx.get(viewer.url + "manifest", headers={"Host": "localhost"}).status_code == 200


def test_a_non_loopback_bind_needs_the_token(store: Path, tmp_path: Path) -> None:
    from test_service_fakes import LiveServer

    from avrcl.view.app import ViewStore, create_view_app

    env = {k: v for k, v in os.environ.items() if k != "AVRCL_TOKEN"}
    r = subprocess.run([sys.executable, "-m", "avrcl", "view", str(store), "--host", "0.0.0.0", "--port", "0"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 1 and "without a token" in r.stderr and "Traceback" not in r.stderr
    # The app as bound to every interface (the socket is loopback's, port 0): the token everywhere.
    with LiveServer(create_view_app(ViewStore(store), "0.0.0.0", "s3cret")) as live, \
            httpx.Client(base_url=live.url, timeout=30) as c:
        assert c.get("/manifest").status_code == 401
        assert c.get("/", headers={"Authorization": "Bearer nope"}).status_code == 401
        assert c.get("/manifest", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_the_encoding_is_the_readers_coefficients(store: Path) -> None:
    from avrcl.store import open_store
    from avrcl.view.encoding import load_texture

    s = open_store(store)
    tex = load_texture(s, 0, None)
    nx, ny, nz = (int(x) for x in tex.dims)
    expect = np.zeros((len(s.types), s.nch, s.nc, nz, ny, nx), np.float32)
    occupied = np.zeros((nz, ny, nx), bool)
    for t in range(len(s.types)):
        for rec in s.blocks(0, t):
            bd = s.read_block(rec)
            x, y, z = bd.voxel_xyz().T
            expect[t, :, :, z, y, x] = bd.dense()
            occupied[z, y, x] = True
    got = tex.values()
    nlm = len(tex.lms)
    np.testing.assert_array_equal(got[:, :, :nlm], expect[:, :, tex.lms])  # exact: the same float32 values
    assert not got[:, :, nlm:].any()  # the last group's padding
    assert not np.delete(expect, tex.lms, axis=2).any()  # no stored index left out
    np.testing.assert_array_equal(tex.occupancy() == 1.0, occupied)


# ------------------------------------------------------------------------------ the page

CAMERAS = [
    {"camera": {"width": 256, "height": 256}},  # the default framing
    {"camera": {"eye": [3.0, 0.6, 0.4], "target": [0.0, 0.0, 0.0], "up": [0, 0, 1], "projection": "orthographic",
                "ortho_height": 2.0, "width": 256, "height": 256}},
    {"camera": {"eye": [-0.9, -1.3, -1.6], "target": [0.05, 0.0, 0.1], "up": [0, 1, 0], "fov_deg": 45.0,
                "width": 256, "height": 192}, "evaluation": "voxel"},
]
#: The first camera with type b hidden, type a thicker and orange, and more opacity.
CONTROLS = {**CAMERAS[0], "styles": {"b": {"visible": False}, "a": {"scale": 2.0, "tint": [1.0, 0.4, 0.2]}},
            "opacity_scale": 1.5}


#: Directions for the check of the shaders' SH basis: the poles and axes (where the
#: recurrences meet sin(theta) = 0 and (x + iy)^m vanishes), then random ones.
SH_DIRS = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [1, 1, 1], [1e-4, 0, -1],
           *np.random.default_rng(19).normal(size=(24, 3)).round(6).tolist()]


#: The first camera on a region of interest (the page loads that region's texels).
ROI = {**CAMERAS[0], "roi": [-0.35, -0.3, -0.45, 0.3, 0.35, 0.4]}
#: The first camera after a drag (orbit), a shift drag (pan) and a wheel turn (zoom).
MOVED = {**CAMERAS[0], "orbit": [60, 25], "pan": [12, -8], "zoom": 0.8}


@pytest.fixture(scope="module")
def webgl_frames(viewer: Viewer, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str], list]:
    """The three cameras and the control change, drawn in one page (WebGL2 on SwiftShader),
    and the shaders' SH basis at SH_DIRS."""
    d = tmp_path_factory.mktemp("webgl")
    mode, commands, sh = page_frames(viewer.url, [*CAMERAS, CONTROLS, MOVED, ROI], d / "profile", SWIFTSHADER, d, SH_DIRS)
    assert mode == "webgl2"
    return d, commands, sh


@pytest.mark.slow
def test_the_shaders_sh_basis_is_avrcls(webgl_frames: tuple[Path, list[str], list], store: Path) -> None:
    from avrcl.core.sh import real_sh
    from avrcl.store import open_store

    order = open_store(store).sh_order
    got = np.array(webgl_frames[2])
    want = real_sh(np.array(SH_DIRS, dtype=np.float64), order)
    assert got.shape == want.shape
    # float32 recurrences (evaluate.cl's, with its float32 constants): |Y| <= sqrt((2l+1)/(2 pi))
    # <= 1.5 up to order 8, and each of the <= 2L steps adds a few float32 ulps (1.2e-7 each).
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5)


@pytest.mark.slow
def test_webgl_frames_agree_with_avrcl_render(webgl_frames: tuple[Path, list[str], list]) -> None:
    d, commands, _ = webgl_frames
    for i in range(len(CAMERAS)):
        (d / f"r{i}").mkdir()
        rendered = render_command_line(commands[i], d / f"r{i}", subprocess_run=i == 0)
        value = psnr(d / f"page{i}.png", rendered)
        assert value >= MIN_PSNR, (i, value, commands[i])


@pytest.mark.slow
def test_a_control_change_changes_the_image_as_the_renderer_predicts(webgl_frames: tuple[Path, list[str], list]) -> None:
    d, commands, _ = webgl_frames
    changed = d / "page3.png"
    assert "--type=b:visible=0" in commands[3] and "--opacity-scale=1.5" in commands[3]
    assert "--type=a:scale=2,tint=1:0.4:0.2" in commands[3]
    (d / "r3").mkdir()
    rendered = render_command_line(commands[3], d / "r3")
    agree = psnr(changed, rendered)
    assert agree >= MIN_PSNR
    # ... and the change is far larger than any disagreement with the renderer (dark
    # images: PSNR over mostly black pixels runs high even where the lines changed)
    moved = psnr(changed, d / "page0.png")
    assert moved < 45.0 and moved < agree - 20.0, (moved, agree)


@pytest.mark.slow
def test_orbit_pan_and_zoom_move_the_camera_the_command_line_renders(webgl_frames: tuple[Path, list[str], list],
                                                                     viewer: Viewer) -> None:
    d, commands, _ = webgl_frames

    def camera(cmd: str) -> dict[str, np.ndarray]:
        return {k[2:]: np.array([float(x) for x in v.split(",")]) for k, _, v in
                (a.partition("=") for a in shlex.split(cmd)) if k in ("--eye", "--target", "--up")}

    before, after = camera(commands[0]), camera(commands[4])
    dist = [float(np.linalg.norm(c["eye"] - c["target"])) for c in (before, after)]
    assert dist[1] == pytest.approx(0.8 * dist[0], rel=1e-6)  # the zoom; the orbit and pan keep it
    assert not np.allclose(after["target"], before["target"])  # the pan moved the target
    up = before["up"] / np.linalg.norm(before["up"])
    height = [float(np.dot(c["eye"] - c["target"], up)) / r for c, r in zip((before, after), dist, strict=True)]
    assert height[1] > height[0] + 0.1  # dragging down raises the eye (the scene turns with the mouse)
    (d / "r4").mkdir()
    assert psnr(d / "page4.png", render_command_line(commands[4], d / "r4")) >= MIN_PSNR


@pytest.mark.slow
def test_a_region_of_interest_renders_as_avrcl_render_roi(webgl_frames: tuple[Path, list[str], list]) -> None:
    d, commands, _ = webgl_frames
    assert "--roi=-0.35,-0.3,-0.45,0.3,0.35,0.4" in commands[5]
    (d / "r5").mkdir()
    assert psnr(d / "page5.png", render_command_line(commands[5], d / "r5")) >= MIN_PSNR
    assert psnr(d / "page5.png", d / "page0.png") < 45.0  # the region cut something off


@pytest.mark.slow
def test_without_webgl_the_page_shows_server_frames(viewer: Viewer, tmp_path: Path) -> None:
    import urllib.request

    # the server's renderer is made at this first frame (its kernels built, the store loaded)
    mode, commands, _ = page_frames(viewer.url, [CAMERAS[1]], tmp_path / "profile", NO_WEBGL, tmp_path)
    assert mode == "fallback"
    with urllib.request.urlopen(viewer.url + "frame.png?view=" + urllib.parse.quote(json.dumps(CAMERAS[1])),
                                timeout=180) as r:  # the endpoint itself, as a script would fetch it
        assert r.status == 200 and r.read(8) == b"\x89PNG\r\n\x1a\n"
    rendered = render_command_line(commands[0], tmp_path)
    assert psnr(tmp_path / "page0.png", rendered) >= MIN_PSNR


def test_the_service_offers_the_viewer_per_finished_job(tmp_path: Path, store: Path) -> None:
    import time

    from avrcl.service.state import JobState
    from test_service_api import Service

    with Service(tmp_path, scheduler=False) as s:
        # a job finished as the scheduler finishes one, its output the module's store; one queued
        now = time.time()
        s.db.submit("done1", "v", {}, str(store.parent), str(store), now)
        assert s.db.claim_job("me", 30.0, now)["id"] == "done1"
        assert s.db.start_voxelizing("done1", "me", 16, 3000, 0, now)
        assert s.db.finish_job("done1", "me", JobState.DONE, None, now)
        s.db.submit("queued1", "q", {}, str(store.parent), str(store), now)
        r = s.http.get("/jobs/done1/view", follow_redirects=False)
        assert r.status_code == 307 and r.headers["location"].endswith("/jobs/done1/view/")
        page = s.http.get("/jobs/done1/view/")
        assert page.status_code == 200 and "viewer.js" in page.text
        m = s.http.get("/jobs/done1/view/manifest").json()
        assert m["store"] == str(store.resolve()) and m["types"] == ["a", "b"]
        assert s.http.get("/jobs/done1/view/region", params={"level": 0}).json()["entries"] > 0
        assert s.http.get("/jobs/queued1/view/manifest").status_code == 409
        assert s.http.get("/jobs/nosuchjob/view/manifest").status_code == 404
        assert s.http.get("/jobs/done1/view/manifest", headers={"Host": "evil.example"}).status_code == 400
