"""``posecast db build`` and ``posecast db info``: make and inspect motion databases.

``posecast db build SOURCE... -o FILE [--manifest M]`` reads every BVH file under the
sources, applies the manifest (the committed one for ``../shared/mocap`` is picked
automatically), segments and annotates, and writes one memory-mappable file. Bad input
exits with status 1 and one line: ``posecast db build: error: <reason>``.

``posecast db info [FILE] [--json]`` describes a database (the built-in one when no FILE
is given; ``--starter``: the procedural starter database). ``posecast db build-default``
rebuilds the built-in database from ``../shared/mocap`` (ReActIdle and ACCAD only).
``--json`` prints one object, the machine-readable contract: at least
``synthetic``, ``clips``, ``frames``, ``fps``, ``skeleton`` (``joints``, ``parents``,
``upper_body``), ``transitions`` (all six ``"a->b"`` pairs), ``gestures`` (lexeme ->
style labels) and ``pca`` (``full``, ``upper``: ``explained_variance_ratio``), plus rest
counts per category, supplemental clips, performers, sources, duration and ``repairs``
(what cleaning repaired at build, ``formats.mocapdb.repairs_summary``; null for a
database built with ``--no-clean`` or by an older version).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from posecast.engine.core.skeleton import LOWER_BODY, UPPER_BODY
from posecast.engine.database.motiondb import ClipKind, MotionDB, Posture
from posecast.formats.database import DatabaseError, load_database, save_database

_CATS = (Posture.LEFT, Posture.RIGHT, Posture.BOTH)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "db",
        help="build or inspect a motion database",
        description="Build a motion database from BVH files, or describe one.",
    )
    dsub = p.add_subparsers(dest="db_command", metavar="ACTION")
    p.set_defaults(func=lambda args: _usage(p))

    b = dsub.add_parser(
        "build",
        help="build a database from BVH folders",
        description="Build a motion database from BVH files and folders. For ../shared/mocap "
        "the committed annotation manifest is used automatically.",
    )
    b.add_argument("sources", nargs="*", metavar="SOURCE", help="BVH files or folders")
    b.add_argument("-o", "--output", required=True, metavar="FILE", help="database file to write")
    b.add_argument("--manifest", metavar="M", help="annotation manifest (TOML)")
    b.add_argument("--starter", action="store_true", help="write the built-in starter database")
    b.add_argument("--workers", type=int, default=None, help="worker processes (default: CPUs)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument(
        "--bone-map",
        metavar="MAP.toml",
        help="source joint -> canonical joint (posecast convert --save-bone-map), for the "
        "files whose skeleton has every joint it names",
    )
    b.add_argument(
        "--compact",
        action="store_true",
        help="keep only representative rests, write a compressed file (as the built-in one)",
    )
    b.add_argument(
        "--no-clean",
        action="store_true",
        help="keep isolated capture spikes (default: repair them, see db info)",
    )
    b.set_defaults(func=run_build)

    d = dsub.add_parser(
        "build-default",
        help="rebuild the built-in database (ReActIdle and ACCAD only)",
        description="Rebuild the built-in database, posecast/data/default.db.gz, from the "
        "ReActIdle (MIT) and ACCAD (CC BY 3.0) recordings in MOCAP (never Bandai Namco's, "
        "which may not be redistributed), compact, with their licences beside it.",
    )
    d.add_argument("--mocap", default="../shared/mocap", metavar="DIR",
                   help="the motion-capture collection (default ../shared/mocap)")  # fmt: skip
    d.add_argument("-o", "--output", default=None, metavar="FILE",
                   help="where to write it (default: the package's built-in database)")  # fmt: skip
    d.add_argument("--workers", type=int, default=None, help="worker processes (default: CPUs)")
    d.set_defaults(func=run_build_default)

    i = dsub.add_parser(
        "info",
        help="describe a database",
        description="Describe a motion database (the built-in one without FILE).",
    )
    i.add_argument("file", nargs="?", metavar="FILE", help="database file")
    i.add_argument("--starter", action="store_true",
                   help="describe the procedural starter database")  # fmt: skip
    i.add_argument("--json", action="store_true", help="one JSON object (the contract)")
    i.set_defaults(func=run_info)


def _usage(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def _fail(action: str, msg: str) -> int:
    print(f"posecast db {action}: error: {msg}", file=sys.stderr)
    return 1


def run_build(args: argparse.Namespace) -> int:
    from ..formats.bonemap import BoneMapError, load_bone_map
    from ..formats.bvh import BVHError
    from ..formats.mocapdb import BuildError, build_database

    t0 = time.perf_counter()
    try:
        if args.starter:
            if args.sources:
                return _fail("build", "--starter takes no SOURCE")
            from posecast.engine.database.synthetic import build_starter_database

            db = build_starter_database()
        else:
            if not args.sources:
                return _fail("build", "give at least one SOURCE (or --starter)")
            if args.workers is not None and args.workers < 1:
                return _fail("build", "--workers must be at least 1")
            bone_map = load_bone_map(args.bone_map) if args.bone_map else None
            db = build_database(
                args.sources, args.manifest, progress=not args.no_progress, workers=args.workers,
                bone_map=bone_map, clean=not args.no_clean, compact=args.compact,
            )  # fmt: skip
        save_database(db, args.output, compact=args.compact)
    except (BuildError, BVHError, DatabaseError, BoneMapError) as e:
        return _fail("build", str(e).splitlines()[0] if str(e) else type(e).__name__)
    except OSError as e:
        return _fail("build", f"{e.filename or args.output}: {e.strerror or e}")
    dt = time.perf_counter() - t0
    print(
        f"wrote {args.output}: {db.num_clips} clips, {db.num_frames} frames "
        f"({db.num_frames / db.fps / 60:.1f} min at {db.fps:g} Hz) in {dt:.1f} s"
    )
    return 0


#: The sets the built-in database is built from (redistributable: ReActIdle MIT, ACCAD
#: CC BY 3.0), folders of the collection, and their licence files.
DEFAULT_SETS = {"reactidle": "ReActIdle-LICENSE.txt", "accad-female1": "ACCAD-LICENSE.txt"}
CREDITS = """The built-in motion database (default.db.gz) of posecast is built by
`posecast db build-default` from two motion-capture sets:

