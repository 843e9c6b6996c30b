"""A crowd load generator for a posecast server: many subscribers and dialogue managers in
several client processes, for a bounded time, and what they measured.

    result = run_load(LoadConfig(url="http://127.0.0.1:8765", characters=100,
                                 subscribers=50, seconds=10))

The main process creates the characters (REST), starts ``processes`` subscriber processes
(``multiprocessing``, spawn) and one process for the dialogue managers, and opens the
measured window once every client is set up: each subscriber subscribed and receiving
frames, each dialogue manager connected and greeted (or failed: its error is reported).
A set-up that does not finish within ``setup_timeout`` seconds raises ``SetupError``
naming how many clients were ready. Then it waits for the reports and merges them:

* a **subscriber** is one raw WebSocket on ``/v1/stream`` (the HTTP port's, or with
  ``broadcast`` the broadcast stream port's, found in ``/v1/health``) that subscribes (all
  characters, or ``select`` of them) and reads frames until the deadline, looking only at
  the header: frame number (gaps are dropped frames), the server timestamp (latency =
  receipt time - timestamp, both on this machine's clock) and size. It is a minimal
  RFC 6455 client on an asyncio protocol (:class:`HeaderReader`: handshake, unmasked server
  frames parsed in place, pings answered, no decoding), a few microseconds per frame, so
  that a thousand of them can share the server's machine and the figures are the
  server's and the network's, not the client's;
* a **dialogue manager** is one ``/v1/control`` socket that sends BML gesture blocks to
  random characters at ``bml_rate`` per second and emotion changes at ``emotion_rate``,
  and times each block from sending to its ``start`` and ``stroke`` feedback.

Server CPU and memory come from ``psutil`` for a given ``server_pid``, else from the
``process_*`` series of ``/metrics`` when the server exports them. Loopback only: the URL
must name 127.0.0.0/8, ``localhost`` or ``[::1]``.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import ipaddress
import json
import multiprocessing as mp
import os
import random
import re
import struct
import time
from collections.abc import Callable, Coroutine
from dataclasses import asdict, dataclass, field
from typing import Any, TypeVar, cast
from urllib.parse import quote, urlsplit

import numpy as np

from posecast_protocol.client_messages import Bml, Emotion, Subscribe, encode_client_message
from posecast_protocol.frames import Encoding
from posecast_protocol.server_messages import parse_server_message

#: Seconds a client process may take beyond the run before it is stopped.
GRACE = 20.0
#: Seconds between the window's opening and its start (the clients poll for it).
LEAD = 0.2


class SetupError(RuntimeError):
    """The clients were not all set up (connected and receiving) within the timeout."""


@dataclass(frozen=True)
class LoadConfig:
    """What to run (see the module docstring).

    Attributes:
        url: the server's base URL (loopback only).
        key: API key (needs the stream, control and admin scopes when keys are in use).
        characters: C characters created for the run (``create``) or expected to exist.
        subscribers: S stream subscribers.
        select: characters per subscriber, 0 = all.
        dialogue_managers: D control connections.
        bml_rate: B BML blocks per second per dialogue manager.
        emotion_rate: emotion changes per second per dialogue manager.
        seconds: T, the measured time.
        processes: subscriber processes.
        encoding: the stream encoding.
        create: create (and afterwards delete) the characters.
        lexeme: the gesture of the BML blocks.
        server_pid: process id of the server, for CPU and memory (psutil).
        seed: seeds which characters are selected and gestured.
        broadcast: subscribe on the broadcast stream port (``stream_port`` of
            ``/v1/health``) instead of the HTTP port's ``/v1/stream``.
        setup_timeout: seconds the client processes may take to start and every client to
            be ready before the run fails (``SetupError``).
    """

    url: str
    key: str | None = None
    characters: int = 20
    subscribers: int = 5
    select: int = 0
    dialogue_managers: int = 1
    bml_rate: float = 1.0
    emotion_rate: float = 0.5
    seconds: float = 5.0
    processes: int = 2
    encoding: str = "q16"
    create: bool = True
    lexeme: str = "beat"
    server_pid: int | None = None
    seed: int = 0
    broadcast: bool = False
    setup_timeout: float = 120.0

    def check(self) -> None:
        """Raises ValueError for a bad configuration (names the field)."""
        check_loopback(self.url)
        for name in ("characters", "subscribers", "processes"):
            if getattr(self, name) < (1 if name != "subscribers" else 0):
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.select < 0 or self.select > self.characters:
            raise ValueError(f"select must be in 0..characters, got {self.select}")
        if self.dialogue_managers < 0 or self.bml_rate < 0 or self.emotion_rate < 0:
            raise ValueError("dialogue_managers, bml_rate and emotion_rate must be >= 0")
        if not 0 < self.seconds <= 3600:
            raise ValueError(f"seconds must be in (0, 3600], got {self.seconds}")
        if not 0 < self.setup_timeout <= 3600:
            raise ValueError(f"setup_timeout must be in (0, 3600], got {self.setup_timeout}")
        Encoding(self.encoding)


def check_loopback(url: str) -> None:
    """Raise ValueError unless ``url`` names a loopback host."""
    host = urlsplit(url).hostname or ""
    if host == "localhost":
        return
    try:
        if ipaddress.ip_address(host).is_loopback:
            return
    except ValueError:
        pass
    raise ValueError(f"the load generator only targets loopback addresses, not {host!r}")


def character_ids(n: int) -> list[str]:
    return [f"load-{i:05d}" for i in range(n)]


def _ws_url(url: str, endpoint: str, key: str | None) -> str:
    parts = urlsplit(url)
    scheme = "wss" if parts.scheme in ("https", "wss") else "ws"
    q = f"?key={quote(key, safe='')}" if key else ""
    return f"{scheme}://{parts.netloc}{parts.path.rstrip('/')}/v1/{endpoint}{q}"


# --------------------------------------------------------------------------- set-up
class _Window:
    """The measured window as a client process sees it: unknown (``start`` and ``end``
    infinite) until the main process opens it (``go`` set, ``bounds`` = start, end Unix
    seconds); ``watch`` polls for that and then sets ``known``."""

    def __init__(self, go: Any, bounds: Any) -> None:
        self.go, self.bounds = go, bounds
        self.start = self.end = float("inf")
        self.known = asyncio.Event()

    async def watch(self) -> None:
        while not self.go.is_set():
            await asyncio.sleep(0.01)
        self.start, self.end = float(self.bounds[0]), float(self.bounds[1])
        self.known.set()


class _Ready:
    """Tells the main process, once per client, that it is set up (``ok``) or gave up."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue
        self.sent = 0

    def client(self) -> Any:
        said = [False]

        def tell(ok: bool) -> None:
            if not said[0]:
                said[0] = True
                self.sent += 1
                self.queue.put(("setup", ok, None))

        return tell

    def rest_failed(self, clients: int) -> None:
        """The clients of this process that said nothing (the process failed) gave up."""
        for _ in range(clients - self.sent):
            self.queue.put(("setup", False, None))
        self.sent = clients


