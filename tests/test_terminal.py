"""Every command as a person runs it: on a terminal (a real pseudo-terminal), with stdout
piped, piped and closed early (``| head``), and redirected to a file.

Each test runs the installed console script in a fresh process, so what a user sees is
what is checked: no traceback anywhere, the exit status, a live progress bar on a
terminal and plain lines otherwise. Sizes are tiny (2000 segments, 16^3 voxels).
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import shutil
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

pytestmark = pytest.mark.opencl

_SCRIPT = Path(sys.executable).with_name("avrcl")
AVRCL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "avrcl"]
COMMANDS = ("generate", "preprocess", "info", "render", "export", "view", "devices")
TIMEOUT = 300


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("COLUMNS", None)
    env.pop("LINES", None)
    return env


def on_pty(*argv: str, cwd: Path, size: tuple[int, int] | None = None) -> tuple[int, str]:
    """Run ``avrcl ARGV`` with stdin, stdout and stderr on one new pseudo-terminal (of
    ``size`` rows x columns; None: as made, 0 x 0, as under ``script`` in a pipe):
    the exit status and everything the terminal showed."""
    master, slave = os.openpty()
    if size is not None:
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", size[0], size[1], 0, 0))
    proc = subprocess.Popen([*AVRCL, *argv], stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=_env(),
                            start_new_session=True)
    os.close(slave)
    chunks = []
    try:
        while True:
            ready, _, _ = select.select([master], [], [], TIMEOUT)
            if not ready:
                proc.kill()
                raise AssertionError(f"avrcl {' '.join(argv)}: no output for {TIMEOUT} s")
            try:
                data = os.read(master, 65536)
            except OSError as exc:  # EIO: the last writer closed the terminal
                if exc.errno != errno.EIO:
                    raise
                break
            if not data:
                break
            chunks.append(data)
    finally:
        os.close(master)
    return proc.wait(TIMEOUT), b"".join(chunks).decode("utf-8", "replace")


def piped(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*AVRCL, *argv], capture_output=True, text=True, cwd=cwd, env=_env(), timeout=TIMEOUT,
                          stdin=subprocess.DEVNULL)


def to_files(*argv: str, cwd: Path) -> tuple[int, str, str]:
    """``avrcl ARGV > out.txt 2> err.txt``: status, stdout's file, stderr's file."""
    with open(cwd / "out.txt", "w") as out, open(cwd / "err.txt", "w") as err:
        rc = subprocess.run([*AVRCL, *argv], stdout=out, stderr=err, cwd=cwd, env=_env(), timeout=TIMEOUT,
                            stdin=subprocess.DEVNULL).returncode
    return rc, (cwd / "out.txt").read_text(), (cwd / "err.txt").read_text()


def closed_early(*argv: str, cwd: Path, lines: int) -> tuple[int, str]:
    """``avrcl ARGV | head -LINES``: read that many lines (0: none, the pipe closed before
    the command writes), close the pipe, wait; the status and stderr."""
    proc = subprocess.Popen([*AVRCL, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=cwd, env=_env(),
                            stdin=subprocess.DEVNULL)
    assert proc.stdout is not None and proc.stderr is not None
    for _ in range(lines):
        proc.stdout.readline()
    proc.stdout.close()
    with proc.stderr:
        err = proc.stderr.read().decode()
    return proc.wait(TIMEOUT), err


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A folder with a 2000-segment scene and its 16^3 store (made piped, so that the
    kernels are in the cache before the tests look at what a terminal shows)."""
    d = tmp_path_factory.mktemp("terminal")
    r = piped("generate", "spirals", "-n", "2000", "-o", "s.npy", cwd=d)
    assert r.returncode == 0, r.stderr
    r = piped("preprocess", "s.npy", "--scene", "spirals", "--resolution", "16", "-o", "s.avr", cwd=d)
    assert r.returncode == 0, r.stderr
    return d


def _clean(text: str) -> None:
    assert "Traceback" not in text, text
    assert "Exception ignored" not in text, text


# ------------------------------------------------------------------------ terminal


@pytest.mark.parametrize("size", [None, (24, 100)], ids=["no-size", "100-columns"])
def test_preprocess_on_a_terminal_draws_a_bar(work, size):
    """`make demo` on a terminal ran exactly this and crashed in the progress bar."""
    out = f"t{size[1] if size else 0}.avr"  # a new store and partition each time
    rc, shown = on_pty("preprocess", "s.npy", "--scene", "spirals", "--resolution", "16", "-o", out,
                       cwd=work, size=size)
    _clean(shown)
    assert rc == 0, shown
    assert "s: partitioning: 2.00k" in shown  # the stage without a total: a counter
    assert "s: voxelizing: 100%|" in shown and "1/1" in shown
    assert "\r" in shown  # redrawn in place
    assert "[s: voxelizing]" not in shown  # not the plain lines
    assert "preprocessed 2000 segments" in shown


