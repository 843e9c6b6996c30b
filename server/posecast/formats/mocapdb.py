"""Building a motion database from BVH folders and an annotation manifest.

``build_database(sources, manifest)`` finds every ``.bvh`` (and USD) file under ``sources``, reads
each one (``formats.bvh.read_bvh``: every file is parsed, even those the manifest
excludes, so a broken file fails the build), retargets it onto the canonical skeleton
against its family's reference pose (``formats.retarget``), cuts and labels it as the
manifest says (``engine.segment`` for long idles, ``engine.annotate`` for gestures), and
hands all clips to ``engine.dbbuild.assemble``. Files are processed in parallel
processes; the result does not depend on the number of workers.

The manifest (TOML, read with ``tomllib``; the committed one for ``../shared/mocap`` is
``posecast/data/mocap_manifest.toml`` and documents the format in its header) holds
annotations only. Without a manifest, and when no committed-manifest rule matches the
files, every file is treated as a long standing idle recording to segment, on its own
reference (its first frame), with neutral emotion.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import multiprocessing
import os
import re
import sys
import time
import tomllib
import warnings
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.emotion import STYLES
from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.database import annotate
from posecast.engine.database.build import DB_FPS, ClipData, assemble, compact_rests
from posecast.engine.database.clean import clean_motion, despike
from posecast.engine.database.motiondb import FULL_DISC, SYNC_POINTS, ClipKind, MotionDB
from posecast.engine.database.segment import SegmentParams, rest_category, segment_idle
from posecast.engine.database.shift_emotion import annotate_shift_emotions

from .bvh import BVHMotion, read_bvh
from .retarget import RetargetError, retarget

__all__ = [
    "KINDS",
    "BuildError",
    "CanonicalTake",
    "Family",
    "Manifest",
    "ManifestError",
    "Rule",
    "build_database",
    "committed_manifest_path",
    "discover_bvh",
    "load_manifest",
    "read_canonical",
    "read_motion",
    "select_manifest",
]

#: What a manifest rule can say a file is (see the manifest's header).
KINDS = ("idle", "gesture", "gestures", "supplemental", "other", "exclude")
Interval = tuple[float, float, float, float]


class BuildError(ValueError):
    """Bad input to a database build; the message is one line naming the culprit."""


class ManifestError(BuildError):
    """A malformed manifest: ``"<manifest>: <what is wrong>"``."""


def committed_manifest_path() -> Path:
    """The committed manifest for ``../shared/mocap`` (package data)."""
    return Path(__file__).resolve().parents[1] / "data" / "mocap_manifest.toml"


# ---------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class Family:
    """A skeleton family: clips retargeted against one reference (file, frame)."""

    name: str
    reference: str | None
    frame: int = 0


@dataclass(frozen=True)
class Rule:
    """One manifest rule (see the manifest's header for the meaning of each field)."""

    glob: str
    kind: str
    family: str | None = None
    pattern: re.Pattern[str] | None = None
    performer: str = ""
    lexeme: str = ""
    style: str = ""
    mode: str = ""
    emotion: str | Interval = "full"
    neutral: bool | None = None
    standing_rests: bool = False
    split: str = "none"

    def matches(self, path: Path) -> re.Match[str] | bool:
        """Whether the rule applies to ``path``: False, or True / the pattern's match."""
        if not fnmatch.fnmatchcase(path.as_posix(), "*/" + self.glob.lstrip("/")):
            return False
        if self.pattern is None:
            return True
        return self.pattern.search(path.name) or False


@dataclass(frozen=True)
class Manifest:
    """A parsed annotation manifest."""

    path: str
    name: str
    version: int
    default_kind: str
    families: dict[str, Family]
    rules: tuple[Rule, ...]
    segment: SegmentParams = field(default_factory=SegmentParams)

    def rule_for(self, path: Path) -> tuple[Rule, dict[str, str]]:
        """The first rule matching ``path`` and its pattern groups (else the default)."""
        for r in self.rules:
            m = r.matches(path)
            if m is not False:
                groups = m.groupdict() if isinstance(m, re.Match) else {}
                return r, {k: v for k, v in groups.items() if v is not None}
        return Rule(glob="*", kind=self.default_kind), {}


_RULE_KEYS = {f.name for f in dataclasses.fields(Rule)}


def _parse_emotion(where: str, v: Any) -> str | Interval:
    if isinstance(v, str):
        if v in ("style", "full") or v in STYLES:
            return v
        raise ManifestError(f"{where}: emotion {v!r} is not 'style', 'full' or a style name")
    if (
        isinstance(v, list)
        and len(v) == 4
        and all(isinstance(x, int | float) for x in v)
        and -1 <= v[0] <= v[1] <= 1
        and -1 <= v[2] <= v[3] <= 1
    ):
        return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))
    raise ManifestError(f"{where}: emotion must be a name or [e_min, e_max, a_min, a_max]")


