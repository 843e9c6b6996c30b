"""Text and binary envelopes of control messages: JSON text, msgpack binary, limits.

A WebSocket text message is one JSON object. A binary message is told apart by its first
byte (SPEC.md, "Binary messages"): ``0x50`` ('P') starts a posecast data message (a pose
frame), ``0x80``-``0x8f``, ``0xde`` and ``0xdf`` start a msgpack map, which is a control
message with exactly the content of its JSON form.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from enum import Enum
from typing import Any, Literal, overload

import msgpack

from .errors import ErrorCode, ProtocolError

#: Default limit on the size of one control message, bytes (UTF-8 for text).
MAX_MESSAGE_BYTES = 1 << 20
#: Deepest nesting of arrays and objects accepted in a control message.
MAX_DEPTH = 32

Format = Literal["json", "msgpack"]
Data = str | bytes | bytearray | memoryview


class BinaryKind(Enum):
    """What a binary WebSocket message holds, from its first byte."""

    POSE_FRAME = "pose_frame"
    MSGPACK = "msgpack"
    UNKNOWN = "unknown"


def binary_kind(data: bytes | bytearray | memoryview) -> BinaryKind:
    """Classify a binary message by its first byte (an empty one is UNKNOWN)."""
    if len(data) == 0:
        return BinaryKind.UNKNOWN
    b = data[0]
    if b == 0x50:
        return BinaryKind.POSE_FRAME
    if 0x80 <= b <= 0x8F or b in (0xDE, 0xDF):
        return BinaryKind.MSGPACK
    return BinaryKind.UNKNOWN


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def load_object(data: Data, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Decode one control message (JSON text or msgpack binary) into a dict.

    Checks the size, the syntax, that the top level is an object with string keys, the
    nesting depth, and that every value is JSON-like (no NaN, no msgpack bin or ext).
    Raises :class:`ProtocolError` with MESSAGE_TOO_LARGE, MALFORMED_JSON,
    MALFORMED_MSGPACK or NOT_AN_OBJECT.
    """
    if isinstance(data, str):
        if len(data) > max_bytes or len(data.encode("utf-8", "surrogatepass")) > max_bytes:
            raise ProtocolError(
                ErrorCode.MESSAGE_TOO_LARGE, f"control messages are limited to {max_bytes} bytes"
            )
        try:
            obj = json.loads(data, parse_constant=_reject_constant)
        except RecursionError:
            raise ProtocolError(ErrorCode.MALFORMED_JSON, "JSON nested too deeply") from None
        except ValueError as e:
            raise ProtocolError(ErrorCode.MALFORMED_JSON, f"invalid JSON: {e}") from None
        fmt = "JSON"
    else:
        raw = bytes(data)
        if len(raw) > max_bytes:
            raise ProtocolError(
                ErrorCode.MESSAGE_TOO_LARGE, f"control messages are limited to {max_bytes} bytes"
            )
        kind = binary_kind(raw)
        if kind is not BinaryKind.MSGPACK:
            first = f"0x{raw[0]:02x}" if raw else "an empty message"
            raise ProtocolError(
                ErrorCode.MALFORMED_MSGPACK,
                "a binary control message must be a msgpack map (first byte 0x80-0x8f, "
                f"0xde or 0xdf), got {first}",
            )
        try:
            obj = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        except Exception as e:  # msgpack raises many unrelated types on bad input
            raise ProtocolError(ErrorCode.MALFORMED_MSGPACK, f"invalid msgpack: {e}") from None
        fmt = "msgpack"
    if not isinstance(obj, dict):
        raise ProtocolError(
            ErrorCode.NOT_AN_OBJECT, f"a control message must be a {fmt} object (a map)"
        )
    mtype = obj.get("type")
    named = isinstance(mtype, str) and 0 < len(mtype) <= 32 and mtype.isidentifier()
    try:
        check_json_value(obj, str(mtype) if named else "message", 0)
    except ProtocolError as e:
        # the answer still names the message's request id when it has a usable one
        rid = obj.get("request_id", obj.get("id") if mtype in ("ping", "pong") else None)
        if isinstance(rid, str) and 0 < len(rid) <= 128:
            e.request_id = rid
        elif isinstance(rid, int) and not isinstance(rid, bool) and -(2**63) <= rid < 2**63:
            e.request_id = rid
        raise
    return obj


def check_json_value(v: Any, path: str, depth: int) -> None:
    """Raise NOT_AN_OBJECT/MALFORMED_* unless ``v`` is JSON-like (what JSON can express)."""
    if depth > MAX_DEPTH:
        raise ProtocolError(ErrorCode.INVALID_FIELD, f"{path} is nested deeper than {MAX_DEPTH}")
    if v is None or isinstance(v, bool | int | str):
        return
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ProtocolError(ErrorCode.INVALID_FIELD, f"{path} is not a finite number")
        return
    if isinstance(v, list):
        for i, x in enumerate(v):
            check_json_value(x, f"{path}[{i}]", depth + 1)
        return
    if isinstance(v, dict):
        for key, x in v.items():
            if not isinstance(key, str):
                raise ProtocolError(ErrorCode.INVALID_FIELD, f"{path} has a non-string key")
            check_json_value(x, f"{path}.{key}", depth + 1)
        return
    raise ProtocolError(
        ErrorCode.INVALID_FIELD,
        f"{path} has a value of a type JSON cannot hold ({type(v).__name__})",
    )


@overload
def dump_object(msg: Mapping[str, Any], fmt: Literal["json"] = "json") -> str: ...
@overload
def dump_object(msg: Mapping[str, Any], fmt: Literal["msgpack"]) -> bytes: ...
@overload
def dump_object(msg: Mapping[str, Any], fmt: Format) -> str | bytes: ...
def dump_object(msg: Mapping[str, Any], fmt: Format = "json") -> str | bytes:
    """Serialize a message: compact JSON text (key order kept) or a msgpack map."""
    if fmt == "json":
        return json.dumps(msg, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    if fmt == "msgpack":
        out: bytes = msgpack.packb(msg, use_bin_type=True)
        return out
    raise ValueError(f"fmt must be 'json' or 'msgpack', got {fmt!r}")
