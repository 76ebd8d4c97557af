"""The service's log hygiene: control characters escaped, repeated errors folded.

Two :class:`logging.Filter` s for the service's handlers (:func:`configure` installs
them on the root handlers and uvicorn's):

* :class:`EscapeControl`: a job name, path or error text holding a newline (or any
  other control character) must not forge a log line, so every record's message is
  rendered with control characters as ``\\n``, ``\\x1b``, ... (the traceback a record
  carries is the logging module's own text and keeps its lines).
* :class:`FoldRepeats`: the same warning or error again and again (a full disk makes
  every scheduler round fail alike) is logged in full once, then at most once per
  ``interval`` as ``same error again (x1077 in 12 min): <message>``, without the
  traceback; after ``forget`` seconds of silence it counts as new.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from dataclasses import dataclass

_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")
_NAMED = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def escape_control(text: str) -> str:
    """``text`` with every control character (C0, DEL, C1, line/paragraph separators) escaped."""
    return _CONTROL.sub(lambda m: _NAMED.get(m.group(), f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256
                                               else f"\\u{ord(m.group()):04x}"), text)


class EscapeControl(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        escaped = escape_control(msg)
        if escaped != msg or record.args:
            record.msg, record.args = escaped, None
        return True


@dataclass
class _Seen:
    first: float
    last_seen: float
    last_logged: float
    count: int = 0  # repeats after the first


def _span(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class FoldRepeats(logging.Filter):
    """Folds identical WARNING-and-above records (same logger, level, message and exception)."""

    def __init__(self, interval: float = 60.0, forget: float = 600.0, remember: int = 256) -> None:
        super().__init__()
        self.interval, self.forget, self.remember = interval, forget, remember
        self._seen: OrderedDict[tuple[str, int, str, str], _Seen] = OrderedDict()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        exc = record.exc_info[1] if record.exc_info else None
        msg = record.getMessage()
        key = (record.name, record.levelno, msg, "" if exc is None else f"{type(exc).__name__}: {exc}")
        now = record.created
        seen = self._seen.get(key)
        if seen is None or now - seen.last_seen > self.forget:
            self._seen[key] = _Seen(now, now, now)
            self._seen.move_to_end(key)
            while len(self._seen) > self.remember:
                self._seen.popitem(last=False)
            return True
        seen.count += 1
        seen.last_seen = now
        if now - seen.last_logged < self.interval:
            return False
        seen.last_logged = now
        record.msg = "same error again (x%d in %s): %s"
        record.args = (seen.count, _span(now - seen.first), msg)
        record.exc_info = record.exc_text = None
        record.stack_info = None
        return True


def install(handler: logging.Handler) -> None:
    """Add the two filters to ``handler`` (once; each handler folds its own repeats)."""
    if not any(isinstance(f, EscapeControl) for f in handler.filters):
        handler.addFilter(FoldRepeats())
        handler.addFilter(EscapeControl())


def install_all() -> None:
    """Both filters on the root logger's handlers and uvicorn's (call after uvicorn's
    ``Config`` set up its logging)."""
    for name in ("", "uvicorn", "uvicorn.error", "uvicorn.access"):
        for h in logging.getLogger(name).handlers:
            install(h)


def configure(level: str = "info") -> None:
    """The service's logging: avrcl's loggers at ``level``, a root handler (one is made
    when none exists), the filters on it."""
    logging.getLogger("avrcl").setLevel(level.upper())
    if not logging.getLogger().handlers:
        logging.basicConfig(format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    install_all()