def _parse_rule(where: str, raw: Any, families: dict[str, Family]) -> Rule:
    if not isinstance(raw, dict):
        raise ManifestError(f"{where}: a rule must be a table")
    unknown = set(raw) - _RULE_KEYS
    if unknown:
        raise ManifestError(f"{where}: unknown key(s) {sorted(unknown)}")
    if not isinstance(raw.get("glob"), str) or not raw["glob"]:
        raise ManifestError(f"{where}: 'glob' (a string) is required")
    kind = raw.get("kind")
    if kind not in KINDS:
        raise ManifestError(f"{where}: kind must be one of {list(KINDS)}, got {kind!r}")
    fam = raw.get("family")
    if fam is not None and fam not in families:
        raise ManifestError(f"{where}: unknown family {fam!r}")
    pattern = None
    if "pattern" in raw:
        try:
            pattern = re.compile(str(raw["pattern"]))
        except re.error as e:
            raise ManifestError(f"{where}: bad pattern ({e})") from e
    for key in ("performer", "lexeme", "style", "mode", "split"):
        if key in raw and not isinstance(raw[key], str):
            raise ManifestError(f"{where}: {key} must be a string")
    for key in ("neutral", "standing_rests"):
        if key in raw and not isinstance(raw[key], bool):
            raise ManifestError(f"{where}: {key} must be true or false")
    split = raw.get("split", "none")
    if split not in ("none", "head"):
        raise ManifestError(f"{where}: split must be 'none' or 'head', got {split!r}")
    mode = raw.get("mode", "")
    if mode not in ("", "auto", "left", "right", "both"):
        raise ManifestError(f"{where}: mode must be auto, left, right, both or empty")
    return Rule(
        glob=raw["glob"],
        kind=kind,
        family=fam,
        pattern=pattern,
        performer=raw.get("performer", ""),
        lexeme=raw.get("lexeme", ""),
        style=raw.get("style", ""),
        mode=mode,
        emotion=_parse_emotion(where, raw.get("emotion", "full")),
        neutral=raw.get("neutral"),
        standing_rests=raw.get("standing_rests", False),
        split=split,
    )


