"""A crowd's state as plain arrays, and back: what an engine snapshot holds.

:func:`snapshot` copies every per-slot array of a ``Crowd`` (every slot of its capacity,
active or not, so that slots keep their numbers), the tracks, feet, profile parameters
and random generator states (``Streams``), the emotion smoothing and coefficient caches,
the last tick's poses, and the profiles (one array per field). :func:`restore`
puts such arrays into a crowd built on the same database: stepping it then gives, bit
for bit, the poses and decisions the snapshotted crowd would have given.

Pure: arrays in, arrays out, no I/O (the service writes them; ``service.durable``).
``tests/engine/test_persist.py`` checks that every per-slot array of the crowd is here,
so one added to ``Crowd`` later cannot be silently left out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.idle.profile import Profile

#: A ``crowd.Crowd`` (not imported: ``Crowd.snapshot`` and ``Crowd.restore`` call this
#: module, which must not import the crowd back).
Crowd = Any

#: Format of the arrays (bumped when their meaning changes; restore refuses others).
VERSION = 1
#: The crowd's plain per-slot arrays (first axis: the capacity).
SLOT_ARRAYS = (
    "active", "phase", "category", "blend_start", "blend_ticks", "next_event", "last_clip",
    "forced_target", "emotion", "emotion_target", "settled", "lod", "position", "heading",
    "noise_phase", "noise_amp", "coef", "style_emotion", "style_strength", "spawn_frame",
    "traits", "home", "pose_ref", "foot_phase", "foot_off",
)  # fmt: skip
#: Its per-slot tables (``SlotArrays`` dataclasses): every field of each.
SLOT_TABLES = ("cur", "prev", "params", "feet", "streams")
#: Derived from the profiles (performers), recomputed on restore instead of copied.
DERIVED = ("mask_row",)
_POSES = ("slots", "root_pos", "rotations", "expmap", "feet", "q16")


class SnapshotError(ValueError):
    """The arrays cannot be restored into this crowd (another format or database)."""


#: Separates performer names in ``profile.performers`` (a control character no name has).
_SEP = "\x1f"


#: Profile fields kept as strings, one per slot; every other field is kept as one number
#: (or bool) per slot, ``profile.<field>``: the per-slot parameters (``crowd._Params``) hold
#: each character's values after its traits, not the profile it was given.
TEXT_FIELDS = ("name", "performers")
NUMBER_FIELDS = tuple(f.name for f in fields(Profile) if f.name not in TEXT_FIELDS)
BOOL_FIELDS = tuple(f.name for f in fields(Profile) if f.type in ("bool", bool))


def _profile_arrays(profiles: list[Profile | None]) -> dict[str, NDArray[Any]]:
    """What the per-slot parameters do not hold of the profiles: ``profile.present (C,)``
    bool, ``profile.name`` and ``profile.performers`` (names joined by a unit separator),
    one string per slot (a few list passes; the numbers are in ``params.*``)."""
    return {
        "profile.present": np.array([p is not None for p in profiles], bool),
        "profile.name": np.array([p.name if p is not None else "" for p in profiles], str),
        "profile.performers": np.array(
            [_SEP.join(p.performers) if p is not None else "" for p in profiles], str
        ),
        **{f"profile.{f}": np.array([getattr(p, f) if p is not None else 0 for p in profiles])
           for f in NUMBER_FIELDS},
    }  # fmt: skip


def _profiles_of(arrays: dict[str, NDArray[Any]], n: int) -> list[Profile | None]:
    try:
        present = np.asarray(arrays["profile.present"]).tolist()
        cols: dict[str, list[Any]] = {f: np.asarray(arrays[f"profile.{f}"]).tolist()
                                      for f in TEXT_FIELDS}  # fmt: skip
        for f in NUMBER_FIELDS:
            cols[f] = np.asarray(arrays[f"profile.{f}"]).tolist()
    except KeyError as e:
        raise SnapshotError(f"the snapshot has no profile array {e}") from None
    out: list[Profile | None] = []
    for i in range(min(n, len(present))):
        if not present[i]:
            out.append(None)
            continue
        d = {k: v[i] for k, v in cols.items()}
        d["performers"] = tuple(x for x in str(d["performers"]).split(_SEP) if x)
        for f in BOOL_FIELDS:
            d[f] = bool(d[f])
        out.append(Profile(**d))
    return out


def _derive_mask(crowd: Crowd, s: int, prof: Profile) -> None:
    """Slot ``s``'s clip mask and candidate pool row from its profile (``DERIVED``: this
    crowd's pools, not the exporter's), as ``Crowd.set_profile`` sets them."""
    if prof.performers:
        mask = np.isin(np.asarray(crowd.db.clip_performers), list(prof.performers))
    elif prof.one_performer and crowd.home[s] >= 0:
        mask = crowd.lib.decisions.clip_performer == crowd.home[s]
    else:
        return
    crowd.clip_masks[s] = mask
    crowd.mask_row[s] = crowd._pools.row_of(mask[crowd.lib.decisions.clips])


def _checked(
    crowd: Crowd, arrays: dict[str, NDArray[Any]], what: str
) -> Callable[[str], NDArray[Any]]:
    """Check that ``arrays`` (``what``: a snapshot, a character's state) fit ``crowd``:
    the format, the database and the tick rate; returns their getter (SnapshotError for
    a missing array)."""

    def get(name: str) -> NDArray[Any]:
        if name not in arrays:
            raise SnapshotError(f"{what} has no array {name!r}")
        return np.asarray(arrays[name])

    if int(get("version")) != VERSION:
        raise SnapshotError(f"{what}: format {int(get('version'))}, this engine reads {VERSION}")
    if (
        int(get("num_clips")) != crowd.frames.clip_start.shape[0]
        or int(get("num_frames")) != crowd.frames.expmap.shape[0]
    ):
        raise SnapshotError(f"{what} was taken on another motion database")
    if float(get("tick_rate")) != crowd.tick_rate:
        raise SnapshotError(
            f"{what} ran at {float(get('tick_rate')):g} Hz, this crowd at {crowd.tick_rate:g} Hz"
        )
    return get


def snapshot(crowd: Crowd) -> dict[str, NDArray[Any]]:
    """Every part of ``crowd``'s state as a new array (copies), keyed by name."""
    return capture(crowd)()


def capture(crowd: Crowd) -> Callable[[], dict[str, NDArray[Any]]]:
    """:func:`snapshot` in two halves: this call copies the state (array copies, a copy
    of the profile list: a few milliseconds for 10,000 characters, between two steps);
    the function it returns builds the snapshot's arrays from those copies, in any
    thread, at any time later (the per-character text arrays are the slow part)."""
    out: dict[str, NDArray[Any]] = {
        "version": np.array(VERSION),
        "capacity": np.array(crowd.capacity),
        "num_clips": np.array(crowd.frames.clip_start.shape[0]),
        "num_frames": np.array(crowd.frames.expmap.shape[0]),
        "tick_rate": np.array(crowd.tick_rate),
        "last_tick": np.array(-1 if crowd.last_tick is None else crowd.last_tick),
        "settled_dt": np.array(np.nan if crowd._settled_dt is None else crowd._settled_dt),
        "all_settled": np.array(crowd._all_settled),
        "fresh": np.array(sorted(crowd._fresh), np.int64),
    }
    for name in SLOT_ARRAYS:
        out[name] = np.array(getattr(crowd, name), copy=True)
    for table in SLOT_TABLES:
        t = getattr(crowd, table)
        for f in t.__dataclass_fields__:
            out[f"{table}.{f}"] = np.array(getattr(t, f), copy=True)
    p = crowd.last_poses
    if p is not None:  # a tick's poses are new arrays, never written after it: kept as they are
        out["poses.tick"] = np.array(p.tick)
        for f in _POSES:
            v = getattr(p, f)
            if v is not None:
                out[f"poses.{f}"] = v
    profiles = list(crowd.profiles)  # (profiles are immutable)

    def finish() -> dict[str, NDArray[Any]]:
        return {**out, **_profile_arrays(profiles)}

    return finish


def restore(crowd: Crowd, arrays: dict[str, NDArray[Any]]) -> dict[str, Any] | None:
    """Replace ``crowd``'s state by ``arrays`` (from :func:`snapshot` of a crowd on the same
    database and tick rate); returns the last tick's poses as the fields of a
    ``crowd.Poses`` (``tick``, ``slots``, ...; None when it had stepped no tick), which
    the caller puts back.

    Raises:
        SnapshotError: another format version, database, tick rate, or missing arrays.
    """

    get = _checked(crowd, arrays, "the snapshot")
    cap = int(get("capacity"))
    while crowd.capacity < cap:
        crowd._grow()
    if crowd.capacity != cap:
        raise SnapshotError(f"restore into a crowd of capacity {cap} or less, not {crowd.capacity}")
    for name in SLOT_ARRAYS:
        a = get(name)
        cur = getattr(crowd, name)
        if a.shape != cur.shape:
            raise SnapshotError(f"{name}: shape {a.shape}, expected {cur.shape}")
        setattr(crowd, name, a.astype(cur.dtype, copy=True))
    for table in SLOT_TABLES:
        t = getattr(crowd, table)
        for f in t.__dataclass_fields__:
            cur = getattr(t, f)
            a = get(f"{table}.{f}")
            if a.shape != cur.shape:
                raise SnapshotError(f"{table}.{f}: shape {a.shape}, expected {cur.shape}")
            setattr(t, f, a.astype(cur.dtype, copy=True))
    profiles = _profiles_of(arrays, cap)
    if len(profiles) != cap:
        raise SnapshotError(f"profiles: {len(profiles)} entries for {cap} slots")
    crowd.profiles = profiles
    crowd.clip_masks = [None] * cap
    crowd.mask_row = np.zeros(cap, np.int64)
    for s in np.flatnonzero(crowd.active).tolist():
        prof = profiles[s]
        if prof is None:
            raise SnapshotError(f"slot {s} is active without a profile")
        _derive_mask(crowd, s, prof)
    last = int(get("last_tick"))
    crowd.last_tick = None if last < 0 else last
    dt = float(get("settled_dt"))
    crowd._settled_dt = None if np.isnan(dt) else dt
    crowd._all_settled = bool(get("all_settled"))
    crowd._fresh = set(get("fresh").tolist())
    crowd._relayout()
    if "poses.tick" not in arrays:
        return None
    parts: dict[str, Any] = {f: np.array(arrays[f"poses.{f}"]) for f in _POSES
                             if f"poses.{f}" in arrays}  # fmt: skip
    parts["slots"].setflags(write=False)
    parts.setdefault("q16", None)
    return {"tick": int(get("poses.tick")), **parts}


# --------------------------------------------------------------------------- one character
#: Per-slot arrays that hold tick numbers (shifted when a character moves to a crowd
#: whose clock reads another tick, :func:`import_slot`).
TICK_ARRAYS = ("blend_start", "next_event")
#: The same in the per-slot tables.
TICK_FIELDS = (("cur", "t0"), ("prev", "t0"))


def export_slot(crowd: Crowd, s: int) -> dict[str, NDArray[Any]]:
    """The state of the one character in slot ``s`` as new arrays: row ``s`` of every
    per-slot array and table (``SLOT_ARRAYS``, ``SLOT_TABLES``; each array without the
    capacity axis), its profile (the ``profile.*`` arrays of one slot), its last output
    pose (``pose.*``, when the last step had it) and ``tick``, the crowd's last step, for
    :func:`import_slot` into another crowd on the same database.

    Raises:
        KeyError: no character in slot ``s``.
    """
    if not (0 <= s < crowd.capacity and crowd.active[s]):
        raise KeyError(f"no character in slot {s}")
    out: dict[str, NDArray[Any]] = {
        "version": np.array(VERSION),
        "num_clips": np.array(crowd.frames.clip_start.shape[0]),
        "num_frames": np.array(crowd.frames.expmap.shape[0]),
        "tick_rate": np.array(crowd.tick_rate),
        "tick": np.array(-1 if crowd.last_tick is None else crowd.last_tick, np.int64),
    }
    for name in SLOT_ARRAYS:
        out[name] = np.array(getattr(crowd, name)[s], copy=True)
    for table in SLOT_TABLES:
        t = getattr(crowd, table)
        for f in t.__dataclass_fields__:
            out[f"{table}.{f}"] = np.array(getattr(t, f)[s], copy=True)
    out.update(_profile_arrays([crowd.profiles[s]]))
    p = crowd.last_poses
    if p is not None and s not in crowd._fresh:
        at = int(np.searchsorted(p.slots, s))
        if at < p.slots.size and int(p.slots[at]) == s:
            for f in _POSES[1:]:
                v = getattr(p, f)
                if v is not None:
                    out[f"pose.{f}"] = np.array(v[at], copy=True)
    return out


def import_slot(
    crowd: Crowd, arrays: dict[str, NDArray[Any]], tick: int
) -> tuple[int, int, dict[str, Any] | None]:
    """Put the character of :func:`export_slot` into a free slot of ``crowd``, whose last
    step was ``tick``: its next step continues the character's motion from the step after
    the exported one. Returns ``(slot, shift, poses)``: ``shift`` the ticks its tick
    numbers moved by (``tick`` minus the exported crowd's; the caller shifts what is a
    function of time, ``Crowd.import_slot``: the noise phases), ``poses`` the fields of
    the ``crowd.Poses`` that should now be ``last_poses`` (the last step's with the
    character's last pose in), or None to keep them.

    Raises:
        SnapshotError: another format, database or tick rate, or a malformed row.
    """
    slots, shifts, poses = import_slots(crowd, [arrays], tick)
    return slots[0], shifts[0], poses


def import_slots(
    crowd: Crowd, states: list[dict[str, NDArray[Any]]], tick: int
) -> tuple[list[int], list[int], dict[str, Any] | None]:
    """:func:`import_slot` of several characters at once (:func:`stack` of their states,
    then :func:`import_batch`): every state is checked before any is placed (one that
    does not fit raises and places none). Returns their ``(slots, shifts, poses)``."""
    return import_batch(crowd, stack(crowd, states), tick)


#: The rows of a batch that are not per-slot arrays or tables: each character's tick and
#: profile, and its last pose (``pose.has``: whether it has one).
_HEAD = ("version", "num_clips", "num_frames", "tick_rate")


def stack(crowd: Crowd, states: list[dict[str, NDArray[Any]]]) -> dict[str, NDArray[Any]]:
    """A batch of characters from :func:`export_slot` states (each checked against
    ``crowd``: format, database, tick rate, its arrays): every per-character array with a
    leading axis of ``len(states)`` rows (``tick``, the per-slot arrays and tables,
    ``profile.*``, ``pose.has`` and the ``pose.*`` rows, zero where a state has none),
    and the format's scalars, for :func:`import_batch`.

    Raises:
        SnapshotError: a state that does not fit, or a missing array.
    """
    if not states:
        raise SnapshotError("no characters to stack")
    names = [*SLOT_ARRAYS, *(f"{t}.{f}" for t in SLOT_TABLES
                             for f in getattr(crowd, t).__dataclass_fields__)]  # fmt: skip
    prof = [f"profile.{f}" for f in ("present", *TEXT_FIELDS, *NUMBER_FIELDS)]
    cols: dict[str, list[NDArray[Any]]] = {k: [] for k in (*names, *prof, "tick")}
    for arrays in states:
        get = _checked(crowd, arrays, "the character's state")
        for k in cols:
            cols[k].append(get(k))
    out: dict[str, NDArray[Any]] = {k: np.asarray(states[0][k]) for k in _HEAD}
    for k, col in cols.items():
        try:
            out[k] = np.concatenate(col) if k in prof else np.stack(col)
        except ValueError as e:  # (rows of different shapes)
            raise SnapshotError(f"{k}: {e}") from None
    keys = [f"pose.{f}" for f in _POSES[1:]]
    has = np.array([all(k in a for k in keys[:4]) for a in states], bool)
    out["pose.has"] = has
    for k in keys:
        got = [a.get(k) for a, h in zip(states, has, strict=True) if h]
        if not got or any(r is None for r in got):
            continue  # (q16 where some state lacks it: the poses' q16 is then None)
        first = np.asarray(got[0])
        rows = np.zeros((len(states), *first.shape), first.dtype)
        try:
            rows[has] = np.stack([np.asarray(r) for r in got])
        except ValueError as e:
            raise SnapshotError(f"{k}: {e}") from None
        out[k] = rows
    return out


def rows_of_snapshot(arrays: dict[str, NDArray[Any]], slots: NDArray[np.int64]) -> dict[str, Any]:
    """The batch (:func:`stack`'s form) of the characters in ``slots`` of a crowd
    :func:`snapshot`, read from its arrays without restoring it: what :func:`export_slot`
    of each on the restored crowd would give, stacked (a stopped shard's characters
    resumed elsewhere, in one pass over the arrays).

    Raises:
        SnapshotError: a missing array, or a slot that holds no character.
    """

    def get(name: str) -> NDArray[Any]:
        if name not in arrays:
            raise SnapshotError(f"the snapshot has no array {name!r}")
        return np.asarray(arrays[name])

    slots = np.asarray(slots, np.int64)
    cap = int(get("capacity"))
    if slots.size and not (0 <= int(slots.min()) and int(slots.max()) < cap):
        raise SnapshotError("a slot beyond the snapshot's capacity")
    if not bool(get("active")[slots].all()):
        raise SnapshotError("a slot of the snapshot that holds no character")
    out: dict[str, Any] = {k: get(k) for k in _HEAD}
    for name in SLOT_ARRAYS:
        out[name] = get(name)[slots]
    tables = {k for k in arrays if k.split(".", 1)[0] in SLOT_TABLES}
    for k in tables:
        out[k] = get(k)[slots]
    for f in ("present", *TEXT_FIELDS, *NUMBER_FIELDS):
        out[f"profile.{f}"] = get(f"profile.{f}")[slots]
    out["tick"] = np.full(slots.size, int(get("last_tick")), np.int64)
    has = np.zeros(slots.size, bool)
    if "poses.tick" in arrays:
        ps = get("poses.slots")
        at = np.minimum(np.searchsorted(ps, slots), max(0, ps.size - 1))
        has = (ps[at] == slots) if ps.size else has
        has &= ~np.isin(slots, get("fresh"))
        for f in _POSES[1:]:
            if f"poses.{f}" in arrays:
                v = get(f"poses.{f}")
                rows = np.zeros((slots.size, *v.shape[1:]), v.dtype)
                rows[has] = v[at[has]]
                out[f"pose.{f}"] = rows
    out["pose.has"] = has
    return out


def take(batch: dict[str, Any], rows: Any) -> dict[str, Any]:
    """The characters ``rows`` (indices or a mask) of a batch (any of this module's or a
    ``Simulation``'s: every array with a first axis is per character, 0-d ones are the
    format's)."""
    return {k: (v[rows] if np.ndim(v) else v) for k, v in batch.items()}


def check_batch(
    crowd: Crowd, batch: dict[str, NDArray[Any]]
) -> tuple[int, dict[str, NDArray[Any]], list[Profile | None]]:
    """Check that a batch (:func:`stack`, :func:`rows_of_snapshot`) fits ``crowd``
    (format, database, tick rate, every array's shape, a profile each) without placing
    it: ``(characters, their per-slot rows, their profiles)``. Reads only what a crowd
    never changes but its capacity: another thread may call it while the crowd steps.

    Raises:
        SnapshotError: what does not fit, said.
    """
    get = _checked(crowd, batch, "the characters' states")
    n = int(get("tick").shape[0])
    rows: dict[str, NDArray[Any]] = {}
    for name in SLOT_ARRAYS:
        a, cur = get(name), getattr(crowd, name)
        if a.shape != (n, *cur.shape[1:]):
            raise SnapshotError(f"{name}: shape {a.shape}, expected {(n, *cur.shape[1:])}")
        rows[name] = a
    for table in SLOT_TABLES:
        t = getattr(crowd, table)
        for f in t.__dataclass_fields__:
            a, cur = get(f"{table}.{f}"), getattr(t, f)
            if a.shape != (n, *cur.shape[1:]):
                want = (n, *cur.shape[1:])
                raise SnapshotError(f"{table}.{f}: shape {a.shape}, expected {want}")
            rows[f"{table}.{f}"] = a
    if not bool(np.all(rows["active"])):
        raise SnapshotError("the character's state is of an empty slot")
    made = batch.get("profile.objects")  # (built by an earlier check: not again)
    profiles = list(made) if made is not None else _profiles_of(batch, n)
    if len(profiles) != n or any(not isinstance(p, Profile) for p in profiles):
        raise SnapshotError("the character's state has no profile")
    return n, rows, profiles


def import_batch(
    crowd: Crowd, batch: dict[str, NDArray[Any]], tick: int
) -> tuple[list[int], list[int], dict[str, Any] | None]:
    """Put the characters of a batch (:func:`stack`, :func:`rows_of_snapshot`) into free
    slots of ``crowd``, whose last step was ``tick``, all checked before any is placed,
    each array assigned once for all of them, their last poses joining ``last_poses`` in
    one insertion. Returns ``(slots, shifts, poses)`` as :func:`import_slot` does, one
    entry per character.

    Raises:
        SnapshotError: another format, database or tick rate, or a malformed row.
    """
    n, rows, profiles = check_batch(crowd, batch)
    if n == 0:
        return [], [], None
    while int(np.count_nonzero(~crowd.active)) < n:
        crowd._grow()
    s = np.flatnonzero(~crowd.active)[:n]  # (ascending: as one by one would take them)
    shift = int(tick) - np.asarray(batch["tick"]).astype(np.int64)
    for name in SLOT_ARRAYS:
        getattr(crowd, name)[s] = rows[name]
    for table in SLOT_TABLES:
        t = getattr(crowd, table)
        for f in t.__dataclass_fields__:
            getattr(t, f)[s] = rows[f"{table}.{f}"]

    def shifted(a: NDArray[Any]) -> None:
        a[s] += shift.reshape(n, *([1] * (a.ndim - 1))).astype(a.dtype)

    for name in TICK_ARRAYS:
        shifted(getattr(crowd, name))
    for table, f in TICK_FIELDS:
        shifted(getattr(getattr(crowd, table), f))
    slots = s.tolist()
    for slot, prof in zip(slots, profiles, strict=True):
        assert prof is not None
        crowd.profiles[slot] = prof
        crowd.clip_masks[slot] = None
        crowd.mask_row[slot] = 0
        _derive_mask(crowd, slot, prof)
    crowd.settled[s] = False
    has = np.asarray(batch.get("pose.has", np.zeros(n, bool)), bool)
    # (one without a last pose is as new: its slot's old row is another character's)
    crowd._fresh.difference_update(s[has].tolist())
    crowd._fresh.update(s[~has].tolist())
    crowd._all_settled = False
    crowd._relayout()
    # their last poses join the last step's (what the next step's decisions compare with)
    if not has.any():
        return slots, shift.tolist(), None
    new = s[has]  # (ascending)
    p = crowd.last_poses
    parts: dict[str, Any] = {}
    if p is None:
        parts = {"tick": int(tick), "slots": new}
        for f in _POSES[1:]:
            got = batch.get(f"pose.{f}")
            parts[f] = None if got is None else np.asarray(got)[has]
    else:
        # (a slot freed since that step keeps its old row there: the import's replaces it)
        keep = ~np.isin(np.asarray(p.slots), new)
        old = np.asarray(p.slots)[keep]
        at = np.searchsorted(old, new)  # (positions in the old rows; new is ascending)
        parts = {"tick": p.tick, "slots": np.insert(old, at, new)}
        for f in _POSES[1:]:
            v, got = getattr(p, f), batch.get(f"pose.{f}")
            if v is None or got is None:
                parts[f] = None
            else:
                parts[f] = np.insert(np.asarray(v)[keep], at, np.asarray(got)[has], axis=0)
    parts["slots"].setflags(write=False)
    return slots, shift.tolist(), parts
