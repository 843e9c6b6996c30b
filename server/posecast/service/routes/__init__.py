"""The REST API under ``/v1`` (and ``/metrics``), documented by the OpenAPI page: one
module per resource, each with a module-level ``router``.

========================  =============================================================
``health``                ``GET /v1/health``
``characters``            ``/v1/characters``, ``/v1/characters/{id}``
``bml``                   ``POST /v1/characters/{id}/bml``, ``GET .../bml/{block}``
``emotion``               ``PUT /v1/characters/{id}/emotion``
``reference``             ``/v1/database``, ``/v1/lexicon``, ``/v1/skeleton``, ``/v1/profiles``
``timeline``              ``GET /v1/characters/{id}/timeline`` (``service.timeline`` keeps it)
``whoami``                ``GET /v1/whoami``
``metrics``               ``GET /metrics``
``recordings``            ``/v1/recordings`` (``service.recording`` keeps them)
``vmc``                   ``/v1/vmc`` (``service.vmc_sender`` keeps the senders)
``scene``                 ``/v1/scene/points`` (named BML targets)
========================  =============================================================

``deps`` holds what they share: the app's state as a dependency (``State``), the key and
scope check (``StreamDep``, ``ControlDep``, ``AdminDep``), waiting on the engine.
"""

from __future__ import annotations

from fastapi import APIRouter

from . import (
    bml,
    characters,
    emotion,
    health,
    metrics,
    recordings,
    reference,
    scene,
    timeline,
    vmc,
    whoami,
)

#: Every router, in the order of the OpenAPI page.
ROUTERS: tuple[APIRouter, ...] = (
    health.router,
    whoami.router,
    characters.router,
    timeline.router,
    bml.router,
    emotion.router,
    reference.router,
    metrics.router,
    recordings.router,
    vmc.router,
    scene.router,
)
