"""Daemon settings: defaults, then an optional TOML file, then ``POSECAST_*`` environment
variables, then command-line flags (later sources win).

Environment names are the field names upper-cased with the prefix ``POSECAST_``, nested
limits with ``__``: ``POSECAST_TICK_RATE=60``, ``POSECAST_LIMITS__MAX_BODY_BYTES=65536``,
``POSECAST_API_KEYS='{"s3cret": ["control", "stream"]}'``. A TOML file holds the same
names (``tick_rate = 60``, ``[limits]``, ``[api_keys]``). Unknown keys are errors.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from posecast.engine.idle.kernels import numba_available

#: Shortest API key accepted (characters): 16 random characters of a 64-symbol alphabet
#: are 96 bits, beyond guessing at any rate the server allows.
MIN_KEY_LENGTH = 16
#: The names a loopback server answers to besides its bind address (``allowed_hosts``).
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1")


class Scope(StrEnum):
    """What an API key may do.

    ``stream``: receive pose streams and read the character list, database, lexicon and
    skeleton. ``control``: that, plus send BML and emotions (REST and ``/v1/control``).
    ``admin``: everything, including creating, changing and deleting characters and
    reading ``/metrics``.
    """

    STREAM = "stream"
    CONTROL = "control"
    ADMIN = "admin"


class Limits(BaseModel):
    """Limits on what clients may ask; each one is answered with a precise error."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_body_bytes: int = Field(
        default=1 << 20, ge=1024, description="REST request body, bytes (413)"
    )
    max_ws_message_bytes: int = Field(
        default=1 << 20, ge=1024, description="one WebSocket control message, bytes"
    )
    max_behaviours_per_block: int = Field(
        default=64, ge=1, description="behaviours in one BML block"
    )
    max_characters: int = Field(
        default=10_000, ge=1, le=65_535, description="characters on the server"
    )
    max_subscriptions_per_connection: int = Field(
        default=8, ge=1, le=65_535, description="subscriptions on one /v1/stream connection"
    )
    max_stream_connections: int = Field(default=4096, ge=1, description="open /v1/stream sockets")
    requests_per_second: float = Field(
        default=100.0,
        ge=0.0,
        description="REST requests and control messages per second per key "
        "(per client address without keys); 0 = unlimited",
    )
    request_burst: int = Field(
        default=200, ge=1, description="requests allowed at once (bucket size)"
    )
    slow_subscriber_seconds: float = Field(
        default=5.0, gt=0.0, description="drop a stream subscriber whose frames wait this long"
    )
    stream_send_buffer_bytes: int = Field(
        default=256 * 1024,
        ge=0,
        description="kernel send buffer per connection (SO_SNDBUF), so a "
        "stalled subscriber is noticed soon; 0 = the OS default (autotuned, up to megabytes)",
    )
    stream_write_limit_bytes: int = Field(
        default=64 * 1024,
        ge=1024,
        description="broadcast stream port: a frame is skipped (counted, and the client "
        "warned) for a connection holding more unsent bytes than this; skipped for "
        "slow_subscriber_seconds in a row, it is closed",
    )
    control_queue_messages: int = Field(
        default=10_000,
        ge=16,
        description="unsent messages queued for one control socket before "
        "it is disconnected as too slow",
    )
    header_timeout_seconds: float = Field(
        default=10.0,
        gt=0.0,
        le=600.0,
        description="an HTTP connection must send a request's complete headers within "
        "this long of opening (or of its last answer) or it is closed; also the broadcast "
        "port's handshake timeout",
    )
    keep_alive_seconds: int = Field(
        default=5, ge=1, le=600, description="idle HTTP keep-alive connections close after"
    )
    max_connections: int = Field(
        default=0,
        ge=0,
        description="open TCP connections on the HTTP port (sockets included); at the cap "
        "the oldest idle HTTP connection is closed for a new one; 0 = automatic (the "
        "process's open-file limit less a reserve)",
    )
    auth_failures_per_second: float = Field(
        default=1.0,
        gt=0.0,
        description="failed authentications allowed per second per client address (after "
        "the burst); beyond, every request from that address gets 429 until it refills",
    )
    auth_failure_burst: int = Field(
        default=20, ge=1, description="failed authentications allowed at once per address"
    )


