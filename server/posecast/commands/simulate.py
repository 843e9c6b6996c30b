"""``posecast simulate``: run the idle engine offline, write BVH and a summary."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from posecast.engine.database.motiondb import Posture
from posecast.engine.idle.crowd import Crowd
from posecast.engine.idle.profile import PRESETS, Profile
from posecast.formats.database import DatabaseError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate idle characters offline; write BVH per character",
        description="Simulate characters with the idle engine and write one BVH per "
        "character (canonical skeleton) and/or a JSON summary.",
    )
    p.add_argument("--database", default=None, help="database file (default: built-in)")
    p.add_argument("--characters", type=int, default=1, help="number of characters")
    p.add_argument("--seconds", type=float, default=30.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=0, help="seed (character i uses seed+i)")
    p.add_argument("--tick-rate", type=float, default=30.0, help="ticks per second")
    p.add_argument("--emotion", default="0,0", help="evaluation,activation in the unit disc")
    p.add_argument(
        "--profile",
        default="default",
        help=f"preset ({', '.join(PRESETS)}) or a JSON object of Profile fields",
    )
    p.add_argument("--lod", type=int, default=0, help="level of detail (>=1: no noise)")
    p.add_argument("--bvh-out", default=None, help="folder for one BVH per character")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


#: Bounds of the command's numbers (the output arrays are held in memory: at most
#: ``MAX_CHARACTER_TICKS`` character-ticks, about 0.5 GB).
MAX_SECONDS = 3600.0
MAX_CHARACTERS = 1000
MAX_CHARACTER_TICKS = 1_200_000


def _fail(msg: str) -> int:
    print(f"posecast simulate: error: {msg}", file=sys.stderr)
    return 2


def parse_profile(text: str) -> Profile:
    if text in PRESETS:
        return PRESETS[text]
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise ValueError(
            f"--profile must be a preset ({', '.join(PRESETS)}) or a JSON object"
        ) from None
    if not isinstance(obj, dict):
        raise ValueError("--profile JSON must be an object")
    preset = obj.pop("preset", "default")
    if preset not in PRESETS:
        raise ValueError(f"--profile preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    return Profile.from_dict({**PRESETS[preset].to_dict(), **obj})


def parse_emotion(text: str) -> tuple[float, float]:
    """``"evaluation,activation"``: two finite numbers in the unit disc; ValueError."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        e, a = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"--emotion must be 'evaluation,activation', got {text!r}") from None
    if not (math.isfinite(e) and math.isfinite(a)):
        raise ValueError(f"--emotion must be two finite numbers, got {text!r}")
    if math.hypot(e, a) > 1.0 + 1e-9:
        raise ValueError(
            f"--emotion must lie in the activation-evaluation disc (e^2 + a^2 <= 1), got {text!r}"
        )
    return e, a


def check_args(args: argparse.Namespace) -> str | None:
    """The first problem of the numeric arguments, or None."""
    if not 1 <= args.characters <= MAX_CHARACTERS:
        return f"--characters must be >= 1 and <= {MAX_CHARACTERS}, got {args.characters}"
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= MAX_SECONDS):
        return f"--seconds must be > 0 and <= {MAX_SECONDS:g}, got {args.seconds}"
    if not (math.isfinite(args.tick_rate) and 1 <= args.tick_rate <= 120):
        return f"--tick-rate must lie in [1, 120], got {args.tick_rate}"
    if not 0 <= args.lod <= 3:
        return f"--lod must be 0..3, got {args.lod}"
    if not 0 <= args.seed <= 2**31 - 1:
        return f"--seed must lie in 0..{2**31 - 1}, got {args.seed}"
    ticks = round(args.seconds * args.tick_rate)
    if ticks * args.characters > MAX_CHARACTER_TICKS:
        return (
            f"{args.characters} characters x {ticks} ticks exceed the "
            f"{MAX_CHARACTER_TICKS:,} character-ticks one run may hold in memory; "
            "simulate fewer characters or seconds"
        )
    return None


def run(args: argparse.Namespace) -> int:
    from ..formats.database import open_database

    try:
        e, a = parse_emotion(args.emotion)
    except ValueError as exc:
        return _fail(str(exc))
    problem = check_args(args)
    if problem is not None:
        return _fail(problem)
    try:
        profile = parse_profile(args.profile)
        db = open_database(args.database)
        crowd = Crowd(db, tick_rate=args.tick_rate, record_events=True)
    except (ValueError, DatabaseError) as exc:
        return _fail(str(exc))
    for i in range(args.characters):
        crowd.add(args.seed + i, profile, emotion=(e, a), lod=args.lod)
    ticks = round(args.seconds * args.tick_rate)
    n = args.characters
    root = np.zeros((ticks, n, 3), np.float32)
    rot = np.zeros((ticks, n, db.skeleton.num_joints, 4), np.float32)
    for t in range(ticks):
        poses = crowd.step(t + 1)
        root[t] = poses.root_pos
        rot[t] = poses.rotations
    summary = summarize(crowd, args.seconds)
    if args.bvh_out:
        from ..formats.bvh import write_bvh

        out = Path(args.bvh_out)
        out.mkdir(parents=True, exist_ok=True)
        sk = db.skeleton
        for i in range(n):
            write_bvh(out / f"character_{i:03d}.bvh", list(sk.names), sk.parents, sk.offsets,
                      sk.end_offsets, args.tick_rate, root[:, i], rot[:, i])  # fmt: skip
        summary["bvh_out"] = str(out)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{n} character(s), {args.seconds:g} s: {summary['shifts_per_minute']:.2f} shifts/min, "
            f"mean pause {summary['mean_pause_s']:.2f} s, {summary['supplemental']} supplemental, "
            f"{len(summary['clips_used'])} distinct clips"
        )
    return 0


def summarize(crowd: Crowd, seconds: float) -> dict[str, Any]:
    """Statistics of a simulation from its recorded events."""
    ev = crowd.events
    shifts = [x for x in ev if x.kind == "shift"]
    rests = [x.rest_ticks / crowd.tick_rate for x in ev if x.kind == "rest"]
    n = max(crowd.num_characters, 1)
    pairs: dict[str, int] = {}
    for x in shifts:
        key = f"{Posture(x.posture_from).label}->{Posture(x.posture_to).label}"
        pairs[key] = pairs.get(key, 0) + 1
    used: dict[str, int] = {}
    for x in ev:
        if x.kind != "rest":
            name = crowd.db.clip_names[x.clip]
            used[name] = used.get(name, 0) + 1
    return {
        "characters": crowd.num_characters,
        "seconds": seconds,
        "shifts": len(shifts),
        "shifts_per_minute": len(shifts) / n / (seconds / 60.0),
        "mean_pause_s": float(np.mean(rests)) if rests else 0.0,
        "supplemental": sum(1 for x in ev if x.kind == "supplemental"),
        "emotion_matched_share": (float(np.mean([x.matched for x in shifts])) if shifts else 1.0),
        "transitions": pairs,
        "clips_used": used,
    }
