"""The service's client side: :class:`ServiceClient` (the REST API over httpx), how the
client commands find the service (:func:`client_for`), one job's line (:func:`job_line`),
and ``python -m avrcl.service COMMAND``, the service's commands of the one ``avrcl``
registry (:mod:`avrcl.cli.service`: ``serve``, ``submit``, ``status``, ``cancel``, ``jobs``).

The client finds the service from ``url``, else ``$AVRCL_URL``, else the config
(``config`` / ``$AVRCL_SERVICE_CONFIG``); the token from ``token_file``, else
``$AVRCL_TOKEN``, else the config's token file (the one ``serve`` creates).
"""

from __future__ import annotations

import os
from typing import Any

from avrcl.core.errors import AvrclError

from .config import load_config


class ServiceUnavailable(AvrclError):
    """The service cannot be reached or answered with an error."""


# ------------------------------------------------------------------------------------
# Client


class ServiceClient:
    """A small httpx client for the REST API; errors become :class:`ServiceUnavailable`."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def request(self, method: str, path: str, accept: tuple[int, ...] = (), **kw: Any) -> Any:
        """The answer's JSON; an error status (not in ``accept``) raises :class:`ServiceUnavailable`."""
        import httpx

        try:
            r = self._http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ServiceUnavailable(f"cannot reach the avrcl service at {self.url}: {exc} "
                                     f"(is `avrcl serve` running? set --url or $AVRCL_URL)") from None
        if r.status_code >= 400 and r.status_code not in accept:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text[:200]
            raise ServiceUnavailable(f"{method} {path}: HTTP {r.status_code}: {detail}")
        return r.json()

    def submit(self, spec: dict[str, Any], base_dir: str) -> dict[str, Any]:
        return self.request("POST", "/jobs", json={"spec": spec, "base_dir": base_dir})

    def job(self, job_id: str) -> dict[str, Any]:
        return self.request("GET", f"/jobs/{job_id}")

    def jobs(self, state: str | None = None) -> list[dict[str, Any]]:
        return self.request("GET", "/jobs", params={"state": state} if state else None)["jobs"]

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self.request("POST", f"/jobs/{job_id}/cancel")

    def health(self) -> dict[str, Any]:
        return self.request("GET", "/healthz", accept=(503,))  # degraded: the body says why

    def close(self) -> None:
        self._http.close()


def client_for(config: str | None = None, url: str | None = None, token_file: str | None = None) -> ServiceClient:
    """The client of the service that ``url`` (else ``$AVRCL_URL``, else the ``config``'s
    URL) names, with the token of ``token_file`` (else the config's token)."""
    cfg = load_config(config)
    url = url or os.environ.get("AVRCL_URL") or cfg.url
    from .security import load_token, read_token_file

    if token_file:
        try:
            token: str | None = read_token_file(token_file)
        except FileNotFoundError:
            raise AvrclError(f"cannot read the token file {token_file}: no such file") from None
    else:
        token = load_token(cfg.token_path, cfg.token_env)
    return ServiceClient(url, token)


def _fmt_s(s: float | None) -> str:
    if s is None:
        return "-"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def job_line(j: dict[str, Any]) -> str:
    """One job's line. Rate and ETA only once the service gives them (a few blocks
    finished after the kernels' warm-up); while the kernels warm up, that phase instead."""
    rate = "" if j.get("segments_per_second") is None else f"{j['segments_per_second']:.0f} seg/s"
    eta = "" if j["state"] in ("done", "failed", "cancelled") or j.get("eta_s") is None \
        else f" eta {_fmt_s(j['eta_s'])}"
    phase = f"  {j['phase']}: {_fmt_s(j.get('kernels_s'))} so far" if j.get("phase") else ""
    return (f"{j['id']}  {j['state']:<12} {j['blocks_done']:>6}/{j['blocks_total']:<6} "
            f"{j['percent']:5.1f}%  {rate:>14}  elapsed {_fmt_s(j.get('elapsed_s'))}{eta}{phase}  {j['name']}")


def main(argv: list[str] | None = None) -> int:
    """``python -m avrcl.service COMMAND``: the service's commands without the rest of the avrcl CLI."""
    from avrcl.cli import commands
    from avrcl.cli import main as cli_main

    return cli_main(argv, commands(("service",)), prog="python -m avrcl.service")
