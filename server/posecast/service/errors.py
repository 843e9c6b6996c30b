"""REST errors: one JSON shape, ``{"error": {"code": ..., "message": ...}}``, for every
failure, including FastAPI's own (validation, unknown route, wrong method)."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from posecast_protocol.errors import ErrorCode

from .metrics import Metrics

log = logging.getLogger("posecast.api")


class ApiError(Exception):
    """An error answered to a REST client.

    Args:
        status: the HTTP status.
        code: a stable machine-readable code, one of the protocol's (SPEC.md, section 6).
        message: a precise explanation naming the offending field or limit.
        headers: extra response headers (``WWW-Authenticate``, ``Retry-After``).
    """

    def __init__(
        self, status: int, code: ErrorCode, message: str, headers: Mapping[str, str] | None = None
    ) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.headers = dict(headers or {})


def error_body(code: ErrorCode, message: str, **extra: Any) -> dict[str, Any]:
    return {"error": {"code": code.value, "message": message, **extra}}


#: The shape of every error answer, for the OpenAPI page.
ERROR_SCHEMA = {
    "type": "object",
    "properties": {
        "error": {
            "type": "object",
            "properties": {"code": {"type": "string"}, "message": {"type": "string"}},
            "required": ["code", "message"],
        }
    },
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the given error statuses."""
    text = {
        400: "Malformed input",
        401: "Missing or unknown API key",
        403: "Key lacks the scope",
        404: "Unknown character",
        409: "Conflict with the server's state",
        413: "Body too large",
        415: "Unsupported content type",
        422: "Invalid field",
        429: "Rate limited",
        503: "Engine unavailable",
    }
    return {
        s: {
            "description": text.get(s, "Error"),
            "content": {"application/json": {"schema": ERROR_SCHEMA}},
        }
        for s in statuses
    }


def _loc(loc: Sequence[Any]) -> str:
    # "body" and the tags of union members (models.TAG, "~...") are not fields
    parts = [str(p) for p in loc if p != "body" and not str(p).startswith("~")]
    return ".".join(parts) or "body"


def describe_validation(errors: Sequence[Mapping[str, Any]]) -> str:
    """One line per pydantic error: ``field.path: message``."""
    lines = []
    for e in errors[:10]:
        got = ""
        v = e.get("input")
        secret = any("key" in str(p) for p in e.get("loc", ()))  # never echo API keys
        if isinstance(v, str | int | float | bool) and e.get("type") != "missing" and not secret:
            shown = repr(v) if len(repr(v)) <= 40 else repr(v)[:37] + "..."
            got = f", got {shown}"
        lines.append(f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}{got}")
    if len(errors) > 10:
        lines.append(f"... and {len(errors) - 10} more")
    return "; ".join(lines)


def install_error_handlers(app: FastAPI, metrics: Metrics) -> None:
    """Answer every error in the one JSON shape, and count it."""

    def answer(
        status: int, code: ErrorCode, message: str, headers: Mapping[str, str] | None = None
    ) -> JSONResponse:
        metrics.errors.inc(1.0, code.value)
        return JSONResponse(error_body(code, message), status_code=status, headers=headers)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return answer(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        if any(e.get("type") == "json_invalid" for e in errors):
            detail = next(e for e in errors if e.get("type") == "json_invalid")
            ctx = detail.get("ctx") or {}
            message = f"invalid JSON: {ctx.get('error', detail['msg'])}"
            return answer(400, ErrorCode.MALFORMED_JSON, message)
        return answer(422, ErrorCode.INVALID_FIELD, describe_validation(errors))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == "There was an error parsing the body":
            cause = exc.__cause__  # FastAPI's wrapper of what the JSON parser raised
            why = "nested too deeply" if isinstance(cause, RecursionError) else str(cause)
            return answer(400, ErrorCode.MALFORMED_JSON, f"invalid JSON: {why}")
        codes = {404: ErrorCode.NOT_FOUND, 405: ErrorCode.METHOD_NOT_ALLOWED}
        msg = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and msg == "Not Found":
            msg = f"no such endpoint: {request.method} {request.url.path}"
        if exc.status_code == 405:
            msg = f"{request.method} is not allowed on {request.url.path}"
        return answer(
            exc.status_code,
            codes.get(exc.status_code, ErrorCode.HTTP_ERROR),
            msg,
            getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        if isinstance(exc, RecursionError):  # a JSON body nested too deeply to parse
            return answer(400, ErrorCode.MALFORMED_JSON, "invalid JSON: nested too deeply")
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return answer(500, ErrorCode.INTERNAL_ERROR, f"the server failed: {type(exc).__name__}")
