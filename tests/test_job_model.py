"""One job model for the job file, the command line and the REST API (issue 15, items 5-7).

Every bad job below is refused through each entry point with the same words: the
source (the file, "command line" or the request body), the key path and the reason,
never a traceback and never a 5xx. Sizes a job may ask for are bounded, types are
strict (no text or float for an integer, no text for a boolean).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import tomli_w
from avrcl.service.api import create_app
from avrcl.service.config import Limits, ServiceConfig
from avrcl.service.db import JobDatabase
from hypothesis import HealthCheck, given, settings
from test_fuzz_jobfile import any_jobs
from test_service_fakes import LiveServer

from avrcl import cli
from avrcl.core.errors import SceneError
from avrcl.core.segments import make_segments
from avrcl.jobs.jobfile import job_from_dict, load_job
from avrcl.jobs.model import JobError, key_path

TOKEN = "t0ken"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _spec(**over: Any) -> dict[str, Any]:
    """A valid job table with ``section__key=value`` overrides."""
    d: dict[str, Any] = {"job": {"name": "j", "output": "j.avr"}, "inputs": [{"path": "l.npy"}],
                         "grid": {"resolution": 16, "block_size": 8}}
    for key, value in over.items():
        section, _, name = key.partition("__")
        if name:
            d.setdefault(section, {})[name] = value
        else:
            d[section] = value
    return d


#: (overrides, key path, words of the reason): each refused by every entry point.
SIZES = [  # 15.5: every size a job can ask for
    ({"scene__specular_table_size": 2_000_000_000}, "scene.specular_table_size",
     "less than or equal to 65536 (got 2000000000)"),
    ({"scene__specular_table_size": 8}, "scene.specular_table_size", "greater than or equal to 16"),
    ({"grid__resolution": 4096}, "grid.resolution", "less than or equal to 2048"),
    ({"grid__block_size": 129}, "grid.block_size", "less than or equal to 128"),
    ({"grid__levels": [16] * 9}, "grid.levels", "at most 8 items"),
    ({"grid__levels": [99999]}, "grid.levels[0]", "less than or equal to 2048"),
    ({"sh__order": 33}, "sh.order", "less than or equal to 32"),
    ({"sh__subdivisions": 6}, "sh.subdivisions", "less than or equal to 5"),
    ({"sh__max_coeffs": 10**6}, "sh.max_coeffs", "less than or equal to 1089"),
    ({"sh__tolerance": 1}, "sh.tolerance", "in [0, 1)"),
    ({"resources__workers": 100_000}, "resources.workers", "less than or equal to 1024"),
    ({"resources__max_open_files": 10**9}, "resources.max_open_files", "less than or equal to 65536"),
    ({"resources__memory_cap": "5TiB"}, "resources.memory_cap", "less than or equal to 1099511627776"),
    ({"resources__memory_cap": "1MiB"}, "resources.memory_cap", "greater than or equal to 4194304"),
    ({"inputs": [{"path": "l.npy"}] * 257}, "inputs", "at most 256 items"),
    ({"scene__materials": [{}] * 257}, "scene.materials", "at most 256 items"),
    ({"scene__lights": [{}] * 65}, "scene.lights", "at most 64 items"),
    ({"job__output": "x" * 16385}, "job.output", "at most 16384 characters"),
    ({"inputs": [{"path": "p" * 16385}]}, "inputs[0].path", "at most 16384 characters"),
    ({"job__name": "n" * 256}, "job.name", "at most 255 characters"),
    ({"inputs": [{"path": "l.npy", "type": "t" * 256}]}, "inputs[0].type", "at most 255 characters"),
]
TYPES = [  # 15.7: strict types, and values that are no values
    ({"resources__skip_invalid": "false"}, "resources.skip_invalid", "valid boolean (got 'false')"),
    ({"resources__skip_invalid": 0}, "resources.skip_invalid", "valid boolean (got 0)"),
    ({"sh__order": 2.7}, "sh.order", "valid integer (got 2.7)"),
    ({"sh__order": 2.0}, "sh.order", "valid integer (got 2.0)"),
    ({"sh__subdivisions": "2"}, "sh.subdivisions", "valid integer (got '2')"),
    ({"scene__specular_table_size": "64"}, "scene.specular_table_size", "valid integer (got '64')"),
    ({"scene__specular_table_size": 2e9}, "scene.specular_table_size", "valid integer (got 2000000000.0)"),
    ({"grid__resolution": True}, "grid.resolution", "valid integer (got True)"),
    ({"sh__tolerance": "0.1"}, "sh.tolerance", "valid number (got '0.1')"),
    ({"inputs": [{"path": "l.npy", "radius": "0.1"}]}, "inputs[0].radius", "valid number"),
    ({"inputs": [{"path": 5}]}, "inputs[0].path", "valid string (got 5)"),
    ({"scene__materials": [{"shininess": "shiny"}]}, "scene.materials[0].shininess", "valid number"),
    ({"scene__precision": "float64"}, "scene.precision", "'float32' or 'float16'"),
    ({"grid__bounds": [[0, 0, 0], [1, 0, 1]]}, "grid.bounds", "min must be below max"),
    ({"grid__bogus": 1}, "grid.bogus", "unknown key; allowed: block_size, bounds, levels, resolution"),
]
BAD = SIZES + TYPES
IDS = [f"{key}={str(over)[:40]}" for over, key, _ in BAD]


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    np.save(tmp_path / "l.npy", make_segments([[0, 0, 0]], [[1, 1, 1]], 0.01))
    return tmp_path


def _write(path: Path, table: dict[str, Any]) -> Path:
    path.write_text(tomli_w.dumps(table), encoding="utf-8")
    return path


def _no_traceback(text: str) -> None:
    assert "Traceback" not in text and "Error:" not in text.replace("error:", ""), text


# ------------------------------------------------------------------------------ the job file


@pytest.mark.parametrize("over, key, words", BAD, ids=IDS)
def test_job_file_refuses(root: Path, over: dict[str, Any], key: str, words: str) -> None:
    path = _write(root / "job.toml", _spec(**over))
    with pytest.raises(SceneError) as info:
        load_job(path)
    assert str(info.value).startswith(f"{path}: {key}: ") and words in str(info.value), str(info.value)


@pytest.mark.parametrize("over, key, words", SIZES[:13] + TYPES[:7],
                         ids=IDS[:13] + IDS[len(SIZES):len(SIZES) + 7])
def test_preprocess_job_refuses(root: Path, capsys: pytest.CaptureFixture[str], over: dict[str, Any], key: str,
                                words: str) -> None:
    path = _write(root / "job.toml", _spec(**over))
    assert cli.main(["preprocess", "--job", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"avrcl preprocess: error: {path}: {key}: " in err and words in err, err
    assert not (root / "j.avr").exists()


def test_one_sh_order_bound() -> None:
    from avrcl.service.config import Limits

    from avrcl import render
    from avrcl.core import scene, sh

    assert scene.MAX_SH_ORDER == render.MAX_PER_VOXEL_ORDER == Limits().max_order == 32 <= sh.MAX_ORDER


def test_skip_invalid_false_is_not_true(root: Path) -> None:
    """The issue's case: "false" (text) once turned skipping on."""
    assert load_job(_write(root / "ok.toml", _spec(resources__skip_invalid=False))).resources.skip_invalid is False
    with pytest.raises(SceneError, match="resources.skip_invalid: Input should be a valid boolean"):
        load_job(_write(root / "bad.toml", _spec(resources__skip_invalid="false")))


