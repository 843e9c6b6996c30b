"""``posecast evaluate idle`` (and ``calibrate``): how alive and how real idle motion is, measured.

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
    """Add ``posecast evaluate idle`` and ``posecast evaluate calibrate`` to the
    ``evaluate`` sub-commands ``esub``."""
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

    c = esub.add_parser(
        "calibrate",
        help="fit the idle engine's profile to real recordings (and check it leave-one-out)",
        description="Fit the idle profile's knobs (sway, pauses, noise amplitude and tempo, "
        "foot motion, speed) and their spread among characters to REFERENCE recordings "
        "(engine.idle.fit), on DATABASE; with --leave-one-out, for every reference "
        "recording: rebuild the database from --sources without that person's "
        "recordings, fit on the others, measure against it, beside the uncalibrated "
        "engine (baseline) in the same run.",
    )
    c.add_argument("reference", nargs="+", metavar="REFERENCE",
                   help="real BVH/USD files or folders")  # fmt: skip
    c.add_argument("--database", default=None, help="database file (default: the built-in one)")
    c.add_argument("--leave-one-out", action="store_true",
                   help="check the fit on each reference recording left out")  # fmt: skip
    c.add_argument("--sources", nargs="+", default=None, metavar="DIR",
                   help="what --leave-one-out builds its databases from (default: "
                   "../shared/mocap/reactidle and ../shared/mocap/accad-female1, as the "
                   "built-in database)")  # fmt: skip
    c.add_argument("--person", default=r"^(\d+)_", metavar="REGEX",
                   help="group 1 of this on a file name names the person (default: "
                   "ReActIdle's leading digits)")  # fmt: skip
    c.add_argument("--characters", type=int, default=12, help="characters per check")
    c.add_argument("--seconds", type=float, default=120.0, help="seconds per character")
    c.add_argument("--design", type=int, default=40, help="characters of the design run")
    c.add_argument("--json", action="store_true", help="one JSON object")
    c.set_defaults(func=run_calibrate)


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


# --------------------------------------------------------------------------- calibrate
def _person(name: str, pattern: str) -> str | None:
    import re

    m = re.search(pattern, Path(name).name)
    return m.group(1) if m else None


def _fold_database(sources: list[str], exclude: str | None, pattern: str) -> Any:
    """The compact database (as the built-in one) of ``sources`` without the recordings
    of person ``exclude``."""
    from posecast.formats.mocapdb import MOTION_SUFFIXES, build_database

    roots = [Path(s) for s in sources]
    root = Path(*Path(roots[0]).absolute().parts[:-1]) if roots else None
    files = sorted(str(f) for r in roots for f in r.rglob("*")
                   if f.suffix.lower() in MOTION_SUFFIXES
                   and (exclude is None or _person(f.name, pattern) != exclude))  # fmt: skip
    return build_database(files, None, progress=False, compact=True, root=root)


def _summary(takes: list[dict[str, float]]) -> dict[str, Any]:
    return {"summary": {s.key: percentiles(x[s.key] for x in takes) for s in STATISTICS},
            "sway_ratio": sway_ratio(takes), "takes": len(takes)}  # fmt: skip


def calibrate(args: argparse.Namespace) -> dict[str, Any]:
    """The ``run_calibrate`` result (see ``--help``)."""
    from posecast.engine.idle import fit
    from posecast.engine.idle.library import build_library
    from posecast.formats.database import open_database

    ref = measure(args.reference)
    real = ref["takes"]
    db = open_database(args.database)
    lib = build_library(db)
    resp = fit.fit_response(fit.design(db, n=args.design, seconds=args.seconds, library=lib))
    cal = fit.refine(db, resp, real, library=lib, n=2 * args.characters, seconds=args.seconds)
    ours = fit.check(db, cal, args.characters, args.seconds, seed=9000, library=lib)
    base = fit.check(db, fit.Calibration({}, {}, fit.BASELINE, {}), args.characters,
                     args.seconds, seed=9000, library=lib)  # fmt: skip
    out: dict[str, Any] = {
        "calibration": cal.to_dict(),
        "response": {"stats": list(fit.FIT_STATS), "coef": resp.coef.tolist(),
                     "resid": resp.resid.tolist()},
        "real": _summary(real), "ours": _summary(ours), "baseline": _summary(base),
        "leave_one_out": None,
    }  # fmt: skip
    if args.leave_one_out:
        out["leave_one_out"] = leave_one_out(args, real)
    return out


def leave_one_out(args: argparse.Namespace, real: list[dict[str, Any]]) -> dict[str, Any]:
    """For each real take: fit on the others, on a database without that person, and
    measure the calibrated engine and the baseline against the take left out."""
    from posecast.engine.idle import fit
    from posecast.engine.idle.library import build_library

    sources = args.sources or ["../shared/mocap/reactidle", "../shared/mocap/accad-female1"]
    folds = []
    ours_all: list[dict[str, float]] = []
    base_all: list[dict[str, float]] = []
    for i, held in enumerate(real):
        train = [t for j, t in enumerate(real) if j != i]
        who = _person(held["name"], args.person)
        db = _fold_database(sources, who, args.person)
        lib = build_library(db)
        d = fit.design(db, n=args.design, seconds=args.seconds, library=lib, seed=1000 + i)
        cal = fit.refine(db, fit.fit_response(d), train, library=lib, n=2 * args.characters,
                         seconds=args.seconds, seed=500 + 10 * i)  # fmt: skip
        ours = fit.check(db, cal, args.characters, args.seconds, seed=7000 + 100 * i,
                         library=lib)  # fmt: skip
        base = fit.check(db, fit.Calibration({}, {}, fit.BASELINE, {}), args.characters,
                         args.seconds, seed=7000 + 100 * i, library=lib)  # fmt: skip
        ours_all += ours
        base_all += base
        fold: dict[str, Any] = {"held_out": held["name"], "person": who,
                                # recordings of the held-out person left in the database: 0
                                "person_sources": sum(1 for s in set(db.clip_sources)
                                                      if who and _person(s, args.person) == who),
                                "knobs": cal.knobs, "spread": cal.spread, "stats": {}}  # fmt: skip
        for s in STATISTICS:
            o = percentiles(x[s.key] for x in ours)
            b = percentiles(x[s.key] for x in base)
            v = float(held[s.key])
            fold["stats"][s.key] = {
                "real": v, "ours": o, "baseline": b,
                "ours_covers": bool(o["p10"] <= v <= o["p90"]),
                "baseline_covers": bool(b["p10"] <= v <= b["p90"]),
            }  # fmt: skip
        folds.append(fold)
    cover = {s.key: {"ours": sum(f["stats"][s.key]["ours_covers"] for f in folds),
                     "baseline": sum(f["stats"][s.key]["baseline_covers"] for f in folds),
                     "of": len(folds)} for s in STATISTICS}  # fmt: skip
    return {"folds": folds, "ours": _summary(ours_all), "baseline": _summary(base_all),
            "real": _summary(real), "coverage": cover}  # fmt: skip


def calibration_table(res: dict[str, Any]) -> str:
    """The human-readable report of ``run_calibrate``."""

    def trio(s: dict[str, float]) -> str:
        return f"{_fmt(s['p10'])} / {_fmt(s['median'])} / {_fmt(s['p90'])}"

    lines = [
        "knobs  " + ", ".join(f"{k} {v:.3g}" for k, v in res["calibration"]["knobs"].items()),
        "spread " + ", ".join(f"{k} {v:.3g}" for k, v in res["calibration"]["spread"].items()),
    ]
    parts = [("fit on all", res)]
    if res["leave_one_out"]:
        parts.append(("leave-one-out", res["leave_one_out"]))
    for title, r in parts:
        real = r["real"]["summary"]
        lines.append(f"{title}: real {r['real']['takes']}, ours {r['ours']['takes']}, "
                     f"baseline {r['baseline']['takes']} takes (p10 / median / p90)")  # fmt: skip
        lines.append(f"{'statistic':<30}{'real':>24}{'ours':>26}{'baseline':>26}")
        for s in STATISTICS:
            o, b = r["ours"]["summary"][s.key], r["baseline"]["summary"][s.key]
            ok = "*" if real[s.key]["p10"] <= o["median"] <= real[s.key]["p90"] else " "
            row = f"{s.label:<30}{trio(real[s.key]):>24}{trio(o):>25}{ok}{trio(b):>26}"
            if "coverage" in r:
                cv = r["coverage"][s.key]
                row += f"   held-out covered {cv['ours']}/{cv['of']} vs {cv['baseline']}/{cv['of']}"
            lines.append(row)
        ratios = [_fmt(r[k]["sway_ratio"]) for k in ("real", "ours", "baseline")]
        lines.append(f"{SWAY_RATIO.label:<30}{ratios[0]:>24}{ratios[1]:>26}{ratios[2]:>26}")
    return "\n".join(lines)


def run_calibrate(args: argparse.Namespace) -> int:
    from posecast.formats.bvh import BVHError
    from posecast.formats.database import DatabaseError

    if args.characters < 2 or args.design < 12 or not (10.0 <= args.seconds <= 3600.0):
        return _fail("--characters >= 2, --design >= 12 and --seconds in [10, 3600]")
    try:
        res = calibrate(args)
    except (ValueError, BVHError, DatabaseError) as e:
        return _fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    if args.json:
        json.dump(res, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(calibration_table(res))
    return 0
