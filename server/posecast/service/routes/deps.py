"""What the route modules share: the app's state, the key check, waiting on the engine,
and reading bodies by content type (FastAPI dependencies and helpers)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Request

from posecast_protocol.errors import ErrorCode, ProtocolError
from posecast_protocol.limits import MAX_BML_BYTES
from posecast_protocol.wire import check_json_value

from ..auth import AuthError, Principal
from ..control import engine_error
from ..errors import ApiError
from ..host import EngineStopped
from ..settings import Scope
from ..state import ServiceState

T = TypeVar("T")

#: How long a request waits for the tick that applies it before answering 503.
ENGINE_TIMEOUT = 10.0


def state_of(request: Request) -> ServiceState:
    """The app's :class:`ServiceState` (set by the lifespan of ``create_app``)."""
    st: ServiceState = request.app.state.posecast
    return st


async def _state(request: Request) -> ServiceState:
    # (a coroutine: FastAPI runs a plain function dependency in its thread pool, a thread
    # hop on every request for nothing)
    return state_of(request)


#: A route parameter that receives the app's state.
State = Annotated[ServiceState, Depends(_state)]


def need(scope: Scope | None) -> Callable[[Request], Awaitable[Principal]]:
    """A dependency: the request's principal, checked for ``scope`` and rate limited (a
    coroutine that never suspends: it runs on the event loop, not in a worker thread)."""

    async def dep(request: Request) -> Principal:
        st = state_of(request)
        client = request.client.host if request.client else None
        port = request.client.port if request.client else None
        try:
            principal = st.auth.authenticate(request.headers, None, client, port)
            if scope is not None:
                st.auth.require(principal, scope, f"{request.method} {request.url.path}")
        except AuthError as e:
            raise e.to_api_error() from None
        wait = st.limiter.check(principal.id)
        if wait > 0:
            raise st.limiter.api_error(wait)
        return principal

    return dep


StreamDep = Depends(need(Scope.STREAM))
ControlDep = Depends(need(Scope.CONTROL))
AdminDep = Depends(need(Scope.ADMIN))


async def engine(fut: Awaitable[T]) -> T:
    """Await an engine operation; its failures become REST errors."""
    try:
        async with asyncio.timeout(ENGINE_TIMEOUT):
            return await fut
    except TimeoutError:
        raise ApiError(
            503, ErrorCode.ENGINE_UNAVAILABLE, "the engine did not tick in time"
        ) from None
    except ApiError:
        raise
    except EngineStopped as e:
        raise ApiError(503, ErrorCode.ENGINE_UNAVAILABLE, str(e)) from None
    except Exception as e:
        raise engine_error(e) from None


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


async def document_body(request: Request, what: str) -> bytes:
    """The body of a BML or EmotionML request, at most ``MAX_BML_BYTES`` (the limit the
    sockets put on the same documents; 413 beyond)."""
    raw = await request.body()
    if len(raw) > MAX_BML_BYTES:
        raise ApiError(
            413,
            ErrorCode.BODY_TOO_LARGE,
            f"{what} documents are limited to {MAX_BML_BYTES} bytes (as on the sockets), "
            f"got {len(raw)}",
        )
    return raw


async def json_body(request: Request, what: str = "BML") -> Any:
    """A JSON body (BML or emotion): at most ``MAX_BML_BYTES``, no NaN or Infinity, nested
    at most 32 deep (as control messages, ``posecast_protocol.wire``)."""
    raw = await document_body(request, what)
    try:
        value = json.loads(raw, parse_constant=_no_constant)
    except RecursionError:
        raise ApiError(400, ErrorCode.MALFORMED_JSON, "invalid JSON: nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise ApiError(400, ErrorCode.MALFORMED_JSON, f"invalid JSON: {e}") from None
    try:
        check_json_value(value, "body", 1)
    except ProtocolError as e:
        raise ApiError(422, ErrorCode.INVALID_FIELD, e.message) from None
    return value


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed in JSON")


def unsupported(request: Request, allowed: tuple[str, ...]) -> ApiError:
    got = media_type(request) or "none"
    return ApiError(
        415,
        ErrorCode.UNSUPPORTED_MEDIA_TYPE,
        f"Content-Type {got!r} is not accepted here; use one of: {', '.join(allowed)}",
    )
