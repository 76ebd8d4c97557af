"""The interactive viewer: ``view`` (a store in the browser, :mod:`avrcl.view`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from . import Command
from .flags import add_device, device_from


def configure_view(p: argparse.ArgumentParser) -> None:
    """Flags of ``avrcl view STORE [--port P]``."""
    p.add_argument("store", help="coefficient store directory (STORE.avr)")
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address (default 127.0.0.1; any other needs the token on every endpoint)")
    p.add_argument("--port", type=int, default=8643, help="port (default 8643; 0 picks a free one)")
    p.add_argument("--token-file", default=None,
                   help="file holding the bearer token a non-loopback bind needs (default: $AVRCL_TOKEN)")
    p.add_argument("--allowed-host", action="append", default=None, dest="allowed_hosts",
                   help="Host header name to answer to (repeatable; default: the bound address)")
    p.add_argument("--no-verify", action="store_true", help="skip the block files' sha256 check")
    # The fallback renderer's device (frames for browsers without WebGL2).
    add_device(p)


def view_command(args: argparse.Namespace) -> int:
    """``avrcl view``: serve the viewer for one store until interrupted."""
    from ..core.errors import AvrclError, StoreError
    from ..service.security import load_token
    from ..view.app import ViewStore, serve_view

    if not (Path(args.store) / "manifest.json").is_file():
        raise StoreError(f"{args.store}: not a coefficient store (no manifest.json)")
    if args.token_file:
        token = load_token(Path(args.token_file), "AVRCL_TOKEN")
        if not token:
            raise AvrclError(f"{args.token_file}: no token in the file")
    else:
        token = os.environ.get("AVRCL_TOKEN", "").strip() or None
    store = ViewStore(args.store, device=device_from(args), verify=not args.no_verify)
    serve_view(store, args.host, args.port, token, tuple(args.allowed_hosts or ()))
    return 0


COMMANDS = (
    Command("view", "view a coefficient store in the browser (WebGL2), with the render-time controls",
            configure_view, view_command),
)
