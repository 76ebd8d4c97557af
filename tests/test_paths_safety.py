"""The project deletes only what it created, and writes and reads only inside its folders.

Issue 15 items 1, 3, 4 and 9 (paths), issue 16 item 5 (re-runs), through the CLI, the
library and the API: every case asserts that the user's files are still there byte
for byte. Most refusals happen before any OpenCL work; the few runs that voxelize
are marked ``opencl``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from avrcl.cli import main
from avrcl.core.errors import AvrclError, SceneError, StoreError
from avrcl.core.grid import Grid
from avrcl.core.segments import SEGMENT_DTYPE
from avrcl.jobs.jobfile import job_from_dict
from avrcl.jobs.paths import check_job_paths, conflicting_job, overlaps
from avrcl.partition import partition
from avrcl.store import StoreWriter, open_store, pack_coefficients, write_block

GRID = Grid.from_bounds((0, 0, 0), (1, 1, 1), 16, 8)


def _segments(path: Path, n: int = 300, seed: int = 3) -> Path:
    rng = np.random.default_rng(seed)
    s = np.zeros(n, dtype=SEGMENT_DTYPE)
    p0 = rng.uniform(0.1, 0.9, (n, 3)).astype(np.float32)
    s["p0"] = p0
    s["p1"] = np.clip(p0 + rng.normal(0, 0.02, (n, 3)), 0, 1).astype(np.float32)
    s["radius"] = 0.002
    np.save(path, s)
    return path


def _user_folder(d: Path) -> Path:
    """The folder of issue 15 item 1: the input, a README.txt and keep/notes.txt."""
    d.mkdir(parents=True, exist_ok=True)
    _segments(d / "s.npy")
    (d / "README.txt").write_text("read me\n")
    (d / "keep").mkdir(exist_ok=True)
    (d / "keep" / "notes.txt").write_bytes(b"precious notes \x00\xff")
    return d


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _job_file(folder: Path, **job: str) -> Path:
    lines = ["[job]"] + [f'{k} = "{v}"' for k, v in job.items()]
    lines += ["[[inputs]]", 'path = "s.npy"', "[grid]", "resolution = 16", "block_size = 8",
              "[sh]", "order = 2", "subdivisions = 1"]
    p = folder / "job.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def _fake_store(path: Path, **kw) -> StoreWriter:
    return StoreWriter.create(path, [GRID], ["a"], ["area", "colour_area", "optical_depth"], 2, "float32",
                              {"name": "other job"}, **kw)


def _run_cli(capsys, *argv: str) -> tuple[int, str]:
    rc = main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


# --------------------------------------------------------------------------- 15.1, CLI


def test_cli_workdir_dot_is_refused_and_the_folder_kept(tmp_path, capsys, monkeypatch):
    d = _user_folder(tmp_path / "run1")
    jf = _job_file(d, output="out.avr", workdir=".")
    before = _snapshot(d)
    monkeypatch.chdir(d)
    rc, err = _run_cli(capsys, "preprocess", "--job", str(jf))
    assert rc == 1 and "working folder" in err and "overlaps" in err and str(d) in err
    assert _snapshot(d) == before


def test_cli_workdir_the_data_root_is_refused(tmp_path, capsys):
    root = tmp_path / "root"
    d = _user_folder(root / "run1")
    (root / "other.txt").write_text("someone else's\n")
    jf = _job_file(d, output="out.avr", workdir=str(root))
    before = _snapshot(root)
    rc, err = _run_cli(capsys, "preprocess", "--job", str(jf))
    assert rc == 1 and str(root) in err
    assert _snapshot(root) == before


def test_cli_workdir_another_jobs_store_is_refused(tmp_path, capsys):
    d = _user_folder(tmp_path / "run1")
    _fake_store(d / "done.avr")
    jf = _job_file(d, output="new.avr", workdir="done.avr")
    before = _snapshot(d)
    rc, err = _run_cli(capsys, "preprocess", "--job", str(jf))
    assert rc == 1 and "is an avrcl store" in err and "done.avr" in err
    assert _snapshot(d) == before
    assert open_store(d / "done.avr").types == ["a"]


def test_cli_workdir_the_input_file_is_refused(tmp_path, capsys):
    d = _user_folder(tmp_path / "run1")
    jf = _job_file(d, output="out.avr", workdir="s.npy")
    before = _snapshot(d)
    rc, err = _run_cli(capsys, "preprocess", "--job", str(jf))
    assert rc == 1 and "s.npy" in err
    assert _snapshot(d) == before and not list(d.glob(".s.npy*"))


def test_cli_workdir_a_user_folder_is_refused(tmp_path, capsys):
    """The folder does not overlap anything: it is refused before any work (and the
    partition would refuse it again where it replaces it), with no device needed."""
    d = _user_folder(tmp_path / "run1")
    (d / "userdir").mkdir()
    (d / "userdir" / "precious.txt").write_text("do not delete\n")
    jf = _job_file(d, output="out.avr", workdir="userdir")
    before = _snapshot(d)
    rc, err = _run_cli(capsys, "preprocess", "--job", str(jf))
    assert rc == 1 and "userdir" in err and "refusing to replace it" in err
    assert _snapshot(d) == before
    assert not [p for p in d.iterdir() if ".partial-" in p.name or ".old-" in p.name]


@pytest.mark.parametrize("output, workdir", [
    ("o.avr", "o.avr/parts"),      # the working folder inside the output
    ("w/o.avr", "w"),              # the output inside the working folder
    (".", "parts"),                # the output holds the input
    ("keep", "parts"),             # a folder of the user's as output, holding notes
])
def test_cli_output_overlapping_workdir_or_input_is_refused(tmp_path, capsys, output, workdir):
    d = _user_folder(tmp_path / "run1")
    jf = _job_file(d, output=output, workdir=workdir)
    before = _snapshot(d)
    rc, err = _run_cli(capsys, "preprocess", "--job", str(jf))
    assert rc == 1 and "error" in err
    assert _snapshot(d) == before


def test_cli_output_a_user_folder_is_refused_even_with_force(tmp_path, capsys):
    d = _user_folder(tmp_path / "run1")
    for extra in ((), ("--force",)):
        rc, err = _run_cli(capsys, "preprocess", str(d / "s.npy"), "-o", str(d / "keep"), "--resolution", "16",
                           *extra)
        assert rc == 1 and "not an avrcl store" in err and "keep" in err
    assert (d / "keep" / "notes.txt").read_bytes() == b"precious notes \x00\xff"


def test_partition_overwrite_replaces_only_its_own_partition(tmp_path):
    """The library guard itself, without the job checks: overwrite=True refuses a folder
    that is not an avrcl partition (a store, a user's folder, a file)."""
    d = _user_folder(tmp_path / "run1")
    _fake_store(d / "done.avr")
    before = _snapshot(d)
    for target in (d / "done.avr", d / "keep", d / "README.txt", d):
        with pytest.raises(StoreError, match="refusing to replace it"):
            partition([d / "s.npy"], target, 16, 8, 8 << 20, overwrite=True, binning="host")
    assert _snapshot(d) == before
    # Its own partition is replaced; a file someone put into it survives, with its folder.
    part = tmp_path / "p"
    partition([d / "s.npy"], part, 16, 8, 8 << 20, binning="host")
    partition([d / "s.npy"], part, 16, 4, 8 << 20, overwrite=True, binning="host")
    assert json.loads((part / "manifest.json").read_text())["grid"]["block_size"] == 4
    (part / "mine.txt").write_text("x")
    with pytest.raises(StoreError, match="mine.txt is not a file avrcl wrote"):
        partition([d / "s.npy"], part, 16, 8, 8 << 20, overwrite=True, binning="host")
    assert (part / "mine.txt").read_text() == "x"


def test_overlaps_on_real_paths(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    os.symlink(tmp_path / "a", tmp_path / "link")
    assert overlaps(tmp_path / "a", tmp_path / "a" / "b" / "c")
    assert overlaps(tmp_path / "link" / "b", tmp_path / "a")
    assert overlaps(tmp_path / "a" / "x" / ".." / "b", tmp_path / "a" / "b")
    assert not overlaps(tmp_path / "a" / "b", tmp_path / "a" / "bb")
    assert not overlaps(tmp_path / "a.avr", tmp_path / "a.avr.parts")


def _job(folder: Path, **job: str):
    return job_from_dict({"job": job, "inputs": [{"path": "s.npy"}], "grid": {"resolution": 16, "block_size": 8}},
                         folder)


def test_conflicting_running_jobs(tmp_path):
    d = _user_folder(tmp_path / "run1")
    a = _job(d, output="a.avr")
    assert conflicting_job(_job(d, output="b.avr"), [("A", a)]) is None
    for kw in ({"output": "a.avr/inner.avr"}, {"output": "b.avr", "workdir": "a.avr.parts/x"},
               {"output": str(tmp_path)}):
        msg = conflicting_job(_job(d, **kw), [("A", a)])
        assert msg is not None and "job A" in msg, kw


def test_a_path_too_long_is_refused_at_validation(tmp_path, capsys):
    d = _user_folder(tmp_path / "run1")
    long_out = "x" * 5000
    with pytest.raises(SceneError, match="over this file system's limit"):
        check_job_paths(_job(d, output=long_out))
    deep = "/".join(["y" * 200] * 25)  # every name fits, the whole does not
    with pytest.raises(SceneError, match="bytes long, over"):
        check_job_paths(_job(d, output=deep))
    rc, err = _run_cli(capsys, "preprocess", str(d / "s.npy"), "-o", str(d / long_out))
    assert rc == 1 and "limit of" in err and len(err) < 1000


# --------------------------------------------------------------------------- 15.1, API


@pytest.fixture
def api(tmp_path):
    pytest.importorskip("fastapi", reason="the service extra")
    from test_service_api import Service

    with Service(tmp_path, scheduler=False) as s:  # jobs stay queued: "running" for overlaps
        yield s


def _spec(**job: str) -> dict:
    return {"job": job, "inputs": [{"path": "s.npy"}], "grid": {"resolution": 16, "block_size": 8},
            "sh": {"order": 2, "subdivisions": 1}, "resources": {"workers": 1}}


def test_api_refuses_every_case_of_item_1(api):
    run1 = _user_folder(api.data / "run1")
    _fake_store(api.data / "done.avr")
    before = _snapshot(api.data)
    cases = [
        ({"output": "out.avr", "workdir": "."}, str(run1)),                   # the folder with the input
        ({"output": "out.avr", "workdir": str(api.data)}, str(run1)),         # the data root
        ({"output": "out.avr", "workdir": str(api.data / "done.avr")}, str(run1)),  # another job's store
        ({"output": "out.avr", "workdir": "s.npy"}, str(run1)),               # the input file
        ({"output": ".", "workdir": "w"}, str(run1)),                         # output holds the input
        ({"output": "o.avr", "workdir": "o.avr/w"}, str(run1)),               # workdir inside output
    ]
    for job, base in cases:
        r = api.http.post("/jobs", json={"spec": _spec(**job), "base_dir": base},
                          headers={"Authorization": "Bearer s3cret-token"})
        assert r.status_code == 400, (job, r.status_code, r.text)
        assert "refusing" in r.json()["detail"] or "overlaps" in r.json()["detail"], r.text
    assert api.http.get("/jobs").json()["jobs"] == []
    assert _snapshot(api.data) == before


def test_api_refuses_paths_overlapping_a_queued_job(api):
    run1 = _user_folder(api.data / "run1")
    auth = {"Authorization": "Bearer s3cret-token"}

    def submit(**job: str):
        return api.http.post("/jobs", json={"spec": _spec(**job), "base_dir": str(run1)}, headers=auth)

    assert submit(output="a.avr").status_code == 201
    for job in ({"output": "a.avr"}, {"output": "a.avr/inner.avr"}, {"output": "b.avr", "workdir": "a.avr.parts/w"},
                {"output": "b.avr", "workdir": "a.avr/w"}):
        r = submit(**job)
        assert r.status_code == 409, (job, r.text)
    assert submit(output="b.avr").status_code == 201
    r = api.http.post("/jobs", json={"spec": _spec(output="x" * 5000), "base_dir": str(run1)}, headers=auth)
    assert r.status_code == 400 and "limit" in r.json()["detail"]


# --------------------------------------------------------------------------- 15.3


def _block_args(seed: int = 0):
    rng = np.random.default_rng(seed)
    vox = np.array([0, 5, 77], np.uint32)
    dense = rng.normal(size=(3, 3, 9)).astype(np.float32)
    return vox, *pack_coefficients(vox, dense, np.ones(dense.shape, bool))


def test_a_level_folder_swapped_for_a_link_gets_no_writes(tmp_path):
    w = _fake_store(tmp_path / "s.avr")
    w.commit([write_block(w.path, 0, 0, (0, 0, 0), *_block_args())])
    outside = tmp_path / "outside"
    (outside / "T0").mkdir(parents=True)
    (w.path / "L0").rename(tmp_path / "L0-moved")
    os.symlink(outside, w.path / "L0")
    with pytest.raises(StoreError, match="symbolic link"):
        write_block(w.path, 0, 0, (1, 0, 0), *_block_args(1))
    assert list(outside.rglob("*")) == [outside / "T0"]
    # readers refuse too: nothing behind the link is read or hashed
    with pytest.raises(StoreError, match="symbolic link"):
        open_store(w.path).read_block((0, 0, (0, 0, 0)))


@pytest.mark.opencl
def test_a_swap_between_blocks_fails_the_job_and_writes_nothing_outside(tmp_path, monkeypatch):
    from avrcl.jobs import pipeline
    from avrcl.voxelize import block

    d = _user_folder(tmp_path / "run1")
    job = _job(d, output="s.avr")
    outside = tmp_path / "outside"
    outside.mkdir()
    calls = []
    real_write = block.write_block

    def swap_after_first(store, level, *a, **kw):
        if calls:  # the hook: between blocks, L0 becomes a link out of the store
            t = Path(store) / f"L{level}"
            if not t.is_symlink():
                for sub in t.iterdir():
                    (outside / sub.name).mkdir(exist_ok=True)
                t.rename(tmp_path / "moved")
                os.symlink(outside, t)
        calls.append(1)
        return real_write(store, level, *a, **kw)

    monkeypatch.setattr(block, "write_block", swap_after_first)
    with pytest.raises(StoreError, match="symbolic link"):
        pipeline.run_job(job, workers=1)
    assert len(calls) >= 2
    assert [p for p in outside.rglob("*") if p.is_file()] == []


# --------------------------------------------------------------------------- 15.4


def _escaping_store(tmp_path: Path, secret: Path) -> Path:
    w = _fake_store(tmp_path / "s.avr")
    rec = write_block(w.path, 0, 0, (0, 0, 0), *_block_args())
    w.commit([rec])
    man = json.loads((w.path / "manifest.json").read_text())
    rel = os.path.relpath(secret, w.path)
    man["blocks"][rel] = {**man["blocks"][rec.path], "bytes": secret.stat().st_size}
    (w.path / "manifest.json").write_text(json.dumps(man))
    return w.path


def test_a_manifest_path_out_of_the_store_is_refused(tmp_path, capsys):
    import hashlib

    secret = tmp_path / "secret.txt"
    secret.write_text("the hostname\n")
    store = _escaping_store(tmp_path, secret)
    with pytest.raises(StoreError, match=r"manifest.json: entry '\.\./secret.txt' is not the path of its block"):
        open_store(store)
    with pytest.raises(StoreError, match="not the path of its block"):
        StoreWriter.open(store).records()
    rc, err = _run_cli(capsys, "info", str(store), "--verify")
    assert rc == 1 and "not the path of its block" in err
    assert hashlib.sha256(secret.read_bytes()).hexdigest()[:12] not in err
    for bad in ("/etc/hostname", "L0/T0/../../../secret.txt", "L0/T0/./b0_0_0.npz", "L0//T0/b0_0_0.npz"):
        with pytest.raises(StoreError, match="not the path of its block"):
            from avrcl.store import BlockRecord

            BlockRecord.from_manifest(bad, {"level": 0, "type": 0, "block": [0, 0, 0], "sha256": "0",
                                            "bytes": 1, "voxels": 1, "coeffs": 1}, "m.json")


def test_the_preview_says_nothing_of_files_outside(api, tmp_path):
    import hashlib

    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"outside the roots " * 50)
    _user_folder(api.data / "run1")
    r = api.http.post("/jobs", json={"spec": _spec(output="s.avr"), "base_dir": str(api.data / "run1")},
                      headers={"Authorization": "Bearer s3cret-token"})
    assert r.status_code == 201
    store = api.data / "run1" / "s.avr"
    w = _fake_store(store)
    w.commit([write_block(store, 0, 0, (0, 0, 0), *_block_args())])
    digest = hashlib.sha256(secret.read_bytes()).hexdigest()
    # an escaping entry, then a link where a level folder belongs
    man = json.loads((store / "manifest.json").read_text())
    man["blocks"]["../../../secret.bin"] = dict(man["blocks"]["L0/T0/b0_0_0.npz"])
    (store / "manifest.json").write_text(json.dumps(man))
    r = api.http.get(f"/jobs/{r.json()['id']}/preview.png", params={"width": 16, "height": 16})
    assert r.status_code == 409 and digest[:12] not in r.text and "not the path of its block" in r.text


# --------------------------------------------------------------------------- 15.9


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_temporaries_of_a_killed_writer_are_removed_at_the_next_run_and_only_those(tmp_path):
    from avrcl.jobs.pipeline import PartitionInfo, prepare_store

    d = _user_folder(tmp_path / "run1")
    job = _job(d, output="s.avr")
    part = PartitionInfo(GRID, (), 0, {}, grids=(GRID,))
    prepare_store(job, part)  # the first run makes the store
    w = StoreWriter.open(job.output)
    w.commit([write_block(w.path, 0, 0, (0, 0, 0), *_block_args())])
    host, pid = socket.gethostname(), _dead_pid()
    ours = [w.path / f".manifest.json.tmp-{host}-{pid}-0123abcd", w.path / f"L0/T0/.b1_0_0.npz.tmp-{host}-{pid}-89abcdef"]
    theirs = [w.path / f".manifest.json.tmp-{host}-{os.getpid()}-0123abcd",  # a live writer
              w.path / f".manifest.json.tmp-otherhost-{pid}-0123abcd",       # another host's
              w.path / "L0/T0/.notes.txt.tmp-mine"]                          # not our naming
    for p in ours + theirs:
        p.write_bytes(b"partial")
    prepare_store(job, part)  # the next run opens it for writing
    assert not any(p.exists() for p in ours)
    assert all(p.exists() for p in theirs)


def test_partials_of_a_killed_partition_are_removed_at_the_next_run(tmp_path):
    d = _user_folder(tmp_path / "run1")
    host, pid = socket.gethostname(), _dead_pid()
    stale = d / f".w.partial-{host}-{pid}-abc123"
    (stale / "blocks").mkdir(parents=True)
    (stale / "blocks" / "b_0000_0000_0000.seg").write_bytes(b"\0" * 32)
    # killed while writing its manifest: the temporary (avrcl.io.durable's name, or the
    # fixed name an older avrcl used) goes with the folder
    (stale / f".manifest.json.tmp-{host}-{pid}-0123abcd").write_bytes(b"{")
    (stale / "manifest.json.tmp").write_bytes(b"{")
    kept = d / f".w.partial-otherhost-{pid}-abc123"
    kept.mkdir()
    partition([d / "s.npy"], d / "w", 16, 8, 8 << 20, binning="host")
    assert not stale.exists() and kept.exists()


def test_render_of_an_incomplete_store_exits_non_zero(tmp_path, capsys):
    w = _fake_store(tmp_path / "s.avr", expected_blocks=3)
    w.commit([write_block(w.path, 0, 0, (0, 0, 0), *_block_args())])
    assert open_store(w.path).missing_blocks == 2
    rc, err = _run_cli(capsys, "render", str(w.path), "-o", str(tmp_path / "x.png"))
    assert rc == 1 and "2 of 3 block files are missing" in err and "--allow-incomplete" in err
    assert not (tmp_path / "x.png").exists()


def test_info_says_a_store_is_incomplete(tmp_path, capsys):
    w = _fake_store(tmp_path / "s.avr", expected_blocks=3)
    w.commit([write_block(w.path, 0, 0, (0, 0, 0), *_block_args())])
    assert main(["info", str(w.path)]) == 0
    out = capsys.readouterr().out
    assert "incomplete: 2 of 3 block files are missing" in out, out
    assert main(["info", "--json", str(w.path)]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["expected_blocks"], s["missing_blocks"]) == (3, 2)
    w.commit([write_block(w.path, 0, 0, (1, 0, 0), *_block_args()),
              write_block(w.path, 0, 0, (0, 1, 0), *_block_args())])
    assert main(["info", str(w.path)]) == 0
    assert "incomplete" not in capsys.readouterr().out


# --------------------------------------------------------------------------- 16.5


@pytest.fixture
def small(tmp_path) -> Path:
    return _segments(tmp_path / "s.npy", 2000)


@pytest.mark.opencl
def test_rerun_with_other_settings_is_refused_then_forced(tmp_path, small, capsys):
    out = tmp_path / "s.avr"
    base = ["preprocess", str(small), "-o", str(out), "--subdivisions", "1", "--workers", "1"]
    rc, err = _run_cli(capsys, *base, "--resolution", "16", "--order", "4")
    assert rc == 0, err
    first = (out / "manifest.json").read_bytes()
    assert not (tmp_path / "s.avr.parts").exists()  # removed after success
    rc, err = _run_cli(capsys, *base, "--resolution", "24", "--order", "2")
    assert rc == 1 and "was made with resolution 16, order 4;" in err and "this job asks resolution 24, order 2;" in err
    assert "--force" in err and (out / "manifest.json").read_bytes() == first
    rc, err = _run_cli(capsys, *base, "--resolution", "16", "--order", "4")  # identical: a no-op
    assert rc == 0 and (out / "manifest.json").read_bytes() == first
    rc, err = _run_cli(capsys, *base, "--resolution", "24", "--order", "2", "--force", "--keep-parts")
    assert rc == 0, err
    s = open_store(out)
    assert s.sh_order == 2 and max(s.grid(0).shape) == 24 and s.missing_blocks == 0
    assert (tmp_path / "s.avr.parts" / "manifest.json").exists()


@pytest.mark.opencl
def test_rerun_with_other_inputs_is_refused(tmp_path, small, capsys):
    out = tmp_path / "s.avr"
    base = ["preprocess", str(small), "-o", str(out), "--subdivisions", "1", "--workers", "1", "--resolution", "16"]
    assert _run_cli(capsys, *base)[0] == 0
    _segments(small, 2000, seed=9)  # same path and size, other segments
    rc, err = _run_cli(capsys, *base)
    assert rc == 1 and "inputs of the same sizes with other contents" in err
    size_before = small.stat().st_size
    _segments(small, 1000, seed=9)
    rc, err = _run_cli(capsys, *base)
    assert rc == 1 and f"made with inputs: {size_before} bytes" in err
    assert f"asks inputs: {small} ({small.stat().st_size} bytes)" in err


@pytest.mark.opencl
def test_a_failed_run_keeps_its_parts_and_the_rerun_resumes(tmp_path, small, monkeypatch):
    from avrcl.jobs import pipeline

    job = job_from_dict({"job": {"output": str(tmp_path / "s.avr")}, "inputs": [{"path": str(small)}],
                         "grid": {"resolution": 16, "block_size": 8}, "sh": {"order": 2, "subdivisions": 1},
                         "resources": {"workers": 1}}, tmp_path)
    real = pipeline.voxelize_block
    seen = []

    def fail_third(*a, **kw):
        seen.append(1)
        if len(seen) == 3:
            raise AvrclError("stopped by the test")
        return real(*a, **kw)

    monkeypatch.setattr(pipeline, "voxelize_block", fail_third)
    with pytest.raises(AvrclError, match="stopped by the test"):
        pipeline.run_job(job, keep_parts=False)
    assert (Path(job.workdir) / "manifest.json").exists()
    done_before = len(open_store(job.output).blocks(0))
    assert done_before == 2
    monkeypatch.setattr(pipeline, "voxelize_block", real)
    report = pipeline.run_job(job, keep_parts=False)
    assert report.blocks >= 3 and open_store(job.output).missing_blocks == 0
    assert not Path(job.workdir).exists()


def test_force_replaces_only_a_store_holding_nothing_but_its_own_files(tmp_path):
    from avrcl.jobs.pipeline import check_output
    from avrcl.store import remove_store

    d = _user_folder(tmp_path / "run1")
    w = _fake_store(d / "s.avr")
    w.commit([write_block(w.path, 0, 0, (0, 0, 0), *_block_args())])
    (w.path / "L0" / "T0" / "mine.txt").write_text("kept")
    job = _job(d, output="s.avr")
    with pytest.raises(StoreError, match="was made with"):  # other settings: refused
        check_output(job)
    with pytest.raises(StoreError, match=r"--force replaces only what avrcl wrote, and L0/T0/mine.txt"):
        check_output(job, force=True)
    with pytest.raises(StoreError, match="refusing to delete it"):
        remove_store(w.path)
    assert (w.path / "L0" / "T0" / "mine.txt").read_text() == "kept" and (w.path / "manifest.json").exists()
    (w.path / "L0" / "T0" / "mine.txt").unlink()
    remove_store(w.path)
    assert not w.path.exists()


def test_the_differences_name_lights_materials_and_sh_settings():
    from dataclasses import replace

    from avrcl.core.scene import Light, Material, Scene
    from avrcl.jobs.pipeline import scene_to_dict
    from avrcl.store import store_header
    from avrcl.store.differences import rerun_message, store_differences

    def header(scene: Scene, res: int = 16) -> dict:
        g = Grid.from_bounds((0, 0, 0), (1, 1, 1), res, 8)
        return store_header([g], list(scene.line_types), ["area", "colour_area", "optical_depth"], scene.sh.order,
                            scene.precision, scene_to_dict(scene))

    a = Scene()
    assert store_differences(header(a), header(a)) == []
    b = a.with_(lights=(Light(kind="ambient", color=(0.3, 0.3, 0.3)),), materials=(Material(ambient=(0.5, 0.5, 0.5)),),
                sh=replace(a.sh, tolerance=0.25))
    msg = rerun_message(Path("s.avr"), store_differences(header(a), header(b, 32)))
    for word in ("resolution 16", "resolution 32", "lights", "materials", "sh.tolerance"):
        assert word in msg, (word, msg)
    assert msg.startswith("s.avr was made with ") and msg.endswith("use --force to replace it (or choose another output)")


@pytest.mark.opencl
def test_render_allow_incomplete_renders_what_is_there(tmp_path, capsys):
    w = _fake_store(tmp_path / "s.avr", expected_blocks=3)
    w.commit([write_block(w.path, 0, 0, (0, 0, 0), *_block_args())])
    rc, err = _run_cli(capsys, "render", str(w.path), "-o", str(tmp_path / "x.png"), "--size", "16x16",
                       "--allow-incomplete")
    assert rc == 0, err
    assert (tmp_path / "x.png").stat().st_size > 0
