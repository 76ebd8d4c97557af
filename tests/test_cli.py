"""The console script: --version and devices, run as a user would."""

from __future__ import annotations

import json
import os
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


# ------------------------------------------------------------------ progress output


class _Stream:
    """A text stream that says whether it is a terminal."""

    def __init__(self, tty: bool) -> None:
        import io

        self.buf = io.StringIO()
        self.tty = tty

    def write(self, s: str) -> int:
        return self.buf.write(s)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return self.tty

    def fileno(self) -> int:
        raise OSError("no file descriptor")  # as a pty made without a size, tqdm draws in 80x24

    @property
    def text(self) -> str:
        return self.buf.getvalue()


def test_progress_bar_without_total_on_a_terminal():
    """The partition stage reports no total; `if self.bar:` asked tqdm for its truth
    (TypeError: bool() undefined when iterable == total == None)."""
    from avrcl.core.progress import BuildNotice, ProgressPrinter

    out = _Stream(tty=True)
    with ProgressPrinter("job", stream=out, notice=BuildNotice(lambda s: None)) as p:
        for done in (0, 1000, 2000):
            p({"stage": "partitioning", "level": 0, "segments_done": done, "segments_total": None})
        p({"stage": "partitioning", "level": 1, "segments_done": 5, "segments_total": None})
        for done in range(5):
            p({"stage": "voxelizing", "blocks_done": done, "blocks_total": 4})
    assert "job: partitioning: 2.00k" in out.text
    assert "job: partitioning (level 1)" in out.text  # a new level is a new bar, not the old one's total
    assert "4/4" in out.text and "100%" in out.text


def test_plain_lines_off_a_terminal_and_eta_only_from_completed_work(monkeypatch):
    from avrcl.core import progress as pm

    clock = iter([0.0, 0.0, 30.0, 31.0, 32.0, 33.0, 34.0])  # made; then block 1 took 30 s (start-up)
    monkeypatch.setattr(pm.time, "perf_counter", lambda: next(clock))
    monkeypatch.setattr(pm, "PLAIN_EVERY_S", 0.0)
    out = _Stream(tty=False)
    p = pm.ProgressPrinter("job", stream=out, notice=pm.BuildNotice(lambda s: None))
    for done in range(6):
        p({"stage": "voxelizing", "blocks_done": done, "blocks_total": 20})
    lines = out.text.splitlines()
    assert lines[0] == "[job: voxelizing] 0/20 blocks after 0.0 s"
    assert all("ETA" not in line for line in lines[:4])  # not from the first block, not from one more
    # From the end of block 1 (t = 30 s) to block 4 (t = 33 s): 1 block/s, 16 left.
    assert lines[4].endswith("4/20 blocks after 33.0 s, ETA 16 s")
    assert "\x1b" not in out.text and "\r" not in out.text  # no bar, no control characters


def test_eta_needs_units_after_the_first():
    from avrcl.core.progress import ETA_MIN_UNITS, Eta

    e = Eta()
    assert e.update(0.0, 0, 10) is None
    assert e.update(20.0, 1, 10) is None  # the first completion: the reference point
    got = [e.update(20.0 + k, 1 + k, 10) for k in range(1, ETA_MIN_UNITS + 1)]
    assert got[:-1] == [None] * (ETA_MIN_UNITS - 1)
    assert got[-1] == pytest.approx(10 - 1 - ETA_MIN_UNITS)  # 1 unit/s
    assert Eta().update(0.0, 0, None) is None


