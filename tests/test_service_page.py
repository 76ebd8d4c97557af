"""The status page in headless Chromium (its DOM, no screenshots): its progress bar
for a finished job reaches 100%, and a running job's bar shows a partial value."""

from __future__ import annotations

from html.parser import HTMLParser
from pathlib import Path

import pytest
from avrcl.service.scheduler import TestHooks
from headless_page import open_page
from test_service_api import Service
from test_service_fakes import holding_warmup, wait_for


class _Bars(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.bars: dict[str, dict[str, str]] = {}
        self.notes: dict[str, str] = {}  # "phase-ID" / "kernels-ID" -> the div's text
        self._note: str | None = None
        self.loaded = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "progress" and a.get("id", "").startswith("progress-"):
            self.bars[a["id"].removeprefix("progress-")] = a
        if tag == "body" and a.get("data-loaded") == "1":
            self.loaded = True
        if tag == "div" and a.get("id", "").startswith(("phase-", "kernels-")):
            self._note = a["id"]
            self.notes[self._note] = ""

    def handle_data(self, data: str) -> None:
        if self._note is not None:
            self.notes[self._note] += data

    def handle_endtag(self, tag: str) -> None:
        if tag == "div":
            self._note = None


def dump_dom(url: str, profile: Path) -> _Bars:
    """The page once its script has filled it in (``data-loaded``), parsed."""
    _, html = open_page(url, profile, ("--disable-gpu",), timeout=60)
    p = _Bars()
    p.feed(html)
    return p


def test_progress_bar_reaches_100_for_a_finished_job(tmp_path: Path) -> None:
    with Service(tmp_path, hooks=TestHooks(delay=0.0)) as s:
        jid = s.submit().json()["id"]
        assert s.wait_state(jid)["state"] == "done"
        page = dump_dom(s.live.url + "/", tmp_path / "profile")
    assert page.loaded, "the page's script did not run"
    assert page.bars[jid]["value"] == "100" and page.bars[jid]["max"] == "100"
    assert page.bars[jid]["data-percent"] == "100"
    assert page.notes[f"kernels-{jid}"].startswith("kernels ready in "), page.notes


def test_the_page_says_a_first_job_compiles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import avrcl.service.scheduler as sched

    monkeypatch.setattr(sched, "KERNEL_NOTICE_S", 0.0)
    with Service(tmp_path) as s, holding_warmup():
        jid = s.submit().json()["id"]
        wait_for(lambda: s.http.get(f"/jobs/{jid}").json()["phase"], 30, "the warm-up")
        page = dump_dom(s.live.url + "/", tmp_path / "profile")
    assert page.loaded and page.bars[jid]["value"] == "0"
    assert page.notes[f"phase-{jid}"].startswith(sched.COMPILING + ", "), page.notes


def test_progress_bar_of_a_queued_job_is_empty(tmp_path: Path) -> None:
    with Service(tmp_path, scheduler=False) as s:
        jid = s.submit().json()["id"]
        page = dump_dom(s.live.url + "/", tmp_path / "profile")
    assert page.loaded and page.bars[jid]["value"] == "0"
