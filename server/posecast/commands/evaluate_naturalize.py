"""``posecast evaluate naturalize``: the held-out protocol of the dependent-joint estimators.

Run on ``../shared/mocap`` (the committed manifest labels its gestures), a database file,
or any folder of gestures::

    posecast evaluate naturalize ../shared/mocap
    posecast evaluate naturalize build/mocap.db --candidates all --per-joint
    posecast evaluate naturalize my_capture/ --gestures \
        --pattern '(?P<lexeme>[a-z]+)_(?P<style>[a-z]+)'
    posecast evaluate naturalize my_capture/ --gestures --database build/mocap.db

For each lexeme and each style of the gestures (``engine.gesture.dependent_eval``):
leave it out of the fit, put its spine, neck and clavicles at neutral, estimate them,
and compare with the recording. With ``--database`` the candidates are fitted on that
database instead and tested on every gesture of the SOURCE (nothing of it was seen).
The table gives each candidate's mean error over the nine dependent joints (degrees) and
its change against leaving them at neutral; ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

#: The manifest of ``--gestures``: every file one gesture clip, its standing start and
#: end also REST clips (the family's rest posture), lexeme and style from the pattern.
_GESTURES_MANIFEST = """version = 1
name = "evaluate-gestures"
default_kind = "exclude"