class Settings(BaseSettings):
    """Everything ``posecast serve`` can be told. See the module docstring for sources."""

    model_config = SettingsConfigDict(
        env_prefix="POSECAST_",
        env_nested_delimiter="__",
        extra="forbid",
        frozen=True,
        toml_file=None,
    )

    host: str = Field(default="127.0.0.1", description="address to listen on")
    port: int = Field(default=8765, ge=0, le=65535, description="TCP port (0 = any free port)")
    stream_port: int | None = Field(
        default=None,
        ge=-1,
        le=65535,
        description="TCP port of the broadcast pose stream (ws://HOST:PORT/v1/stream, the "
        "websockets library's own server, for many subscribers); default (unset): port + 1, "
        "or any free port when port is 0; 0 = any free port; -1 = off",
    )
    tick_rate: float = Field(default=30.0, ge=1.0, le=120.0, description="ticks per second")
    database: Path | None = Field(
        default=None, description="motion database file (default: built-in)"
    )
    seed: int = Field(default=0, ge=0, description="simulation seed")
    api_keys: dict[str, list[Scope]] = Field(
        default_factory=dict,
        description="API key -> scopes; empty = no authentication, loopback only",
    )
    insecure_bind: bool = Field(
        default=False, description="allow listening on a non-loopback address without API keys"
    )
    limits: Limits = Field(default_factory=lambda: Limits())
    state_dir: Path | None = Field(
        default=None,
        description="directory of the server's state store (characters, scene points, VMC "
        "targets, recordings, engine snapshots; service.durable); default: "
        "$XDG_DATA_HOME/posecast/state (~/.local/share/posecast/state)",
    )
    state: bool = Field(
        default=True,
        description="keep state across restarts (false: --no-state, everything lives in "
        "memory and is gone when the process ends)",
    )
    snapshot_seconds: float = Field(
        default=5.0,
        ge=0.0,
        le=3600.0,
        description="seconds between engine snapshots (motion state lost at a crash is at "
        "most this long); 0 = only at shutdown",
    )
    allowed_origins: list[str] = Field(
        default_factory=list,
        description="web origins (scheme://host[:port]) whose pages may use the API and "
        "open sockets (CORS, WebSocket Origin check); '*' = any; empty = same origin only "
        "(requests without an Origin header, e.g. from programs, are not affected)",
    )
    allowed_hosts: list[str] = Field(
        default_factory=list,
        description="host names the server answers to (the Host header; DNS rebinding); "
        "empty: the loopback names and the bind address when the server has no API keys, "
        "any name when it has",
    )
    demo: int = Field(
        default=0, ge=0, le=1000, description="characters of the demo crowd (0 = none)"
    )
    demo_gestures: bool = Field(
        default=True, description="let the demo crowd gesture on a schedule"
    )
    pca_components: int = Field(
        default=20, ge=1, le=75, description="components of the PCA basis of the 'pca' encoding"
    )
    engine_backend: Literal["auto", "numpy", "numba"] = Field(
        default="auto",
        description="the engine's pose pipeline: auto (numba if installed), numpy (the "
        "reference) or numba (compiled, the 'fast' extra)",
    )
    numba_wide: bool = Field(
        default=True,
        description="compile the numba kernels for 512-bit vectors on CPUs with AVX-512 "
        "(~20% faster there); false: LLVM's default 256-bit preference",
    )
    step_in_thread: bool = Field(
        default=False,
        description="run the engine step in a worker thread instead of on the event loop "
        "(measured: lower latency on the loop while the step holds the GIL for a few ms)",
    )
    gc_freeze_every: int = Field(
        default=1000,
        ge=0,
        le=1_000_000,
        description="move the objects alive after the warm-up, and again after every this "
        "many characters came or went, out of the garbage collector's full collections "
        "(service.memory: those took 130-260 ms with 5,000 characters, several ticks); "
        "0: never",
    )
    log_level: str = Field(default="info", description="uvicorn log level")
    server_name: str = Field(default="posecast", description="name sent in hello messages")
    vmc: list[str] = Field(
        default_factory=list,
        description="VMC (OSC over UDP) outputs, HOST:PORT:CHARACTER each (service.vmc_sender)",
    )
    vmc_allow_remote: bool = Field(
        default=False, description="allow VMC targets that are not loopback addresses"
    )

    @field_validator("engine_backend")
    @classmethod
    def _check_backend(cls, v: str) -> str:
        if v == "numba" and not numba_available():
            raise ValueError("the numba engine backend needs numba: pip install 'posecast[fast]'")
        return v

    @field_validator("api_keys")
    @classmethod
    def _check_keys(cls, v: dict[str, list[Scope]]) -> dict[str, list[Scope]]:
        for key, scopes in v.items():
            if len(key) < MIN_KEY_LENGTH:
                raise ValueError(f"API keys must have at least {MIN_KEY_LENGTH} characters")
            if not key.isprintable() or any(c.isspace() for c in key):
                raise ValueError("API keys must be printable and contain no whitespace")
            if not scopes:
                raise ValueError(f"API key {key[:3]}... has no scopes")
        return v

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        del dotenv_settings, file_secret_settings
        return (init_settings, env_settings, TomlConfigSettingsSource(settings_cls))

    @field_validator("allowed_origins")
    @classmethod
    def _check_origins(cls, v: list[str]) -> list[str]:
        out = []
        for o in v:
            o = o.strip().rstrip("/").lower()
            if o != "*" and not re.fullmatch(r"https?://[^/\s?#]+", o):
                raise ValueError(f"allowed origin {o!r} must be scheme://host[:port] or '*'")
            out.append(o)
        return out

    @field_validator("allowed_hosts")
    @classmethod
    def _check_hosts(cls, v: list[str]) -> list[str]:
        out = []
        for h in v:
            h = h.strip().lower()
            if not h or any(c.isspace() or c in "/?#@" for c in h):
                raise ValueError(f"allowed host {h!r} must be a host name or address")
            out.append(h)
        return out

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)

    def host_names(self) -> frozenset[str] | None:
        """The Host header names accepted (lower case, without port), or None for any."""
        if self.allowed_hosts:
            return frozenset(h.strip("[]") for h in self.allowed_hosts)
        if self.auth_enabled or not is_loopback(self.host):
            return None
        return frozenset({*LOOPBACK_HOSTS, self.host.strip("[]").lower()})


