"""``/v1/vmc``: the VMC (OSC over UDP) senders, added and removed at run time (admin scope;
``service.vmc_sender`` keeps the senders)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response

from ..errors import error_responses
from ..vmc_sender import VmcSenders, VmcTarget, VmcTargetIn
from .deps import AdminDep, State

router = APIRouter(tags=["vmc"])


async def senders_of(request: Request) -> VmcSenders:
    """The app's :class:`VmcSenders` (``app.state.vmc``, set by ``create_app``)."""
    s: VmcSenders = request.app.state.vmc
    return s


#: A route parameter that receives the app's VMC senders.
Senders = Annotated[VmcSenders, Depends(senders_of)]


@router.get("/v1/vmc", dependencies=[AdminDep], responses=error_responses(401, 403, 429))
def list_senders(vmc: Senders) -> list[dict[str, Any]]:
    """The VMC senders and their counters."""
    return [s.public() for s in vmc.items.values()]


@router.post(
    "/v1/vmc",
    status_code=201,
    dependencies=[AdminDep],
    responses=error_responses(401, 403, 404, 422, 429),
)
async def add_sender(body: VmcTargetIn, st: State, vmc: Senders) -> dict[str, Any]:
    """Send a character's pose as VMC (OSC over UDP) to ``host:port``."""
    st.require_character(body.character)  # 404 unknown_character
    sender = await vmc.add(st, VmcTarget(body.host, body.port, body.character), save=True)
    return sender.public()


@router.delete(
    "/v1/vmc/{sender_id}",
    status_code=204,
    dependencies=[AdminDep],
    responses=error_responses(401, 403, 404, 429),
)
async def delete_sender(sender_id: str, vmc: Senders) -> Response:
    await vmc.remove(sender_id)
    return Response(status_code=204)