[[rules]]
glob = "*.bvh"
kind = "gesture"
pattern = {pattern}
lexeme = "{{lexeme}}"
style = {style}
mode = "auto"
emotion = "normal"
standing_rests = true
"""


def register(sub: Any) -> None:
    p = sub.add_parser(
        "naturalize",
        help="leave-one-lexeme/style-out errors of the dependent-joint estimators",
        description="The held-out protocol of posecast naturalize's estimators: for each "
        "lexeme and each style of the SOURCE's gestures, fit without it, put its spine, "
        "neck and clavicles at neutral, estimate them from the arms and head, and compare "
        "with the recording (mean angle over the nine dependent joints, degrees, and the "
        "share of the neutral baseline's error removed). SOURCE: BVH files or folders "
        "(built like posecast db build: ../shared/mocap is labelled by the committed "
        "manifest; other folders need --manifest or --gestures), or a database file.",
    )
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="folders, BVH files or a .db")
    p.add_argument("--manifest", default=None, metavar="M", help="annotation manifest (TOML)")
    p.add_argument(
        "--gestures",
        action="store_true",
        help="every BVH file is one gesture (standing at its start); lexeme and style from "
        "--pattern",
    )
    p.add_argument(
        "--pattern",
        default=None,
        metavar="REGEX",
        help="with --gestures: a regular expression on the file name with named groups "
        "'lexeme' and optionally 'style' (default: the file's stem is its lexeme, so every "
        "file is held out on its own)",
    )
    p.add_argument(
        "--database",
        default=None,
        metavar="DB",
        help="fit on this database and test on every gesture of SOURCE (default: "
        "leave-one-out within SOURCE)",
    )
    p.add_argument(
        "--by",
        default="lexeme,style",
        help="folds: lexeme, style or both (default lexeme,style)",
    )
    p.add_argument(
        "--candidates",
        default=None,
        metavar="NAMES",
        help="comma-separated estimators (default neutral,regress,scale,map; 'all' for "
        "every one: also regress-family, regress-canonical, regress-raw, regress-fixed, "
        "ridge-exp, ridge-exp-vel, knn)",
    )
    p.add_argument(
        "--at-rest",
        action="store_true",
        help="the realizer's case: express every held-out frame relative to its family's "
        "rest posture first (standing at rest = our neutral, as a gesture keyed on our "
        "skeleton) and estimate without family or style",
    )
    p.add_argument("--per-joint", action="store_true", help="also the error of each joint")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--workers", type=int, default=None, help="build workers (default: CPUs)")
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"posecast evaluate naturalize: error: {msg}", file=sys.stderr)
    return 1


def _gestures_manifest(pattern: str | None, folder: Path) -> Path:
    """A manifest file (in ``folder``) marking every BVH file as one gesture."""
    if pattern is None:
        pattern = r"^(?P<lexeme>.+)\.bvh$"
    rx = re.compile(pattern)  # re.error is the caller's
    if "lexeme" not in rx.groupindex:
        raise ValueError("--pattern needs a named group 'lexeme'")
    style = '"{style}"' if "style" in rx.groupindex else '"normal"'
    text = _GESTURES_MANIFEST.format(pattern=json.dumps(pattern), style=style)
    path = folder / "gestures.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _load(sources: list[str], manifest: str | None, gestures: bool, pattern: str | None,
          workers: int | None) -> Any:  # fmt: skip
    """The database of the SOURCE arguments (a .db file, or built from motion files)."""
    from ..formats.database import load_database
    from ..formats.mocapdb import build_database

    if len(sources) == 1 and Path(sources[0]).suffix.lower() == ".db":
        if gestures or manifest:
            raise ValueError("--gestures and --manifest apply to motion files, not a .db")
        return load_database(sources[0])
    if gestures and manifest:
        raise ValueError("give --gestures or --manifest, not both")
    with tempfile.TemporaryDirectory(prefix="posecast-evaluate-") as tmp:
        man = _gestures_manifest(pattern, Path(tmp)) if gestures else manifest
        return build_database(sources, man, progress=False, workers=workers)


def _table(results: list[Any], candidates: list[str], per_joint: bool) -> str:
    from posecast.engine.gesture.dependent import DEPENDENT_JOINTS
    from posecast.engine.gesture.dependent_eval import summary

    lines = []
    width = max([14, *(len(r.fold.name) for r in results)])
    for by in ("lexeme", "style"):
        rs = [r for r in results if r.fold.by == by]
        if not rs:
            continue
        head = f"{'held-out ' + by:<{width}} {'frames':>7} {'neutral':>8}"
        head += "".join(f" {c:>16}" for c in candidates if c != "neutral")
        lines += [head, "-" * len(head)]
        for r in rs:
            row = f"{r.fold.name:<{width}} {r.frames:7d} {r.error('neutral'):8.2f}"
            for c in candidates:
                if c == "neutral":
                    continue
                cell = (f"{r.error(c):5.2f} ({-100 * r.gain(c):+4.0f}%)" if c in r.errors
                        else "-")  # fmt: skip
                row += f" {cell:>16}"
            lines.append(row)
            if per_joint:
                for c in candidates:
                    if c in r.errors:
                        pairs = zip(DEPENDENT_JOINTS, r.errors[c], strict=True)
                        vals = " ".join(f"{n[:6]} {v:5.2f}" for n, v in pairs)
                        lines.append(f"{'':<{width}}   {c:>13}: {vals}")
        lines.append("")
    summ = summary(results)
    lines.append("gain = share of the neutral error removed; keyed joints moved (max, deg):")
    for c in candidates:
        if c == "neutral" or c not in summ:
            continue
        s = summ[c]
        folds = "; ".join(f"{by}: {v['folds_20pct']}/{v['folds']} folds >= 20%, min "
                          f"{100 * v['min_gain']:.0f}%, mean {100 * v['mean_gain']:.0f}%"
                          for by, v in s.items() if isinstance(v, dict))  # fmt: skip
        lines.append(f"  {c}: {folds}; keyed joints moved {s['keyed_moved_max_deg']:.2f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from posecast.engine.database.motiondb import ClipKind
    from posecast.engine.gesture.dependent_eval import (
        CANDIDATES,
        DEFAULT_CANDIDATES,
        evaluate,
        folds,
        summary,
    )

    from ..formats.bvh import BVHError
    from ..formats.database import DatabaseError, load_database
    from ..formats.mocapdb import BuildError, ManifestError

    by = [b.strip() for b in args.by.split(",") if b.strip()]
    if not by or any(b not in ("lexeme", "style") for b in by):
        return _fail(f"--by takes lexeme, style or both, got {args.by!r}")
    if args.candidates is None:
        cands = list(DEFAULT_CANDIDATES)
    elif args.candidates.strip() == "all":
        cands = list(CANDIDATES)
    else:
        cands = [c.strip() for c in args.candidates.split(",") if c.strip()]
        unknown = [c for c in cands if c not in CANDIDATES]
        if unknown:
            return _fail(f"unknown candidate(s) {', '.join(unknown)}; known: "
                         f"{', '.join(CANDIDATES)}")  # fmt: skip
    if "neutral" not in cands:
        cands.insert(0, "neutral")
    if args.pattern is not None and not args.gestures:
        return _fail("--pattern needs --gestures")
    if args.workers is not None and args.workers < 1:
        return _fail("--workers must be at least 1")
    try:
        db = _load(args.sources, args.manifest, args.gestures, args.pattern, args.workers)
        fit_db = load_database(args.database) if args.database else None
    except re.error as e:
        return _fail(f"--pattern: {e}")
    except (ValueError, BuildError, BVHError, DatabaseError, ManifestError, OSError) as e:
        return _fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    n_gest = int(sum(1 for k in db.clip_kind if k == int(ClipKind.GESTURE)))
    if n_gest == 0:
        return _fail(
            'no gesture clips in SOURCE: label them in a manifest (kind = "gesture", '
            "--manifest) or pass --gestures"
        )
    fold_list = folds(db, by)
    if fit_db is None:  # a fold needs something left to fit on
        fold_list = [f for f in fold_list if f.test.size < n_gest]
    if not fold_list:
        return _fail(f"no {' or '.join(by)} to hold out: the gestures carry no such labels "
                     "(or only one)")  # fmt: skip

    def progress(msg: str) -> None:
        if not args.json and sys.stderr.isatty():
            print(f"  {msg} ...", file=sys.stderr)

    results = evaluate(db, fold_list, cands, progress=progress, fit_db=fit_db,
                       at_rest=args.at_rest)  # fmt: skip
    if args.json:
        print(json.dumps({
            "protocol": "held-out" if fit_db is None else f"fitted on {args.database}",
            "at_rest": bool(args.at_rest),
            "sources": args.sources, "candidates": cands,
            "folds": [r.to_dict() for r in results], "summary": summary(results),
        }, indent=2))  # fmt: skip
    else:
        where = (f"fitted on {args.database}, tested on every gesture of SOURCE"
                 if fit_db is not None else "each fold left out of the fit")  # fmt: skip
        if args.at_rest:
            where += "; relative to each family's rest posture"
        print(f"dependent joints (spine, neck, clavicles) from arms and head: mean angle "
              f"error, degrees ({n_gest} gesture clips; {where})\n")  # fmt: skip
        print(_table(results, cands, args.per_joint))
    return 0
