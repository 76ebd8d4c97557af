"""A page in headless Chromium, waited for in real time: the tests' pages say they are done
in ``document.body.dataset`` (``loaded`` or ``error``), and this module waits for that over
the DevTools protocol on a pipe (``--remote-debugging-pipe``), then returns the DOM.

Why not ``--dump-dom --virtual-time-budget``: virtual time stops for network fetches but not
for work off the page's main thread (``createImageBitmap``'s decode, a blob's read), so a
page could be dumped before its first frame was drawn however large the budget; it failed so
in CI about one run in six.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
_NEEDS = "this test needs Chromium (Debian: apt-get install -y chromium)"

#: What the page is asked, every poll: its dataset once it says it is done, else null.
_DONE = ("(() => { const d = document.body && document.body.dataset;"
         " return d && (d.loaded || d.error) ? JSON.stringify(Object.assign({}, d)) : null; })()")


class PageError(AssertionError):
    pass


class _ProtocolError(PageError):
    """An error answer to a DevTools call (say, no page to evaluate in mid-navigation)."""


class _Pipe:
    """The DevTools protocol on Chromium's pipe: NUL-terminated JSON messages, Chromium
    reading fd 3 and writing fd 4 (its ``--remote-debugging-pipe``)."""

    def __init__(self, argv: list[str], profile: Path) -> None:
        to_chromium, self._w = os.pipe()
        self._r, from_chromium = os.pipe()
        # fds 3 and 4 in the child, whatever numbers the pipes have here (bash: dash takes one digit)
        script = f'exec "$0" "$@" 3<&{to_chromium} 4>&{from_chromium} {to_chromium}<&- {from_chromium}>&-'
        # its log to a file: a pipe nobody reads while the page runs could fill and stall it
        profile.mkdir(parents=True, exist_ok=True)
        self.log = profile.parent / f"{profile.name}-chromium.log"
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(["bash", "-c", script, *argv, "--remote-debugging-pipe",
                                          f"--user-data-dir={profile}", "about:blank"],
                                         pass_fds=(to_chromium, from_chromium), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=log)
        os.close(to_chromium)
        os.close(from_chromium)
        self._buf = b""
        self._id = 0

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout: float = 60.0) -> dict[str, Any]:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise _ProtocolError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._r], [], [], left)[0]:
                raise PageError(f"Chromium did not answer {method} in {timeout:.0f} s")
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise PageError(f"Chromium exited (rc {self.proc.wait()}): {self.log.read_bytes()[-1500:]!r}")
            self._buf += chunk

    def close(self) -> None:
        try:
            os.write(self._w, json.dumps({"id": 0, "method": "Browser.close"}).encode() + b"\0")
        except OSError:
            pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)


def _html(pipe: _Pipe, session: str) -> str:
    got = pipe.call("Runtime.evaluate", {"expression": "document.documentElement.outerHTML", "returnByValue": True},
                    session)
    return str(got.get("result", {}).get("value", ""))


def _first_page(pipe: _Pipe, timeout: float = 30.0) -> dict[str, Any]:
    """The browser's page target (about:blank), once it has one."""
    deadline = time.monotonic() + timeout
    while True:
        pages = [t for t in pipe.call("Target.getTargets")["targetInfos"] if t["type"] == "page"]
        if pages:
            return pages[0]
        if time.monotonic() > deadline:
            raise PageError(f"Chromium opened no page in {timeout:.0f} s")
        time.sleep(0.05)


def open_page(url: str, profile: Path, flags: tuple[str, ...] = (), timeout: float = 180.0) -> tuple[dict[str, str], str]:
    """Load ``url`` and wait, up to ``timeout`` seconds of real time, until its body's dataset
    has ``loaded`` or ``error``; (that dataset, the page's HTML then)."""
    assert CHROMIUM, _NEEDS
    # root in a container needs --no-sandbox
    pipe = _Pipe([CHROMIUM, "--headless", "--no-sandbox", "--disable-dev-shm-usage", *flags], profile)
    try:
        page = _first_page(pipe)
        session = pipe.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        pipe.call("Page.navigate", {"url": url}, session)
        deadline = time.monotonic() + timeout
        while True:
            try:
                got = pipe.call("Runtime.evaluate", {"expression": _DONE, "returnByValue": True}, session)
            except _ProtocolError:  # between two documents while the page navigates
                got = {}
            value = got.get("result", {}).get("value")
            if value:
                data = json.loads(value)
                break
            if time.monotonic() > deadline:
                raise PageError(f"{url[:200]}: the page did not finish in {timeout:.0f} s; its HTML ends "
                                f"{_html(pipe, session)[-1500:]!r}; Chromium's log ends {pipe.log.read_bytes()[-1500:]!r}")
            time.sleep(0.1)
        return data, _html(pipe, session)
    finally:
        pipe.close()
