"""Client -> server control messages: typed, validated at the edge, no pydantic.

:func:`parse_client_message` turns one WebSocket message (JSON text or msgpack binary)
into one of the frozen dataclasses below, or raises :class:`ProtocolError` naming the
offending field. Unknown fields are ignored (a newer client may send more); an unknown
``type`` is an error (the server cannot do what it does not know). ``to_dict()`` gives the
canonical wire form and :func:`encode_client_message` serializes it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, overload

from .errors import ErrorCode, ProtocolError
from .frames import Encoding
from .limits import FLOOR_EXTENT, MAX_CLOCK, MAX_REGION_RADIUS
from .limits import MAX_BML_BYTES as MAX_BML_BYTES
from .wire import MAX_MESSAGE_BYTES, Data, Format, check_json_value, dump_object, load_object

RequestId = str | int

#: Limits of client messages (SPEC.md, "Limits").
MAX_ID_LENGTH = 128
MAX_SUBSCRIBE_IDS = 10_000
MAX_RATE_DIVISOR = 120
MAX_PCA_K = 3 * 0xFFFF


@dataclass(frozen=True)
class Region:
    """Characters whose root lies within ``radius`` metres of (x, z) on the floor."""

    x: float
    z: float
    radius: float

    def to_dict(self) -> dict[str, Any]:
        return {"region": {"x": self.x, "z": self.z, "radius": self.radius}}


@dataclass(frozen=True)
class Box:
    """Characters whose root lies in the floor rectangle ``[min_x, max_x] x [min_z, max_z]``."""

    min_x: float
    min_z: float
    max_x: float
    max_z: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "box": {
                "min_x": self.min_x,
                "min_z": self.min_z,
                "max_x": self.max_x,
                "max_z": self.max_z,
            }
        }


#: ``"all"``, a tuple of character ids, or a floor area re-evaluated every tick.
CharacterSelection = Literal["all"] | tuple[str, ...] | Region | Box


def _selection_to_wire(sel: CharacterSelection) -> Any:
    if isinstance(sel, Region | Box):
        return sel.to_dict()
    return sel if sel == "all" else list(sel)


#: The channels a subscription may ask for (SPEC.md 4.5): the body's pose, the face's
#: blendshape weights and eye rotations.
CHANNELS = ("body", "face")


@dataclass(frozen=True)
class Subscribe:
    """Ask for a pose stream. ``k`` (pca only) None lets the server pick its basis's K;
    ``channels``: what the frames carry, a non-empty subset of ``CHANNELS`` in that order."""

    type: ClassVar[str] = "subscribe"
    characters: CharacterSelection = "all"
    rate_divisor: int = 1
    encoding: Encoding = Encoding.Q16
    k: int | None = None
    world_positions: bool = False
    request_id: RequestId | None = None
    channels: tuple[str, ...] = ("body",)

    @property
    def body(self) -> bool:
        return "body" in self.channels

    @property
    def face(self) -> bool:
        return "face" in self.channels

    def to_dict(self) -> dict[str, Any]:
        d = _head(self)
        d["characters"] = _selection_to_wire(self.characters)
        d["rate_divisor"] = self.rate_divisor
        d["encoding"] = self.encoding.value
        if self.k is not None:
            d["k"] = self.k
        d["world_positions"] = self.world_positions
        if self.channels != ("body",):
            d["channels"] = list(self.channels)
        return d


@dataclass(frozen=True)
class Unsubscribe:
    """Stop one subscription, or all of this connection's when ``subscription`` is None."""

    type: ClassVar[str] = "unsubscribe"
    subscription: int | None = None
    request_id: RequestId | None = None

    def to_dict(self) -> dict[str, Any]:
        d = _head(self)
        if self.subscription is not None:
            d["subscription"] = self.subscription
        return d


@dataclass(frozen=True)
class Ping:
    """Latency probe; the server answers ``pong`` echoing ``id`` and ``client_time``."""

    type: ClassVar[str] = "ping"
    id: RequestId | None = None
    client_time: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return _opt({"type": self.type, "id": self.id, "client_time": self.client_time})


@dataclass(frozen=True)
class Pong:
    """Answer to a server ``ping``, echoing its ``id`` and ``server_time``."""

    type: ClassVar[str] = "pong"
    id: RequestId | None = None
    server_time: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return _opt({"type": self.type, "id": self.id, "server_time": self.server_time})