def test_build_notice_says_compiling_then_how_long(monkeypatch):
    from avrcl.core import progress as pm
    from avrcl.core.progress import BUILD_LISTENERS
    from avrcl.ocl.program import notify_build

    now = [100.0]
    monkeypatch.setattr(pm.time, "perf_counter", lambda: now[0])
    said: list[str] = []
    n = pm.BuildNotice(said.append)
    with n.listening():
        assert n in BUILD_LISTENERS
        notify_build("start", {"device": "dev0"})
        notify_build("start", {"device": "dev0"})  # one burst: one line
        now[0] = 103.0
        notify_build("done", {"device": "dev0", "seconds": 3.0, "how": "pocl compile"})
        assert not n.finish()  # the second build still runs
        now[0] = 112.3
        notify_build("done", {"device": "dev0", "seconds": 9.3, "how": "pocl compile"})
        assert n.finish()
        assert not n.finish()
        notify_build("start", {"device": "dev0", "since": 90.0})  # announced late
        now[0] = 95.0
    assert n not in BUILD_LISTENERS
    assert said == ["compiling OpenCL kernels for dev0 (first run; cached afterwards)...", "built in 12.3 s",
                    "compiling OpenCL kernels for dev0 (first run; cached afterwards)...", "built in 5.0 s"]


@pytest.mark.opencl
def test_first_build_from_source_is_heard(monkeypatch):
    """A build the binary cache does not serve tells the listeners; a cached one does not."""
    from avrcl.core import progress
    from avrcl.ocl import get_runtime
    from avrcl.ocl import program as pg

    heard: list[tuple[str, object]] = []
    monkeypatch.setattr(progress, "BUILD_LISTENERS", [lambda ev, d: heard.append((ev, d.get("how")))])
    rt = get_runtime(None)
    import uuid

    source = pg.load_source("axpy.cl") + f"\n// {uuid.uuid4()}\n"  # a source no cache has seen
    pg.build(rt, source, pg.build_options({}))
    assert [ev for ev, _ in heard] == ["start", "done"]
    heard.clear()
    pg.build(rt, source, pg.build_options({}))  # in-process memo
    assert heard == []


# --------------------------------------------------------------- command-line parsing


@pytest.mark.parametrize("argv", [["render", "s.avr", "-o", "x.png", "--device", "0:1"],
                                  ["--device", "0:1", "render", "s.avr", "-o", "x.png"],
                                  ["preprocess", "a.npy", "--device", "0:1"],
                                  ["reference", "a.npy", "-o", "x.png", "--device", "0:1"],
                                  ["tradeoff", "a.npy", "-o", "d", "--device", "0:1"],
                                  ["devices", "--device", "0:1"]])
def test_device_before_or_after_the_sub_command(argv):
    from avrcl.cli import build_parser

    assert build_parser().parse_args(argv).device == "0:1"


def test_device_defaults_to_none_and_the_global_value_stands():
    from avrcl.cli import build_parser

    assert build_parser().parse_args(["render", "s.avr", "-o", "x.png"]).device is None
    assert build_parser().parse_args(["--device", "1", "info", "s.avr"]).device == "1"


def test_one_registry_one_module_per_group():
    """Every command is registered once, by its group's ``COMMANDS``, in ``avrcl --help``'s order;
    ``python -m avrcl.service`` parses the service group of the same registry."""
    from avrcl.cli import GROUPS, build_parser, commands

    names = [c.name for c in commands()]
    assert len(names) == len(set(names))
    listed = [line.split()[0] for line in build_parser().format_help().splitlines()
              if line.startswith("    ") and not line.startswith("     ")]
    assert listed == names
    assert [c.name for c in commands(("service",))] == ["serve", "submit", "status", "cancel", "jobs"]
    assert set(GROUPS) == {"preprocess", "render", "export", "view", "service", "analysis"}
    device = {c.name for c in commands() if c.device}
    assert device == {"devices", "preprocess", "render", "reference", "tradeoff"}


def test_camera_flags_are_one_group():
    """``render`` and ``reference`` take the same camera flags, read back as
    :func:`avrcl.core.camera.camera_from_options`'s keywords."""
    from avrcl.cli import build_parser
    from avrcl.cli.flags import camera_options

    flags = ["--size", "40x30", "--eye", "1,2,3", "--fov", "20", "--view-dir", "0,-1,0"]
    r = camera_options(build_parser().parse_args(["render", "s.avr", "-o", "x.png", *flags]))
    f = camera_options(build_parser().parse_args(["reference", "a.npy", "-o", "x.png", *flags]))
    assert r == f and r["size"] == "40x30" and r["eye"] == (1.0, 2.0, 3.0) and r["target"] is None


