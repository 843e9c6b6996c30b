"""Which web pages and host names the server answers: the Origin and Host checks.

Without API keys the server trusts loopback clients, and a web page the user visits is a
loopback client too: it could open ``/v1/control`` and drive the characters (cross-site
WebSocket hijacking, which CORS does not prevent), or reach the server under a name of
its own that resolves to 127.0.0.1 (DNS rebinding). So every request and socket
handshake on both ports is checked:

* **Origin** (sent by browsers with every WebSocket handshake and every cross-origin or
  non-GET request; never by programs such as the Python client): it must be the page's
  own origin (the Host it asked, on the HTTP port or the broadcast port) or one of
  ``allowed_origins`` (``*``: any). A request without an Origin header passes.
* **Host**: with no API keys on a loopback bind, the Host header's name must be one of
  ``allowed_hosts`` (default: ``localhost``, ``127.0.0.1``, ``::1`` and the bind address).

Refusals are 403 with the usual error body (``forbidden``), before any handler runs.
"""

from __future__ import annotations

from collections.abc import Iterable
from urllib.parse import urlsplit

from .settings import Settings

_DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}


def split_host(value: str) -> tuple[str, int | None]:
    """``(name, port)`` of a Host header value (lower case, IPv6 brackets removed)."""
    value = value.strip().lower()
    if value.startswith("["):
        name, _, rest = value[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    else:
        name, _, port = value.rpartition(":") if value.count(":") == 1 else (value, "", "")
    try:
        return name, int(port) if port else None
    except ValueError:
        return name, None


class OriginPolicy:
    """The Origin and Host rules of one server (see the module docstring).

    Args:
        settings: ``allowed_origins``, ``allowed_hosts`` and the bind address.
    """

    def __init__(self, settings: Settings) -> None:
        self.any_origin = "*" in settings.allowed_origins
        self.origins = frozenset(_normal(o) for o in settings.allowed_origins if o != "*")
        self.hosts = settings.host_names()
        #: The ports of this server (the HTTP port and the broadcast port, once bound): a
        #: page of either is same-origin for both.
        self.ports: set[int] = set()

    def add_ports(self, ports: Iterable[int]) -> None:
        self.ports.update(int(p) for p in ports)

    def check(self, host: str | None, origin: str | None, scheme: str = "http") -> str | None:
        """Why a request with these Host and Origin headers is refused, or None."""
        if self.hosts is not None:
            name, _ = split_host(host or "")
            if name not in self.hosts:
                shown = (host or "")[:80]
                return (
                    f"this server does not answer to the host name {shown!r} (Host header; "
                    f"known: {', '.join(sorted(self.hosts))}); add it with --allowed-host"
                )
        if origin is None or self.any_origin:
            return None
        if self._same_origin(host, origin, scheme) or _normal(origin) in self.origins:
            return None
        return (
            f"pages of origin {origin[:80]!r} may not use this server (Origin header); "
            "allow it with --allowed-origin"
        )

    def _same_origin(self, host: str | None, origin: str, scheme: str) -> bool:
        if host is None:
            return False
        try:
            o = urlsplit(origin.strip().lower())
            o_port = o.port or _DEFAULT_PORTS.get(o.scheme)
        except ValueError:
            return False
        if o.scheme not in ("http", "https") or not o.hostname:
            return False  # "null" (a sandboxed or file: page) and the like
        name, port = split_host(host)
        if o.hostname.strip("[]") != name:
            return False
        port = port or _DEFAULT_PORTS.get(scheme)
        return o_port == port or o_port in self.ports


def _normal(origin: str) -> str:
    """An origin as compared: lower case, no trailing slash, no default port."""
    o = origin.strip().rstrip("/").lower()
    for scheme, port in (("http", 80), ("https", 443)):
        if o.startswith(f"{scheme}://") and o.endswith(f":{port}"):
            return o[: -len(f":{port}")]
    return o
