"""Hosts simulated with Linux network namespaces, for tests (``tests/test_netns.py``).

:class:`Network` makes a hub namespace holding a Linux bridge, and one namespace per
"host", each joined to the bridge by a veth pair whose host end is ``eth0`` with a
10.x.y.N/24 address of this network's own; the test's own (root) namespace gets a
veth to the bridge too (address .1), so the test reaches every host over a real
interface and no connection between hosts goes through loopback. File systems are
not separated: every host sees the same files (a shared store, as on NFS or Lustre).

Every name carries this process's pid and a random tag (``avrcl<pid><tag>-<host>``;
the root-namespace veth is ``av<tag>``), so parallel or left-over runs never collide,
and :meth:`Network.close` deletes exactly what this object created: it SIGKILLs the
processes still in its namespaces, then deletes the namespaces (their veth pairs go
with them) and the root veth. A run killed before ``close`` leaves namespaces named
with its pid; ``ip netns list`` shows them and ``ip netns del NAME`` removes them.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import shlex
import shutil
import signal
import subprocess
import time
from typing import Any

IP = "ip"


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [IP, *(["-n", ns] if ns else []), *args]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"`{' '.join(cmd)}` failed ({r.returncode}): {r.stderr.strip()}")
    return r


def unavailable() -> str | None:
    """Why network namespaces cannot be made here (None: they can): not root, or a
    kernel or container that refuses them (no CAP_NET_ADMIN). A missing ``ip`` is no
    such reason (tools/system-deps.sh installs iproute2): :class:`Network` fails then."""
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_SYS_ADMIN, CAP_NET_ADMIN); running as uid " + str(os.geteuid())
    if shutil.which(IP) is None:
        return None
    name = f"avrcl{os.getpid()}probe{secrets.token_hex(2)}"
    r = subprocess.run([IP, "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` is refused here: {r.stderr.strip()}"
    try:
        r = _ip("link", "add", "br0", "type", "bridge", ns=name, check=False)
        if r.returncode != 0:
            return f"cannot create a bridge in a network namespace: {r.stderr.strip()}"
    finally:
        subprocess.run([IP, "netns", "del", name], capture_output=True)
    return None


def _free_subnet() -> ipaddress.IPv4Network:
    """A 10.x.y.0/24 that no route of the root namespace overlaps (x, y from the pid)."""
    routes = subprocess.run([IP, "-4", "route", "show", "table", "all"], capture_output=True, text=True).stdout
    taken = []
    for line in routes.splitlines():
        word = line.split()[0] if line.split() else ""
        if word in ("local", "broadcast", "unicast", "multicast"):
            word = line.split()[1]
        try:
            taken.append(ipaddress.ip_network(word, strict=False))
        except ValueError:
            continue
    pid = os.getpid()
    for i in range(4096):
        n = (pid + i * 7919) % (200 * 250)
        net = ipaddress.ip_network(f"10.{50 + n // 250}.{n % 250}.0/24")
        if not any(net.overlaps(t) for t in taken if t.prefixlen > 0):
            return net
    raise RuntimeError("no free 10.x.y.0/24 subnet for the test network")


class Network:
    """A bridge in a hub namespace, hosts attached by veth pairs, the root namespace too."""

    def __init__(self) -> None:
        if shutil.which(IP) is None:
            raise RuntimeError("no `ip` command (iproute2): tools/system-deps.sh installs it")
        self.tag = secrets.token_hex(3)
        self.prefix = f"avrcl{os.getpid()}{self.tag}"
        self.subnet = _free_subnet()
        self.hub = f"{self.prefix}-hub"
        self.hosts: dict[str, str] = {}  # host name -> its address
        self.namespaces: list[str] = []
        self.root_veth = f"av{self.tag}"
        self.root_made = False
        self.procs: list[subprocess.Popen] = []
        self._next = 2
        try:
            self._add_ns(self.hub)
            _ip("link", "add", "br0", "type", "bridge", ns=self.hub)
            _ip("link", "set", "br0", "up", ns=self.hub)
            # the test's own end: av<tag> here, its peer on the bridge
            _ip("link", "add", self.root_veth, "type", "veth", "peer", "name", "root", "netns", self.hub)
            self.root_made = True
            self.root_address = str(self.subnet[1])
            _ip("addr", "add", f"{self.root_address}/24", "dev", self.root_veth)
            _ip("link", "set", self.root_veth, "up")
            _ip("link", "set", "root", "master", "br0", "up", ns=self.hub)
        except BaseException:
            self.close()
            raise

    def _add_ns(self, name: str) -> None:
        r = subprocess.run([IP, "netns", "add", name], capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"`ip netns add {name}` failed: {r.stderr.strip()}")
        self.namespaces.append(name)
        _ip("link", "set", "lo", "up", ns=name)

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def add_host(self, host: str) -> str:
        """A namespace for ``host`` on the bridge; returns its address."""
        name = self.ns(host)
        self._add_ns(name)
        addr = str(self.subnet[self._next])
        peer = f"h{self._next}"
        self._next += 1
        _ip("link", "add", "eth0", "netns", name, "type", "veth", "peer", "name", peer, "netns", self.hub)
        _ip("link", "set", peer, "master", "br0", "up", ns=self.hub)
        _ip("addr", "add", f"{addr}/24", "dev", "eth0", ns=name)
        _ip("link", "set", "eth0", "up", ns=name)
        self.hosts[host] = addr
        return addr

    def link(self, host: str, up: bool) -> None:
        """``ip netns exec NS ip link set eth0 up|down``: the host's cable in or out."""
        r = subprocess.run([IP, "netns", "exec", self.ns(host), IP, "link", "set", "eth0", "up" if up else "down"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"link {'up' if up else 'down'} on {host} failed: {r.stderr.strip()}")

    def popen(self, host: str, cmd: list[str], **kw: Any) -> subprocess.Popen:
        """``ip netns exec NS cmd...`` (its own session, so it can be killed as a group),
        in a UTS namespace of its own whose host name is ``host``, so what a process
        names by its host (the store's temporaries, a Dask worker's name) differs per
        host as it would on real ones. Process ids are not separated: one pid space."""
        named = ["unshare", "--uts", "--", "sh", "-c", 'hostname "$0" && exec "$@"', host, *cmd]
        p = subprocess.Popen([IP, "netns", "exec", self.ns(host), *named], start_new_session=True, **kw)
        self.procs.append(p)
        return p

    def pids(self, host: str) -> list[int]:
        """Every process in ``host``'s namespace (``ip netns pids``)."""
        r = subprocess.run([IP, "netns", "pids", self.ns(host)], capture_output=True, text=True)
        return [int(x) for x in r.stdout.split()]

    def kill_host(self, host: str) -> int:
        """SIGKILL every process of ``host``, as a power cut would; returns how many."""
        n = 0
        for _ in range(20):  # a supervisor may fork between listing and killing
            pids = self.pids(host)
            if not pids:
                break
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                    n += 1
                except ProcessLookupError:
                    pass
            time.sleep(0.05)
        for p in self.procs:
            if p.poll() is None and p.pid not in self.pids(host):
                try:
                    p.wait(0.5)
                except subprocess.TimeoutExpired:
                    pass
        return n

    def close(self) -> None:
        for name in list(reversed(self.namespaces)):
            if name == self.hub:
                continue
            self.kill_host(name[len(self.prefix) + 1:])
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        for name in reversed(self.namespaces):
            subprocess.run([IP, "netns", "del", name], capture_output=True)
        self.namespaces.clear()
        if self.root_made:
            subprocess.run([IP, "link", "del", self.root_veth], capture_output=True)
            self.root_made = False

    def __enter__(self) -> Network:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def supervised(cmd: list[str], pause: float = 0.2) -> list[str]:
    """``cmd`` started again whenever it exits, as a host's service manager would
    (``Restart=always``): a shell loop around it."""
    return ["sh", "-c", f"while :; do {shlex.join(cmd)}; sleep {pause}; done"]
