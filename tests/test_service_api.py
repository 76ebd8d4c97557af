"""The REST API on a real uvicorn server (127.0.0.1, port 0), with the fake pipeline and a
thread executor: submission, status, errors, security, metrics, cancel, failing blocks."""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import httpx
import pytest
from avrcl.service.api import create_app
from avrcl.service.config import Limits, ServiceConfig
from avrcl.service.db import JobDatabase
from avrcl.service.scheduler import Scheduler, TestHooks
from test_service_fakes import (
    FAKE,
    LiveServer,
    ThreadExecutor,
    block_name,
    holding,
    holding_warmup,
    job_spec,
    wait_for,
    write_segments,
)

TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def make_config(tmp_path: Path, **kw) -> ServiceConfig:
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    base = dict(state_dir=str(tmp_path / "state"), data_roots=(str(data),), pipeline=FAKE,
                token_env="AVRCL_TEST_NO_SUCH_VAR", lease_seconds=5.0, poll_seconds=0.02, commit_interval=0.1,
                max_attempts=2, limits=Limits(max_resolution=64, max_block_size=32, max_order=4,
                                              max_input_bytes=10_000_000, max_request_bytes=64_000))
    base.update(kw)
    return ServiceConfig(**base).validate()


class Service:
    def __init__(self, tmp_path: Path, hooks: TestHooks | None = None, bound_host: str | None = None,
                 scheduler: bool = True, start: bool = True, **kw) -> None:
        """``scheduler``: have one; ``start``: start it with the server (else the test
        calls ``self.scheduler.start()`` once it has seen what must come first)."""
        self.start = start
        self.config = make_config(tmp_path, **kw)
        self.data = Path(self.config.data_roots[0])
        write_segments(self.data / "tiny.npy", 500)
        self.db = JobDatabase(self.config.database_path)
        self.scheduler = (Scheduler(self.db, self.config, executor=ThreadExecutor(2), hooks=hooks or TestHooks())
                          if scheduler else None)
        self.app = create_app(self.config, self.db, token=TOKEN, scheduler=self.scheduler,
                              bound_host=bound_host)
        self.live = LiveServer(self.app)

    def __enter__(self) -> Service:
        self.live.__enter__()
        if self.scheduler and self.start:
            self.scheduler.start()
        self.http = httpx.Client(base_url=self.live.url, timeout=10)
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()
        if self.scheduler:
            self.scheduler.stop()
        self.live.__exit__(*exc)

    def submit(self, spec=None, **kw):
        return self.http.post("/jobs", json={"spec": spec or job_spec(), "base_dir": str(self.data), **kw},
                              headers=AUTH)

    def wait_state(self, jid: str, states=("done", "failed", "cancelled"), timeout: float = 30.0) -> dict:
        return wait_for(lambda: (j := self.http.get(f"/jobs/{jid}").json())["state"] in states and j,
                        timeout, f"job {jid} to reach {states}")


@pytest.fixture
def svc(tmp_path: Path):
    with Service(tmp_path) as s:
        yield s


def test_submit_poll_done(tmp_path: Path) -> None:
    # Issue 16 item 6: with the scheduler running, it could claim the job before the
    # 201 was written ('partitioning' == 'queued'); it starts once the answer is in.
    with Service(tmp_path, start=False) as svc:
        r = svc.submit()
        assert r.status_code == 201, r.text
        job = r.json()
        assert r.headers["location"] == f"/jobs/{job['id']}"
        assert job["state"] == "queued" and job["blocks_total"] == 0
        svc.scheduler.start()
        done = svc.wait_state(job["id"])
        assert done["state"] == "done", done
        assert done["blocks_done"] == done["blocks_total"] == 8  # 32^3 grid / 16^3 blocks
        assert done["percent"] == 100.0 and done["eta_s"] == 0.0
        assert done["n_segments"] == 500 and done["segments_per_second"] > 0
        assert done["elapsed_s"] >= 0 and done["errors"] == [] and done["claims"] == 1
        man = json.loads((svc.data / "tiny.avr" / "manifest.json").read_text())
        assert len(man["blocks"]) == 8
        listed = svc.http.get("/jobs").json()["jobs"]
        assert [j["id"] for j in listed] == [job["id"]]
        assert svc.http.get("/jobs", params={"state": "queued"}).json()["jobs"] == []