- ReActIdle (standing idle recordings, acted and genuine), MIT licence:
  ReActIdle-LICENSE.txt.
- ACCAD Motion Capture Lab, "Female1" recordings.
  Credit: ACCAD, The Ohio State University.
  Licence: Creative Commons Attribution 3.0 Unported (CC BY 3.0),
  https://creativecommons.org/licenses/by/3.0/ (ACCAD-LICENSE.txt).

Changes made: retargeted onto posecast's 25-joint canonical skeleton, resampled to
30 Hz, isolated capture spikes re-interpolated and frame-to-frame jitter low-passed,
segmented into rests and balance shifts (and gesture and supplemental clips), rests
shortened, and built into a motion database with principal-component models.
"""


def run_build_default(args: argparse.Namespace) -> int:
    import shutil
    from pathlib import Path

    from ..formats.bvh import BVHError
    from ..formats.database import builtin_database_path
    from ..formats.mocapdb import BuildError, build_database

    mocap = Path(args.mocap)
    out = Path(args.output) if args.output else builtin_database_path()
    sets = [mocap / name for name in DEFAULT_SETS]
    missing = [str(p) for p in sets if not p.is_dir()]
    if missing:
        return _fail("build-default", f"{missing[0]}: no such directory (give --mocap DIR)")
    if args.workers is not None and args.workers < 1:
        return _fail("build-default", "--workers must be at least 1")
    t0 = time.perf_counter()
    try:
        db = build_database(sets, None, progress=False, workers=args.workers, compact=True,
                            root=mocap)  # fmt: skip
        # the same recordings give the same bytes: nothing of this machine or this run
        for key in ("build_seconds", "manifest_path"):
            db.meta.pop(key, None)
        db.meta["built_by"] = "posecast db build-default"
        save_database(db, out, compact=True)
        lic = out.parent / "licenses"
        lic.mkdir(parents=True, exist_ok=True)
        for name, target in DEFAULT_SETS.items():
            shutil.copyfile(mocap / name / "LICENSE.txt", lic / target)
        (lic / "CREDITS.txt").write_text(CREDITS)
    except (BuildError, BVHError, DatabaseError) as e:
        return _fail("build-default", str(e).splitlines()[0] if str(e) else type(e).__name__)
    except OSError as e:
        return _fail("build-default", f"{e.filename or out}: {e.strerror or e}")
    size = out.stat().st_size
    print(
        f"wrote {out}: {db.num_clips} clips, {db.num_frames} frames "
        f"({db.num_frames / db.fps / 60:.1f} min), {size / 1e6:.1f} MB, licences in {lic}, "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


# ---------------------------------------------------------------------------- info


def describe(db: MotionDB, path: str | None = None) -> dict[str, Any]:
    """The ``db info --json`` object of a database (see the module docstring)."""
    kind = np.asarray(db.clip_kind)
    frm = np.asarray(db.clip_from)
    to = np.asarray(db.clip_to)
    trans = kind == int(ClipKind.TRANSITION)
    rest = kind == int(ClipKind.REST)
    transitions = {
        f"{a.label}->{b.label}": int(np.sum(trans & (frm == int(a)) & (to == int(b))))
        for a in _CATS
        for b in _CATS
        if a != b
    }
    gestures: dict[str, set[str]] = {}
    gesture_clips: dict[str, int] = {}
    modes: dict[str, set[str]] = {}
    supplemental: dict[str, int] = {}
    emotional_rests: dict[str, int] = {}
    for c in range(db.num_clips):
        lex, style = db.clip_lexemes[c], db.clip_styles[c]
        if kind[c] == int(ClipKind.GESTURE):
            gestures.setdefault(lex, set()).add(style or "normal")
            gesture_clips[lex] = gesture_clips.get(lex, 0) + 1
            if db.clip_modes[c]:
                modes.setdefault(lex, set()).add(db.clip_modes[c])
        elif kind[c] == int(ClipKind.SUPPLEMENTAL):
            supplemental[lex or "unnamed"] = supplemental.get(lex or "unnamed", 0) + 1
        elif kind[c] == int(ClipKind.REST) and style:
            emotional_rests[style] = emotional_rests.get(style, 0) + 1

    def pca(model: Any) -> dict[str, Any]:
        ratio = np.asarray(model.explained_variance_ratio, dtype=np.float64)
        cum = np.cumsum(ratio)
        ks = [k for k in (1, 5, 10, 20, 30) if k <= ratio.shape[0]]
        return {
            "dim": model.dim,
            "components": model.num_components,
            "explained_variance_ratio": [round(float(v), 6) for v in ratio],
            "cumulative": {str(k): round(float(cum[k - 1]), 6) for k in ks},
        }

    lengths = (np.asarray(db.clip_stop) - np.asarray(db.clip_start)) / db.fps
    meta = db.meta
    return {
        "path": path,
        "synthetic": bool(db.synthetic),
        "clips": db.num_clips,
        "frames": db.num_frames,
        "fps": db.fps,
        "duration_s": round(db.num_frames / db.fps, 2),
        "skeleton": {
            "joints": list(db.skeleton.names),
            "parents": [int(p) for p in db.skeleton.parents],
            "upper_body": list(UPPER_BODY),
            "lower_body": list(LOWER_BODY),
        },
        "kinds": {k.name.lower(): int(np.sum(kind == int(k))) for k in ClipKind},
        "transitions": transitions,
        "transitions_total": int(trans.sum()),
        "neutral_transitions": int(np.sum(trans & np.asarray(db.clip_neutral))),
        "rests": {p.label: int(np.sum(rest & (frm == int(p)))) for p in _CATS},
        "rest_seconds": round(float(lengths[rest].sum()), 2),
        "emotional_rests": dict(sorted(emotional_rests.items())),
        "gestures": {k: sorted(v) for k, v in sorted(gestures.items())},
        "gesture_clips": dict(sorted(gesture_clips.items())),
        "gesture_modes": {k: sorted(v) for k, v in sorted(modes.items())},
        "supplemental": dict(sorted(supplemental.items())),
        "pca": {"full": pca(db.pca_full), "upper": pca(db.pca_upper)},
        "rest_pc_std": [round(float(v), 6) for v in np.asarray(db.rest_pc_std)[:10]],
        "performers": sorted({p for p in db.clip_performers if p}),
        "sources": sorted(set(db.clip_sources)),
        "repairs": meta.get("repairs"),
        "build": {
            k: meta[k]
            for k in ("manifest", "files_parsed", "files_used", "build_seconds", "generator")
            if k in meta
        },
    }


def _table(info: dict[str, Any]) -> str:
    lines = []
    kind = "synthetic (procedural starter)" if info["synthetic"] else "motion capture"
    where = info["path"] or ("<starter>" if info["synthetic"] else "<built-in>")
    lines.append(f"database   {where}  [{kind}]")
    lines.append(
        f"frames     {info['frames']} at {info['fps']:g} Hz ({info['duration_s'] / 60:.1f} min), "
        f"{info['clips']} clips"
    )
    lines.append("kinds      " + ", ".join(f"{k} {v}" for k, v in info["kinds"].items()))
    r = info["rests"]
    lines.append(
        f"rests      left {r['left']}, right {r['right']}, both {r['both']} "
        f"({info['rest_seconds']:.0f} s)"
    )
    if info["emotional_rests"]:
        lines.append(
            "  emotional: " + ", ".join(f"{k} {v}" for k, v in info["emotional_rests"].items())
        )
    lines.append(
        f"transitions ({info['transitions_total']}, neutral {info['neutral_transitions']})"
    )
    cats = ("left", "right", "both")
    lines.append("  from\\to  " + "".join(f"{c:>8}" for c in cats))
    for a in cats:
        cells = "".join(f"{'-' if a == b else info['transitions'][f'{a}->{b}']:>8}" for b in cats)
        lines.append(f"  {a:<8}" + cells)
    lines.append("gestures")
    for lex, styles in info["gestures"].items():
        modes = ",".join(info["gesture_modes"].get(lex, [])) or "-"
        lines.append(
            f"  {lex:<14}{info['gesture_clips'][lex]:>4} clips  mode {modes:<16}"
            f"styles {len(styles)}: {', '.join(styles)}"
        )
    if info["supplemental"]:
        lines.append(
            "supplemental " + ", ".join(f"{k} {v}" for k, v in info["supplemental"].items())
        )
    lines.append("PCA        variance explained by the first k components")
    ks = sorted({int(k) for p in info["pca"].values() for k in p["cumulative"]})
    lines.append("  k        " + "".join(f"{k:>8}" for k in ks))
    for name in ("full", "upper"):
        p = info["pca"][name]
        cells = "".join(
            f"{100 * p['cumulative'][str(k)]:>7.1f}%" if str(k) in p["cumulative"] else " " * 8
            for k in ks
        )
        lines.append(f"  {name + ' (' + str(p['dim']) + ')':<9}" + cells)
    if info["performers"]:
        lines.append(f"performers {len(info['performers'])}: " + ", ".join(info["performers"]))
    lines.append(f"sources    {len(info['sources'])} files")
    rep = info.get("repairs")
    if rep:
        top = ", ".join(f"{k} {v}" for k, v in list(rep["joints"].items())[:5])
        lines.append(
            f"repairs    {rep['joint_frames']} joint-frames re-interpolated ({rep['spikes']} "
            f"spikes in {len(rep['files_repaired'])} files, {rep['left']} left)"
            + (f": {top}" if top else "")
        )
    elif "repairs" in info and not info["synthetic"]:
        lines.append("repairs    none (built with --no-clean)")
    return "\n".join(lines)


def run_info(args: argparse.Namespace) -> int:
    from ..formats.database import open_database

    try:
        if args.file is not None and args.starter:
            return _fail("info", "give FILE or --starter, not both")
        if args.starter:
            db, path = open_database("starter"), None
        elif args.file is None:
            db, path = open_database(None), None
        else:
            db, path = load_database(args.file), str(args.file)
    except DatabaseError as e:
        return _fail("info", str(e))
    info = describe(db, path)
    if args.json:
        json.dump(info, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(_table(info))
    return 0
