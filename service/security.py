"""The bearer token and the data-root check.

A job may read and write only under the configured data roots. Paths are compared
after ``os.path.realpath`` (symlinks and ``..`` resolved), so neither a ``..`` in a
job file nor a symlink inside a root pointing out of it gets past. For a path that
does not exist yet (an output), realpath resolves its existing ancestors, which is
where a symlink escape would have to live.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from avrcl.core.errors import AvrclError


class PathNotAllowed(AvrclError):
    """A job path outside every data root."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and "localhost"; False for 0.0.0.0 and every other address."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


_WILDCARDS = ("0.0.0.0", "::", "[::]", "")


def host_name(value: str) -> str:
    """The host part of a ``Host`` header or a configured name: lower case, without port,
    IPv6 brackets or a trailing dot (``[::1]:8642`` -> ``::1``, ``Localhost.`` -> ``localhost``)."""
    v = value.strip().lower()
    if v.startswith("["):
        v = v[1:].split("]", 1)[0]
    elif v.count(":") == 1:
        v = v.split(":", 1)[0]
    return v.rstrip(".")


def allowed_hosts(bound: str, configured: Iterable[str] = ()) -> frozenset[str] | None:
    """The ``Host`` names the service answers to, against DNS rebinding (a page on
    evil.example whose name then resolves to 127.0.0.1 would otherwise read the token-free
    loopback endpoints from the user's browser): the configured list when there is one
    (``"*"``: any), else the bound address (and, bound to loopback, the loopback names).
    None: any name, for a bind to every interface (where every endpoint needs the token)."""
    names = {host_name(h) for h in configured}
    if "*" in names:
        return None
    if names:
        return frozenset(names)
    if bound in _WILDCARDS:
        return None
    names = {host_name(bound)}
    if is_loopback(bound):
        names |= {"localhost", "127.0.0.1", "::1"}
    return frozenset(names)


class HostCheck:
    """ASGI middleware: refuse (400) requests whose ``Host`` is not one of ``names``
    (:func:`allowed_hosts`); a request without one too. The service's API and the
    viewer (``avrcl view``) both put it in front of their apps."""

    def __init__(self, app: Any, names: frozenset[str]) -> None:
        self.app = app
        self.names = names

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            given = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"host"), None)
            if given is None or host_name(given) not in self.names:
                shown = "no Host header" if given is None else f"Host {given[:100]!r}"
                detail = (f"{shown} is not a name this service answers to (allowed: "
                          f"{', '.join(sorted(self.names))}; set [server] allowed_hosts)")
                body = json.dumps({"detail": detail}).encode()
                await send({"type": "http.response.start", "status": 400,
                            "headers": [(b"content-type", b"application/json"),
                                        (b"content-length", str(len(body)).encode())]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


class InvalidPath(AvrclError):
    """A path that is no path (a NUL byte, too long for the OS)."""


def real_path(p: str | Path) -> Path:
    """``p`` with ``~``, ``..`` and symlinks resolved; :class:`InvalidPath` when it cannot be."""
    text = str(p)
    if "\0" in text:
        raise InvalidPath(f"{text!r}: a path may not contain a NUL byte")
    try:
        return Path(os.path.realpath(os.path.expanduser(text)))
    except (OSError, ValueError) as exc:
        raise InvalidPath(f"{text[:200]!r}: not a usable path ({exc})") from None


def check_under_roots(paths: Iterable[str | Path], roots: Iterable[Path]) -> None:
    """Raise :class:`PathNotAllowed` unless every path resolves under some root."""
    roots = [real_path(r) for r in roots]
    for p in paths:
        rp = real_path(p)
        if not any(rp == r or rp.is_relative_to(r) for r in roots):
            raise PathNotAllowed(f"{p}: outside the data roots ({', '.join(map(str, roots))})")


def load_token(token_path: Path, env_var: str, *, create: bool = False) -> str | None:
    """The token from ``$env_var``, else from the file (created with a random token, mode 0600, when
    ``create``); None when neither exists."""
    env = os.environ.get(env_var, "").strip() if env_var else ""
    if env:
        return env
    try:
        tok = read_token_file(token_path)
        if tok:
            return tok
    except FileNotFoundError:
        pass
    if not create:
        return None
    token_path.parent.mkdir(parents=True, exist_ok=True)
    tok = secrets.token_urlsafe(32)
    fd = os.open(token_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(tok + "\n")
    return tok


def read_token_file(token_path: str | Path) -> str:
    """The token a file holds (stripped; "" when empty). FileNotFoundError when there is no
    file; :class:`AvrclError` naming the file when it cannot be read (a folder, not text)."""
    try:
        return Path(token_path).read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as exc:
        raise AvrclError(f"cannot read the token file {token_path}: {os_reason(exc)}") from None


def os_reason(exc: BaseException) -> str:
    """Why a file operation failed, in words that name the path at fault."""
    if isinstance(exc, IsADirectoryError):
        return f"{exc.filename} is a folder, not a file"
    if isinstance(exc, FileExistsError):
        return f"{exc.filename} is a file, not a folder"
    if isinstance(exc, NotADirectoryError):
        return f"a folder on the way to {exc.filename} is a file"
    if isinstance(exc, UnicodeDecodeError):
        return f"not text (byte {exc.start})"
    return getattr(exc, "strerror", None) or str(exc)


def token_matches(expected: str | None, given: str | None) -> bool:
    """Constant-time comparison; no token configured never matches."""
    if not expected or not given:
        return False
    return secrets.compare_digest(expected.encode(), given.encode())
