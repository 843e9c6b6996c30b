"""``posecast realize``: play BML on characters offline; write BVH and the feedback."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np


def register(sub: Any) -> None:
    p = sub.add_parser(
        "realize",
        help="play BML blocks on idle characters offline; write BVH and feedback",
        description="Play BML 1.0 blocks (XML or JSON files) on characters over the idle "
        "engine and write one BVH per character (canonical skeleton) and the feedback "
        "events (one per line: JSON, or BML 1.0 feedback XML). Characters are the blocks' "
        "characterIds (side by side, 1.5 m apart, facing +Z), or 'agent' for blocks that "
        "name none. Named scene points (--point, --scene) are gaze and pointing targets.",
    )
    p.add_argument("--database", default=None, help="database file (default: built-in)")
    p.add_argument(
        "--bml",
        action="append",
        required=True,
        metavar="FILE",
        help="a BML block (XML or JSON); repeat for several, submitted in order",
    )
    p.add_argument(
        "--at",
        action="append",
        type=float,
        default=None,
        metavar="SECONDS",
        help="submit time of each --bml (default 0 for all)",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="simulated seconds (default: until the last block ends, plus 1 s)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the simulation")
    p.add_argument("--tick-rate", type=float, default=30.0, help="ticks per second")
    p.add_argument("--bvh-out", default=None, metavar="DIR", help="folder for <character>.bvh")
    p.add_argument(
        "--feedback-out",
        default=None,
        metavar="FILE",
        help="feedback events, one per line ('-': stdout)",
    )
    p.add_argument(
        "--feedback-format",
        choices=("json", "xml"),
        default="json",
        help="feedback as JSON objects (default) or BML 1.0 feedback XML elements",
    )
    p.add_argument(
        "--point",
        action="append",
        default=[],
        metavar="NAME=x,y,z",
        help="a named scene point (metres, Y up) for gaze and pointing targets; repeatable",
    )
    p.add_argument(
        "--scene",
        default=None,
        metavar="FILE",
        help='named scene points as JSON: {"points": {"door": [x, y, z], ...}} (--point '
        "entries override it)",
    )
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"posecast realize: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from posecast.engine.core.skeleton import CANONICAL
    from posecast.engine.gesture.realizer import Realizer
    from posecast.engine.simulation import Simulation
    from posecast.formats.database import DatabaseError

    from ..formats.bml import BMLError, parse_bml
    from ..formats.bmlfeedback import feedback_to_json, feedback_to_xml
    from ..formats.bvh import write_bvh
    from ..formats.database import open_database
    from ..formats.scene import SceneError, load_scene, parse_point

    points: dict[str, tuple[float, float, float]] = {}
    try:
        if args.scene is not None:
            points.update(load_scene(args.scene))
        for text in args.point:
            name, pos = parse_point(text)
            points[name] = pos
    except SceneError as e:
        return _fail(str(e))
    at = args.at or [0.0] * len(args.bml)
    if len(at) != len(args.bml):
        return _fail(f"give --at once per --bml ({len(args.bml)}), or not at all")
    if not all(math.isfinite(t) and 0 <= t <= 1e6 for t in at) or (
        args.seconds is not None and not (math.isfinite(args.seconds) and 0 < args.seconds <= 1e6)
    ):
        return _fail("--at must be in [0, 1e6] seconds and --seconds in (0, 1e6]")
    blocks = []
    for f in args.bml:
        try:
            blocks.append(parse_bml(Path(f).read_bytes()))
        except OSError as e:
            return _fail(f"{f}: {e.strerror or e}")
        except BMLError as e:
            return _fail(f"{f}: {e}")
    try:
        db = open_database(args.database)
        sim = Simulation(db, tick_rate=args.tick_rate, seed=args.seed)
    except (ValueError, DatabaseError) as e:
        return _fail(str(e))
    chars = list(dict.fromkeys(c for b in blocks for c in b.character_ids)) or ["agent"]
    if any(not b.character_ids for b in blocks) and "agent" not in chars:
        chars.append("agent")
    for i, c in enumerate(chars):
        sim.add_character(c, position=(1.5 * i, 0.0, 0.0))
    realizer = Realizer(sim, seed=args.seed)
    for name, pos in points.items():
        realizer.set_point(name, pos)
    sim.layers.append(realizer)
    rate = sim.tick_rate
    due = sorted(((round(t * rate), i) for i, t in enumerate(at)), key=lambda x: x)
    events: list[Any] = []
    ends = []
    ticks = None if args.seconds is None else round(args.seconds * rate)
    frames: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {c: [] for c in chars}
    k = 0
    while True:
        while k < len(due) and due[k][0] <= sim.tick:
            blk = blocks[due[k][1]]
            res = realizer.submit(blk, character_id=None if blk.character_ids else "agent")
            if res.accepted:
                ends.append(max((p.global_end or 0.0 for p in res.predictions), default=0.0))
            k += 1
        if ticks is not None and sim.tick >= ticks:
            break
        if ticks is None and k == len(due) and sim.tick >= round((max(ends, default=0) + 1) * rate):
            break
        tr = sim.step()
        events += tr.events
        for j, cid in enumerate(tr.ids):
            frames[str(cid)].append((tr.poses.root_pos[j], tr.poses.rotations[j]))
    if args.bvh_out:
        out = Path(args.bvh_out)
        out.mkdir(parents=True, exist_ok=True)
        for c, fr in frames.items():
            write_bvh(out / f"{c}.bvh", list(CANONICAL.names), CANONICAL.parents,
                      CANONICAL.offsets, CANONICAL.end_offsets, rate,
                      np.stack([f[0] for f in fr]), np.stack([f[1] for f in fr]))  # fmt: skip
    if args.feedback_format == "xml":
        lines = [feedback_to_xml(e) for e in events]
    else:
        lines = [json.dumps(feedback_to_json(e)) for e in events]
    if args.feedback_out == "-":
        print("\n".join(lines))
    elif args.feedback_out:
        Path(args.feedback_out).write_text("\n".join(lines) + ("\n" if lines else ""))
    warnings = sum(1 for e in events if type(e).__name__ == "WarningEvent")
    print(f"realized {len(blocks)} block(s) on {len(chars)} character(s) over {sim.tick} ticks "
          f"({sim.tick / rate:.1f} s): {len(events)} feedback events, {warnings} warning(s)",
          file=sys.stderr)  # fmt: skip
    return 0
