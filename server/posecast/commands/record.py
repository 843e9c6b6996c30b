"""``posecast record``: record characters from a running server's pose stream into a file.

A client: it subscribes to ``/v1/stream`` with exact ``f32`` rotations (the server's own
``POST /v1/recordings`` does the same on the server side), keeps S seconds of frames and
writes the format of the output's suffix: ``.bvh`` (one character), ``.usda``, ``.usdc``
or ``.usd`` (any number; needs usd-core)::

    posecast record --url http://127.0.0.1:8765 --character demo01 --seconds 5 -o wave.usda
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
from pathlib import Path
from typing import Any

from ..formats.take import Take, TakeBuilder, TakeError, export_take, format_of


def register(sub: Any) -> None:
    p = sub.add_parser(
        "record",
        help="record characters from a server's stream to BVH or USD",
        description="Subscribe to a posecast server's pose stream, record characters for a "
        "number of seconds and write them to a file whose suffix gives the format: .bvh "
        "(one character), .usda, .usdc or .usd (any number of characters).",
    )
    p.add_argument("--url", default="http://127.0.0.1:8765", help="server base URL")
    p.add_argument(
        "--key", default=None, help="API key with the stream scope (if the server has keys)"
    )
    p.add_argument(
        "--character",
        action="append",
        metavar="ID",
        help="character id to record (repeatable; default: every character)",
    )
    p.add_argument("--seconds", type=float, required=True, help="length of the take, seconds")
    p.add_argument("--divisor", type=int, default=1, help="record every n-th tick (default 1)")
    p.add_argument(
        "-o", "--output", required=True, metavar="FILE", help="output .bvh/.usda/.usdc/.usd"
    )
    p.set_defaults(func=run)


async def record(
    url: str,
    seconds: float,
    characters: list[str] | None = None,
    key: str | None = None,
    divisor: int = 1,
) -> tuple[Take, int]:
    """Record from the server at ``url``; returns the take and the frames the client
    dropped. Raises ``posecast_client`` errors (connection, unknown characters)."""
    from posecast_client import connect

    client = await connect(url, key)
    try:
        msg = await client.subscribe(characters or "all", encoding="f32", divisor=divisor)
        fps = float(msg.get("frame_rate") or client.hello["tick_rate"] / divisor)
        builder = TakeBuilder(fps, characters, divisor)
        target = max(1, round(seconds * fps))
        async for frame in client.frames(timeout=max(10.0, 5.0 / fps)):
            for i, c in zip(frame.indices.tolist(), frame.ids, strict=True):
                if c is not None and c not in builder.names:
                    builder.names[c] = client.table.entries[i].name
            d = frame.decoded
            builder.add(d.frame_number, frame.ids, d.root_positions, d.rotations_wxyz(), d.valid)
            if builder.num_frames >= target:
                break
        return builder.build(), client.frames_dropped
    finally:
        await client.close()


def check_output(path: Path) -> str | None:
    """Why the take could not be written to ``path`` (checked before recording), or None."""
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        return f"-o {path}: is a directory"
    if not parent.is_dir():
        return f"-o {path}: the directory {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"-o {path}: the directory {parent} is not writable"
    if path.exists() and not os.access(path, os.W_OK):
        return f"-o {path}: the file exists and is not writable"
    return None


def run(args: argparse.Namespace) -> int:
    def fail(msg: str) -> int:
        print(f"posecast record: error: {msg}", file=sys.stderr)
        return 1

    try:
        fmt = format_of(args.output)
    except TakeError as e:
        return fail(str(e))
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 3600):
        return fail(f"--seconds must be in (0, 3600], got {args.seconds}")
    if not 1 <= args.divisor <= 120:
        return fail(f"--divisor must be in 1..120, got {args.divisor}")
    if fmt == "bvh" and (args.character is None or len(args.character) != 1):
        return fail("a .bvh file holds one character: give exactly one --character")
    problem = check_output(Path(args.output))
    if problem is not None:  # before recording, not after the whole take
        return fail(problem)
    from posecast_client import Disconnected, ServerError

    try:
        take, dropped = asyncio.run(
            record(args.url, args.seconds, args.character, args.key, args.divisor)
        )
        export_take(take, args.output, args.character)
    except (ServerError, Disconnected, TakeError, ValueError, OSError, TimeoutError) as e:
        return fail(f"{type(e).__name__}: {e}")
    missed = int((~take.valid).sum())
    print(
        f"posecast record: {take.num_frames} frames ({take.seconds:.2f} s at {take.fps:g} fps) "
        f"of {len(take.ids)} character(s) -> {args.output}"
        + (f"; {dropped} frames dropped, {missed} character-frames held" if missed else "")
    )
    return 0
