"""Hostile requests against a live service (uvicorn on 127.0.0.1, port 0, fake pipeline).

Complements tests/test_service_api.py (token on write endpoints, dotdot/absolute/
symlinked input and output, base_dir, limits, malformed bodies, the same output twice)
and tests/test_service_schema.py (schemathesis over the whole schema, with and without
the token): here every path field of ``POST /jobs`` is attacked every way, bodies are
oversized without a Content-Length or nested 20 000 deep, and slow clients hold
connections open while others are served. After each attack the service must still
answer, nothing may have been written outside the data root, and no job may exist
that was refused.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("fastapi", reason="the service extra")
from test_service_api import AUTH, Service  # noqa: E402
from test_service_fakes import job_spec, write_segments  # noqa: E402


@pytest.fixture
def svc(tmp_path: Path):
    with Service(tmp_path) as s:
        yield s


def _escapes(svc: Service, tmp_path: Path) -> dict[str, str]:
    """Ways out of the data root, each a path string relative to it or absolute."""
    outside = tmp_path / "outside"
    outside.mkdir(exist_ok=True)
    write_segments(outside / "evil.npy", 10)
    link = svc.data / "link"
    if not link.exists():
        os.symlink(outside, link)
    deep = svc.data / "a" / "b"
    deep.mkdir(parents=True, exist_ok=True)
    return {
        "dotdot": "../outside/evil.npy",
        "dotdot deep": "a/b/../../../outside/evil.npy",
        "dotdot after a real folder": "a/../../outside/evil.npy",
        "absolute": str(outside / "evil.npy"),
        "symlink": "link/evil.npy",
        "home": "~/evil.npy",
        "root": "/",
        "proc": "/proc/self/environ",
        "double slash": "//" + str(outside / "evil.npy").lstrip("/"),
        "trailing dotdot": "a/b/../../..",
    }


FIELDS = ("input", "second input", "output", "workdir")


def _spec(field: str, value: str) -> dict[str, Any]:
    spec = job_spec()
    if field == "input":
        spec["inputs"][0]["path"] = value
    elif field == "second input":
        spec["inputs"].append({"path": value, "type": "b"})
        spec["inputs"][0]["type"] = "a"
    elif field == "output":
        spec["job"]["output"] = value if not value.endswith(".npy") else value[:-4] + ".avr"
    else:
        spec["job"]["workdir"] = value if not value.endswith(".npy") else value[:-4] + ".parts"
    return spec


@pytest.mark.parametrize("field", FIELDS)
def test_every_path_field_refuses_every_escape(svc: Service, tmp_path: Path, field: str) -> None:
    for what, value in _escapes(svc, tmp_path).items():
        r = svc.submit(_spec(field, value))
        assert r.status_code in (400, 403), (field, what, r.status_code, r.text)
        assert r.status_code != 500 and "detail" in r.json(), (field, what)
    outside = tmp_path / "outside"
    assert sorted(p.name for p in outside.iterdir()) == ["evil.npy"]  # nothing written out there
    assert svc.http.get("/jobs").json()["jobs"] == []
    assert svc.http.get("/healthz").status_code == 200


@pytest.mark.parametrize("what", ["dotdot", "absolute", "symlink"])
def test_base_dir_escapes_are_refused(svc: Service, tmp_path: Path, what: str) -> None:
    outside = tmp_path / "outside"
    outside.mkdir(exist_ok=True)
    write_segments(outside / "tiny.npy", 10)
    if not (svc.data / "link").exists():
        os.symlink(outside, svc.data / "link")
    base = {"dotdot": str(svc.data / ".." / "outside"), "absolute": str(outside),
            "symlink": str(svc.data / "link")}[what]
    r = svc.http.post("/jobs", json={"spec": job_spec(), "base_dir": base}, headers=AUTH)
    assert r.status_code == 403, r.text
    assert not list(outside.glob("*.avr"))


@pytest.mark.parametrize("value", [
    "tiny\x00.npy", "tiny.npy\x00../../x",
    "\udcff.npy",
])
def test_odd_path_strings_are_4xx(svc: Service, value: str) -> None:
    """NUL bytes and lone surrogates in a path: a 4xx, never a 500."""
    for field in FIELDS:
        try:
            body = json.dumps({"spec": _spec(field, value), "base_dir": str(svc.data)})
        except UnicodeEncodeError:  # pragma: no cover - json.dumps escapes surrogates
            continue
        r = svc.http.post("/jobs", content=body.encode(), headers={**AUTH, "content-type": "application/json"})
        assert 400 <= r.status_code < 500, (field, repr(value)[:40], r.status_code, r.text[:200])
    assert svc.http.get("/jobs").json()["jobs"] == []


def test_oversized_chunked_body_is_cut_off(svc: Service) -> None:
    """No Content-Length: the body is counted as it arrives and refused past the limit."""
    def chunks():
        yield b'{"spec": {"pad": "'
        for _ in range(200):
            yield b"x" * 1000  # 200 kB against the configured 64 kB
        yield b'"}}'

    r = svc.http.post("/jobs", content=chunks(), headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 413, (r.status_code, r.text[:200])
    assert svc.http.get("/healthz").status_code == 200


def test_lying_content_length_is_refused(svc: Service) -> None:
    with socket.create_connection(("127.0.0.1", svc.live.port), timeout=10) as s:
        s.sendall(b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: " + AUTH["Authorization"].encode()
                  + b"\r\nContent-Type: application/json\r\nContent-Length: 999999999\r\n\r\n{}")
        head = s.recv(200)
    assert b" 413 " in head.split(b"\r\n")[0], head


@pytest.mark.parametrize("depth", [1000, 20000])
def test_deeply_nested_json_is_4xx_and_the_service_lives(svc: Service, depth: int) -> None:
    for body in ('{"spec": ' + "[" * depth + "]" * depth + "}",
                 '{"spec": {"job": ' + '{"a": ' * depth + "1" + "}" * depth + "}}"):
        r = svc.http.post("/jobs", content=body.encode(), headers={**AUTH, "content-type": "application/json"})
        assert 400 <= r.status_code < 500, (depth, r.status_code, r.text[:200])
    assert svc.http.get("/healthz").status_code == 200
    assert svc.http.get("/jobs").json()["jobs"] == []


def test_slow_clients_do_not_block_others(svc: Service) -> None:
    """Ten connections trickling headers and bodies: other requests are still answered."""
    slow = []
    try:
        for i in range(10):
            s = socket.create_connection(("127.0.0.1", svc.live.port), timeout=10)
            if i % 2:
                s.sendall(b"GET /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # headers never finished
            else:
                s.sendall(b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                          + b"Authorization: " + AUTH["Authorization"].encode()
                          + b"\r\nContent-Length: 5000\r\n\r\n{\"spec\"")  # body never finished
            slow.append(s)
        # 20 health checks and a submission while ten clients stall; a request that waited
        # for a stalled connection would never be answered and raise the client's timeout
        for _ in range(20):
            assert svc.http.get("/healthz").status_code == 200
        assert svc.submit().status_code == 201
    finally:
        for s in slow:
            s.close()


@pytest.mark.parametrize("header", ["", "Bearer", "Bearer ", "Bearer wrong", "Bearer s3cret-tokenX", "Bearer s3cret-toke",
                                    "Basic czNjcmV0LXRva2Vu", "Bearer s3cret-token\x00", "Bearer " + "x" * 10000])
def test_bad_tokens_are_401(svc: Service, header: str) -> None:
    """Sent on a raw socket: httpx would refuse to send some of these headers."""
    body = json.dumps({"spec": job_spec(), "base_dir": str(svc.data)}).encode()
    auth = b"Authorization: " + header.encode("latin-1") + b"\r\n" if header else b""
    with socket.create_connection(("127.0.0.1", svc.live.port), timeout=10) as s:
        s.sendall(b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n" + auth
                  + b"Content-Type: application/json\r\nContent-Length: " + str(len(body)).encode()
                  + b"\r\n\r\n" + body)
        status = s.recv(100).split(b"\r\n")[0]
    # 401, or 400 where the HTTP layer itself refuses the header (a NUL): never accepted.
    assert status.split()[1] in (b"401", b"400"), (header[:30], status)
    assert svc.http.get("/jobs").json()["jobs"] == []


def test_the_same_job_submitted_twice(svc: Service) -> None:
    """While the first runs, the second is a 409 naming it; once it is done, the same
    job again is accepted and finds every block already in the store."""
    first = svc.submit().json()
    r = svc.submit()
    assert r.status_code in (201, 409)
    if r.status_code == 409:
        assert first["id"] in r.json()["detail"]
    done = svc.wait_state(first["id"])
    assert done["state"] == "done"
    again = svc.submit()
    assert again.status_code == 201
    j = svc.wait_state(again.json()["id"])
    assert j["state"] == "done" and j["blocks_done"] == j["blocks_total"] == done["blocks_total"]


# Issue 15 item 9: any Host header was accepted, so a DNS-rebinding page (evil.example,
# then resolved to 127.0.0.1) could read the token-free loopback endpoints.


def test_host_header_must_name_the_bound_address(svc: Service) -> None:
    port = svc.live.port
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "LOCALHOST.", f"[::1]:{port}"):
        assert svc.http.get("/jobs", headers={"Host": host}).status_code == 200, host
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", "10.0.0.1"):
        r = svc.http.get("/jobs", headers={"Host": host})
        assert r.status_code == 400, host
        assert "is not a name this service answers to" in r.json()["detail"] and "allowed_hosts" in r.json()["detail"]
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:  # HTTP/1.0, no Host at all
        s.sendall(b"GET /jobs HTTP/1.0\r\n\r\n")
        assert b" 400 " in s.recv(4096).split(b"\r\n")[0]
    assert svc.http.post("/jobs", json={"spec": job_spec(), "base_dir": str(svc.data)},
                         headers={**AUTH, "Host": "evil.example"}).status_code == 400
    assert svc.http.get("/jobs").json()["jobs"] == []


def test_allowed_hosts_from_the_config(tmp_path: Path) -> None:
    with Service(tmp_path, allowed_hosts=("avrcl.lab.example",)) as s:
        assert s.http.get("/healthz", headers={"Host": "avrcl.lab.example:8642"}).status_code == 200
        assert s.http.get("/healthz", headers={"Host": "evil.example"}).status_code == 400
        assert s.http.get("/healthz").status_code == 400  # only the listed names


def test_allowed_host_names() -> None:
    from avrcl.service.security import allowed_hosts, host_name

    assert host_name("[::1]:8642") == "::1" and host_name("Example.ORG.:80") == "example.org"
    assert host_name("127.0.0.1") == "127.0.0.1" and host_name("::1") == "::1"
    assert allowed_hosts("127.0.0.1") == {"127.0.0.1", "localhost", "::1"}
    assert allowed_hosts("192.0.2.7") == {"192.0.2.7"}
    assert allowed_hosts("0.0.0.0") is None  # every interface: every endpoint needs the token anyway
    assert allowed_hosts("0.0.0.0", ["a.example", "B.example."]) == {"a.example", "b.example"}
    assert allowed_hosts("127.0.0.1", ["*"]) is None
