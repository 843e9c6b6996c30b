"""``posecast evaluate idle``: how alive and how real idle motion is, measured.

``posecast evaluate idle FILES... [--reference FILES...] [--window S] [--json]`` reads
BVH or USD files (or folders of them), generated (``posecast simulate --bvh-out``) or
recorded, puts each on the canonical skeleton (``formats.mocapdb.read_canonical``) and
computes the idle statistics of ``engine.idle.quality.STATISTICS`` per *take* (a file,
or each ``--window`` seconds of one): pelvis sway, weight shifts per minute, head and
wrist amplitude, neck and head angular speed, micro-motion tempo, periodicity, foot
micro-motion, frozen frames and pops; and over the set, the busiest take's sway over the
stillest one's. With ``--reference`` (e.g. ReActIdle's genuine recordings) the two sets
are reported side by side, with whether the median of FILES lies within the reference's
10th-90th percentile range.

``--json`` prints one object: ``{"files": SET, "reference": SET | null, "comparison":
{key: {"inside": bool, "ratio": median / reference median}} | null}``, a SET being
``{"takes": [{"name", "seconds", "reference_pose", key: value, ...}], "summary": {key:
{"p10", "median", "p90", "min", "max"}}, "sway_ratio": float}``. Bad input exits with
status 1 and one line: ``posecast evaluate: error: <reason>``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from posecast.engine.idle.quality import (
    STATISTICS,
    SWAY_RATIO,
    percentiles,
    sway_ratio,
    take_statistics,
)


def register(esub: Any) -> None:
    """Add ``posecast evaluate idle`` to the ``evaluate`` sub-commands ``esub``."""
    i = esub.add_parser(
        "idle",
        help="idle statistics of BVH/USD files, beside a reference set",
        description="Idle statistics (sway, weight shifts, head and wrist amplitude, "
        "neck/head speed, tempo, periodicity, foot motion, frozen frames, pops) of BVH or "
        "USD files or folders, per file or per window, optionally beside a reference set.",
    )
    i.add_argument("files", nargs="+", metavar="FILE", help="BVH/USD files or folders")
    i.add_argument("--reference", nargs="+", metavar="FILE", default=None,
                   help="reference BVH/USD files or folders (e.g. real recordings)")  # fmt: skip
    i.add_argument("--window", type=float, default=None, metavar="S",
                   help="measure every S seconds of a file as its own take (default: whole "
                   "files; a remainder shorter than S is dropped)")  # fmt: skip
    i.add_argument("--json", action="store_true", help="one JSON object")
    i.set_defaults(func=run_idle)


def _fail(msg: str) -> int:
    print(f"posecast evaluate: error: {msg}", file=sys.stderr)
    return 1


def motion_files(sources: Sequence[str]) -> list[Path]:
    """The motion files named by ``sources`` (files, or folders searched recursively),
    sorted per source; raises ValueError for a missing path or an empty folder."""
    from posecast.formats.mocapdb import MOTION_SUFFIXES

    out: list[Path] = []
    for src in sources:
        s = Path(src)
        if s.is_file():
            out.append(s)
        elif s.is_dir():
            found = sorted(f for f in s.rglob("*") if f.suffix.lower() in MOTION_SUFFIXES)
            if not found:
                raise ValueError(f"{s}: no motion files ({', '.join(MOTION_SUFFIXES)})")
            out.extend(found)
        else:
            raise ValueError(f"{s}: no such file or directory")
    return out


def measure(sources: Sequence[str], window: float | None = None) -> dict[str, Any]:
    """The SET object (module docstring) of the files under ``sources``.

    Raises:
        ValueError: a missing or unreadable file, or one too short to measure.
    """
    from posecast.formats.mocapdb import read_canonical

    takes: list[dict[str, Any]] = []
    for path in motion_files(sources):
        t = read_canonical(path)
        f = t.root_pos.shape[0]
        spans = [(0, f, t.name)]
        if window is not None:
            n = round(window * t.fps)
            spans = [(a, a + n, f"{t.name}@{a / t.fps:g}-{(a + n) / t.fps:g}s")
                     for a in range(0, f - n + 1, n)]  # fmt: skip
            if not spans:
                raise ValueError(f"{path}: shorter ({f / t.fps:.1f} s) than --window {window:g}")
        for a, b, name in spans:
            if b - a < 2 * t.fps:
                raise ValueError(f"{path}: {(b - a) / t.fps:.2f} s is too short to measure (2 s)")
            stats = take_statistics(t.root_pos[a:b], t.rotations[a:b], t.fps)
            takes.append({"name": name, "reference_pose": t.reference, **stats})
    summary = {s.key: percentiles(x[s.key] for x in takes) for s in STATISTICS}
    return {"takes": takes, "summary": summary, "sway_ratio": sway_ratio(takes)}


def compare(ours: dict[str, Any], ref: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per statistic: whether the median of ``ours`` lies within ``ref``'s 10th-90th
    percentile range, and its ratio to ``ref``'s median (SET objects); ``sway_ratio``
    likewise against the reference's ratio."""
    out: dict[str, dict[str, Any]] = {}
    for s in STATISTICS:
        m, r = ours["summary"][s.key], ref["summary"][s.key]
        out[s.key] = {
            "inside": bool(r["p10"] <= m["median"] <= r["p90"]),
            "ratio": _ratio(m["median"], r["median"]),
        }
    out[SWAY_RATIO.key] = {"ratio": _ratio(ours["sway_ratio"], ref["sway_ratio"])}
    return out


def _ratio(a: float, b: float) -> float | None:
    return a / b if b and math.isfinite(a) and math.isfinite(b) else None


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def table(result: dict[str, Any]) -> str:
    """The human-readable report of a ``run_idle`` result."""
    ours, ref, cmp = result["files"], result["reference"], result["comparison"]
    n = len(ours["takes"])
    head = f"{'statistic':<32}{'unit':<7}{f'files ({n}) p10 / median / p90':>32}"
    if ref is not None:
        head += f"{'reference (' + str(len(ref['takes'])) + ') p10 / median / p90':>38}  inside"
    lines = [head]

    def trio(s: dict[str, float]) -> str:
        return f"{_fmt(s['p10'])} / {_fmt(s['median'])} / {_fmt(s['p90'])}"

    for s in STATISTICS:
        row = f"{s.label:<32}{s.unit:<7}{trio(ours['summary'][s.key]):>32}"
        if ref is not None:
            ok = "yes" if cmp[s.key]["inside"] else "no"
            row += f"{trio(ref['summary'][s.key]):>38}  {ok}"
        lines.append(row)
    row = f"{SWAY_RATIO.label:<32}{SWAY_RATIO.unit:<7}{_fmt(ours['sway_ratio']):>32}"
    if ref is not None:
        row += f"{_fmt(ref['sway_ratio']):>38}"
    lines.append(row)
    return "\n".join(lines)


def run_idle(args: argparse.Namespace) -> int:
    from posecast.formats.bvh import BVHError

    if args.window is not None and not (math.isfinite(args.window) and args.window >= 2.0):
        return _fail(f"--window must be at least 2 seconds, got {args.window:g}")
    try:
        ours = measure(args.files, args.window)
        ref = measure(args.reference, args.window) if args.reference else None
    except (ValueError, BVHError) as e:  # BuildError and BVHError are ValueErrors
        return _fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    result = {"files": ours, "reference": ref,
              "comparison": compare(ours, ref) if ref is not None else None}  # fmt: skip
    if args.json:
        json.dump(result, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(table(result))
    return 0