@pytest.mark.parametrize("before, after", [
    (["--size", "40x30", "--eye", "1,2,3"], ["render", "s.avr", "-o", "x.png"]),
    (["--size", "40x30", "--eye", "1,2,3"], ["reference", "a.npy", "-o", "x.png"]),
    (["--job", "j.toml", "--scene", "spirals", "--light", "headlight", "--skip-invalid"], ["preprocess", "a.npy"]),
    (["--job", "j.toml", "--radius", "0.5"], ["reference", "a.npy", "-o", "x.png"]),
])
def test_camera_and_job_groups_before_or_after_the_sub_command(before, after):
    """``avrcl --size 40x30 render ...`` is ``avrcl render ... --size 40x30``; after the name wins."""
    from avrcl.cli import build_parser
    from avrcl.cli.flags import merge_top_groups

    parser = build_parser()
    first, second = parser.parse_args(before + after), parser.parse_args(after + before)
    merge_top_groups(parser, first)
    merge_top_groups(parser, second)
    assert vars(first) == vars(second)
    if "--size" in before:
        later = parser.parse_args(before + after + ["--size", "8x8"])
        merge_top_groups(parser, later)
        assert later.size == "8x8" and later.eye == (1.0, 2.0, 3.0)


def test_a_group_option_before_a_command_without_it_is_a_usage_error(capsys):
    from avrcl.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--size", "40x30", "info", "s.avr"])
    assert e.value.code == 2
    assert "--size before the command: avrcl info takes no camera options" in capsys.readouterr().err


def test_ctrl_c_is_a_quiet_exit_130(monkeypatch, capsys):
    from avrcl.cli import main
    from avrcl.store import info

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "info_summary", interrupted)
    assert main(["info", "nowhere.avr"]) == 130
    assert capsys.readouterr().err == "avrcl info: interrupted\n"


def test_unknown_scene_suggests_the_names_help_gives(tmp_path):
    r = _run("generate", "spiral", "-o", str(tmp_path / "x.npy"))
    assert r.returncode == 1
    assert "did you mean 'spirals'?" in r.stderr
    assert "known: spirals, dark-current, streamlines" in r.stderr
    assert "vortex" not in r.stderr and "abc-flow" not in r.stderr
    help_text = _run("generate", "--help").stdout
    assert "spirals, dark-current or streamlines" in help_text


def _without(modules: list[str], *argv: str) -> subprocess.CompletedProcess[str]:
    """``avrcl ARGV`` as where the modules are not installed (None in sys.modules: their import fails)."""
    code = ("import sys\n"
            f"for m in {modules!r}: sys.modules[m] = None\n"
            "from avrcl.cli import main\n"
            f"sys.exit(main({list(argv)!r}))\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_compare_and_tradeoff_without_the_analysis_extra(tmp_path):
    import numpy as np

    from avrcl.io.generate import generate
    from avrcl.io.imageio import write_png

    a = tmp_path / "a.png"
    write_png(a, np.zeros((4, 4, 4), np.float32))
    generate("spirals", 100, 1, tmp_path / "s.npy")
    for modules, argv in ((["skimage"], ["compare", str(a), str(a)]),
                          (["matplotlib"], ["compare", str(a), str(a), "--diff", str(tmp_path / "d.png")]),
                          (["skimage", "matplotlib"], ["tradeoff", str(tmp_path / "s.npy"), "-o", str(tmp_path / "t")])):
        r = _without(modules, *argv)
        assert r.returncode == 1, r.stderr
        assert "Traceback" not in r.stderr
        assert "pip install 'avrcl[analysis]'" in r.stderr
        assert f"avrcl {argv[0]}: error:" in r.stderr
    assert not (tmp_path / "t").exists()


def _tractogram(path) -> None:
    import nibabel as nib
    import numpy as np

    lines = [np.cumsum(np.random.default_rng(k).normal(size=(6, 3)), axis=0).astype(np.float32) for k in range(4)]
    nib.streamlines.save(nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4)), str(path))


