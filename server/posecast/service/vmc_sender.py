"""The VMC senders: optional OSC-over-UDP streams, one per (target, character).

Configured at start (``posecast serve --vmc HOST:PORT:CHARACTER``, repeatable; settings
field ``vmc``) or at run time (``POST /v1/vmc`` ``{"host", "port", "character"}``,
``GET /v1/vmc``, ``DELETE /v1/vmc/{id}``; admin scope). Targets must be loopback
addresses unless ``vmc_allow_remote`` is set (``--vmc-allow-remote``): a VMC receiver
trusts whatever reaches its port.

Each sender is a :class:`~.taps.FrameTap` on its character (exact ``f32`` frames), so it
runs in its own task, never in the tick: every frame it gets becomes the VMC bundles of
``formats.vmc_messages.encode_vmc_frame`` (``/VMC/Ext/T`` = frame number / tick rate, the bundles'
time tag = the frame's server timestamp), sent without waiting (UDP). A character that
does not exist yet, or is deleted and created again, simply sends nothing meanwhile.
"""

from __future__ import annotations

import asyncio
import ipaddress
import itertools
import logging
import socket
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from posecast_protocol.errors import ErrorCode, ProtocolError
from posecast_protocol.frames import PoseFrame
from posecast_protocol.schema import CharacterTable

from ..formats.vmc_messages import encode_vmc_frame
from .errors import ApiError
from .state import ServiceState
from .taps import FrameTap

log = logging.getLogger("posecast.vmc")

#: The VMC protocol's default port towards a receiver (the "performer" side listens here).
DEFAULT_PORT = 39539
#: Senders at once.
MAX_SENDERS = 64


class VmcError(ValueError):
    """A VMC target that cannot be used (the message says why)."""


@dataclass(frozen=True)
class VmcTarget:
    """Where one character's VMC stream goes."""

    host: str
    port: int
    character: str

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}:{self.character}"


def parse_vmc_target(text: str, allow_remote: bool = False) -> VmcTarget:
    """``HOST:PORT:CHARACTER`` (IPv6 hosts in brackets: ``[::1]:39539:demo01``), checked
    with :func:`check_target`; raises VmcError."""
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]:")
        if not sep:
            raise VmcError(f"VMC target {text!r}: expected [IPV6]:PORT:CHARACTER")
    else:
        host, sep, rest = text.partition(":")
        if not sep:
            raise VmcError(f"VMC target {text!r}: expected HOST:PORT:CHARACTER")
    port_s, sep, character = rest.partition(":")
    if not sep or not character:
        raise VmcError(f"VMC target {text!r}: expected HOST:PORT:CHARACTER (character id last)")
    try:
        port = int(port_s)
    except ValueError:
        raise VmcError(f"VMC target {text!r}: port {port_s!r} is not a number") from None
    return check_target(VmcTarget(host, port, character), allow_remote)


def _resolve(host: str, port: int) -> list[tuple[Any, ...]]:
    try:
        return socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except OSError as e:
        raise VmcError(f"VMC host {host!r} does not resolve: {e}") from None


def check_target(target: VmcTarget, allow_remote: bool) -> VmcTarget:
    """Check the port, the host and (unless ``allow_remote``) that it is loopback."""
    if not 1 <= target.port <= 65535:
        raise VmcError(f"VMC port must be in 1..65535, got {target.port}")
    if not target.host:
        raise VmcError("VMC host is empty")
    infos = _resolve(target.host, target.port)
    if not allow_remote:
        addrs = {ipaddress.ip_address(str(i[4][0]).split("%")[0]) for i in infos}
        if not all(a.is_loopback for a in addrs):
            raise VmcError(
                f"VMC target {target.host} is not a loopback address; VMC has no "
                "authentication, so remote targets need --vmc-allow-remote"
            )
    return target


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, sender: VmcSender) -> None:
        self.sender = sender

    def error_received(self, exc: Exception) -> None:  # e.g. nobody listens (ICMP)
        self.sender.send_errors += 1


