"""schemathesis against the service's own OpenAPI schema, over HTTP to a live server:
no 500s, every response (status, content type, body) as documented, with and
without the token.

schemathesis's pytest plugin (``schemathesis.pytest.from_fixture``) fails on pytest 9
("'Function' object has no attribute '_nodeid'"), so each operation's hypothesis
strategy is driven directly.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance
from test_service_api import AUTH, Service


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory):
    tmp = Path(tmp_path_factory.mktemp("schema"))
    # no scheduler: a generated job that happens to be valid stays queued, runs nothing
    with Service(tmp, scheduler=False) as s:
        s.submit()  # one real job, so /jobs/{id} paths can hit something
        yield s


def _operations(s: Service) -> list:
    schema = schemathesis.openapi.from_url(s.live.url + "/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert {f"{o.method.upper()} {o.path}" for o in ops} >= {
        "POST /jobs", "GET /jobs", "GET /jobs/{job_id}", "POST /jobs/{job_id}/cancel",
        "GET /jobs/{job_id}/preview.png", "GET /healthz", "GET /metrics", "GET /"}
    return ops


@pytest.mark.slow
@pytest.mark.parametrize("with_token", [True, False], ids=["token", "no-token"])
def test_api_conforms_to_its_schema(live: Service, with_token: bool) -> None:
    headers = AUTH if with_token else None
    checked = []
    for op in _operations(live):

        @given(case=op.as_strategy())
        @settings(max_examples=25 if with_token else 8, deadline=None, suppress_health_check=list(HealthCheck),
                  database=None)
        def run(case) -> None:
            # The schema holds the job model (types, bounds), but a job is also checked by
            # meaning (its files must exist under a data root, this service's [limits]), so
            # POST /jobs rejects schema-valid bodies with 400 or 422 by design; every other
            # check runs everywhere.
            op = case.operation
            skip = [positive_data_acceptance] if op.path == "/jobs" and op.method.upper() == "POST" else None
            case.call_and_validate(headers=headers, excluded_checks=skip)

        run()
        checked.append(op.path)
    assert len(checked) >= 8