@dataclass(frozen=True)
class Bml:
    """A BML block, as BML 1.0 XML text (``xml``) or as its JSON form (``block``).

    ``character`` may be omitted when the XML's ``characterId`` names it. Feedback comes
    back as ``feedback`` messages in ``feedback_format`` ("json" or "xml").
    """

    type: ClassVar[str] = "bml"
    xml: str | None = None
    block: dict[str, Any] | None = field(default=None, hash=False)
    character: str | None = None
    feedback_format: Literal["json", "xml"] = "json"
    request_id: RequestId | None = None

    def to_dict(self) -> dict[str, Any]:
        d = _head(self)
        d.update(_opt({"character": self.character, "xml": self.xml, "block": self.block}))
        d["feedback_format"] = self.feedback_format
        return d


@dataclass(frozen=True)
class Emotion:
    """Set a character's emotion: exactly one of (evaluation, activation) in [-1, 1]
    (the paper's activation-evaluation disc), ``emotions`` (name -> intensity in [0, 1]),
    or an EmotionML document (``emotionml``).

    :func:`parse_client_message` checks the envelope (``character``, one form, the
    document's text) and leaves the values as sent: they are the server's emotion
    vocabulary and ranges, which it checks as it checks a REST body (``invalid_emotion``).
    """

    type: ClassVar[str] = "emotion"
    character: str
    evaluation: float | None = None
    activation: float | None = None
    emotions: dict[str, float] | None = field(default=None, hash=False)
    emotionml: str | None = None
    request_id: RequestId | None = None

    def to_dict(self) -> dict[str, Any]:
        d = _head(self)
        d["character"] = self.character
        d.update(
            _opt(
                {
                    "evaluation": self.evaluation,
                    "activation": self.activation,
                    "emotions": self.emotions,
                    "emotionml": self.emotionml,
                }
            )
        )
        return d


ClientMessage = Subscribe | Unsubscribe | Ping | Pong | Bml | Emotion
CLIENT_MESSAGE_TYPES: tuple[str, ...] = (
    "subscribe",
    "unsubscribe",
    "ping",
    "pong",
    "bml",
    "emotion",
)


def _head(m: Any) -> dict[str, Any]:
    d: dict[str, Any] = {"type": m.type}
    if m.request_id is not None:
        d["request_id"] = m.request_id
    return d