async def _until(*aws: Any) -> None:
    """Wait until the first of ``aws`` (coroutines, tasks or futures) is done; the tasks
    started here for coroutines are cancelled, tasks and futures passed in left as they
    are."""
    tasks = [asyncio.ensure_future(a) for a in aws]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for a, t in zip(aws, tasks, strict=True):
            if t is not a:
                t.cancel()


# --------------------------------------------------------------------------- subscribers
_WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
_FRAME = struct.Struct("<Qd")  # frame_number, timestamp at offset 8 of a pose frame


def _client_frame(opcode: int, payload: bytes) -> bytes:
    """One masked client-to-server WebSocket frame (FIN set)."""
    n = len(payload)
    if n < 126:
        head = bytes((0x80 | opcode, 0x80 | n))
    elif n < 1 << 16:
        head = bytes((0x80 | opcode, 0x80 | 126)) + n.to_bytes(2, "big")
    else:
        head = bytes((0x80 | opcode, 0x80 | 127)) + n.to_bytes(8, "big")
    mask = os.urandom(4)
    keys = (mask * (n // 4 + 1))[:n]
    body = (int.from_bytes(payload, "little") ^ int.from_bytes(keys, "little")).to_bytes(
        n, "little"
    )
    return head + mask + body


class HeaderReader(asyncio.Protocol):
    """A minimal WebSocket client that reads pose frames' headers only.

    It performs the opening handshake (RFC 6455, 4.1, checking ``Sec-WebSocket-Accept``),
    parses the server's (unmasked) frames in place, answers pings and the closing
    handshake, and hands on: control messages (text, or msgpack binary) to ``messages``;
    for each pose frame, ``(frame_number, timestamp, nbytes, received_at)`` to
    ``on_frame``. Nothing is decoded beyond the 16 header bytes it needs.
    """

    def __init__(self, host: str, path: str, on_frame: Any) -> None:
        self.host = host
        self.path = path
        self.on_frame = on_frame
        self.key = base64.b64encode(os.urandom(16))
        self.buf = bytearray()
        self.open = False
        self.transport: asyncio.Transport | None = None
        loop = asyncio.get_running_loop()
        self.opened: asyncio.Future[None] = loop.create_future()
        self.closed: asyncio.Future[None] = loop.create_future()
        self.messages: asyncio.Queue[str | bytes] = asyncio.Queue()
        self.close_code: int | None = None
        self.close_reason = ""
        self._frag_op = 0
        self._frag = bytearray()

    # the asyncio protocol
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # uvloop's is no subclass
        self.transport.write(
            f"GET {self.path} HTTP/1.1\r\nHost: {self.host}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {self.key.decode()}\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n".encode()
        )

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.opened.done():  # (done also when a timeout cancelled the wait)
            self.opened.set_exception(ConnectionError(f"connection lost in the handshake: {exc}"))
        if not self.closed.done():
            self.closed.set_result(None)

    def data_received(self, data: bytes) -> None:
        now = time.time()
        buf = self.buf
        buf += data
        if not self.open and not self._handshake():
            return
        pos, n = 0, len(buf)
        while n - pos >= 2:
            b0, b1 = buf[pos], buf[pos + 1]
            length, head = b1 & 0x7F, 2
            if length == 126:
                if n - pos < 4:
                    break
                length, head = int.from_bytes(buf[pos + 2 : pos + 4], "big"), 4
            elif length == 127:
                if n - pos < 10:
                    break
                length, head = int.from_bytes(buf[pos + 2 : pos + 10], "big"), 10
            if n - pos < head + length:
                break
            start = pos + head
            pos = start + length
            if b1 & 0x80:
                self._fail(1002, "the server masked a frame")
                return
            opcode = b0 & 0x0F
            if (
                opcode == 2
                and b0 & 0x80
                and length >= 40
                and buf[start] == 0x50
                and buf[start + 1] == 0x43
                and buf[start + 2] == 1
            ):
                number, stamp = _FRAME.unpack_from(buf, start + 8)
                self.on_frame(number, stamp, length, now)
            else:
                self._other(opcode, bool(b0 & 0x80), bytes(buf[start:pos]), now)
        if pos:
            del buf[:pos]

    # helpers
    def _handshake(self) -> bool:
        end = self.buf.find(b"\r\n\r\n")
        if end < 0:
            if len(self.buf) > 65536:
                self._fail(1002, "no end of the handshake response")
            return False
        head = bytes(self.buf[:end]).decode("latin-1").split("\r\n")
        del self.buf[: end + 4]
        fields = {k.strip().lower(): v.strip() for k, _, v in (h.partition(":") for h in head[1:])}
        want = base64.b64encode(hashlib.sha1(self.key + _WS_GUID).digest()).decode()
        if not head[0].startswith("HTTP/1.1 101") or fields.get("sec-websocket-accept") != want:
            if not self.opened.done():
                self.opened.set_exception(ConnectionError(f"handshake refused: {head[0]}"))
            assert self.transport is not None
            self.transport.close()
            return False
        self.open = True
        if not self.opened.done():
            self.opened.set_result(None)
        return True

    def _other(self, opcode: int, fin: bool, payload: bytes, now: float) -> None:
        if opcode == 0:  # continuation
            self._frag += payload
            if not fin:
                return
            opcode, payload = self._frag_op, bytes(self._frag)
            self._frag.clear()
        elif opcode in (1, 2) and not fin:
            self._frag_op, self._frag = opcode, bytearray(payload)
            return
        if opcode == 1:
            self.messages.put_nowait(payload.decode())
        elif opcode == 2:
            if payload[:3] == b"PC\x01" and len(payload) >= 40:  # a fragmented pose frame
                number, stamp = _FRAME.unpack_from(payload, 8)
                self.on_frame(number, stamp, len(payload), now)
            else:
                self.messages.put_nowait(payload)
        elif opcode == 8:
            if len(payload) >= 2:
                self.close_code = int.from_bytes(payload[:2], "big")
                self.close_reason = payload[2:].decode(errors="replace")
            self._send_close(payload[:2])
        elif opcode == 9:
            self.send(10, payload)

    def send(self, opcode: int, payload: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(_client_frame(opcode, payload))

    def send_text(self, text: str) -> None:
        self.send(1, text.encode())

    def _send_close(self, code: bytes = b"\x03\xe8") -> None:
        self.send(8, code)
        if self.transport is not None:
            self.transport.close()

    def _fail(self, code: int, reason: str) -> None:
        self.close_code, self.close_reason = code, reason
        self._send_close(code.to_bytes(2, "big"))

    async def close(self) -> None:
        """Start the closing handshake and wait (briefly) for the connection to end."""
        self._send_close()
        try:
            async with asyncio.timeout(5):
                await asyncio.shield(self.closed)
        except TimeoutError:
            if self.transport is not None:
                self.transport.abort()


async def _subscriber(
    cfg: LoadConfig,
    stream_url: str,
    ids: list[str],
    win: _Window,
    rng: random.Random,
    ready: Any,
) -> dict[str, Any]:
    """One subscriber: set up (``ready(True)`` at its first frame, ``ready(False)`` if it
    fails before), then measure the frames inside ``win``."""
    out: dict[str, Any] = {"frames": 0, "gaps": 0, "missing": 0, "bytes": 0, "errors": [],
                           "latency": [], "first": None, "last": None, "t_first": None,
                           "t_last": None, "closed": None, "warnings": 0}  # fmt: skip
    lat: list[float] = out["latency"]
    prev: list[int | None] = [None]

    def on_frame(number: int, stamp: float, nbytes: int, now: float) -> None:
        p = prev[0]
        prev[0] = number
        if p is None:
            ready(True)  # subscribed and receiving
        if now < win.start or now > win.end:  # outside the measured window
            return
        out["frames"] += 1
        out["bytes"] += nbytes
        lat.append(now - stamp)
        if out["first"] is None:
            out["first"], out["t_first"] = number, now
        out["last"], out["t_last"] = number, now
        if p is not None and number != p + 1:
            out["gaps"] += 1
            out["missing"] += max(number - p - 1, 0)

    reader: HeaderReader | None = None
    phase = "connecting"
    try:
        parts = urlsplit(stream_url)
        loop = asyncio.get_running_loop()
        path = parts.path + (f"?{parts.query}" if parts.query else "")
        # a thousand handshakes at once take the server a while
        async with asyncio.timeout(cfg.setup_timeout):
            _, reader = await loop.create_connection(
                lambda: HeaderReader(parts.netloc, path, on_frame),
                parts.hostname or "127.0.0.1",
                parts.port or 80,
            )
            phase = "opening handshake"
            await reader.opened
            phase = "waiting for hello and schema"
            while True:  # hello, schema, characters ...
                msg = await reader.messages.get()
                if isinstance(msg, str) and parse_server_message(msg)["type"] == "schema":
                    break
            sel: Any = "all" if not cfg.select else tuple(rng.sample(ids, cfg.select))
            phase = "subscribing"
            await _subscribe(reader, Subscribe(sel, 1, Encoding(cfg.encoding), None, False,
                                               "s1"), out)  # fmt: skip
        phase = "waiting for the window"  # (the main process gives up after the set-up time)
        async with asyncio.timeout(cfg.setup_timeout + GRACE):
            await _until(win.known.wait(), asyncio.shield(reader.closed))
        phase = "streaming"
        if win.known.is_set():
            try:
                async with asyncio.timeout(max(0.0, win.end - time.time())):
                    await asyncio.shield(reader.closed)
            except TimeoutError:
                pass
        if reader.closed.done():
            out["closed"] = [reader.close_code, reader.close_reason]
        while not reader.messages.empty():
            m = reader.messages.get_nowait()
            if isinstance(m, str) and '"error"' in m:
                out["errors"].append(m[:300])
            elif isinstance(m, str) and '"warning"' in m:
                out["warnings"] += 1
    except Exception as e:  # a failed connection is a measured error, not a crash
        out["errors"].append(f"{type(e).__name__} while {phase}: {e}"[:300])
    finally:
        ready(False)  # (nothing if it was ready)
        if reader is not None:
            await reader.close()
    out["latency"] = np.asarray(lat, np.float64)
    return out


async def _subscribe(reader: HeaderReader, sub: Subscribe, out: dict[str, Any]) -> None:
    """Send ``sub`` until the server says ``subscribed``; a ``rate_limited`` answer is
    retried after a random pause (many subscribers share one key's request budget)."""
    text = encode_client_message(sub)
    assert isinstance(text, str)
    reader.send_text(text)
    retries = 0
    while True:
        msg = await reader.messages.get()
        if not isinstance(msg, str):
            continue
        m = parse_server_message(msg)
        if m.get("type") == "subscribed":
            out["subscribe_retries"] = retries
            return
        if m.get("type") == "error" and m.get("code") == "rate_limited" and retries < 500:
            retries += 1
            await asyncio.sleep(0.05 + 0.3 * random.random())
            reader.send_text(text)
        elif m.get("type") == "error":
            raise RuntimeError(f"subscribe refused: {m.get('code')}: {m.get('message')}")


_T = TypeVar("_T")


def _run(coro: Coroutine[Any, Any, _T]) -> _T:
    """Run on uvloop when it is installed (cheaper per message), else asyncio's loop."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


def _subscriber_process(cfg: LoadConfig, stream_url: str, n: int, index: int, go: Any,
                        bounds: Any, queue: Any) -> None:  # fmt: skip
    said = _Ready(queue)

    async def main() -> list[dict[str, Any]]:
        rng = random.Random(cfg.seed * 7919 + index)
        ids = character_ids(cfg.characters)
        win = _Window(go, bounds)
        watch = asyncio.get_running_loop().create_task(win.watch())
        try:
            return list(await asyncio.gather(
                *(_subscriber(cfg, stream_url, ids, win, random.Random(rng.random()),
                              said.client()) for _ in range(n))))  # fmt: skip
        finally:
            watch.cancel()

    c0 = time.process_time()
    try:
        reps = _run(main())
    except Exception as e:
        reps = [{"errors": [f"process: {e}"], "frames": 0}]
    said.rest_failed(n)
    # this process's CPU seconds, for the report (the clients share the server's machine)
    reps[0]["process_cpu_s"] = time.process_time() - c0
    queue.put(("subscribers", index, reps))


# --------------------------------------------------------------------------- dialogue
async def _manager(cfg: LoadConfig, index: int, win: _Window, ready: Any) -> dict[str, Any]:
    """One dialogue manager: set up (``ready(True)`` at the server's first message,
    ``ready(False)`` if it fails before), then send inside ``win``."""
    from websockets.asyncio.client import connect

    rng = random.Random(cfg.seed * 104729 + index)
    ids = character_ids(cfg.characters)
    sent: dict[str, float] = {}
    out: dict[str, Any] = {"bml_sent": 0, "emotions_sent": 0, "acks": 0, "emotion_acks": 0,
                           "errors": [],
                           "start": [], "stroke": [], "warnings": 0}  # fmt: skip
    try:
        async with connect(_ws_url(cfg.url, "control", cfg.key), max_size=None,
                           compression=None, open_timeout=cfg.setup_timeout) as ws:  # fmt: skip

            async def reader() -> None:
                async for msg in ws:
                    ready(True)  # connected and greeted (hello)
                    if isinstance(msg, bytes):
                        continue
                    m = parse_server_message(msg)
                    kind = m.get("type")
                    if kind == "ack":
                        bml_ack = str(m.get("request_id", "")).startswith("lt")
                        out["acks" if bml_ack else "emotion_acks"] += 1
                    elif kind == "error":
                        out["errors"].append(json.dumps(m)[:300])
                    elif kind == "feedback":
                        _on_feedback(m, sent, out)

            task = asyncio.get_running_loop().create_task(reader())
            async with asyncio.timeout(cfg.setup_timeout + GRACE):
                await _until(win.known.wait(), task)
            await asyncio.sleep(max(0.0, win.start - time.time()) if win.known.is_set() else 0)
            t_end = win.end
            n = 0
            next_bml = next_emo = time.time()
            while time.time() < t_end and not task.done():
                now = time.time()
                if cfg.bml_rate > 0 and now >= next_bml:
                    n += 1
                    bid = f"lt{index}x{n}"
                    cid = rng.choice(ids)
                    sent[f"{cid}/{bid}"] = time.time()
                    await ws.send(encode_client_message(Bml(
                        block={"id": bid, "behaviors": [
                            {"type": "gesture", "id": "g", "lexeme": cfg.lexeme}]},
                        character=cid, feedback_format="json", request_id=bid)))  # fmt: skip
                    out["bml_sent"] += 1
                    next_bml += 1.0 / cfg.bml_rate
                if cfg.emotion_rate > 0 and now >= next_emo:
                    e, a = rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7)
                    await ws.send(encode_client_message(
                        Emotion(rng.choice(ids), e, a, None, None, f"e{index}x{n}")))  # fmt: skip
                    out["emotions_sent"] += 1
                    next_emo += 1.0 / cfg.emotion_rate
                waits = [t for t, r in ((next_bml, cfg.bml_rate), (next_emo, cfg.emotion_rate))
                         if r > 0]  # fmt: skip
                await asyncio.sleep(max(0.0, min([*waits, t_end]) - time.time()))
            # let the strokes of the last blocks arrive (a stroke comes ~1 s after the start)
            await asyncio.sleep(min(2.0, max(0.0, t_end + 2.0 - time.time())))
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
    except Exception as e:
        out["errors"].append(f"{type(e).__name__}: {e}"[:300])
    finally:
        ready(False)  # (nothing if it was ready)
    return out


def _on_feedback(m: dict[str, Any], sent: dict[str, float], out: dict[str, Any]) -> None:
    ident = str(m.get("id", ""))
    block = ident.split(":")[0]
    t0 = sent.get(f"{m.get('character')}/{block}")
    if t0 is None:
        return
    now = time.time()
    kind = m.get("kind")
    if kind == "blockProgress" and ident.endswith(":start"):
        out["start"].append(now - t0)
    elif kind == "syncPointProgress" and ident.endswith(":stroke"):
        out["stroke"].append(now - t0)
    elif kind == "warningFeedback":
        out["warnings"] += 1


def _manager_process(cfg: LoadConfig, go: Any, bounds: Any, queue: Any) -> None:
    said = _Ready(queue)

    async def main() -> list[dict[str, Any]]:
        win = _Window(go, bounds)
        watch = asyncio.get_running_loop().create_task(win.watch())
        try:
            return list(await asyncio.gather(*(_manager(cfg, i, win, said.client())
                                               for i in range(cfg.dialogue_managers))))  # fmt: skip
        finally:
            watch.cancel()

    c0 = time.process_time()
    try:
        reps = asyncio.run(main())
    except Exception as e:
        reps = [{"errors": [f"process: {e}"]}]
    said.rest_failed(cfg.dialogue_managers)
    if reps:
        reps[0]["process_cpu_s"] = time.process_time() - c0
    queue.put(("managers", 0, reps))


# --------------------------------------------------------------------------- the run
@dataclass
class LoadResult:
    """Merged measurements of a run (``to_dict`` for JSON)."""

    config: dict[str, Any]
    seconds: float
    tick_rate_expected: float | None
    tick_rate_achieved: float | None
    frames_per_second_per_subscriber: dict[str, float]
    latency_ms: dict[str, float]
    dropped_frames: int
    frame_gaps: int
    bytes_per_frame: float
    bml: dict[str, Any]
    errors: list[str]
    server: dict[str, Any]
    subscribers_connected: int
    clients_cpu_seconds: float
    notes: list[str] = field(default_factory=list)
    #: Seconds from the window's start to each subscriber's first frame in it (p50, max);
    #: frames/s per subscriber count from there (every subscriber that did not give up
    #: receives frames before the window opens).
    first_frame_after_s: dict[str, float] = field(default_factory=dict)
    #: Seconds from starting the client processes to the window's start (the window opens
    #: when every client is set up or gave up).
    setup_s: float = 0.0
    #: Clients (subscribers and dialogue managers) set up before the window, and those
    #: that gave up (their errors are in ``errors``).
    clients_ready: int = 0
    clients_gave_up: int = 0
    #: The measured window: its start and end, Unix seconds.
    window: tuple[float, float] = (0.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _headers(key: str | None) -> dict[str, str]:
    return {"authorization": f"Bearer {key}"} if key else {}


async def _create(cfg: LoadConfig, ids: list[str], delete: bool = False) -> list[str]:
    import httpx

    errors: list[str] = []
    sem = asyncio.Semaphore(64)
    async with httpx.AsyncClient(base_url=cfg.url.rstrip("/"), headers=_headers(cfg.key),
                                 timeout=60.0) as http:  # fmt: skip

        async def one(i: int, cid: str) -> None:
            side = int(np.ceil(np.sqrt(len(ids))))
            body = {"id": cid, "position": [1.5 * (i % side), 0.0, 1.5 * (i // side)],
                    "emotion": {"evaluation": 0.0, "activation": 0.0}}  # fmt: skip
            async with sem:
                for _ in range(200):  # a rate-limited request is retried, as a client would
                    if delete:
                        r = await http.delete(f"/v1/characters/{cid}")
                        ok = r.status_code in (204, 404)
                    else:
                        r = await http.post("/v1/characters", json=body)
                        ok = r.status_code in (201, 409)
                    if r.status_code != 429:
                        break
                    await asyncio.sleep(float(r.headers.get("retry-after", 0.1)) or 0.1)
                if not ok:
                    errors.append(f"{r.request.method} {cid}: {r.status_code} {r.text[:200]}")

        await asyncio.gather(*(one(i, c) for i, c in enumerate(ids)))
    return errors


def _metrics(cfg: LoadConfig) -> dict[str, float]:
    """A few series of ``/metrics`` (totals: ticks, skipped ticks, frames, CPU, memory)."""
    import httpx

    try:
        text = httpx.get(cfg.url.rstrip("/") + "/metrics", headers=_headers(cfg.key),
                         timeout=10.0).text  # fmt: skip
    except httpx.HTTPError:
        return {}
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+(\S+)$", line)
        if not m:
            continue
        name, labels, value = m.groups()
        if labels and name.endswith("_bucket"):
            continue
        try:
            out[name + (labels or "")] = float(value)
        except ValueError:
            continue
    return out


def _sum(series: dict[str, float], name: str) -> float | None:
    vals = [v for k, v in series.items() if k == name or k.startswith(name + "{")]
    return float(sum(vals)) if vals else None


def run_load(cfg: LoadConfig, open_window: Callable[[], float] | None = None) -> LoadResult:
    """Run the load for ``cfg.seconds`` (plus set-up) and return what was measured.

    ``open_window``, when given, is called once every client is set up (or gave up) and returns
    the Unix time at which the measured window starts (default: now + ``LEAD`` s); several
    runs against several servers open one common window this way (each one waits
    for the others). An exception it raises stops the clients and becomes a
    ``SetupError``.
    """
    import httpx

    cfg.check()
    ids = character_ids(cfg.characters)
    errors: list[str] = []
    health = httpx.get(cfg.url.rstrip("/") + "/v1/health", headers=_headers(cfg.key),
                       timeout=30.0).json()  # fmt: skip
    tick_rate = health.get("tick_rate")
    stream_url = _ws_url(cfg.url, "stream", cfg.key)
    if cfg.broadcast:
        port = health.get("stream_port")
        if port is None:
            raise ValueError("the server has no broadcast stream (its stream_port is off)")
        parts = urlsplit(stream_url)
        host = parts.hostname or "127.0.0.1"
        host = f"[{host}]" if ":" in host else host
        stream_url = f"{parts.scheme}://{host}:{port}/v1/stream" + (
            f"?{parts.query}" if parts.query else ""
        )
    if cfg.create:
        errors += asyncio.run(_create(cfg, ids))
    proc = None
    if cfg.server_pid is not None:
        try:
            import psutil

            proc = psutil.Process(cfg.server_pid)
            proc.cpu_percent(None)
        except Exception as e:
            errors.append(f"server pid {cfg.server_pid}: {e}")
            proc = None
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    go, bounds = ctx.Event(), ctx.Array("d", 2)  # the window, once every client is ready
    procs = []
    per = [cfg.subscribers // cfg.processes + (1 if i < cfg.subscribers % cfg.processes else 0)
           for i in range(cfg.processes)]  # fmt: skip
    for i, n in enumerate(per):
        if n:
            args = (cfg, stream_url, n, i, go, bounds, queue)
            procs.append(ctx.Process(target=_subscriber_process, args=args))
    if cfg.dialogue_managers:
        procs.append(ctx.Process(target=_manager_process, args=(cfg, go, bounds, queue)))
    t_setup = time.time()
    for p in procs:
        p.daemon = True
        p.start()
    reports: dict[str, list[dict[str, Any]]] = {"subscribers": [], "managers": []}
    try:
        ready, gave_up, ended = _await_setup(cfg, queue, reports)
        try:
            t_start = open_window() if open_window is not None else time.time() + LEAD
        except Exception as e:
            raise SetupError(f"the window did not open: {type(e).__name__}: {e}") from e
    except SetupError:
        for p in procs:
            p.terminate()
        if cfg.create:
            asyncio.run(_create(cfg, ids, delete=True))
        raise
    t_end = t_start + cfg.seconds
    bounds[0], bounds[1] = t_start, t_end
    go.set()
    setup_s = t_start - t_setup
    time.sleep(max(0.0, t_start - time.time()))
    m0 = _metrics(cfg)
    w0 = time.time()
    rss_peak = 0
    cpu_samples: list[float] = []
    while time.time() < t_end:
        time.sleep(min(1.0, max(0.0, t_end - time.time())))
        if proc is not None:
            try:
                cpu_samples.append(proc.cpu_percent(None))
                rss_peak = max(rss_peak, proc.memory_info().rss)
            except Exception:
                proc = None
    m1 = _metrics(cfg)
    w1 = time.time()
    expected = len(procs) - ended
    deadline = t_end + GRACE + 5.0
    while expected and time.time() < deadline:
        try:
            kind, _, rep = queue.get(timeout=max(0.1, deadline - time.time()))
        except Exception:
            break
        if kind == "setup":  # (a late word from a client that gave up)
            continue
        reports[kind].extend(rep)
        expected -= 1
    for p in procs:
        p.join(timeout=max(0.1, deadline - time.time()))
        if p.is_alive():
            p.terminate()
            errors.append("a client process did not finish in time")
    if expected:
        errors.append(f"{expected} client process(es) sent no report")
    if cfg.create:
        errors += asyncio.run(_create(cfg, ids, delete=True))

    subs = reports["subscribers"]
    for s in subs:
        errors += s.get("errors", [])
    for m in reports["managers"]:
        errors += m.get("errors", [])
    lat = np.concatenate([s["latency"] for s in subs if len(s.get("latency", []))]
                         or [np.zeros(0)]) * 1e3  # fmt: skip
    # frames per second while subscribed in the window (a late joiner's wait for its
    # handshake is reported as first_frame_after_s, not averaged in)
    fps = [s["frames"] / max(t_end - max(t_start, s.get("t_first") or t_start), 1e-3)
           for s in subs]  # fmt: skip
    rates = [(s["last"] - s["first"]) / (s["t_last"] - s["t_first"]) for s in subs
             if s.get("first") is not None and s["t_last"] > s["t_first"]]  # fmt: skip
    ticks = _delta(m0, m1, "posecast_ticks_total")
    achieved = ticks / (w1 - w0) if ticks is not None else (float(np.median(rates))
                                                             if rates else None)  # fmt: skip
    server: dict[str, Any] = {}
    if cpu_samples:
        server["cpu_percent_mean"] = float(np.mean(cpu_samples[1:] or cpu_samples))
        server["rss_mib_peak"] = rss_peak / 2**20
    cpu = _delta(m0, m1, "process_cpu_seconds_total")
    if cpu is not None:
        server["cpu_percent_from_metrics"] = 100.0 * cpu / (w1 - w0)
    for name in ("posecast_ticks_skipped_total", "posecast_frames_dropped_total",
                 "posecast_frames_sent_total"):  # fmt: skip
        d = _delta(m0, m1, name)
        if d is not None:
            server[name.removeprefix("posecast_")] = d
    sent = server.get("frames_sent_total")
    if sent and "cpu_percent_mean" in server:
        # the server's CPU per frame it sent (engine step included): the fan-out's cost
        server["cpu_us_per_frame_sent"] = server["cpu_percent_mean"] / 100 * (w1 - w0) / sent * 1e6
    rss = _sum(m1, "process_resident_memory_bytes")
    if rss is not None:
        server["rss_mib_from_metrics"] = rss / 2**20
    mgr = reports["managers"]
    start = np.concatenate([np.asarray(m.get("start", []), float) for m in mgr] or [np.zeros(0)])
    stroke = np.concatenate([np.asarray(m.get("stroke", []), float) for m in mgr]
                            or [np.zeros(0)]) * 1e3  # fmt: skip
    bml = {
        "sent": int(sum(m.get("bml_sent", 0) for m in mgr)),
        "acknowledged": int(sum(m.get("acks", 0) for m in mgr)),
        "emotions_sent": int(sum(m.get("emotions_sent", 0) for m in mgr)),
        "emotions_acknowledged": int(sum(m.get("emotion_acks", 0) for m in mgr)),
        "starts": int(start.size),
        "strokes": int(stroke.size),
        "warnings": int(sum(m.get("warnings", 0) for m in mgr)),
        "to_start_ms": _pcts(start * 1e3),
        "to_stroke_ms": _pcts(stroke),
    }
    return LoadResult(
        config=asdict(cfg),
        seconds=cfg.seconds,
        tick_rate_expected=tick_rate,
        tick_rate_achieved=achieved,
        frames_per_second_per_subscriber={
            "mean": float(np.mean(fps)) if fps else 0.0,
            "min": float(np.min(fps)) if fps else 0.0,
            "max": float(np.max(fps)) if fps else 0.0,
        },
        latency_ms=_pcts(lat),
        dropped_frames=int(sum(s.get("missing", 0) for s in subs)),
        frame_gaps=int(sum(s.get("gaps", 0) for s in subs)),
        bytes_per_frame=float(
            sum(s.get("bytes", 0) for s in subs) / max(sum(s.get("frames", 0) for s in subs), 1)
        ),
        bml=bml,
        errors=errors,
        server=server,
        subscribers_connected=sum(1 for s in subs if s.get("frames", 0) > 0),
        clients_cpu_seconds=float(sum(x.get("process_cpu_s", 0.0) for x in subs + mgr)),
        first_frame_after_s=_first_frames(subs, t_start),
        setup_s=setup_s,
        clients_ready=ready,
        clients_gave_up=gave_up,
        window=(t_start, t_end),
    )


def _await_setup(
    cfg: LoadConfig, queue: Any, reports: dict[str, list[dict[str, Any]]]
) -> tuple[int, int, int]:
    """Wait until every client said it is set up or gave up; returns ``(ready, gave_up,
    ended)``, ``ended`` the processes that ended meanwhile (their reports are added to
    ``reports``).

    Raises:
        SetupError: not every client said so within ``cfg.setup_timeout`` seconds.
    """
    clients = cfg.subscribers + cfg.dialogue_managers
    ready = gave_up = early = 0
    deadline = time.time() + cfg.setup_timeout
    while ready + gave_up < clients:
        left = deadline - time.time()
        if left <= 0:
            firsts = [e for r in reports["subscribers"] + reports["managers"]
                      for e in r.get("errors", [])][:3]  # fmt: skip
            raise SetupError(
                f"the clients were not set up within {cfg.setup_timeout:g} s: {ready} of "
                f"{clients} ready ({cfg.subscribers} subscribers, {cfg.dialogue_managers} "
                f"dialogue managers), {gave_up} gave up"
                + (f"; first errors: {'; '.join(firsts)}" if firsts else "")
            )
        try:
            msg = queue.get(timeout=min(0.5, left))
        except Exception:  # queue.Empty
            continue
        if msg[0] == "setup":
            ready, gave_up = ready + bool(msg[1]), gave_up + (not msg[1])
        else:  # a process that ended already (all its clients gave up)
            reports[msg[0]].extend(msg[2])
            early += 1
    return ready, gave_up, early


def _first_frames(subs: list[dict[str, Any]], t_start: float) -> dict[str, float]:
    late = np.asarray([s["t_first"] - t_start for s in subs if s.get("t_first") is not None])
    if late.size == 0:
        return {}
    return {"p50": float(np.median(late)), "max": float(late.max())}


def _delta(m0: dict[str, float], m1: dict[str, float], name: str) -> float | None:
    a, b = _sum(m0, name), _sum(m1, name)
    return None if a is None or b is None else b - a


def _pcts(x: np.ndarray[Any, Any]) -> dict[str, float]:
    if x.size == 0:
        return {"count": 0}
    return {
        "count": int(x.size),
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
        "mean": float(x.mean()),
    }


def missed_targets(
    r: LoadResult, target_fps: float | None = None, target_p99_ms: float | None = None
) -> list[str]:
    """Why the run missed its targets (empty when it met them)."""
    missed = []
    if target_fps is not None:
        low = r.frames_per_second_per_subscriber["min"]
        if low < target_fps:
            missed.append(f"frames per second per subscriber: min {low:.1f} < {target_fps}")
        if r.subscribers_connected < r.config["subscribers"]:
            missed.append(f"only {r.subscribers_connected} of {r.config['subscribers']} "
                          "subscribers received frames")  # fmt: skip
    if target_p99_ms is not None:
        p99 = r.latency_ms.get("p99")
        if p99 is None or p99 > target_p99_ms:
            missed.append(f"p99 frame latency {p99} ms > {target_p99_ms} ms")
    return missed


def default_processes() -> int:
    return max(1, min(8, (os.cpu_count() or 2)))