def load_manifest(path: str | os.PathLike[str]) -> Manifest:
    """Read and validate a TOML manifest. Raises ``ManifestError`` (one line) when bad."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise ManifestError(f"{p}: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ManifestError(f"{p}: not valid TOML ({e})") from e
    if data.get("version") != 1:
        raise ManifestError(f"{p}: version must be 1, got {data.get('version')!r}")
    default = data.get("default_kind", "exclude")
    if default not in KINDS:
        raise ManifestError(f"{p}: default_kind must be one of {list(KINDS)}")
    families: dict[str, Family] = {}
    for name, spec in (data.get("families") or {}).items():
        if not isinstance(spec, dict):
            raise ManifestError(f"{p}: families.{name} must be a table")
        ref = spec.get("reference")
        frame = spec.get("frame", 0)
        if (ref is not None and not isinstance(ref, str)) or not isinstance(frame, int):
            raise ManifestError(f"{p}: families.{name}: reference (path) and frame (int)")
        families[name] = Family(name, ref, frame)
    rules = tuple(
        _parse_rule(f"{p}: rules[{i}]", r, families) for i, r in enumerate(data.get("rules", []))
    )
    seg_raw = data.get("segment") or {}
    try:
        seg = SegmentParams(**seg_raw)
    except TypeError as e:
        raise ManifestError(f"{p}: [segment]: {e}") from e
    return Manifest(str(p), str(data.get("name", p.stem)), 1, default, families, rules, seg)


#: File suffixes a database is built from: BVH, and USD skeletal animation.
MOTION_SUFFIXES = (".bvh", ".usd", ".usda", ".usdc", ".usdz")


def _read_motion(path: str | os.PathLike[str]) -> BVHMotion:
    """A BVH file, or the SkelAnimation of a USD file in the same form (``formats.usd``)."""
    path = Path(path)
    if path.suffix.lower() == ".bvh":
        return read_bvh(path)
    from .usd import UsdError, read_usd_motion  # the only module that imports pxr

    try:
        return read_usd_motion(path)
    except UsdError as e:
        raise BuildError(f"{path.name}: {e}") from e


def read_motion(path: str | os.PathLike[str]) -> BVHMotion:
    """A motion file (BVH or USD) as ``read_bvh`` returns it (``BuildError`` for a USD
    file that cannot be read, ``BVHError`` for a malformed BVH file)."""
    return _read_motion(path)


@dataclass(frozen=True)
class CanonicalTake:
    """A motion file on the canonical skeleton: ``root_pos (F, 3)`` float64 metres,
    ``rotations (F, 25, 4)`` float64 local (w, x, y, z), ``fps``, and ``reference``:
    the standing pose it was retargeted against (``"canonical"`` when the file already
    is on the canonical skeleton, e.g. ``posecast simulate --bvh-out``)."""

    name: str
    root_pos: NDArray[np.float64]
    rotations: NDArray[np.float64]
    fps: float
    reference: str


def read_canonical(path: str | os.PathLike[str]) -> CanonicalTake:
    """Read a BVH or USD file onto the canonical skeleton.

    A file on the canonical skeleton is taken as it is; any other is retargeted
    (``formats.retarget``) against its family's reference pose where the committed
    manifest's rules place it (``reactidle/...``, ``accad-female1/...``: the pose every
    database clip of the family uses), else against its own first frame.

    Raises:
        BuildError: unreadable or not retargetable; ``BVHError`` for a malformed BVH.
    """
    from posecast.engine.core.skeleton import CANONICAL

    p = Path(path)
    try:
        motion = _read_motion(p)
    except OSError as e:
        raise BuildError(f"{p}: {e.strerror or e}") from e
    if tuple(motion.names) == CANONICAL.names:
        return CanonicalTake(p.name, np.asarray(motion.positions[:, 0], np.float64),
                             np.asarray(motion.rotations, np.float64), float(motion.fps),
                             "canonical")  # fmt: skip
    ref: tuple[BVHMotion, int] | None = None
    label = "own first frame"
    man = load_manifest(committed_manifest_path())
    rule, _ = man.rule_for(p.absolute())
    fam = man.families.get(rule.family or "")
    if fam is not None and fam.reference:
        rp = _find_reference(fam.reference, [], [p.parent])
        if rp is not None:
            try:
                cand = read_bvh(rp)
            except (OSError, ValueError):
                cand = None
            if cand is not None and cand.names == motion.names:
                ref, label = (_one_frame(cand, fam.frame), 0), fam.reference
    try:
        res = retarget(motion, reference=ref)
    except RetargetError as e:
        raise BuildError(f"{p.name}: {e}") from e
    return CanonicalTake(p.name, np.asarray(res.root_pos, np.float64),
                         np.asarray(res.rotations, np.float64), float(res.fps), label)  # fmt: skip


def generic_manifest() -> Manifest:
    """What a build without a manifest does: every file is a standing idle to segment."""
    rule = Rule(glob="*.bvh", kind="idle", emotion="full", neutral=True)
    return Manifest("<none>", "generic", 1, "idle", {}, (rule,))


# ---------------------------------------------------------------------------- discovery


def discover_bvh(
    sources: Sequence[str | os.PathLike[str]], root: str | os.PathLike[str] | None = None
) -> list[tuple[Path, str]]:
    """Every ``.bvh`` file under ``sources`` (files or folders), sorted, with a display name.

    The name is the path relative to the source folder given (a file given directly is
    named by itself), or to ``root`` when given. Raises ``BuildError`` for a missing path
    or when nothing is found.
    """
    if not sources:
        raise BuildError("no SOURCE given")
    out: dict[Path, tuple[Path, str]] = {}  # real path -> (path as found, name)
    for src in sources:
        s = Path(src)
        if not s.exists():
            raise BuildError(f"{s}: no such file or directory")
        if s.is_file():
            if s.suffix.lower() not in MOTION_SUFFIXES:
                raise BuildError(f"{s}: not a motion file ({', '.join(MOTION_SUFFIXES)})")
            name = s.absolute().relative_to(Path(root).absolute()).as_posix() if root else s.name
            out.setdefault(s.resolve(), (s.absolute(), name))
            continue
        for f in sorted(s.rglob("*")):
            if f.is_file() and f.suffix.lower() in MOTION_SUFFIXES:
                base = Path(root) if root is not None else s
                out.setdefault(f.resolve(), (f.absolute(), f.relative_to(base).as_posix()))
    if not out:
        raise BuildError(
            f"no motion files ({', '.join(MOTION_SUFFIXES)}) found in "
            f"{', '.join(str(s) for s in sources)}"
        )
    # paths as found (a symlinked folder keeps its own name for manifest matching)
    return sorted(out.values(), key=lambda kv: kv[1])


def select_manifest(files: Iterable[Path], manifest: str | os.PathLike[str] | None) -> Manifest:
    """The manifest to use: the given one, else the committed one if one of its rules
    (other than a catch-all) matches a file, else ``generic_manifest()``."""
    if manifest is not None:
        return load_manifest(manifest)
    committed = load_manifest(committed_manifest_path())
    for f in files:
        for r in committed.rules:
            if r.matches(f) is not False:
                return committed
    return generic_manifest()


# ---------------------------------------------------------------------------- per file


@dataclass(frozen=True)
class _Job:
    index: int
    path: str
    name: str
    rule: Rule
    groups: dict[str, str]
    reference: BVHMotion | None
    segment: SegmentParams
    bone_map: dict[str, str] | None = None
    clean: bool = True


@dataclass
class _FileResult:
    index: int
    clips: list[ClipData]
    info: dict[str, Any]


def _fill(template: str, groups: dict[str, str], where: str) -> str:
    try:
        return template.format(**groups)
    except (KeyError, IndexError, ValueError) as e:
        raise BuildError(f"{where}: manifest template {template!r} needs {e}") from e


def _interval(job: _Job, style: str) -> tuple[Interval, bool]:
    """Emotion interval and neutral flag of a job's clips."""
    emo = job.rule.emotion
    if emo == "style":
        if style not in STYLES:
            raise BuildError(f"{job.name}: style {style!r} has no placement in emotion.STYLES")
        iv = STYLES[style].interval
        out: Interval = (iv.e_min, iv.e_max, iv.a_min, iv.a_max)
        neutral = style == "normal"
    elif emo == "full":
        out, neutral = FULL_DISC, True
    elif isinstance(emo, str):
        iv = STYLES[emo].interval
        out, neutral = (iv.e_min, iv.e_max, iv.a_min, iv.a_max), emo == "normal"
    else:
        out, neutral = emo, False
    if job.rule.neutral is not None:
        neutral = job.rule.neutral
    return out, neutral


