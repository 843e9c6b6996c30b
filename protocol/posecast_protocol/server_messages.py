"""Server -> client control messages: builders, serialization, and the client's parser.

Each builder returns a plain dict in canonical key order, ready for
:func:`encode_server_message`. ``schema`` comes from :meth:`Schema.to_message`,
``characters`` from :func:`characters_full` / :func:`characters_delta`, ``pca_basis``
from :meth:`PcaBasis.to_message`. Clients parse with :func:`parse_server_message` and must
ignore message types and fields they do not know.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, overload

from .client_messages import RequestId, Subscribe
from .errors import ErrorCode, ProtocolError
from .wire import MAX_MESSAGE_BYTES, Data, Format, dump_object, load_object

#: The protocol version this package speaks ("major.minor").
PROTOCOL_VERSION = "1.0"

#: BML feedback kinds carried by ``feedback`` messages.
FEEDBACK_KINDS = ("blockProgress", "syncPointProgress", "warningFeedback", "predictionFeedback")


def _with_rid(d: dict[str, Any], request_id: RequestId | None) -> dict[str, Any]:
    if request_id is not None:
        d["request_id"] = request_id
    return d


def hello(
    *,
    server_name: str,
    server_version: str,
    tick_rate: float,
    server_time: float,
    frame: int,
    session: str | None = None,
    limits: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The first message of every connection.

    ``server_time`` is Unix seconds on the clock of the frame timestamps; ``frame`` the
    current tick number; ``limits`` the server's limits (numbers, e.g. ``max_message_bytes``,
    and ``profile``: field -> [lo, hi]).
    """
    d: dict[str, Any] = {
        "type": "hello",
        "protocol": PROTOCOL_VERSION,
        "server": {"name": server_name, "version": server_version},
        "tick_rate": float(tick_rate),
        "server_time": float(server_time),
        "frame": int(frame),
        "encodings": ["q16", "f32", "pca"],
    }
    if session is not None:
        d["session"] = session
    if limits is not None:
        d["limits"] = dict(limits)
    return d


def subscribed(subscription: int, request: Subscribe, frame_rate: float) -> dict[str, Any]:
    """Acknowledge ``request`` as subscription number ``subscription``; ``frame_rate`` is
    ``tick_rate / rate_divisor`` in Hz. Pass the request with its effective values, e.g.
    ``dataclasses.replace(request, k=basis.num_components)`` when a pca request left ``k``
    to the server."""
    d = _with_rid({"type": "subscribed"}, request.request_id)
    d["subscription"] = int(subscription)
    d.update({k: v for k, v in request.to_dict().items() if k not in ("type", "request_id")})
    d["frame_rate"] = float(frame_rate)
    return d


def unsubscribed(subscriptions: list[int], request_id: RequestId | None = None) -> dict[str, Any]:
    """Confirm that ``subscriptions`` ended (their frames stop after this message)."""
    d = _with_rid({"type": "unsubscribed"}, request_id)
    d["subscriptions"] = [int(s) for s in subscriptions]
    return d


def ack(request_id: RequestId | None, of: str, **result: Any) -> dict[str, Any]:
    """Accept request ``of`` (``"bml"``, ``"emotion"``); ``result`` e.g. ``block="bml1"``."""
    d = _with_rid({"type": "ack"}, request_id)
    d["of"] = of
    d.update(result)
    return d


def error(code: ErrorCode, message: str, request_id: RequestId | None = None) -> dict[str, Any]:
    """Report a failed request (or a malformed message); the connection stays open."""
    return _with_rid({"type": "error", "code": code.value, "message": message}, request_id)


def warning(
    code: ErrorCode, message: str, request_id: RequestId | None = None, character: str | None = None
) -> dict[str, Any]:
    """Something was done, but not as asked (e.g. a BML scheduling warning)."""
    d = _with_rid({"type": "warning", "code": code.value, "message": message}, request_id)
    if character is not None:
        d["character"] = character
    return d


def feedback(
    *,
    character: str,
    kind: str,
    id: str,
    time: float | None = None,
    global_time: float | None = None,
    request_id: RequestId | None = None,
    warning_type: str | None = None,
    message: str | None = None,
    xml: str | None = None,
) -> dict[str, Any]:
    """A BML feedback event passed through: ``kind`` one of :data:`FEEDBACK_KINDS`, ``id``
    like ``"bml1:start"`` or ``"bml1:beh1:stroke"``, times in seconds (``time`` from the
    block start, ``global_time`` on the server clock); ``xml`` its BML XML form when the
    client asked for feedback_format "xml"."""
    if kind not in FEEDBACK_KINDS:
        raise ValueError(f"kind must be one of {FEEDBACK_KINDS}, got {kind!r}")
    d = _with_rid({"type": "feedback"}, request_id)
    d.update({"character": character, "kind": kind, "id": id})
    extra = {
        "time": time,
        "global_time": global_time,
        "warning_type": warning_type,
        "message": message,
        "xml": xml,
    }
    d.update({k: v for k, v in extra.items() if v is not None})
    return d


def ping(id: RequestId, server_time: float) -> dict[str, Any]:
    """Server-initiated latency probe; the client answers ``pong`` echoing both fields."""
    return {"type": "ping", "id": id, "server_time": float(server_time)}


def pong(
    server_time: float, id: RequestId | None = None, client_time: float | None = None
) -> dict[str, Any]:
    """Answer to a client ``ping``: echoes ``id`` and ``client_time``."""
    d: dict[str, Any] = {"type": "pong"}
    if id is not None:
        d["id"] = id
    if client_time is not None:
        d["client_time"] = client_time
    d["server_time"] = float(server_time)
    return d


def bye(code: ErrorCode, reason: str) -> dict[str, Any]:
    """Last message before the server closes the connection."""
    return {"type": "bye", "code": code.value, "reason": reason}


@overload
def encode_server_message(msg: Mapping[str, Any], fmt: Literal["json"] = "json") -> str: ...
@overload
def encode_server_message(msg: Mapping[str, Any], fmt: Literal["msgpack"]) -> bytes: ...
@overload
def encode_server_message(msg: Mapping[str, Any], fmt: Format) -> str | bytes: ...
def encode_server_message(msg: Mapping[str, Any], fmt: Format = "json") -> str | bytes:
    """Serialize a server message as compact JSON text (default) or a msgpack map.

    Raises ``ValueError`` unless ``msg["type"]`` is a string and every value is JSON-like.
    """
    if not isinstance(msg.get("type"), str):
        raise ValueError("a message needs a string 'type'")
    try:
        return dump_object(msg, fmt)
    except TypeError as e:
        raise ValueError(f"message is not JSON-like: {e}") from e


def parse_server_message(data: Data, *, max_bytes: int = 64 * MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Decode a server control message (JSON text or msgpack binary) for a client.

    Checks only the envelope (an object with a string ``type``); messages of unknown
    types are returned as they are, for the caller to ignore. Raises ProtocolError.
    """
    d = load_object(data, max_bytes)
    if not isinstance(d.get("type"), str):
        raise ProtocolError(ErrorCode.MISSING_FIELD, "message.type must be a string")
    return d