# No device needed: what the inputs' names and specs tell is checked before the device
# is resolved (run_job's check_inputs_and_folders; wheel-only machines run this too).
@pytest.mark.parametrize("command", ["preprocess", "tradeoff"])
def test_tractogram_without_radius_names_the_flag_and_the_job_key(tmp_path, command):
    tck = tmp_path / "brain.tck"
    _tractogram(tck)
    out = tmp_path / "out"
    r = _run(command, str(tck), "-o", str(out))
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert "--radius" in r.stderr and "[[inputs]]" in r.stderr and "brain.tck" in r.stderr
    assert not out.exists()  # failed before making anything


@pytest.mark.opencl
def test_kernels_are_warmed_before_the_blocks_and_a_slow_warm_up_is_announced(tmp_path, monkeypatch):
    """run_job builds the voxelizer (and launches it once) before the first block, in
    this process, where the CLI hears it; a warm-up slower than WARM_NOTICE_S (here 0)
    is announced as compiling, with its start time."""
    from avrcl.core import progress
    from avrcl.io.generate import generate
    from avrcl.jobs import pipeline
    from avrcl.jobs.jobfile import job_from_dict

    generate("spirals", 500, 1, tmp_path / "s.npy")
    job = job_from_dict({"job": {"output": str(tmp_path / "s.avr")}, "inputs": [{"path": str(tmp_path / "s.npy")}],
                         "grid": {"resolution": 16}, "scene": {"preset": "spirals"}}, tmp_path)
    log: list[tuple[str, object]] = []
    monkeypatch.setattr(pipeline, "WARM_NOTICE_S", 0.0)
    monkeypatch.setattr(progress, "BUILD_LISTENERS", [lambda ev, d: log.append((ev, d))])
    pipeline.run_job(job, progress=lambda e: log.append(("progress", dict(e))))
    vox = [i for i, (ev, _) in enumerate(log) if ev == "progress" and log[i][1]["stage"] == "voxelizing"]
    warm = [i for i, (ev, d) in enumerate(log) if ev in ("start", "done") and "since" in d]
    assert len(warm) == 2 and log[warm[0]][0] == "start" and log[warm[1]][1]["how"] == "warm-up"
    assert vox[0] < warm[0] < warm[1] < vox[1]  # announced between the stage's start and its work
    assert log[vox[1]][1]["blocks_done"] == 0


def test_exit_now_runs_the_exit_handlers_and_flushes_then_skips_the_teardown() -> None:
    """The console script ends through exit_now: its status, every atexit handler run and
    the buffered output written (to a pipe: block-buffered); with a non-daemon thread
    still running it waits for it, as an ordinary exit does."""
    import subprocess
    import sys

    code = ("import atexit, sys, threading, time\n"
            "from avrcl.cli import exit_now\n"
            "atexit.register(lambda: print('handler ran'))\n"
            "if sys.argv[1] == 'thread':\n"
            "    threading.Thread(target=lambda: (time.sleep(0.3), print('thread done'))).start()\n"
            "print('x' * 100000)\n"
            "exit_now(5)\n")
    for how in ("plain", "thread"):
        r = subprocess.run([sys.executable, "-c", code, how], capture_output=True, text=True, timeout=60)
        assert r.returncode == 5, r.stderr
        lines = r.stdout.splitlines()
        assert lines[0] == "x" * 100000 and "handler ran" in lines
        assert ("thread done" in lines) == (how == "thread")


