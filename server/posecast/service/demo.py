"""The demo crowd: characters with different profiles and emotions spread on the floor,
some of them gesturing on a schedule, so a newcomer sees the server alive."""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass

import numpy as np

from posecast.engine.idle.profile import PRESETS

from ..formats.bml import parse_bml_json
from .host import CharacterSpec
from .state import ServiceState

log = logging.getLogger("posecast.demo")

NAMES = (
    "Ada",
    "Bruno",
    "Chloe",
    "Dmitri",
    "Esther",
    "Farid",
    "Greta",
    "Hiro",
    "Ines",
    "Jonas",
    "Kemal",
    "Lena",
    "Marek",
    "Nadia",
    "Oscar",
    "Priya",
    "Quentin",
    "Rosa",
    "Sami",
    "Tove",
)
#: Row spacing and character spacing on the floor, metres.
SPACING = 1.3
#: Seconds between two scheduled gestures of the demo.
GESTURE_PERIOD = 2.5
#: Lexemes the demo uses, when the lexicon has them ("conversation": ACCAD's recorded
#: conversation gestures in the built-in database).
DEMO_LEXEMES = ("wave", "beat", "conversation", "nod", "shrug", "offer", "point", "bow",
                "beckon", "shake")  # fmt: skip


@dataclass(frozen=True)
class DemoCharacter:
    spec: CharacterSpec
    gestures: bool


def demo_crowd(n: int, seed: int = 0) -> list[DemoCharacter]:
    """``n`` characters in rows of up to 6 (a square of rows of ceil(sqrt(n)) beyond 36
    characters, so that a big crowd is not a long column) facing +Z (towards the default
    camera), centred on the origin; profiles cycle through the presets; emotions spread
    around the activation-evaluation disc; every other character gestures."""
    presets = list(PRESETS)
    per_row = min(6, max(1, n)) if n <= 36 else math.ceil(math.sqrt(n))
    rows = math.ceil(n / per_row)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        r, c = divmod(i, per_row)
        in_row = min(per_row, n - r * per_row)
        x = (c - (in_row - 1) / 2) * SPACING + (0.35 * SPACING if r % 2 else 0.0)
        z = ((rows - 1) / 2 - r) * SPACING
        angle = 2 * math.pi * i / max(n, 1)
        radius = 0.35 + 0.5 * ((i * 7) % 5) / 4
        emotion = (round(radius * math.cos(angle), 3), round(radius * math.sin(angle), 3))
        heading = float(rng.uniform(-0.35, 0.35))
        name = NAMES[i % len(NAMES)] + ("" if i < len(NAMES) else f" {i // len(NAMES) + 1}")
        spec = CharacterSpec(
            id=f"demo{i + 1:02d}",
            name=name,
            profile=PRESETS[presets[i % len(presets)]],
            emotion=emotion,
            position=(round(x, 3), 0.0, round(z, 3)),
            heading=heading,
        )
        out.append(DemoCharacter(spec, gestures=i % 2 == 0))
    return out


async def start_demo(state: ServiceState, n: int, gestures: bool = True, add: bool = True) -> None:
    """Add the demo crowd (before the first client connects) and start its gestures.

    ``add`` False (a server whose state was restored): the demo characters are not added
    again (those deleted stay deleted, those changed keep their changes); the gestures go
    to the ones that are still there."""
    crowd = demo_crowd(n, state.settings.seed)
    futures = []
    for d in crowd if add else ():
        rec = state.roster.reserve(d.spec)
        futures.append((rec, state.host.add_character(d.spec)))
    for rec, fut in futures:
        rec.index = await fut
        rec.created_tick = state.host.tick
    if gestures and state.realizer is not None:
        ids = [d.spec.id for d in crowd if d.gestures]
        lexemes = [lx for lx in DEMO_LEXEMES if lx in state.control.lexemes]
        if ids and lexemes:
            state.spawn(_gesture_loop(state, ids, lexemes))


async def _gesture_loop(state: ServiceState, ids: list[str], lexemes: list[str]) -> None:
    """Every ``GESTURE_PERIOD`` seconds, one of the gesturing characters performs the next
    lexeme of the list (characters deleted meanwhile are skipped)."""
    n = 0
    while True:
        await asyncio.sleep(GESTURE_PERIOD)
        char = ids[n % len(ids)]
        lexeme = lexemes[(n // len(ids) + n) % len(lexemes)]
        n += 1
        if char not in state.roster.records or state.durable.draining:
            continue
        kind = "head" if lexeme in ("nod", "shake", "tilt") else "gesture"
        block = parse_bml_json(
            {"id": f"demo{n}", "behaviors": [{"type": kind, "id": "b1", "lexeme": lexeme}]}
        )
        try:
            state.control.submit_bml(block, [char], on_done=_log_failure)
        except Exception:  # the demo must never take the server down
            log.exception("demo gesture failed")


def _log_failure(result: object, error: BaseException | None) -> None:
    if error is not None:
        log.warning("demo gesture failed: %s", error)