def test_values_that_were_valid_still_parse_unchanged(root: Path) -> None:
    """The documented example and typical tables: same JobSpec fields as before, ints kept ints."""
    text = Path(__file__).parents[1].joinpath("avrcl", "jobs", "jobfile.py").read_text()
    example = text.split("Example::", 1)[1].split('"""', 1)[0]
    (root / "doc.toml").write_text("\n".join(line[4:] for line in example.splitlines()), encoding="utf-8")
    job = load_job(root / "doc.toml")
    assert (job.name, job.grid.resolution, job.grid.block_size) == ("spirals", 256, 32)
    assert (job.scene.sh.order, job.scene.sh.subdivisions, job.scene.sh.tolerance) == (6, 2, 1e-3)
    assert job.resources.memory_cap == 2**30 and job.resources.workers == 2 and job.preset == "spirals"
    job = job_from_dict(_spec(sh__tolerance=0, grid__bounds=[[0, 0, 0], [1, 2, 3]], resources__memory_cap="64MiB",
                              scene__materials=[{"diffuse": [1, 0, 0], "shininess": 8}]), root)
    assert job.scene.sh.tolerance == 0 and isinstance(job.scene.sh.tolerance, int)  # manifest bytes as before
    assert job.grid.bounds == ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)) and job.resources.memory_cap == 64 * 2**20
    assert job.scene.materials[0].diffuse == (1.0, 0.0, 0.0) and job.scene.materials[0].shininess == 8.0
    assert job.inputs[0].path == str(root / "l.npy") and job.output == str(root / "j.avr")