def _opt(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


@overload
def encode_client_message(msg: ClientMessage, fmt: Literal["json"] = "json") -> str: ...
@overload
def encode_client_message(msg: ClientMessage, fmt: Literal["msgpack"]) -> bytes: ...
@overload
def encode_client_message(msg: ClientMessage, fmt: Format) -> str | bytes: ...
def encode_client_message(msg: ClientMessage, fmt: Format = "json") -> str | bytes:
    """The wire form of a client message: JSON text (default) or msgpack bytes."""
    return dump_object(msg.to_dict(), fmt)


class _Fields:
    """Typed field access with errors that name ``type.field``."""

    def __init__(self, d: dict[str, Any], mtype: str, request_id: RequestId | None):
        self.d = d
        self.mtype = mtype
        self.rid = request_id

    def fail(
        self, name: str, what: str, code: ErrorCode = ErrorCode.INVALID_FIELD
    ) -> ProtocolError:
        return ProtocolError(code, f"{self.mtype}.{name} {what}", self.rid)

    def has(self, name: str) -> bool:
        return self.d.get(name) is not None

    def raw(self, name: str, required: bool) -> Any:
        v = self.d.get(name)
        if v is None and required:
            raise self.fail(name, "is required", ErrorCode.MISSING_FIELD)
        return v

    def get_int(self, name: str, lo: int, hi: int, default: int | None = None) -> int | None:
        v = self.raw(name, False)
        if v is None:
            return default
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise self.fail(name, f"must be an integer in {lo}..{hi}, got {_show(v)}")
        return v

    def get_num(self, name: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
        v = self.raw(name, False)
        if v is None:
            return None
        try:
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        except OverflowError:  # an integer beyond float range
            ok = False
        if not ok:
            raise self.fail(name, f"must be a finite number, got {_show(v)}")
        if not lo <= v <= hi:
            raise self.fail(name, f"must lie in [{lo:g}, {hi:g}], got {v:g}")
        return float(v)

    def req_num(self, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
        self.raw(name, True)
        v = self.get_num(name, lo, hi)
        assert v is not None
        return v

    def get_str(self, name: str, max_len: int, required: bool = False) -> str | None:
        v = self.raw(name, required)
        if v is None:
            return None
        if not isinstance(v, str) or not v:
            raise self.fail(name, f"must be a non-empty string, got {_show(v)}")
        if len(v) > max_len:
            raise self.fail(name, f"must be at most {max_len} characters, got {len(v)}")
        return v

    def get_bool(self, name: str, default: bool) -> bool:
        v = self.raw(name, False)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise self.fail(name, f"must be true or false, got {_show(v)}")
        return v

    def choice(self, name: str, options: tuple[str, ...], default: str) -> str:
        v = self.raw(name, False)
        if v is None:
            return default
        if v not in options:
            raise self.fail(name, f"must be one of {', '.join(map(repr, options))}, got {_show(v)}")
        return str(v)

    def ident(self, name: str, required: bool) -> RequestId | None:
        v = self.raw(name, required)
        if v is None:
            return None
        if isinstance(v, int) and not isinstance(v, bool) and -(2**63) <= v < 2**63:
            return v
        if isinstance(v, str) and 0 < len(v) <= MAX_ID_LENGTH:
            return v
        raise self.fail(
            name, f"must be a string of 1..{MAX_ID_LENGTH} characters or a 64-bit integer"
        )


def _show(v: Any) -> str:
    s = (
        repr(v)
        if isinstance(v, str)
        else type(v).__name__
        if isinstance(v, dict | list)
        else str(v)
    )
    return s if len(s) <= 40 else s[:37] + "..."


def parse_client_message(data: Data, *, max_bytes: int = MAX_MESSAGE_BYTES) -> ClientMessage:
    """Parse and validate one client control message.

    ``data`` is a WebSocket text message (JSON) or binary message (msgpack map). Raises
    :class:`ProtocolError` (and nothing else) with a precise message; its ``request_id``
    is set when the message had a readable one.
    """
    d = load_object(data, max_bytes)
    rid_f = _Fields(d, "message", None)
    rid = rid_f.ident("request_id", False)
    mtype = d.get("type")
    if mtype is None:
        raise ProtocolError(ErrorCode.MISSING_FIELD, "message.type is required", rid)
    if not isinstance(mtype, str):
        raise ProtocolError(ErrorCode.INVALID_FIELD, "message.type must be a string", rid)
    f = _Fields(d, mtype, rid)
    parser = _PARSERS.get(mtype)
    if parser is None:
        raise ProtocolError(
            ErrorCode.UNKNOWN_TYPE,
            f"unknown message type {_show(mtype)}; clients may send "
            + ", ".join(CLIENT_MESSAGE_TYPES),
            rid,
        )
    return parser(f)


def _parse_selection(f: _Fields) -> CharacterSelection:
    v = f.raw("characters", False)
    if v is None or v == "all":
        return "all"
    if isinstance(v, list):
        if not 1 <= len(v) <= MAX_SUBSCRIBE_IDS:
            raise f.fail("characters", f"must list 1..{MAX_SUBSCRIBE_IDS} ids, got {len(v)}")
        for i, x in enumerate(v):
            if not isinstance(x, str) or not 0 < len(x) <= MAX_ID_LENGTH:
                raise f.fail(f"characters[{i}]", f"must be an id of 1..{MAX_ID_LENGTH} characters")
        return tuple(v)
    if isinstance(v, dict) and len(v) == 1 and isinstance(v.get("region"), dict):
        g = _Fields(v["region"], f"{f.mtype}.characters.region", f.rid)
        x = g.req_num("x", -FLOOR_EXTENT, FLOOR_EXTENT)
        z = g.req_num("z", -FLOOR_EXTENT, FLOOR_EXTENT)
        return Region(x, z, g.req_num("radius", 0.0, MAX_REGION_RADIUS))
    if isinstance(v, dict) and len(v) == 1 and isinstance(v.get("box"), dict):
        g = _Fields(v["box"], f"{f.mtype}.characters.box", f.rid)
        lo, hi = -FLOOR_EXTENT, FLOOR_EXTENT
        box = Box(*(g.req_num(n, lo, hi) for n in ("min_x", "min_z", "max_x", "max_z")))
        if box.min_x > box.max_x or box.min_z > box.max_z:
            raise f.fail("characters.box", "must have min_x <= max_x and min_z <= max_z")
        return box
    raise f.fail(
        "characters",
        'must be "all", a list of ids, {"region": {x, z, radius}} or '
        '{"box": {min_x, min_z, max_x, max_z}}',
    )


def _parse_subscribe(f: _Fields) -> Subscribe:
    enc = Encoding(f.choice("encoding", tuple(e.value for e in Encoding), Encoding.Q16.value))
    k = f.get_int("k", 1, MAX_PCA_K)
    if k is not None and enc is not Encoding.PCA:
        raise f.fail("k", f"applies only to encoding 'pca', not {enc.value!r}")
    divisor = f.get_int("rate_divisor", 1, MAX_RATE_DIVISOR, 1)
    assert divisor is not None
    return Subscribe(
        characters=_parse_selection(f),
        rate_divisor=divisor,
        encoding=enc,
        k=k,
        world_positions=f.get_bool("world_positions", False),
        request_id=f.rid,
        channels=_parse_channels(f),
    )


def _parse_channels(f: _Fields) -> tuple[str, ...]:
    v = f.raw("channels", False)
    if v is None:
        return ("body",)
    if not isinstance(v, list) or not v or not all(isinstance(c, str) for c in v):
        raise f.fail("channels", f"must be a non-empty list of {', '.join(CHANNELS)}")
    bad = [c for c in v if c not in CHANNELS]
    if bad or len(set(v)) != len(v):
        raise f.fail("channels", f"must name each of {', '.join(CHANNELS)} at most once, got "
                     f"{v!r}"[:200])  # fmt: skip
    return tuple(c for c in CHANNELS if c in v)


def _parse_unsubscribe(f: _Fields) -> Unsubscribe:
    return Unsubscribe(subscription=f.get_int("subscription", 0, 0xFFFF), request_id=f.rid)


def _parse_ping(f: _Fields) -> Ping:
    t = f.get_num("client_time", -MAX_CLOCK, MAX_CLOCK)
    return Ping(id=f.ident("id", False), client_time=t)


def _parse_pong(f: _Fields) -> Pong:
    t = f.get_num("server_time", -MAX_CLOCK, MAX_CLOCK)
    return Pong(id=f.ident("id", False), server_time=t)


def _parse_bml(f: _Fields) -> Bml:
    xml = f.get_str("xml", MAX_BML_BYTES)
    block = f.raw("block", False)
    if (xml is None) == (block is None):
        raise f.fail(
            "xml", "or bml.block: exactly one of the two is required", ErrorCode.MISSING_FIELD
        )
    if block is not None:
        if not isinstance(block, dict):
            raise f.fail("block", "must be an object (the JSON form of a BML block)")
        check_json_value(block, "bml.block", 1)
    character = f.get_str("character", MAX_ID_LENGTH)
    fmt = f.choice("feedback_format", ("json", "xml"), "json")
    return Bml(
        xml=xml,
        block=block,
        character=character,
        feedback_format="xml" if fmt == "xml" else "json",
        request_id=f.rid,
    )


def _parse_emotion(f: _Fields) -> Emotion:
    character = f.get_str("character", MAX_ID_LENGTH, required=True)
    assert character is not None
    emotionml = f.get_str("emotionml", MAX_BML_BYTES)
    values = [name for name in ("evaluation", "activation", "emotions") if f.has(name)]
    if emotionml is not None:
        if values:
            raise f.fail("emotionml", f"and emotion.{values[0]} exclude each other: give one form")
        return Emotion(character, emotionml=emotionml, request_id=f.rid)
    if not values:
        raise f.fail(
            "evaluation",
            "and emotion.activation, emotion.emotions or emotion.emotionml: one form is required",
            ErrorCode.MISSING_FIELD,
        )
    # The values as sent: the server checks them, as it checks a REST body (SPEC.md, 5.2).
    return Emotion(
        character,
        evaluation=f.raw("evaluation", False),
        activation=f.raw("activation", False),
        emotions=f.raw("emotions", False),
        request_id=f.rid,
    )


_PARSERS: dict[str, Callable[[_Fields], ClientMessage]] = {
    "subscribe": _parse_subscribe,
    "unsubscribe": _parse_unsubscribe,
    "ping": _parse_ping,
    "pong": _parse_pong,
    "bml": _parse_bml,
    "emotion": _parse_emotion,
}
