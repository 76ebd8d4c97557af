"""The service's CLI commands (serve's siblings: submit, status, jobs, cancel) against a live
server, and the service config loader."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
import tomli_w
from avrcl.service import cli
from avrcl.service.config import ConfigError, ServiceConfig, config_from_dict, load_config
from avrcl.service.scheduler import TestHooks
from avrcl.service.security import PathNotAllowed, check_under_roots, is_loopback, load_token
from test_service_api import TOKEN, Service
from test_service_fakes import job_spec

from avrcl.core.errors import AvrclError


def _args(url: str, tmp_path: Path) -> list[str]:
    tok = tmp_path / "tok"
    tok.write_text(TOKEN + "\n")
    return ["--url", url, "--token-file", str(tok)]


def test_submit_wait_status_jobs_cancel(tmp_path: Path, capsys) -> None:
    with Service(tmp_path, hooks=TestHooks(fail=("[0,0,0]",))) as s:
        job_file = s.data / "job.toml"
        job_file.write_text(tomli_w.dumps(job_spec()))
        common = _args(s.live.url, tmp_path)
        assert cli.main(["submit", str(job_file), "--wait", *common]) == 1  # the job fails: exit 1
        out, err = capsys.readouterr()
        assert "submitted" in out and "failed: block [0,0,0] failed after 2 attempt(s)" in err
        jid = out.split()[1]
        assert cli.main(["status", jid, *common]) == 0
        out = capsys.readouterr().out
        assert "7 done" in out and "1 failed" in out and "block [0,0,0] attempt 2: RuntimeError" in out
        assert "kernels: ready on the workers in" in out  # the warm-up before the first blocks
        assert cli.main(["jobs", "--json", *common]) == 0
        assert [j["id"] for j in json.loads(capsys.readouterr().out)] == [jid]
        assert cli.main(["status", *common]) == 0
        assert "executor threads" in capsys.readouterr().out
        assert cli.main(["cancel", jid, *common]) == 1  # already failed: 409
        assert "HTTP 409" in capsys.readouterr().err
        assert cli.main(["submit", str(job_file), "--url", s.live.url, "--token-file", str(tmp_path / "none")]) == 1
        assert "cannot read the token" in capsys.readouterr().err


def test_job_line_shows_the_warm_up_and_no_rate_before_blocks_finish() -> None:
    j = {"id": "j1", "state": "voxelizing", "blocks_done": 0, "blocks_total": 8, "percent": 0.0,
         "segments_per_second": None, "eta_s": None, "elapsed_s": 12.0, "name": "tiny",
         "phase": "compiling OpenCL kernels (first run; cached afterwards)", "kernels_s": 11.5}
    line = cli.job_line(j)
    assert "compiling OpenCL kernels (first run; cached afterwards): 0m12s so far" in line, line
    assert "seg/s" not in line and "eta" not in line, line
    j.update(phase=None, blocks_done=4, percent=50.0, segments_per_second=250.0, eta_s=3.0)
    line = cli.job_line(j)
    assert "250 seg/s" in line and "eta " in line and "compiling" not in line, line


def test_cli_errors_are_one_line(tmp_path: Path, capsys) -> None:
    assert cli.main(["jobs", "--url", "http://127.0.0.1:9"]) == 1  # nothing listens on port 9
    assert "cannot reach the avrcl service" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[job\n")
    assert cli.main(["submit", str(bad), "--url", "http://127.0.0.1:9"]) == 1
    assert "not valid TOML" in capsys.readouterr().err


CONFIGS_THAT_ARE_NONE = {  # what avrcl.jobs.jobfile.read_job_table refuses in a job file, in a service config
    "a-folder": (lambda p: p.mkdir(), "is a folder, not a file"),
    "not-utf8": (lambda p: p.write_bytes(b"\xff\xfe[server]\n"), "not text (byte 0)"),
    "deep": (lambda p: p.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n"), "nested too deeply"),
}


@pytest.mark.parametrize("kind", list(CONFIGS_THAT_ARE_NONE))
def test_a_config_that_is_no_config_file_is_one_line(tmp_path: Path, capsys, kind: str) -> None:
    make, words = CONFIGS_THAT_ARE_NONE[kind]
    p = tmp_path / "service.toml"
    make(p)
    with pytest.raises(ConfigError, match=f"^{re.escape(str(p))}: .*{re.escape(words)}"):
        load_config(p)
    for args in (["jobs", "--config", str(p), "--url", "http://127.0.0.1:9"], ["serve", "--config", str(p)]):
        assert cli.main(args) in (1, 2)
        err = capsys.readouterr().err
        assert f"{p}: " in err and words in err and "Traceback" not in err, err


def test_a_token_file_that_is_not_text_is_one_line(tmp_path: Path, capsys) -> None:
    tok = tmp_path / "tok"
    tok.write_bytes(b"\xff\xfe")
    assert cli.main(["jobs", "--url", "http://127.0.0.1:9", "--token-file", str(tok)]) == 1
    err = capsys.readouterr().err
    assert f"cannot read the token file {tok}: not text (byte 0)" in err and "Traceback" not in err, err
    with pytest.raises(AvrclError, match="not text"):  # the config's token file: the same words
        load_token(tok, "")


def test_config_from_dict_and_errors(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    cfg = config_from_dict({"server": {"data_roots": ["d"], "state_dir": "st"},
                            "scheduler": {"executor": "dask", "dask_scheduler": "sched.json", "lease_seconds": 9},
                            "limits": {"max_input_bytes": "2GiB"}}, tmp_path)
    assert cfg.roots == (tmp_path / "d",) and cfg.state_path == tmp_path / "st"
    assert cfg.dask_scheduler == str(tmp_path / "sched.json") and cfg.lease_seconds == 9.0
    assert cfg.limits.max_input_bytes == 2 * 2**30
    bad = [({"server": {"hots": 1}}, "unknown key"), ({"scheduler": {"executor": "mpi"}}, "executor must be"),
           ({"scheduler": {"executor": "dask"}}, "needs dask_scheduler"), ({"server": {"port": "80"}}, "integer"),
           ({"scheduler": {"max_attempts": 0}}, ">= 1"), ({"limits": {"max_order": 1.5}}, "integer"),
           ({"server": {"data_roots": ["nope"]}}, "not a directory"), ({"extra": {}}, "unknown section"),
           ({"scheduler": {"lease_seconds": 0.1}}, "3 x poll"),
           ({"scheduler": {"pipeline": "avrcl.pipeline"}}, "no module 'avrcl.pipeline' .the stage functions live in "
                                                           "avrcl.jobs.pipeline"),
           ({"scheduler": {"pipeline": "no.such.module"}}, "no module 'no.such.module'")]
    for d, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            config_from_dict(d, tmp_path, source="x.toml")
    p = tmp_path / "c.toml"
    p.write_text("[server\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    assert tomllib.loads(tomli_w.dumps({"a": 1})) == {"a": 1}


def test_security_helpers(tmp_path: Path, monkeypatch) -> None:
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    (tmp_path / "out").mkdir()
    (root / "esc").symlink_to(tmp_path / "out")
    check_under_roots([root / "sub" / "new.avr", root / "sub" / ".." / "x"], [root])
    for p in (root / ".." / "out", root / "esc" / "x", tmp_path, "/etc/passwd"):
        with pytest.raises(PathNotAllowed):
            check_under_roots([p], [root])
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("10.0.0.1") and not is_loopback("example.org")
    tok = tmp_path / "state" / "token"
    monkeypatch.delenv("AVRCL_T", raising=False)
    assert load_token(tok, "AVRCL_T") is None
    made = load_token(tok, "AVRCL_T", create=True)
    assert len(made) >= 40 and load_token(tok, "AVRCL_T") == made
    monkeypatch.setenv("AVRCL_T", "from-env")
    assert load_token(tok, "AVRCL_T") == "from-env"
    assert ServiceConfig(host="::1", port=1).url == "http://[::1]:1"