class SettingsError(ValueError):
    """The settings cannot be used as given (e.g. a refused bind address)."""


def load_settings(config_file: str | Path | None = None, **overrides: Any) -> Settings:
    """Settings from a TOML file (optional), the environment and ``overrides`` (flags).

    Raises ``SettingsError`` if the file is missing, and pydantic's ``ValidationError`` for
    bad values (it names the field).
    """
    if config_file is None:
        return Settings(**overrides)
    path = Path(config_file)
    if not path.is_file():
        raise SettingsError(f"config file {path} does not exist")
    cfg = SettingsConfigDict(**{**Settings.model_config, "toml_file": path})
    file_settings: type[Settings] = type("FileSettings", (Settings,), {"model_config": cfg})
    return file_settings(**overrides)


def is_loopback(host: str) -> bool:
    """True if ``host`` (an address or a name) resolves only to loopback addresses."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    addrs = {ipaddress.ip_address(str(i[4][0]).split("%")[0]) for i in infos}
    return bool(addrs) and all(a.is_loopback for a in addrs)


def check_bind(settings: Settings) -> None:
    """Refuse a non-loopback bind without API keys unless ``insecure_bind`` is set."""
    if settings.auth_enabled or settings.insecure_bind or is_loopback(settings.host):
        return
    raise SettingsError(
        f"refusing to listen on {settings.host}: no API keys are configured, so anyone who "
        "can reach the port could drive the characters. Configure api_keys "
        "(--api-key KEY=SCOPES or POSECAST_API_KEYS) or pass --insecure-bind."
    )