def test_a_failing_preprocess_leaves_no_forkserver_behind(tmp_path) -> None:
    """avrcl preprocess starts its pool's forkserver before reading the job; when the
    command fails before any worker (a missing input), it says why in one line and no
    forkserver outlives it."""
    import time

    import psutil

    t0 = time.time()
    r = subprocess.run([sys.executable, "-m", "avrcl", "preprocess", str(tmp_path / "missing.tck"), "--radius", "1",
                        "-o", str(tmp_path / "out.avr")], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 1 and "missing.tck" in r.stderr and "Traceback" not in r.stderr
    left = [p for p in psutil.process_iter(["cmdline", "create_time"])
            if p.info["create_time"] >= t0 - 1 and "forkserver import main" in " ".join(p.info["cmdline"] or [])
            and p.pid != os.getpid() and p.ppid() != os.getpid()]
    assert not left, left


@pytest.mark.parametrize("argv,named", [
    (["--device", "pocl:0", "render", "-o", "x.png", "s.avr"], "render"),
    (["--size", "64x64", "--eye", "1,2,3", "render", "s.avr"], "render"),
    (["-v", "-v", "preprocess", "--help"], "preprocess"),
    (["info", "--device", "cpu"], "info"),
    (["--help"], None), ([], None), (["bogus"], None), (["--device"], None),
])
def test_the_command_is_named_before_any_flags_are_built(argv, named):
    from avrcl.cli import command_named

    assert command_named(argv) == named


def test_a_command_builds_only_its_own_flags():
    """avrcl info's parse does not import the renderer, which avrcl render's flags need."""
    code = ("import sys\n"
            "from avrcl.cli import main\n"
            "try:\n"
            "    main(['info', '--help'])\n"
            "except SystemExit:\n"
            "    pass\n"
            "print('avrcl.render' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "False"


@pytest.mark.opencl
def test_sigterm_ends_a_preprocess_like_ctrl_c(tmp_path) -> None:
    """SIGTERM to the process group mid-job (timeout, kill, a batch system's limit): the
    command says so in one line and exits 143 after its clean-up; no process of the group
    is left and multiprocessing reports no leaked semaphores (a job killed outright did);
    the same command again completes the store."""
    import signal
    import time

    import psutil

    from avrcl.io.generate import generate

    generate("dark-current", 3_000_000, 3, tmp_path / "big.npy")
    p = subprocess.Popen([sys.executable, "-m", "avrcl", "preprocess", str(tmp_path / "big.npy"), "--scene",
                          "dark-current", "-o", str(tmp_path / "big.avr")], cwd=tmp_path, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.monotonic()
        while True:  # until the pool's workers run: the job is under way, far from its end
            kids = psutil.Process(p.pid).children(recursive=True)
            workers = [k for k in kids if "forkserver import main" in " ".join(k.parent().cmdline())]
            if len(workers) >= 2:
                break
            assert p.poll() is None and time.monotonic() - t0 < 120, p.communicate()
            time.sleep(0.02)
        os.killpg(p.pid, signal.SIGTERM)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
    assert p.returncode == 143, err
    assert "avrcl preprocess: terminated (SIGTERM)" in err
    assert "Traceback" not in err and "leaked semaphore" not in err, err
    time.sleep(1.5)  # a worker that was mid-block notices its pool's maker gone within a second
    left = [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]
    assert not left, left
    # As after a failure: the same command again resumes the job and completes the store.
    again = subprocess.run([sys.executable, "-m", "avrcl", "preprocess", str(tmp_path / "big.npy"), "--scene",
                            "dark-current", "-o", str(tmp_path / "big.avr")], cwd=tmp_path, capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    info = subprocess.run([sys.executable, "-m", "avrcl", "info", str(tmp_path / "big.avr")], capture_output=True,
                          text=True, timeout=120)
    assert info.returncode == 0 and "incomplete" not in info.stdout, info.stdout


def test_the_console_script_quiets_openblas_before_numpy_loads() -> None:
    """``OPENBLAS_THREAD_TIMEOUT`` is read once, as numpy loads OpenBLAS: the console
    script sets it (a user's own value kept) before any command imports numpy."""
    code = ("import os, sys\n"
            "import avrcl.cli as cli\n"
            "def fake_main():\n"
            "    print('numpy' in sys.modules, os.environ.get('OPENBLAS_THREAD_TIMEOUT'))\n"
            "    return 0\n"
            "cli.main = fake_main\n"
            "cli.console_main()\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "4"]
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**env, "OPENBLAS_THREAD_TIMEOUT": "10"})
    assert r.stdout.split() == ["False", "10"]
