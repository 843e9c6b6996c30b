"""The one exception the protocol raises on bad input, and its error codes.

Every parser and decoder of this package fails only with :class:`ProtocolError`; its
``code`` is one of :class:`ErrorCode` and is what the server puts in an ``error``
message (SPEC.md, "Error codes"). Encoders, which the server calls with its own arrays,
raise ``ValueError`` for arrays of the wrong shape: those are programming errors, not
bad input from the network.
"""

from __future__ import annotations

from enum import StrEnum


class ErrorCode(StrEnum):
    """Every code the server sends: in ``error`` and ``bye`` messages, ``warning`` messages
    and REST error bodies (``{"error": {"code", "message"}}``). SPEC.md, section 6, lists
    each with its meaning and where it occurs (``tests/protocol/test_error_codes.py``
    checks that it lists them all, and that the server sends no code outside this enum).
    """

    # Malformed input, detected by this package.
    MALFORMED_JSON = "malformed_json"
    MALFORMED_MSGPACK = "malformed_msgpack"
    MALFORMED_FRAME = "malformed_frame"
    MESSAGE_TOO_LARGE = "message_too_large"
    NOT_AN_OBJECT = "not_an_object"
    MISSING_FIELD = "missing_field"
    INVALID_FIELD = "invalid_field"
    UNKNOWN_TYPE = "unknown_type"
    UNSUPPORTED_VERSION = "unsupported_version"
    PCA_BASIS_MISSING = "pca_basis_missing"
    # Detected by the server when it acts on a well-formed message.
    UNKNOWN_CHARACTER = "unknown_character"
    UNKNOWN_SUBSCRIPTION = "unknown_subscription"
    UNKNOWN_LEXEME = "unknown_lexeme"
    TOO_MANY_SUBSCRIPTIONS = "too_many_subscriptions"
    LIMIT_EXCEEDED = "limit_exceeded"
    RATE_LIMITED = "rate_limited"
    UNAUTHORIZED = "unauthorized"
    FORBIDDEN = "forbidden"
    INVALID_BML = "invalid_bml"
    INVALID_EMOTION = "invalid_emotion"
    INVALID_REQUEST = "invalid_request"
    UNKNOWN_BLOCK = "unknown_block"
    ALREADY_EXISTS = "already_exists"
    BML_UNAVAILABLE = "bml_unavailable"
    ENGINE_UNAVAILABLE = "engine_unavailable"
    INTERNAL_ERROR = "internal_error"
    # Detected by the server's REST API only.
    UNKNOWN_RECORDING = "unknown_recording"
    RECORDING_IN_PROGRESS = "recording_in_progress"
    RECORDING_FAILED = "recording_failed"
    UNKNOWN_VMC_SENDER = "unknown_vmc_sender"
    USD_UNAVAILABLE = "usd_unavailable"
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"
    BODY_TOO_LARGE = "body_too_large"
    NOT_FOUND = "not_found"
    METHOD_NOT_ALLOWED = "method_not_allowed"
    HTTP_ERROR = "http_error"
    # Reasons of a ``bye`` message.
    SHUTTING_DOWN = "shutting_down"
    TOO_SLOW = "too_slow"
    POLICY = "policy"
    # Codes of a ``warning`` message.
    FRAMES_DROPPED = "frames_dropped"
    CHARACTER_RESET = "character_reset"


class ProtocolError(Exception):
    """Bad input: a message that cannot be decoded or does not follow SPEC.md.

    Attributes:
        code: what kind of error (an :class:`ErrorCode`).
        message: a precise human-readable explanation naming the offending field.
        request_id: the ``request_id`` of the offending message when it could be read.
    """

    def __init__(self, code: ErrorCode, message: str, request_id: str | int | None = None):
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id

    def to_message(self) -> dict[str, object]:
        """The ``error`` message that reports this error to the peer."""
        msg: dict[str, object] = {"type": "error", "code": self.code.value, "message": self.message}
        if self.request_id is not None:
            msg["request_id"] = self.request_id
        return msg