def test_every_command_on_a_terminal(work):
    shutil.rmtree(work / "missing_dir", ignore_errors=True)
    for argv in (("generate", "streamlines", "-n", "500", "-o", "g/x.npy"),
                 ("info", "s.avr"),
                 ("render", "s.avr", "-o", "missing_dir/x.png", "--size", "16x16", "--device", "0"),
                 ("export", "s.avr", "-o", "missing_dir/x.vti", "--force"),
                 ("devices",)):
        rc, shown = on_pty(*argv, cwd=work)
        _clean(shown)
        assert rc == 0, (argv, shown)
    assert (work / "missing_dir" / "x.png").is_file()  # its folder made, as preprocess and generate do
    assert (work / "missing_dir" / "x.vti").is_file()
    assert (work / "g" / "x.npy").is_file()


@pytest.mark.parametrize("command", COMMANDS)
def test_help_on_a_terminal_and_closed_early(work, command):
    rc, shown = on_pty(command, "--help", cwd=work)
    _clean(shown)
    assert rc == 0 and f"usage: avrcl {command}" in shown
    for lines in (0, 1):
        rc, err = closed_early(command, "--help", cwd=work, lines=lines)
        _clean(err)
        assert rc in (0, 141), err  # 141: as a tool SIGPIPE ended, what the shell reports
        assert err == ""


# ------------------------------------------------------------------ pipes and files


def test_preprocess_piped_and_to_a_file_prints_plain_lines(work):
    r = piped("preprocess", "s.npy", "--scene", "spirals", "--resolution", "16", "-o", "p.avr", cwd=work)
    _clean(r.stdout + r.stderr)
    assert r.returncode == 0
    assert r.stdout.startswith("preprocessed 2000 segments")  # the result alone on stdout
    assert "[s: voxelizing] 1/1 blocks after" in r.stderr
    assert "\r" not in r.stderr and "%|" not in r.stderr
    rc, out, err = to_files("preprocess", "s.npy", "--scene", "spirals", "--resolution", "16", "-o", "f.avr",
                            cwd=work)
    _clean(out + err)
    assert rc == 0 and out.startswith("preprocessed 2000 segments")
    assert "[s: partitioning] 2000/? segments" in err and "\r" not in err


def test_info_gives_the_segment_count_piped_to_a_file_and_closed_early(work):
    r = piped("info", "s.avr", cwd=work)
    assert r.returncode == 0 and r.stderr == ""
    assert "input: 2,000 segments" in r.stdout
    rc, out, err = to_files("info", "s.avr", cwd=work)
    assert rc == 0 and out == r.stdout and err == ""
    for lines in (0, 1):
        rc, err = closed_early("info", "s.avr", cwd=work, lines=lines)
        _clean(err)
        assert rc in (0, 141) and err == ""


def test_other_commands_piped_closed_early_and_to_a_file(work):
    for argv in (("generate", "spirals", "-n", "300", "-o", "y.npy"),
                 ("render", "s.avr", "-o", "y.png", "--size", "16x16"),
                 ("export", "s.avr", "-o", "y.nii.gz", "--what", "density", "--force"),
                 ("devices",)):
        r = piped(*argv, cwd=work)
        _clean(r.stdout + r.stderr)
        assert r.returncode == 0, (argv, r.stderr)
        rc, out, err = to_files(*argv, cwd=work)
        _clean(out + err)
        assert rc == 0
        rc, err = closed_early(*argv, cwd=work, lines=0)
        _clean(err)
        assert rc in (0, 141), (argv, err)


def test_a_failing_command_is_one_line_on_every_output(work):
    rc, shown = on_pty("render", "nothere.avr", "-o", "x.png", cwd=work)
    _clean(shown)
    assert rc == 1 and "avrcl render: error:" in shown
    r = piped("render", "nothere.avr", "-o", "x.png", cwd=work)
    _clean(r.stderr)
    assert r.returncode == 1 and r.stdout == "" and r.stderr.startswith("avrcl render: error:")


@pytest.mark.slow
def test_a_first_run_says_it_is_compiling_and_how_long(work, tmp_path):
    """A cold kernel cache (a new POCL_CACHE_DIR): the first block took 14-19 s in silence
    and the ETA said 2926 s. Now the compile is announced and timed before the blocks,
    and no ETA comes from it."""
    env = {**_env(), "POCL_CACHE_DIR": str(tmp_path / "cold-cache")}
    r = subprocess.run([*AVRCL, "preprocess", "s.npy", "--scene", "spirals", "--resolution", "16",
                        "--workers", "2", "-o", str(tmp_path / "c.avr")], capture_output=True, text=True,
                       cwd=work, env=env, timeout=TIMEOUT, stdin=subprocess.DEVNULL)
    _clean(r.stderr)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    compiling = [i for i, s in enumerate(lines) if s.startswith("compiling OpenCL kernels for ")]
    built = [i for i, s in enumerate(lines) if s.startswith("built in ")]
    assert compiling and built and compiling[0] < built[0], r.stderr
    assert lines[compiling[0]].endswith("(first run; cached afterwards)...")
    first_block = next(i for i, s in enumerate(lines) if s.startswith("[s: voxelizing] 1/"))
    assert built[-1] < first_block, r.stderr  # compiled before the blocks, not inside the first
    assert not any("ETA" in s for s in lines), r.stderr  # one block: never an ETA