class VmcSender:
    """One character's VMC stream to one UDP target."""

    def __init__(self, sender_id: str, state: ServiceState, target: VmcTarget) -> None:
        self.id = sender_id
        self.state = state
        self.target = target
        self.tick_rate = state.settings.tick_rate
        self.tap = FrameTap(state, self.on_frame, (target.character,), channels=("body", "face"))
        self.transport: asyncio.DatagramTransport | None = None
        self.frames_sent = 0
        self.packets_sent = 0
        self.send_errors = 0

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        family = _resolve(self.target.host, self.target.port)[0][0]
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self),
            remote_addr=(self.target.host, self.target.port),
            family=family,
        )
        try:
            self.tap.start()
        except ProtocolError:  # not created yet: watch the whole table for it
            self.tap = FrameTap(self.state, self.on_frame, "all", channels=("body", "face"))
            self.tap.start()

    async def stop(self) -> None:
        await self.tap.stop()
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def on_frame(self, frame: PoseFrame, table: CharacterTable) -> None:
        if self.transport is None or frame.num_characters == 0:
            return
        if frame.num_characters == 1 and self.tap.request.characters != "all":
            row = 0
        else:
            ids = table.ids(frame.char_indices)
            if self.target.character not in ids:
                return
            row = ids.index(self.target.character)
        if not frame.valid[row]:
            return
        bundles = encode_vmc_frame(
            frame.frame_number / self.tick_rate,
            frame.root_positions[row],
            frame.rotations_wxyz()[row],
            timestamp=frame.timestamp,
            blendshapes=None if frame.face_weights is None else frame.face_weights[row],
        )
        for b in bundles:
            self.transport.sendto(b)
        self.frames_sent += 1
        self.packets_sent += len(bundles)

    def public(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "host": self.target.host,
            "port": self.target.port,
            "character": self.target.character,
            "frames_sent": self.frames_sent,
            "packets_sent": self.packets_sent,
            "send_errors": self.send_errors,
            "frames_dropped": self.tap.dropped,
        }


class VmcTargetIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    host: str = Field(default="127.0.0.1", min_length=1, max_length=253, strict=True)
    port: int = Field(default=DEFAULT_PORT, ge=1, le=65535, strict=True)
    character: str = Field(min_length=1, max_length=128, strict=True)


class VmcSenders:
    """The VMC senders of one app."""

    def __init__(self) -> None:
        self.items: dict[str, VmcSender] = {}
        self._ids = itertools.count(1)
        self._saved: set[str] = set()

    async def add(
        self,
        state: ServiceState,
        target: VmcTarget,
        save: bool = False,
        sender_id: str | None = None,
    ) -> VmcSender:
        """Start a sender; ``save``: keep its target in the state store (one added over
        REST; configured ones come from the settings at every start)."""
        if len(self.items) >= MAX_SENDERS:
            raise ApiError(429, ErrorCode.LIMIT_EXCEEDED, f"at most {MAX_SENDERS} VMC senders")
        try:
            check_target(target, state.settings.vmc_allow_remote)
        except VmcError as e:
            raise ApiError(422, ErrorCode.INVALID_FIELD, str(e)) from None
        sender = VmcSender(sender_id or f"vmc{next(self._ids)}", state, target)
        await sender.start()
        self.items[sender.id] = sender
        if save:
            state.durable.put("vmc", sender.id, {"host": target.host, "port": target.port,
                                                 "character": target.character})  # fmt: skip
            self._saved.add(sender.id)
        log.info("VMC: sending %s to %s:%d", target.character, target.host, target.port)
        return sender

    async def restore(self, state: ServiceState) -> None:
        """Start the senders added over REST before the last stop (the state store's)."""
        records = state.durable.store.records("vmc")
        numbers = [int(k[3:]) for k in records if k.startswith("vmc") and k[3:].isdigit()]
        self._ids = itertools.count(max([*numbers, len(self.items)]) + 1)
        for key, d in records.items():
            try:
                target = VmcTarget(str(d["host"]), int(d["port"]), str(d["character"]))
                await self.add(state, target, sender_id=key)
                self._saved.add(key)
            except (ApiError, KeyError, ValueError, OSError) as e:
                log.error("VMC sender %s cannot be restored (%s); dropped", key, e)
                state.durable.delete("vmc", key)

    async def start_configured(self, state: ServiceState) -> None:
        """Start the senders of ``settings.vmc`` (called once the app's state exists);
        raises VmcError for a target that cannot be used."""
        for text in state.settings.vmc:
            try:
                await self.add(state, parse_vmc_target(text, state.settings.vmc_allow_remote))
            except ApiError as e:
                raise VmcError(f"--vmc {text}: {e.message}") from None

    async def remove(self, sender_id: str) -> None:
        sender = self.items.pop(sender_id, None)
        if sender is None:
            raise ApiError(404, ErrorCode.UNKNOWN_VMC_SENDER, f"no VMC sender {sender_id!r}")
        if sender_id in self._saved:
            self._saved.discard(sender_id)
            sender.state.durable.delete("vmc", sender_id)
        await sender.stop()

    async def stop_all(self) -> None:
        for sid in list(self.items):
            await self.items.pop(sid).stop()
