"""Hosts of their own on one machine, for the tests of what crosses a network: each host is
a Linux network namespace with one interface (``eth0``, its own address) on a bridge, the
switch; the test process, outside, reaches every host through the bridge's address, as a
machine next to them would. Host names resolve as Docker's network resolves service
names: ``ip netns exec`` mounts ``/etc/netns/<namespace>/hosts`` over ``/etc/hosts``,
and that file names every host of the network.

A host is cut off (:meth:`Network.cut`) by taking its cable out of the switch (the
bridge's end of its veth pair down): its packets are dropped without a reset, so its TCP
connections stay open and silent, as across a real network partition, until it is put
back (:meth:`Network.heal`).

Namespaces need root and ``ip`` (Debian's iproute2). Without them the tests skip, or fail
when ``CI`` is set (``.ci/run`` runs as root and installs iproute2)."""

from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
from pathlib import Path

import pytest


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def require_namespaces() -> None:
    """Skip (fail under ``CI``) unless this process can make network namespaces."""
    why = None
    if shutil.which("ip") is None:
        why = "ip (iproute2) is not installed"
    elif os.geteuid() != 0:
        why = "network namespaces need root"
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)


def _free_subnet() -> ipaddress.IPv4Network:
    """A /24 under 10.0.0.0/8 that no route of this machine's covers."""
    used = []
    for line in _ip("-4", "route", "show", "table", "all").stdout.splitlines():
        word = line.split()[0] if line.split() else ""
        if word[:1].isdigit():
            used.append(ipaddress.ip_network(word if "/" in word else f"{word}/32", strict=False))
    for k in range(1, 255):
        net = ipaddress.ip_network(f"10.{200 + os.getpid() % 50}.{k}.0/24")
        if not any(net.overlaps(u) for u in used):
            return net
    raise RuntimeError("no free /24 for the test network")


class Network:
    """Hosts ``names`` on one bridge.

    Attributes:
        address: host name -> its IPv4 address (a string).
        outside: the bridge's address, the test process's on this network.
    """

    def __init__(self, names: list[str]) -> None:
        require_namespaces()
        self.tag = f"pc{os.getpid() % 100000}"
        self.bridge = f"{self.tag}br"
        self.subnet = _free_subnet()
        hosts = list(self.subnet.hosts())
        self.outside = str(hosts[0])
        self.address = {n: str(hosts[10 + i]) for i, n in enumerate(names)}
        self.namespace = {n: f"{self.tag}-{n}" for n in names}
        self._cable = {n: f"{self.tag}v{i}" for i, n in enumerate(names)}
        self._made: list[str] = []
        try:
            self._build()
        except subprocess.CalledProcessError as e:
            self.close()
            msg = f"network namespaces failed: {' '.join(e.cmd)}: {e.stderr.strip()}"
            if os.environ.get("CI"):
                pytest.fail(msg)
            pytest.skip(msg)

    def _build(self) -> None:
        _ip("link", "add", self.bridge, "type", "bridge")
        self._made.append("bridge")
        _ip("addr", "add", f"{self.outside}/{self.subnet.prefixlen}", "dev", self.bridge)
        _ip("link", "set", self.bridge, "up")
        hosts_file = "127.0.0.1 localhost\n" + "".join(
            f"{a} {n}\n" for n, a in self.address.items()
        )
        for n, ns in self.namespace.items():
            _ip("netns", "add", ns)
            self._made.append(n)
            etc = Path("/etc/netns") / ns
            etc.mkdir(parents=True, exist_ok=True)
            (etc / "hosts").write_text(hosts_file)
            cable, inner = self._cable[n], f"{self._cable[n]}i"
            _ip("link", "add", cable, "type", "veth", "peer", "name", inner)
            _ip("link", "set", inner, "netns", ns)
            _ip("-n", ns, "link", "set", inner, "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{self.address[n]}/{self.subnet.prefixlen}",
                "dev", "eth0")  # fmt: skip
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "set", cable, "master", self.bridge, "up")

    def prefix(self, name: str) -> list[str]:
        """The words that run a command on host ``name`` (``ip netns exec`` execs it: the
        process keeps its pid, so signals reach it)."""
        return ["ip", "netns", "exec", self.namespace[name]]

    def cut(self, name: str) -> None:
        """Take host ``name`` off the network (its packets dropped, nothing reset)."""
        _ip("link", "set", self._cable[name], "down")

    def heal(self, name: str) -> None:
        """Put host ``name`` back on the network."""
        _ip("link", "set", self._cable[name], "up")

    def close(self) -> None:
        for n in self.namespace:
            if n in self._made:
                _ip("netns", "del", self.namespace[n], check=False)
                shutil.rmtree(Path("/etc/netns") / self.namespace[n], ignore_errors=True)
            _ip("link", "del", self._cable[n], check=False)  # (gone with its namespace)
        if "bridge" in self._made:
            _ip("link", "del", self.bridge, check=False)