def _process(job: _Job) -> _FileResult:
    """Read, retarget, cut and label one file (runs in a worker process)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            motion = _read_motion(job.path)
        except OSError as e:
            raise BuildError(f"{job.name}: {e.strerror or e}") from e
    info: dict[str, Any] = {
        "file": job.name,
        "kind": job.rule.kind,
        "frames": motion.num_frames,
        "fps": motion.fps,
        "warnings": [str(w.message) for w in caught],
    }
    if job.rule.kind == "exclude":
        return _FileResult(job.index, [], info)
    try:
        # a bone map applies to the skeletons that have every joint it names
        bm = job.bone_map if job.bone_map and set(job.bone_map) <= set(motion.names) else None
        res = retarget(motion, reference=(job.reference, 0) if job.reference else None,
                       bone_map=bm)  # fmt: skip
    except RetargetError as e:
        if job.reference is None:
            raise BuildError(f"{job.name}: {e}") from e
        info["warnings"].append(f"reference not usable ({e}); retargeted on its own frame 0")
        try:
            res = retarget(motion, bone_map=bm)
        except RetargetError as e2:
            raise BuildError(f"{job.name}: {e2}") from e2
    root = np.asarray(res.root_pos, dtype=np.float64)
    rot = np.asarray(res.rotations, dtype=np.float64)
    if job.clean:  # capture spikes and jitter out (engine.database.clean)
        if job.rule.kind == "gesture":
            # spikes only: the jitter low-pass would flatten a gesture's stroke, whose
            # hand-speed peak the realizer times to BML sync points
            root, rot, repairs = despike(root, rot, float(res.fps))
        else:
            root, rot, repairs = clean_motion(root, rot, float(res.fps))
        info["repairs"] = repairs.to_dict()
    g_raw, pos_raw = fk_canonical(root, rot)
    g = np.asarray(g_raw, dtype=np.float64)
    pos = np.asarray(pos_raw, dtype=np.float64)
    fps = float(res.fps)
    where = job.name
    performer = _fill(job.rule.performer, job.groups, where)
    lexeme = _fill(job.rule.lexeme, job.groups, where)
    style = _fill(job.rule.style, job.groups, where)
    iv, neutral = _interval(job, style)
    base = job.name.rsplit(".", 1)[0]
    clips: list[ClipData] = []

    def clip(suffix: str, kind: ClipKind, s: int, e: int, **kw: Any) -> ClipData:
        return ClipData(
            name=f"{base}#{suffix}",
            source=job.name,
            performer=performer,
            kind=kind,
            root_pos=root[s:e].astype(np.float32),
            rotations=rot[s:e].astype(np.float32),
            fps=fps,
            emotion_start=iv,
            emotion_end=iv,
            neutral=neutral,
            style=style,
            source_time=(s / fps, e / fps),
            **kw,
        )

    kind = job.rule.kind
    if kind == "idle":
        seg = segment_idle(pos, fps, job.segment)
        for k, r in enumerate(seg.rests):
            clips.append(
                clip(
                    f"rest{k:03d}",
                    ClipKind.REST,
                    r.start,
                    r.stop,
                    from_posture=r.from_posture,
                    to_posture=r.to_posture,
                )
            )
        for k, t in enumerate(seg.transitions):
            clips.append(
                clip(
                    f"shift{k:03d}",
                    ClipKind.TRANSITION,
                    t.start,
                    t.stop,
                    from_posture=t.from_posture,
                    to_posture=t.to_posture,
                )
            )
        info["segmentation"] = {
            "centre": round(seg.centre, 4),
            "rests": len(seg.rests),
            "transitions": seg.counts(),
            "rejected": seg.rejected,
        }
    elif kind == "gesture":
        clips.extend(_gesture_clips(job, clip, pos, g, 0, pos.shape[0], lexeme, "gesture"))
        if job.rule.standing_rests:
            ends = annotate.standing_ends(pos, fps, g)
            for tag, rng in zip(("start", "end"), ends, strict=True):
                if rng is not None:
                    cat = rest_category(pos[rng[0] : rng[1]], params=job.segment)
                    clips.append(
                        clip(tag, ClipKind.REST, rng[0], rng[1], from_posture=cat, to_posture=cat)
                    )
    elif kind == "gestures":
        hands = annotate.effector_offsets(pos)[:, :2]
        d = np.linalg.norm(hands - np.median(hands, axis=0), axis=-1).max(axis=1)
        feet = pos[:, list(annotate.FEET[:2])]
        k = 0
        for a, b in annotate.episodes(d, fps, high=0.1, low=0.04):
            travel = np.linalg.norm(feet[a:b] - feet[a], axis=-1).max(axis=0)
            if travel.min() > job.segment.max_planted_slide:
                continue  # stepping, not gesturing in place
            clips.extend(_gesture_clips(job, clip, pos, g, a, b, lexeme, f"gesture{k:02d}"))
            k += 1
        info["gestures"] = k
    elif kind == "supplemental":
        ranges = [(0, pos.shape[0])]
        if job.rule.split == "head":
            ranges = annotate.episodes(
                annotate.head_turn(g), fps, high=0.26, low=0.1, min_s=1.0, merge_s=0.6, pad_s=0.4
            )
        for k, (a, b) in enumerate(ranges):
            c0 = rest_category(pos[a : a + 3], params=job.segment)
            c1 = rest_category(pos[b - 3 : b], params=job.segment)
            clips.append(
                clip(
                    f"supplemental{k:02d}",
                    ClipKind.SUPPLEMENTAL,
                    a,
                    b,
                    lexeme=lexeme,
                    from_posture=c0,
                    to_posture=c1,
                )
            )
    elif kind == "other":
        clips.append(clip("other", ClipKind.OTHER, 0, pos.shape[0], lexeme=lexeme))
    info["clips"] = len(clips)
    return _FileResult(job.index, clips, info)


def _gesture_clips(
    job: _Job,
    clip: Any,
    pos: NDArray[np.float64],
    glob: NDArray[np.float64],
    s: int,
    e: int,
    lexeme: str,
    suffix: str,
) -> list[ClipData]:
    """One GESTURE clip over frames ``s:e`` with automatic sync points and mode.

    ``pos (F, 25, 3)`` and ``glob (F, 25, 4)``: FK positions and global rotations.
    """
    part = pos[s:e]
    if e - s < 2:
        return []
    auto = job.rule.mode in ("", "auto")
    mode = annotate.gesture_mode(part, glob[s:e]) if auto else job.rule.mode
    sync = annotate.gesture_sync(part, glob[s:e])
    cat0 = rest_category(part[:3], params=job.segment)
    cat1 = rest_category(part[-3:], params=job.segment)
    out: ClipData = clip(
        suffix,
        ClipKind.GESTURE,
        s,
        e,
        lexeme=lexeme,
        mode=mode,
        sync=sync,
        from_posture=cat0,
        to_posture=cat1,
    )
    return [out]


# ---------------------------------------------------------------------------- the build


def _find_reference(ref: str, files: list[Path], sources: Sequence[Path]) -> Path | None:
    for f in files:
        if f.as_posix().endswith("/" + ref.lstrip("/")):
            return f
    for src in sources:
        for anc in [src.resolve(), *src.resolve().parents]:
            cand = anc / ref
            if cand.is_file():
                return cand
    return None


def _one_frame(m: BVHMotion, frame: int) -> BVHMotion:
    if not 0 <= frame < m.num_frames:
        raise BuildError(f"{m.source}: reference frame {frame} outside its {m.num_frames} frames")
    return dataclasses.replace(
        m, positions=m.positions[frame : frame + 1], rotations=m.rotations[frame : frame + 1]
    )


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    # disable=None: no bar when stderr is not a terminal (logs, CI); leave=False: the bar
    # disappears when done, so an error is the one line left
    return tqdm(
        total=total, desc="posecast db build", unit="file", file=sys.stderr,
        dynamic_ncols=True, disable=None, leave=False,
    )  # fmt: skip


def build_database(
    sources: Sequence[str | os.PathLike[str]],
    manifest: str | os.PathLike[str] | None = None,
    progress: bool = True,
    workers: int | None = None,
    fps: float = DB_FPS,
    bone_map: dict[str, str] | None = None,
    clean: bool = True,
    compact: bool = False,
    root: str | os.PathLike[str] | None = None,
) -> MotionDB:
    """Build a database from BVH files (see the module docstring).

    Args:
        sources: files and folders (searched recursively for ``*.bvh``).
        manifest: a TOML manifest; None picks one with ``select_manifest``.
        progress: show a progress bar on stderr (only if it is a terminal).
        workers: worker processes (default: the CPU count, at most the number of files;
            1 runs everything in this process).
        fps: database frame rate.
        bone_map: source joint -> canonical joint (``bonemap.load_bone_map``), used for
            every file whose skeleton has all the joints it names.
        clean: repair isolated capture spikes and take out jitter of every file before
            it is cut (``engine.database.clean.clean_motion``; ``meta["repairs"]`` says
            what changed).
        compact: keep only the representative rests (``engine.database.build.
            compact_rests``): the built-in database.
        root: name files relative to this folder (default: to the SOURCE they are in).

    Raises:
        BuildError: a missing path, no BVH files, a bad manifest, a file that cannot be
            retargeted, or nothing to build a database from.
        BVHError: a malformed BVH file (``"<file>:<line>: ..."``).
    """
    t0 = time.perf_counter()
    found = discover_bvh(sources, root)
    files = [p for p, _ in found]
    man = select_manifest(files, manifest)
    src_paths = [Path(s) for s in sources]

    refs: dict[str, BVHMotion | None] = {}
    notes: list[str] = []
    jobs: list[_Job] = []
    for i, (path, name) in enumerate(found):
        rule, groups = man.rule_for(path)
        ref = None
        fam = man.families.get(rule.family or "")
        if rule.kind != "exclude" and fam is not None and fam.reference:
            if fam.name not in refs:
                rp = _find_reference(fam.reference, files, src_paths)
                if rp is None:
                    notes.append(
                        f"family {fam.name}: reference {fam.reference} not found; "
                        "each file uses its own first frame"
                    )
                    refs[fam.name] = None
                else:
                    refs[fam.name] = _one_frame(read_bvh(rp), fam.frame)
            ref = refs[fam.name]
        jobs.append(_Job(i, str(path), name, rule, groups, ref, man.segment, bone_map,
                         clean))  # fmt: skip

    n_workers = workers or min(len(jobs), os.cpu_count() or 1)
    results: list[_FileResult] = []
    bar = _progress(len(jobs), progress)
    try:
        if n_workers <= 1:
            for job in jobs:
                results.append(_process(job))
                if bar is not None:
                    bar.update(1)
        else:
            # fork where there is one (no re-import of __main__, cheap start); else spawn
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            # largest files first, so the pool does not end waiting on one long file
            order = sorted(jobs, key=lambda j: -os.path.getsize(j.path))
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
                futures = [pool.submit(_process, j) for j in order]
                for fut in as_completed(futures):
                    results.append(fut.result())
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    results.sort(key=lambda r: r.index)
    clips = [c for r in results for c in r.clips]
    if compact:
        clips = compact_rests(clips)
    if not clips:
        raise BuildError(
            "no clips: the manifest excludes every file, or nothing could be segmented"
        )
    if progress and sys.stderr.isatty():
        print(f"posecast db build: assembling {len(clips)} clips ...", file=sys.stderr)
    per_file = [r.info for r in results]
    meta = {
        "manifest": man.name,
        "manifest_path": man.path,
        "files_parsed": len(results),
        "files_used": sum(1 for r in results if r.clips),
        "sources": [r.info["file"] for r in results if r.clips],
        "excluded": [r.info["file"] for r in results if r.info["kind"] == "exclude"],
        "families": {
            k: (man.families[k].reference if v is not None else None) for k, v in refs.items()
        },
        "performers": sorted({c.performer for c in clips if c.performer}),
        "files": per_file,
        "notes": notes,
        "sync_points": list(SYNC_POINTS),
        "repairs": repairs_summary(per_file) if clean else None,
    }
    db = assemble(clips, fps=fps, synthetic=False, meta=meta)
    # Unlabelled balance shifts get emotion intervals from how they were performed.
    annotate_shift_emotions(db)
    db.meta["build_seconds"] = round(time.perf_counter() - t0, 2)
    return db


def repairs_summary(files: list[dict[str, Any]]) -> dict[str, Any]:
    """What cleaning did over a build, from the per-file ``info["repairs"]``: joint-frames
    re-interpolated, spikes found and left, files touched, and joint-frames per joint."""
    reps = [(f["file"], f["repairs"]) for f in files if f.get("repairs")]
    joints: dict[str, int] = {}
    for _, r in reps:
        for k, v in r["joints"].items():
            joints[k] = joints.get(k, 0) + int(v)
    return {
        "method": "despike + jitter low-pass",
        "smoothing_frames": max((float(r.get("smoothing", 0.0)) for _, r in reps), default=0.0),
        "joint_frames": sum(int(r["joint_frames"]) for _, r in reps),
        "spikes": sum(int(r["spikes"]) for _, r in reps),
        "left": sum(int(r["left"]) for _, r in reps),
        "frames": sum(int(r["frames"]) for _, r in reps),
        "files_repaired": sorted(n for n, r in reps if r["joint_frames"]),
        "joints": dict(sorted(joints.items(), key=lambda kv: -kv[1])),
    }