# ------------------------------------------------------------------------------ the command line


def test_flags_go_through_the_same_model(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = str(root / "l.npy")
    cases = [(["--order", "40"], "command line: sh.order: Input should be less than or equal to 32 (got 40)"),
             (["--resolution", "5000"], "command line: grid.resolution: Input should be less than or equal to 2048"),
             (["--memory-cap", "lots"], "command line: resources.memory_cap: cannot read 'lots' as a size"),
             (["--radius", "-1"], "command line: inputs[0].radius: Input should be greater than 0")]
    for flags, words in cases:
        assert cli.main(["preprocess", src, "-o", str(root / "o.avr"), *flags]) == 1
        err = capsys.readouterr().err
        assert words in err, (flags, err)
    path = _write(root / "job.toml", _spec())
    assert cli.main(["preprocess", "--job", str(path), "--subdivisions", "9"]) == 1
    assert f"{path}: sh.subdivisions: Input should be less than or equal to 5 (got 9)" in capsys.readouterr().err


def test_a_flag_on_a_job_file_section_that_is_no_table(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = root / "job.toml"
    path.write_text('grid = 3\n[[inputs]]\npath = "l.npy"\n', encoding="utf-8")
    assert cli.main(["preprocess", "--job", str(path), "--resolution", "16"]) == 1
    assert f"{path}: grid: must be a table (got 3)" in capsys.readouterr().err


# ------------------------------------------------------------------------------ job files that are no job files


def _not_utf8(path: Path) -> Path:
    path.write_bytes(b'[job]\nname = "caf\xe9"\n')  # Latin-1: byte 17 is no UTF-8
    return path


def _deep_inline(path: Path) -> Path:
    path.write_text("x = " + "{a = " * 5000 + "1" + "}" * 5000 + "\n", encoding="utf-8")
    return path


def _deep_array(path: Path) -> Path:
    path.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n", encoding="utf-8")
    return path


def _deep_tables(path: Path) -> Path:
    path.write_text("[" + ".".join(["a"] * 5000) + "]\n", encoding="utf-8")
    return path


def _huge(path: Path) -> Path:
    path.write_text("# " + "x" * (1 << 20) + "\n", encoding="utf-8")
    return path


NOT_JOBS = {
    "not-utf8": (_not_utf8, "not UTF-8 text: byte 17 (0xe9)"),
    "deep-inline-tables": (_deep_inline, "nested too deeply"),
    "deep-arrays": (_deep_array, "nested too deeply"),
    "deep-table-headers": (_deep_tables, "nested more than 32 deep"),
    "over-1MiB": (_huge, "larger than 1048576 bytes"),
    "a-folder": (lambda p: (p.mkdir(), p)[1], "is a folder, not a job file"),
}


@pytest.mark.parametrize("kind", list(NOT_JOBS))
def test_not_a_job_file(root: Path, capsys: pytest.CaptureFixture[str], kind: str) -> None:
    make, words = NOT_JOBS[kind]
    path = make(root / "job.toml")
    with pytest.raises(SceneError, match=f"^{re.escape(str(path))}: .*{re.escape(words)}"):
        load_job(path)
    assert cli.main(["preprocess", "--job", str(path)]) == 1
    assert f"avrcl preprocess: error: {path}: " in (err := capsys.readouterr().err) and words in err
    # submit checks the file before it reaches for the service (nothing listens on port 9)
    assert cli.main(["submit", str(path), "--url", "http://127.0.0.1:9"]) == 1
    assert f"avrcl submit: error: {path}: " in (err := capsys.readouterr().err) and words in err
    assert cli.main(["reference", "--job", str(path), "-o", str(root / "r.png")]) == 1
    assert words in capsys.readouterr().err


def test_submit_checks_the_model_before_sending(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(root / "job.toml", _spec(scene__specular_table_size=2_000_000_000))
    assert cli.main(["submit", str(path), "--url", "http://127.0.0.1:9"]) == 1
    err = capsys.readouterr().err
    assert f"{path}: scene.specular_table_size: Input should be less than or equal to 65536" in err
    assert "cannot reach" not in err


@pytest.mark.parametrize("kind", ["not-utf8", "deep-inline-tables", "deep-table-headers"])
def test_not_a_job_file_as_a_user_runs_it(root: Path, kind: str) -> None:
    make, words = NOT_JOBS[kind]
    path = make(root / "job.toml")
    for args in (["preprocess", "--job", str(path)], ["submit", str(path), "--url", "http://127.0.0.1:9"]):
        r = subprocess.run([sys.executable, "-m", "avrcl", *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and words in r.stderr, (args, r.stderr[-2000:])
        _no_traceback(r.stderr)


# ------------------------------------------------------------------------------ the API


class Api:
    """The API on a real server (127.0.0.1, port 0) over one data root, no scheduler."""

    def __init__(self, root: Path) -> None:
        np.save(root / "l.npy", make_segments([[0, 0, 0]], [[1, 1, 1]], 0.01))
        self.root = root
        cfg = ServiceConfig(state_dir=str(root / "state"), data_roots=(str(root),),
                            token_env="AVRCL_TEST_NO_SUCH_VAR", limits=Limits(max_resolution=64, max_order=8))
        self.db = JobDatabase(cfg.validate().database_path)
        self.live = LiveServer(create_app(cfg, self.db, token=TOKEN))
        self.http = httpx.Client(timeout=30)

    def post(self, path: str, **kw: Any) -> httpx.Response:
        return self.http.post(self.live.url + path, **kw)

    def get(self, path: str) -> httpx.Response:
        return self.http.get(self.live.url + path)


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory):
    a = Api(tmp_path_factory.mktemp("api"))
    with a.live:
        yield a
    a.http.close()
    a.db.close()


def _post(api: Api, spec: Any) -> httpx.Response:
    return api.post("/jobs", json={"spec": spec, "base_dir": str(api.root)}, headers=AUTH)


@pytest.mark.parametrize("over, key, words", BAD, ids=IDS)
def test_api_refuses_with_422_and_the_key_path(root: Path, api: Api, over: dict[str, Any], key: str,
                                               words: str) -> None:
    r = _post(api, _spec(**over))
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert all(e["loc"][:2] == ["body", "spec"] for e in detail)
    got = {(key_path(e["loc"][2:]), e["msg"]) for e in detail}
    assert any(k == key and words in m for k, m in got), got
    # the same words as the job file's message
    with pytest.raises(SceneError) as info:
        load_job(_write(root / "same.toml", _spec(**over)))
    assert any(m in str(info.value) for _, m in got)


def test_api_service_limits_are_422_too(api: Api) -> None:
    r = _post(api, _spec(grid__resolution=128, sh__order=9))
    assert r.status_code == 422
    assert [(e["loc"], e["msg"]) for e in r.json()["detail"]] == [
        (["body", "spec", "grid", "resolution"],
         "Input should be less than or equal to 64, this service's max_resolution (got 128)"),
        (["body", "spec", "sh", "order"], "Input should be less than or equal to 8, this service's max_order (got 9)")]


def test_api_accepts_and_stores_what_the_file_would(api: Api) -> None:
    spec = _spec(sh__tolerance=0, resources__memory_cap="64MiB", resources__skip_invalid=True)
    spec["job"]["output"] = "stored.avr"
    r = _post(api, spec)
    assert r.status_code == 201, r.text
    stored = json.loads(api.db.get_job(r.json()["id"])["spec"])
    assert stored["sh"] == {"tolerance": 0} and stored["resources"]["memory_cap"] == 64 * 2**20
    assert job_from_dict(stored, api.root) == job_from_dict(spec, api.root)


@pytest.mark.parametrize("body", [
    {"spec": {"inputs": [{"path": "\udcff.npy"}], "sh": {"order": "\udcff"}}},  # lone surrogates echoed
    {"spec": 3}, {"spec": {"inputs": []}}, {"spec": {"inputs": [{"path": "l.npy"}], "job": []}},
])
def test_api_validation_errors_are_never_5xx(api: Api, body: Any) -> None:
    r = api.post("/jobs", content=json.dumps(body).encode(), headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert all({"loc", "msg", "type"} <= set(e) for e in r.json()["detail"])


def test_openapi_describes_the_job_and_its_bounds(api: Api) -> None:
    schema = api.get("/openapi.json").json()["components"]["schemas"]
    assert schema["SceneTable"]["properties"]["specular_table_size"]["maximum"] == 65536
    assert schema["SHTable"]["properties"]["order"]["maximum"] == 32
    assert schema["ResourcesTable"]["properties"]["skip_invalid"]["type"] == "boolean"


# ------------------------------------------------------------------------------ avrcl serve


@pytest.mark.parametrize("what", ["token-is-a-folder", "state-dir-is-a-file", "database-is-a-folder"])
def test_serve_refuses_unusable_state_clearly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str], what: str) -> None:
    monkeypatch.delenv("AVRCL_TOKEN", raising=False)
    data = tmp_path / "data"
    data.mkdir()
    args = ["serve", "--port", "0", "--data-root", str(data)]
    if what == "token-is-a-folder":
        (tmp_path / "tok").mkdir()
        cfg = _write(tmp_path / "service.toml", {"server": {"token_file": "tok", "state_dir": "st"}})
        args += ["--config", str(cfg)]
        words = f"cannot read the token file {tmp_path / 'tok'}: {tmp_path / 'tok'} is a folder, not a file"
    elif what == "state-dir-is-a-file":
        (tmp_path / "st").write_text("")
        args += ["--state-dir", str(tmp_path / "st")]
        words = f"cannot open the job database {tmp_path / 'st' / 'jobs.sqlite'}: {tmp_path / 'st'} is a file"
    else:
        (tmp_path / "st" / "jobs.sqlite").mkdir(parents=True)
        args += ["--state-dir", str(tmp_path / "st")]
        words = f"cannot open the job database {tmp_path / 'st' / 'jobs.sqlite'}"
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert f"avrcl serve: error: {words}" in err, err
    _no_traceback(err)


def test_client_commands_with_a_token_path_that_is_a_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("AVRCL_TOKEN", raising=False)
    (tmp_path / "tok").mkdir()
    (tmp_path / "data").mkdir()
    cfg = _write(tmp_path / "service.toml", {"server": {"token_file": "tok", "data_roots": ["data"]}})
    assert cli.main(["jobs", "--config", str(cfg), "--url", "http://127.0.0.1:9"]) == 1
    err = capsys.readouterr().err
    assert f"cannot read the token file {tmp_path / 'tok'}: {tmp_path / 'tok'} is a folder, not a file" in err


# ------------------------------------------------------------------------------ the same words, fuzzed


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(d=any_jobs())
def test_api_and_job_file_refuse_the_same_tables_with_the_same_words(api: Api, d: Any) -> None:
    """Any table: the API's 422 lists exactly the job model's problems (never a 5xx)."""
    r = api.post("/jobs", content=json.dumps({"spec": d, "base_dir": str(api.root)}).encode(),
                 headers={**AUTH, "content-type": "application/json"})
    assert r.status_code < 500, r.text
    try:
        job_from_dict(d, api.root, limits={"max_resolution": 64, "max_order": 8})
    except JobError as exc:
        assert r.status_code == 422, r.text
        assert [(key_path(e["loc"][2:]), e["msg"]) for e in r.json()["detail"]] == \
            [(key_path(loc), msg) for loc, msg in exc.problems]
        return
    assert r.status_code in (201, 400, 403, 409), r.text  # valid: queued, or its files refused


def test_the_models_defaults_are_the_scenes():
    """The job model states no defaults of its own (the schema shows them): a minimal job
    gets exactly avrcl.core.scene's SH settings and scene fields."""
    from dataclasses import asdict

    from avrcl.core.scene import Scene, SHSettings
    from avrcl.jobs.model import SceneTable, SHTable

    assert SHTable().model_dump() == asdict(SHSettings())
    scene = SceneTable().model_dump()
    assert {k: scene[k] for k in ("precision", "kernel_dtype", "specular_table_size")} == {
        "precision": Scene.precision, "kernel_dtype": Scene.kernel_dtype,
        "specular_table_size": Scene.specular_table_size}


def test_one_loader_of_job_files_for_preprocess_and_reference(root: Path) -> None:
    """``load_job`` reads a job file alone, or under the command line's inputs and settings;
    ``ignore`` drops what a command does not read (``reference``: ``[sh]``, ``[resources]``,
    ``levels``), so a bad value there does not stop it. ``input_specs`` types the inputs."""
    from avrcl.io.inputs import InputSpec

    path = _write(root / "j.toml", _spec(sh__order=99, grid__levels=[8], resources__workers=0,
                                         inputs=[{"path": "l.npy", "type": "b"}, {"path": "l.npy", "type": "a"}]))
    with pytest.raises(JobError, match="sh.order"):
        load_job(path)
    job = load_job(path, settings={"resolution": 32}, ignore=("sh", "resources", "levels"))
    assert job.grid.resolution == 32 and job.grid.levels == () and job.scene.line_types == ("b", "a")
    assert job.input_specs() == [InputSpec(str(root / "l.npy"), line_type=0), InputSpec(str(root / "l.npy"), line_type=1)]
    flags = load_job(None, inputs=[{"path": str(root / "l.npy"), "radius": 0.5}], settings={})
    assert flags.input_specs() == [InputSpec(str(root / "l.npy"), radius=0.5)]  # the file's own type
    with pytest.raises(SceneError, match="no inputs"):
        load_job(None, inputs=None, settings={"resolution": 32})
