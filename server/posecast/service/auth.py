"""API keys with scopes, the loopback rule, and per-key rate limits.

A key comes as ``Authorization: Bearer KEY``, ``X-API-Key: KEY``, or (WebSockets, whose
browser API cannot set headers) the query parameter ``?key=KEY``. Scopes nest:
``stream`` < ``control`` < ``admin`` (a control key may also stream; admin may do all).
Without configured keys every request is allowed, but only from loopback addresses
unless the server was started with ``insecure_bind``.

Rate limits (:class:`RateLimiter`) count per key; without keys, per client address, and
on loopback (where every local program has the same address) per connection (address
and port), so one flooding client does not lock the others out. Failed authentications
are limited per client address (``limits.auth_failures_per_second``, burst
``limits.auth_failure_burst``): past them, every request from that address that needs a
key gets 429 without its key being looked at, so guessing keys costs a second a guess.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from posecast_protocol.errors import ErrorCode

from .errors import ApiError
from .settings import Scope, Settings

_RANK = {Scope.STREAM: 0, Scope.CONTROL: 1, Scope.ADMIN: 2}


@dataclass(frozen=True)
class Principal:
    """Who is asking: ``id`` names the key (a hash prefix, never the key) or the address."""

    id: str
    scopes: frozenset[Scope]

    def allows(self, scope: Scope) -> bool:
        return any(_RANK[s] >= _RANK[scope] for s in self.scopes)


class AuthError(Exception):
    """Authentication failed: ``status`` 401 (no or unknown key) or 403 (scope, address)."""

    def __init__(
        self, status: int, code: ErrorCode, message: str, retry_after: float = 0.0
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.retry_after = retry_after

    def to_api_error(self) -> ApiError:
        headers = {"WWW-Authenticate": 'Bearer realm="posecast"'} if self.status == 401 else {}
        if self.status == 429:
            headers["Retry-After"] = str(max(1, math.ceil(self.retry_after)))
        return ApiError(self.status, self.code, self.message, headers)


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def _is_loopback(host: str | None) -> bool:
    if host is None:
        return False
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return host in ("localhost", "testclient")


class Authenticator:
    """Checks keys and scopes (constant-time comparison of key digests)."""

    def __init__(self, settings: Settings, clock: Callable[[], float] = time.monotonic) -> None:
        self.enabled = settings.auth_enabled
        self.loopback_only = not settings.auth_enabled and not settings.insecure_bind
        self._keys = [
            (_digest(k), frozenset(v), "key:" + hashlib.sha256(k.encode()).hexdigest()[:8])
            for k, v in settings.api_keys.items()
        ]
        lim = settings.limits
        self.failures = RateLimiter(lim.auth_failures_per_second, lim.auth_failure_burst, clock)

    def authenticate(
        self,
        headers: Mapping[str, str],
        query_key: str | None,
        client_host: str | None,
        client_port: int | None = None,
    ) -> Principal:
        """The principal of a request, or ``AuthError`` (401, 403, or 429 for an address
        past its failed authentications). ``client_port`` makes loopback clients without
        keys rate-limited per connection."""
        if not self.enabled:
            if self.loopback_only and not _is_loopback(client_host):
                raise AuthError(
                    403,
                    ErrorCode.FORBIDDEN,
                    "this server has no API keys configured and serves loopback clients only",
                )
            who = f"addr:{client_host}"
            if client_port is not None and _is_loopback(client_host):
                who += f":{client_port}"
            return Principal(who, frozenset(Scope))
        address = f"addr:{client_host}"
        wait = self.failures.wait(address)
        if wait > 0:
            raise AuthError(
                429,
                ErrorCode.RATE_LIMITED,
                f"too many failed authentications from this address (more than "
                f"{self.failures.rate:g} per second after {self.failures.burst:g}); retry in "
                f"{wait:.1f} s",
                wait,
            )
        key = _key_from(headers, query_key)
        if key is None:
            self.failures.check(address)
            raise AuthError(
                401,
                ErrorCode.UNAUTHORIZED,
                "an API key is required: send 'Authorization: Bearer KEY' or 'X-API-Key: KEY' "
                "(WebSockets may use the query parameter ?key=KEY)",
            )
        d = _digest(key)
        match = None
        for digest, scopes, name in self._keys:  # compare with every key: constant time
            if hmac.compare_digest(digest, d):
                match = (scopes, name)
        if match is None:
            self.failures.check(address)
            raise AuthError(401, ErrorCode.UNAUTHORIZED, "the API key is not known to this server")
        return Principal(match[1], match[0])

    @staticmethod
    def require(principal: Principal, scope: Scope, what: str) -> None:
        if not principal.allows(scope):
            have = ", ".join(sorted(s.value for s in principal.scopes))
            raise AuthError(
                403,
                ErrorCode.FORBIDDEN,
                f"{what} needs an API key with scope '{scope.value}' (this key has: {have})",
            )


def _key_from(headers: Mapping[str, str], query_key: str | None) -> str | None:
    auth = headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    key = headers.get("x-api-key")
    if key:
        return key.strip()
    if query_key:
        return query_key
    return None


class RateLimiter:
    """Token buckets per principal: ``rate`` tokens per second, at most ``burst`` saved.

    ``rate`` 0 disables limiting.
    """

    def __init__(
        self, rate: float, burst: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.rate = float(rate)
        self.burst = float(burst)
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}

    def check(self, who: str, cost: float = 1.0) -> float:
        """Take ``cost`` tokens; returns 0 if allowed, else the seconds until it would be.

        Safe to call from several threads (FastAPI runs the routes' dependencies in a
        thread pool): a caller that read the clock before another one stored a later time
        refills nothing, rather than a negative amount."""
        if self.rate <= 0:
            return 0.0
        now = self.clock()
        tokens, last = self._buckets.get(who, (self.burst, now))
        tokens = min(self.burst, tokens + max(0.0, now - last) * self.rate)
        now = max(now, last)
        if tokens >= cost:
            self._buckets[who] = (tokens - cost, now)
            return 0.0
        self._buckets[who] = (tokens, now)
        if len(self._buckets) > 100_000:  # forget idle clients (addresses without keys)
            self._buckets = {k: v for k, v in self._buckets.items() if now - v[1] < 60.0}
        return (cost - tokens) / self.rate

    def wait(self, who: str, cost: float = 1.0) -> float:
        """Seconds until ``who`` could take ``cost`` tokens (0: now), taking none."""
        if self.rate <= 0:
            return 0.0
        now = self.clock()
        tokens, last = self._buckets.get(who, (self.burst, now))
        tokens = min(self.burst, tokens + max(0.0, now - last) * self.rate)
        return 0.0 if tokens >= cost else (cost - tokens) / self.rate

    def api_error(self, wait: float) -> ApiError:
        return ApiError(
            429,
            ErrorCode.RATE_LIMITED,
            f"more than {self.rate:g} requests per second (burst {self.burst:g}) with this "
            f"key; retry in {wait:.2f} s",
            {"Retry-After": str(max(1, math.ceil(wait)))},
        )