def test_write_endpoints_need_the_token(svc: Service) -> None:
    body = {"spec": job_spec(), "base_dir": str(svc.data)}
    r = svc.http.post("/jobs", json=body)
    assert r.status_code == 401 and "bearer token" in r.json()["detail"]
    assert r.headers["www-authenticate"] == "Bearer"
    assert svc.http.post("/jobs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert svc.http.post("/jobs", json=body, headers={"Authorization": f"Basic {TOKEN}"}).status_code == 401
    assert svc.http.post("/jobs/abc/cancel").status_code == 401
    # reads are open on a loopback bind
    assert svc.http.get("/jobs").status_code == 200
    assert svc.http.get("/healthz").json()["status"] == "ok"


def test_every_endpoint_needs_the_token_off_loopback(tmp_path: Path) -> None:
    with Service(tmp_path, bound_host="0.0.0.0", scheduler=False) as s:
        for path in ("/", "/jobs", "/healthz", "/metrics", "/jobs/x", "/openapi.json"):
            r = s.http.get(path)
            assert r.status_code == 401, (path, r.status_code)
        assert s.http.get("/jobs", headers=AUTH).status_code == 200
    with pytest.raises(Exception, match="without a token"):
        create_app(make_config(tmp_path), JobDatabase(tmp_path / "x.sqlite"), token=None, bound_host="10.1.2.3")


def test_paths_outside_the_data_roots_are_refused(svc: Service, tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    write_segments(outside / "evil.npy", 10)
    cases = {
        "dotdot input": job_spec(inputs="../outside/evil.npy"),
        "absolute input": job_spec(inputs=str(outside / "evil.npy")),
        "dotdot output": job_spec(output="../outside/x.avr"),
    }
    os.symlink(outside, svc.data / "link")  # a symlink inside the root pointing out of it
    cases["symlinked input"] = job_spec(inputs="link/evil.npy")
    cases["symlinked output"] = job_spec(output="link/out.avr")
    for what, spec in cases.items():
        r = svc.submit(spec)
        assert r.status_code == 403, (what, r.status_code, r.text)
        assert "outside the data roots" in r.json()["detail"], what
    r = svc.submit(base_dir=str(outside))
    assert r.status_code == 403
    assert not list(outside.glob("*.avr")) and svc.http.get("/jobs").json()["jobs"] == []


def test_limits_and_malformed_requests_get_clear_4xx(svc: Service) -> None:
    # job-model errors: FastAPI's 422 shape, the key path in loc, the job model's words in msg
    def invalid(r: httpx.Response) -> list[tuple[str, str]]:
        assert r.status_code == 422, r.text
        return [(".".join(map(str, e["loc"])), e["msg"]) for e in r.json()["detail"]]

    assert invalid(svc.submit(job_spec(resolution=4096))) == [
        ("body.spec.grid.resolution", "Input should be less than or equal to 2048 (got 4096)")]
    assert invalid(svc.submit(job_spec(resolution=128))) == [  # over this service's lower limit
        ("body.spec.grid.resolution", "Input should be less than or equal to 64, this service's max_resolution "
                                      "(got 128)")]
    assert [k for k, _ in invalid(svc.submit(job_spec(order=40)))] == ["body.spec.sh.order"]
    assert [k for k, _ in invalid(svc.submit(job_spec(order=8)))] == ["body.spec.sh.order"]
    assert [k for k, _ in invalid(svc.submit(job_spec(block_size=1000)))] == ["body.spec.grid.block_size"]
    r = svc.submit(job_spec(inputs="missing.npy"))
    assert r.status_code == 400 and "no such file" in r.json()["detail"]
    assert invalid(svc.submit({"inputs": "nope"})) == [("body.spec.inputs", "Input should be a valid list (got 'nope')")]
    [(key, msg)] = invalid(svc.submit({**job_spec(), "bogus": {}}))
    assert key == "body.spec.bogus" and msg.startswith("unknown key; allowed: grid, inputs, job")
    # not JSON at all / not an object / wrong shape: FastAPI's 422 with the location
    r = svc.http.post("/jobs", content=b"{not json", headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in json.dumps(r.json())
    assert svc.http.post("/jobs", json=[1, 2], headers=AUTH).status_code == 422
    assert svc.http.post("/jobs", json={"spec": 3}, headers=AUTH).status_code == 422
    assert svc.http.post("/jobs", json={"spec": {}, "extra": 1}, headers=AUTH).status_code == 422
    # a body over the configured request limit never reaches the parser
    big = {"spec": job_spec(), "pad": "x" * 70_000}
    r = svc.http.post("/jobs", json=big, headers=AUTH)
    assert r.status_code == 413 and "request body" in r.json()["detail"]
    assert svc.http.get("/jobs/nope").status_code == 404
    assert svc.http.get("/jobs", params={"state": "sideways"}).status_code == 422
    assert svc.http.get("/jobs/nope/preview.png").status_code == 404
    assert svc.http.get("/jobs").json()["jobs"] == []


def test_input_size_limit(tmp_path: Path) -> None:
    with Service(tmp_path, scheduler=False, limits=Limits(max_input_bytes=1000)) as s:
        r = s.submit()
        assert r.status_code == 413 and "at most 1000 bytes" in r.json()["detail"]


def test_same_output_twice_conflicts_and_cancel(tmp_path: Path) -> None:
    with Service(tmp_path, scheduler=False) as s:
        a = s.submit().json()
        r = s.submit()
        assert r.status_code == 409 and a["id"] in r.json()["detail"]
        c = s.http.post(f"/jobs/{a['id']}/cancel", headers=AUTH)
        assert c.status_code == 200 and c.json()["state"] == "cancelled"
        assert s.http.post(f"/jobs/{a['id']}/cancel", headers=AUTH).status_code == 409
        assert s.http.post("/jobs/nope/cancel", headers=AUTH).status_code == 404
        assert s.submit().status_code == 201  # the output is free again


def test_cancel_a_running_job(tmp_path: Path) -> None:
    # the last block is held running, so the job cannot end before the cancel does
    with Service(tmp_path) as s, holding((1, 1, 1)):
        jid = s.submit().json()["id"]
        s.wait_state(jid, ("voxelizing",))
        assert s.http.post(f"/jobs/{jid}/cancel", headers=AUTH).status_code == 200
        j = s.wait_state(jid)
        assert j["state"] == "cancelled" and j["reason"] == "cancelled on request"
        assert j["blocks_done"] < 8


def test_a_block_that_always_fails_fails_the_job_not_the_others(tmp_path: Path) -> None:
    bad = (1, 0, 1)
    with Service(tmp_path, hooks=TestHooks(fail=('[1,0,1]',))) as s:
        jid = s.submit().json()["id"]
        j = s.wait_state(jid)
    assert j["state"] == "failed"
    assert "block [1,0,1] failed after 2 attempt(s)" in j["reason"] and "injected failure" in j["reason"]
    assert [(e["block"], e["attempt"]) for e in j["errors"]] == [("[1,0,1]", 1), ("[1,0,1]", 2)]
    assert j["failed_blocks"] == [{"block": "[1,0,1]", "attempts": 2, "error": j["errors"][-1]["error"]}]
    assert j["blocks"]["done"] == 7 and j["blocks"]["failed"] == 1
    man = json.loads((s.data / "tiny.avr" / "manifest.json").read_text())
    assert block_name(bad) not in man["blocks"] and len(man["blocks"]) == 7


def test_hooks_from_env() -> None:
    h = TestHooks.from_env({"AVRCL_SERVICE_FAIL_BLOCKS": "[[1, 0, 1], [0, 0, 0]]", "AVRCL_SERVICE_BLOCK_DELAY": "0.5"})
    assert h.fail == ("[1,0,1]", "[0,0,0]") and h.delay == 0.5
    assert TestHooks.from_env({}).as_dict() is None


_SAMPLE = re.compile(r'^[a-zA-Z_:][a-zA-Z0-9_:]*(\{[a-zA-Z_][a-zA-Z0-9_]*="[^"]*"(,[a-zA-Z_][a-zA-Z0-9_]*="[^"]*")*\})? '
                     r'-?[0-9.e+]+$')


def test_metrics_are_prometheus_text(svc: Service) -> None:
    jid = svc.submit().json()["id"]
    svc.wait_state(jid)
    r = svc.http.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    values = {}
    typed = set()
    for line in r.text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(" ")
            assert kind in ("gauge", "counter", "summary")
            typed.add(name)
        elif not line.startswith("# HELP "):
            assert _SAMPLE.match(line), line
            name, value = line.rsplit(" ", 1)
            values[name] = float(value)
    assert values['avrcl_jobs{state="done"}'] == 1
    assert values['avrcl_blocks{state="done"}'] == 8
    assert values["avrcl_block_seconds_count"] == 8
    assert values["avrcl_scheduler_up"] == 1
    assert {n.split("{")[0].removesuffix("_sum").removesuffix("_count") for n in values} <= typed


def test_preview_before_the_store_is_renderable(svc: Service) -> None:
    jid = svc.submit().json()["id"]
    r = svc.http.get(f"/jobs/{jid}/preview.png")  # queued: nothing yet
    assert r.status_code == 409 and r.json()["detail"]
    svc.wait_state(jid)
    # the fake store is no avrcl store: a clear 409, not a 500
    r = svc.http.get(f"/jobs/{jid}/preview.png")
    assert r.status_code == 409 and r.json()["detail"], r.text
    assert svc.http.get(f"/jobs/{jid}/preview.png", params={"width": 5}).status_code == 422


def test_status_page_is_served(svc: Service) -> None:
    r = svc.http.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "<progress" not in r.text.split("<script>")[0]  # rows come from JS
    assert 'fetch("jobs"' in r.text
    assert svc.http.get("/openapi.json").json()["info"]["title"] == "avrcl preprocessing service"


def test_queue_survives_a_second_scheduler_on_the_same_database(tmp_path: Path) -> None:
    # two coordinators share one database: every job runs once, each block once per job;
    # job0's last block is held until job1 is claimed, so each coordinator runs one for sure
    with Service(tmp_path) as s, holding((1, 1, 1), job="job0") as release:
        other = Scheduler(s.db, s.config, executor=ThreadExecutor(2), hooks=TestHooks())
        other.start()
        try:
            ids = [s.submit(job_spec("job0")).json()["id"]]
            wait_for(lambda: s.db.get_job(ids[0])["state"] == "voxelizing", 30, "job0 to run")
            ids += [s.submit(job_spec(f"job{i}")).json()["id"] for i in range(1, 4)]
            wait_for(lambda: s.db.get_job(ids[1])["state"] != "queued", 30, "job1 to be claimed")
            release.set()
            jobs = [s.wait_state(j) for j in ids]
        finally:
            other.stop()
    assert all(j["state"] == "done" and j["claims"] == 1 for j in jobs)
    assert all(j["errors"] == [] for j in jobs)
    total = s.scheduler.stats["blocks_submitted"] + other.stats["blocks_submitted"]
    assert total == 4 * 8
    assert s.scheduler.stats["blocks_submitted"] > 0 and other.stats["blocks_submitted"] > 0


def test_a_stopping_service_hands_its_job_back_at_once(tmp_path: Path) -> None:
    # the last block is held running (released when the executor closes), so the job is
    # mid-way when the service stops
    with Service(tmp_path) as s, holding((1, 1, 1)):
        jid = s.submit().json()["id"]
        wait_for(lambda: s.http.get(f"/jobs/{jid}").json()["blocks_done"] >= 2, 30, "some blocks done")
        s.scheduler.stop()  # what SIGTERM does
        row = s.db.get_job(jid)
        assert row["state"] == "voxelizing" and row["lease_expires"] <= time.time()
        assert s.db.block_counts(jid).running == 0
        assert s.db.block_errors(jid) == []  # handing back costs no attempt
        nxt = Scheduler(s.db, s.config, executor=ThreadExecutor(2), hooks=TestHooks())
        nxt.start()  # no lease to wait for
        try:
            j = s.wait_state(jid, timeout=10)
        finally:
            nxt.stop()
    assert j["state"] == "done" and j["claims"] == 2 and j["errors"] == []
    assert j["blocks_skipped"] >= 2


def test_pollers_share_one_status_snapshot_and_see_their_own_changes_at_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Issue 15 item 10: every poll of GET /jobs/{id} took a thread and five queries; 50
    # pollers queued for the GIL (p99 in seconds). Within STATUS_TTL_S they share one read
    # (an hour here, so that nothing but the API's own writes can refresh it).
    from avrcl.service import api

    monkeypatch.setattr(api, "STATUS_TTL_S", 3600.0)
    with Service(tmp_path, scheduler=False) as s:
        jid = s.submit().json()["id"]
        reads = {"n": 0}
        get_job = s.db.get_job

        def counting(job_id: str):
            reads["n"] += 1
            return get_job(job_id)

        s.db.get_job = counting  # type: ignore[method-assign]
        first = s.http.get(f"/jobs/{jid}").json()
        assert all(s.http.get(f"/jobs/{jid}").json() == first for _ in range(20))
        assert reads["n"] == 1
        # a cancel through the API is seen by the very next poll, and the list too
        assert s.http.post(f"/jobs/{jid}/cancel", headers=AUTH).json()["state"] == "cancelled"
        assert s.http.get(f"/jobs/{jid}").json()["state"] == "cancelled"
        assert [j["state"] for j in s.http.get("/jobs").json()["jobs"]] == ["cancelled"]
        assert s.http.get("/jobs/nope").status_code == 404


def test_a_first_job_says_it_compiles_then_gives_a_rate_once_blocks_finish(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Issue 16 item 4: a first service job sat at "0/1 0 seg/s eta -" for 38 s while the
    # workers compiled. Now the kernels are warmed on every worker before the first block,
    # the status says so meanwhile, and rate and ETA come only after blocks finished.
    import avrcl.service.scheduler as sched

    monkeypatch.setattr(sched, "KERNEL_NOTICE_S", 0.0)  # "compiling" at once, not after 2 s
    with Service(tmp_path) as svc, holding_warmup() as warm, holding((1, 1, 1)) as last:
        jid = svc.submit().json()["id"]
        j = wait_for(lambda: (j := svc.http.get(f"/jobs/{jid}").json())["phase"] and j, 30, "the warm-up")
        assert j["phase"] == sched.COMPILING and j["blocks_done"] == 0
        assert j["segments_per_second"] is None and j["eta_s"] is None and j["kernels_s"] >= 0
        page = svc.http.get("/jobs").json()["jobs"][0]
        assert page["phase"] == sched.COMPILING
        time.sleep(0.3)
        warm.set()
        # 7 of 8 blocks finish, the last is held: rate and ETA now, the phase over
        j = wait_for(lambda: (j := svc.http.get(f"/jobs/{jid}").json())["blocks_done"] == 7 and j, 30, "7 blocks")
        assert j["phase"] is None and j["kernels_s"] >= 0.3
        assert j["segments_per_second"] > 0 and j["eta_s"] is not None and j["eta_s"] >= 0
        last.set()
        done = svc.wait_state(jid)
    assert done["state"] == "done" and done["phase"] is None and done["kernels_s"] >= 0.3
    assert done["eta_s"] == 0.0


def test_a_failed_warm_up_fails_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the blocks build the kernels themselves; their errors, if any, go the blocks' way
    monkeypatch.setenv("FAKE_WARM_FAIL", "1")
    with Service(tmp_path) as svc:
        jid = svc.submit().json()["id"]
        done = svc.wait_state(jid)
        assert done["state"] == "done" and done["errors"] == []
        w = svc.scheduler.warmups[jid]
        assert w.workers == 2 and len(w.errors) == 2 and "fake kernel build failed" in w.errors[0]
