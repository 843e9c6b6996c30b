"""The crowd: every character's motion program as arrays, stepped all at once.

A character's *motion program* is a pair of tracks that reference database frames — the
clip now playing and the one it is fading out of — plus the time of its next decision.
It never holds motion data. Each tick, ``Crowd.step``:

1. runs decisions only for characters whose rest or clip just ended, all of a tick's at
   once (boolean masks over the database's idle clips, ``decisions``): pick the next
   balance shift from the current resting posture, filtered by the emotion's target
   intervals with a neutral fallback (section 3.3.1), or a supplemental idle; or start a
   rest whose length follows equation 2 (each character's own generator draws);
2. for all characters at once: samples both tracks from the shared arrays, aligns each clip
   to where the character stands (heading from the root, position from the feet), cross-
   fades in exponential-map space, adds emotional resting-posture offsets and Perlin noise
   on the principal components (only for characters with level of detail 0), blends the
   gesture overlay, plants the feet with two-joint IK, and places the character in the scene.

Spaces: *clip space* is a database clip's own world; *character space* is the character's
own frame (it starts facing +Z with its feet around the origin); the *scene* places each
character at ``position`` with ``heading`` (radians about +Y). The tick number is the only
clock; randomness comes from one seeded ``np.random.Generator`` per character, whose
state ``streams`` keeps so that a tick draws for all its characters at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.noise import FRACTAL_STD
from posecast.engine.core.rng import Streams
from posecast.engine.core.slots import SlotArrays
from posecast.engine.database.motiondb import MotionDB, Posture
from posecast.engine.idle import kernels
from posecast.engine.idle.calibration import TRAITS, character_draws, trait_factors
from posecast.engine.idle.decisions import (
    CandidatePools,
    any_rows,
    count_rows,
    gap_rows,
    kth_true,
    pack_rows,
    prefer_rows,
    unpack_rows,
)
from posecast.engine.idle.kernels import reference as K
from posecast.engine.idle.kernels import types as T
from posecast.engine.idle.kernels.types import (
    IK_RAMP,
    MAX_REACH,
    RELOCK_DISTANCE,
    FootState,
    Tracks,
)
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import Profile
from posecast.engine.idle.selection import eligible_words

__all__ = [
    "IK_RAMP", "MAX_FADE_SPEED", "MAX_REACH", "RELOCK_DISTANCE", "Crowd", "Event", "Overlay",
    "Phase", "Poses",
]  # fmt: skip


class Phase(IntEnum):
    REST = 0
    SHIFT = 1
    SUPPLEMENTAL = 2


_REST = int(Phase.REST)  # numpy compares plain ints several times faster than IntEnums


#: Largest joint rotation (radians, joints below the root) between the current pose and a
#: clip's first frame for the clip to be chosen (the *junction compatibility* filter):
#: a character whose arms are crossed does not start a clip whose arms hang, as no fade
#: turns a joint half a turn gracefully. All candidates stay when none is compatible, and
#: the filter applies only where there are several (``decisions.gap_rows`` measures it
#: against the database frame the character's idle motion shows: decisions never depend
#: on gesture layers or noise).
MAX_JUNCTION_GAP = 2.0
#: Fastest joint rotation a cross-fade may cause, radians per second (see _start_clip).
MAX_FADE_SPEED = 6.0
#: Balance shifts a performer must have recorded to be a character's own
#: (``Profile.one_performer``).
MIN_HOME_SHIFTS = 3
#: Base frequencies of the planted feet's wander (left x, left z, right x, right z), Hz.
FOOT_FREQ = np.array([0.11, 0.13, 0.12, 0.14], np.float32)


@dataclass
class Overlay:
    """A layer blended over the idle pose, e.g. a gesture (see ``blend`` / the realizer).

    Attributes:
        slots: ``(M,)`` int64 character slots.
        expmap: ``(M, J, 3)`` exponential maps in character space.
        weight: ``(M, J)`` per-joint weight of the overlay in [0, 1] (0 = idle only).
    """

    slots: NDArray[np.int64]
    expmap: NDArray[np.floating[Any]]
    weight: NDArray[np.floating[Any]]


@dataclass
class Poses:
    """The crowd's poses at one tick.

    Attributes:
        tick: the tick number.
        slots: ``(N,)`` int64 slots of the characters, ascending (read-only: the same
            array every tick while no character comes or goes).
        root_pos: ``(N, 3)`` float32 root positions in the scene, metres.
        rotations: ``(N, J, 4)`` float32 local joint rotations (w, x, y, z); the root's
            includes the character's heading.
        expmap: ``(N, J, 3)`` float32 the same rotations in character space as exp maps
            (the root's without the scene heading), the space blending happens in.
        feet: ``(N, 2, 3)`` float32 left/right ankle positions in the scene, metres.
        q16: ``(N, J, 3)`` uint16 ``rotations`` as q16 words (protocol SPEC 4.3, what
            ``posecast_protocol.quaternions.pack_wxyz`` gives), or None where the
            backend does not pack them (numpy).
    """

    tick: int
    slots: NDArray[np.int64]
    root_pos: NDArray[np.float32]
    rotations: NDArray[np.float32]
    expmap: NDArray[np.float32]
    feet: NDArray[np.float32]
    q16: NDArray[np.uint16] | None = None


@dataclass
class Event:
    """One decision of a motion program (kept for feedback, tests and statistics)."""

    slot: int
    tick: int
    kind: str  # "shift", "supplemental" or "rest"
    clip: int
    posture_from: int
    posture_to: int
    rest_ticks: int = 0
    emotion: tuple[float, float] = (0.0, 0.0)
    matched: bool = True  # the target interval contained the emotion (else neutral set)


@dataclass
class _Params(SlotArrays):
    """Profile parameters as per-slot arrays."""

    pause_min: NDArray[np.float64]
    pause_offset: NDArray[np.float64]
    alpha: NDArray[np.float64]
    beta: NDArray[np.float64]
    adapt: NDArray[np.bool_]
    noise_amp: NDArray[np.float64]
    noise_speed: NDArray[np.float64]
    speed: NDArray[np.float64]
    supp_rate: NDArray[np.float64]
    blend_time: NDArray[np.float64]
    tau: NDArray[np.float64]
    emo_posture: NDArray[np.float64]
    sway: NDArray[np.float64]
    foot_amp: NDArray[np.float64]

    @classmethod
    def empty(cls, n: int) -> _Params:
        return cls(*(np.zeros(n, dtype=bool if f == "adapt" else np.float64)
                     for f in cls.__dataclass_fields__))  # fmt: skip

    def set(self, slot: int, p: Profile, f: dict[str, float]) -> None:
        """Slot ``slot`` gets profile ``p`` scaled by its trait factors ``f``
        (``calibration.trait_factors``)."""
        self.pause_min[slot] = p.pause_min * f["pause"]
        self.pause_offset[slot] = p.pause_offset * f["pause"]
        self.alpha[slot] = p.alpha
        self.beta[slot] = p.beta
        self.adapt[slot] = p.adapt_pause
        self.noise_amp[slot] = p.noise_amplitude * f["noise_amplitude"]
        self.noise_speed[slot] = p.noise_speed * f["noise_speed"]
        self.speed[slot] = p.speed * f["speed"]
        self.supp_rate[slot] = p.supplemental_rate
        self.blend_time[slot] = p.blend_time
        self.tau[slot] = p.emotion_tau
        self.emo_posture[slot] = p.emotional_posture
        self.sway[slot] = min(p.sway * f["sway"], 3.0)
        self.foot_amp[slot] = min(p.foot_motion * f["foot_motion"], 0.05)


def _rot_y(yaw: Any, v: NDArray[Any]) -> NDArray[Any]:
    """Rotate ``v (..., 3)`` about +Y by ``yaw (...)`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


@dataclass
class Crowd:
    """All characters' state, as arrays indexed by slot.

    Args:
        db: the shared motion database (read-only).
        tick_rate: ticks per second (the engine's clock is the tick number).
        library: derived tables; built from ``db`` if not given (share one across crowds).
        record_events: keep every decision in ``events`` (tests, statistics).
        capacity: slots allocated at first (doubled whenever full).
        backend: the pose pipeline, ``"auto"`` (numba if installed, else numpy),
            ``"numpy"`` or ``"numba"`` (see ``kernels``).
        wide_vectors: 512-bit vectors for the compiled pipeline on AVX-512 CPUs
            (``kernels.target``; one choice per process).
        trait_spread: log-spread of each trait among the characters
            (``calibration.TRAIT_SPREAD`` if None; a calibration's own when measuring it).
    """

    db: MotionDB
    tick_rate: float = 30.0
    library: IdleLibrary | None = None
    record_events: bool = False
    capacity: int = 16
    events: list[Event] = field(default_factory=list)
    backend: str = "auto"
    wide_vectors: bool = True
    trait_spread: dict[str, float] | None = None

    def __post_init__(self) -> None:
        if not 1.0 <= self.tick_rate <= 1000.0:
            raise ValueError(f"tick_rate must be in [1, 1000] Hz, got {self.tick_rate}")
        if self.library is None:
            self.library = build_library(self.db)
        self.lib: IdleLibrary = self.library
        self.kernels: T.Backend = kernels.backend(self.backend, wide_vectors=self.wide_vectors)
        self.backend = self.kernels.name
        db = self.db
        self.frames = T.Frames(
            *(_read_only(a) for a in (db.expmap, db.root_pos, db.contacts, db.clip_start,
                                      db.clip_stop))
        )  # fmt: skip
        self.basis = K.basis(self.lib.style_offsets, self.lib.noise_components)
        # Decisions read these per clip: plain arrays (indexing a memmap is slow).
        self._clip_len = self.frames.clip_stop - self.frames.clip_start
        self._clip_to = _read_only(np.asarray(db.clip_to))
        self._rotations = _read_only(db.rotations)
        n = max(1, self.capacity)
        self.capacity = n
        self.active = np.zeros(n, bool)
        self.phase = np.zeros(n, np.int8)
        self.category = np.full(n, int(Posture.BOTH), np.int8)
        self.cur = Tracks.empty(n)
        self.prev = Tracks.empty(n)
        self.blend_start = np.zeros(n, np.int64)
        self.blend_ticks = np.zeros(n, np.int64)
        self.next_event = np.zeros(n, np.int64)
        self.last_clip = np.full(n, -1, np.int64)
        self.forced_target = np.full(n, -1, np.int8)
        self.emotion = np.zeros((n, 2))
        self.emotion_target = np.zeros((n, 2))
        # Smoothing settles: True where the last step left the emotion as it was (at its
        # target, or as near as float64 steps get) with its style weights up to date, so
        # that the next step would change nothing until the target, the profile or dt
        # changes (those clear it); ``_all_settled``: every slot is.
        self.settled = np.zeros(n, bool)
        self._all_settled = False
        self._settled_dt: float | None = None
        self.params = _Params.empty(n)
        self.lod = np.zeros(n, np.int8)
        self.position = np.zeros((n, 3))
        self.heading = np.zeros(n)
        k = self.lib.noise_components.shape[0]
        self.noise_phase = np.zeros((n, k))
        # each character's trait draws (calibration.TRAITS) and its feet's wander: noise
        # phases, and the offset (metres, x and z of each foot) applied to planted feet
        self.traits = np.zeros((n, len(TRAITS)))
        # each character's own performer (an id of ``lib.decisions.performers``, -1: none),
        # drawn among those who recorded balance shifts (``Profile.one_performer``)
        self.home = np.full(n, -1, np.int64)
        # the pose each character's sway scales its joints about: the mean resting pose of
        # the performer of the clip it was added in (``IdleLibrary.performer_pose``)
        self.pose_ref = np.zeros((n, self.db.skeleton.num_joints, 3), np.float32)
        t = self.lib.decisions
        shifts = np.bincount(t.performer[~t.supplemental], minlength=len(t.performers))
        self._home_choices = np.flatnonzero(shifts >= MIN_HOME_SHIFTS)
        self.foot_phase = np.zeros((n, 4))
        self.foot_off = np.zeros((n, 4))
        # Per-slot caches of the coefficients: noise amplitudes follow the profile; in
        # ``coef`` (S style weights, then K noise coefficients, over ``self.basis``) style
        # weights are recomputed only where the emotion or the posture weight changed
        # since ``style_emotion``/``style_strength`` (NaN: never computed).
        self.noise_amp = np.zeros((n, k))
        self.coef = np.zeros((n, self.basis.shape[0]), np.float32)
        self.style_emotion = np.full((n, 2), np.nan)
        self.style_strength = np.full(n, np.nan)
        self.feet = FootState.empty(n)
        # the database frame a character was added on (its pose until its first step)
        self.spawn_frame = np.zeros(n, np.int64)
        self.last_poses: Poses | None = None
        self._fresh: set[int] = set()  # slots added since the last step
        self.profiles: list[Profile | None] = [None] * n
        # each character's generator (np.random.default_rng(seed)) as per-slot state
        self.streams = Streams.empty(n)
        self.clip_masks: list[NDArray[np.bool_] | None] = [None] * n
        # each slot's row of candidate columns (its clip mask's, see decisions)
        self._pools = CandidatePools(self.lib.decisions)
        self.mask_row = np.zeros(n, np.int64)
        # the junction-compatible columns (``MAX_JUNCTION_GAP``) from each idle clip's end
        self._compatible = pack_rows(self.lib.decisions.gap <= MAX_JUNCTION_GAP)
        self._layout_cache: tuple[NDArray[np.int64], NDArray[np.bool_], bool, bool] | None
        self._layout_cache = None
        self._foot_cache: (
            tuple[slice | NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]] | None
        ) = None
        self.last_tick: int | None = None

    # ------------------------------------------------------------------ management
    @property
    def num_characters(self) -> int:
        return int(self.active.sum())

    def slots(self) -> NDArray[np.int64]:
        return np.flatnonzero(self.active)

    def _grow(self) -> None:
        n = self.capacity * 2
        for name in ("active", "phase", "category", "blend_start", "blend_ticks",
                     "next_event", "last_clip", "lod", "heading", "forced_target",
                     "spawn_frame", "settled", "mask_row", "home"):  # fmt: skip
            a = getattr(self, name)
            b = np.zeros(n, dtype=a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)
        for name in ("emotion", "emotion_target", "position", "noise_phase",
                     "noise_amp", "coef", "style_emotion", "style_strength", "traits",
                     "foot_phase", "foot_off", "pose_ref"):  # fmt: skip
            a = getattr(self, name)
            b = np.zeros((n, *a.shape[1:]), dtype=a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)
        self.cur.grow(n)
        self.prev.grow(n)
        self.params.grow(n)
        self.feet.grow(n)
        self.streams.grow(n)
        pad = n - self.capacity
        self.profiles += [None] * pad
        self.clip_masks += [None] * pad
        self.capacity = n

    def add(
        self,
        seed: int,
        profile: Profile | None = None,
        *,
        emotion: tuple[float, float] = (0.0, 0.0),
        position: tuple[float, float, float] = (0.0, 0.0, 0.0),
        heading: float = 0.0,
        lod: int = 0,
        tick: int = 0,
    ) -> int:
        """Add a character; returns its slot. It starts resting at ``tick``."""
        free = np.flatnonzero(~self.active)
        if free.size == 0:
            self._grow()
            free = np.flatnonzero(~self.active)
        s = int(free[0])
        rng = np.random.default_rng(seed)
        self.traits[s], self.foot_phase[s], u = character_draws(seed)
        choices = self._home_choices
        self.home[s] = int(choices[min(int(u * choices.size), choices.size - 1)]) \
            if choices.size else -1  # fmt: skip
        self.foot_off[s] = 0.0
        self.set_profile(s, profile or Profile())
        self.active[s] = True
        self._relayout()
        e = _clamp_disc(np.asarray(emotion, dtype=np.float64))
        self.emotion[s] = e
        self.emotion_target[s] = e
        self.position[s] = position
        self.heading[s] = heading
        self.lod[s] = lod
        self.noise_phase[s] = rng.uniform(0.0, 1.0e4, size=self.noise_phase.shape[1])
        self.style_emotion[s] = np.nan
        self._unsettle(s)
        self.last_clip[s] = -1
        self.forced_target[s] = -1
        self._start_initial_rest(s, tick, rng)
        return s

    def remove(self, slot: int) -> None:
        self._check(slot)
        self.active[slot] = False
        self.profiles[slot] = None
        self.clip_masks[slot] = None
        self._relayout()

    def _check(self, slot: int) -> None:
        if not (0 <= slot < self.capacity and self.active[slot]):
            raise KeyError(f"no character in slot {slot}")

    def set_profile(self, slot: int, profile: Profile) -> None:
        """Give the character in ``slot`` ``profile`` (nothing changes if it is refused).

        Raises:
            ValueError: ``profile.performers`` recorded no clip, or no balance shift.
        """
        mask, row = None, 0
        if profile.performers:
            who = ", ".join(profile.performers)
            mask = np.isin(np.asarray(self.db.clip_performers), list(profile.performers))
            if not mask.any():
                raise ValueError(
                    f"no clips recorded by {who}; known performers: "
                    f"{', '.join(sorted(set(self.db.clip_performers)))}"
                )
            row = self._pools.row_of(mask[self.lib.decisions.clips])
            if not self._pools.has_shift[row] and self._pools.has_shift[0]:
                raise ValueError(f"no balance shifts recorded by {who}")
        elif profile.one_performer and self.home[slot] >= 0:
            # one person: the clips of the character's own performer (drawn at ``add``)
            mask = self.lib.decisions.clip_performer == self.home[slot]
            row = self._pools.row_of(mask[self.lib.decisions.clips])
        self.profiles[slot] = profile
        f = trait_factors(self.traits[slot], profile.individuality, self.trait_spread)
        self.params.set(slot, profile, f)
        self._unsettle(slot)
        self.noise_amp[slot] = K.noise_amplitudes(
            self.lib.noise_std, self.params.noise_amp[slot : slot + 1], np.ones(1, bool)
        )[0]
        self.clip_masks[slot] = mask
        self.mask_row[slot] = row
        self._relayout()

    def set_emotion(self, slot: int, evaluation: float, activation: float, *,
                    immediate: bool = False) -> None:  # fmt: skip
        """Set the target emotion; it is approached smoothly (``Profile.emotion_tau``)."""
        self._check(slot)
        e = _clamp_disc(np.array([evaluation, activation], dtype=np.float64))
        self.emotion_target[slot] = e
        if immediate:
            self.emotion[slot] = e
        self._unsettle(slot)

    def _relayout(self) -> None:
        """Forget what ``_layout`` keeps (a character came or went, or its profile or level
        of detail changed)."""
        self._layout_cache = None
        self._foot_cache = None

    def _layout(self) -> tuple[NDArray[np.int64], NDArray[np.bool_], bool, bool]:
        """``(idx, near, any, all)``: the active slots ``(n,)`` ascending (read-only) and
        which of them get posture noise ``(n,)`` bool (level of detail 0, a noise
        amplitude), kept until ``_relayout``."""
        if self._layout_cache is None:
            idx = np.flatnonzero(self.active)
            idx.setflags(write=False)
            near = (self.lod[idx] == 0) & (self.params.noise_amp[idx] > 0)
            self._layout_cache = (idx, near, bool(near.any()), bool(near.all()))
        return self._layout_cache

    def _unsettle(self, slot: int) -> None:
        self.settled[slot] = False
        self._all_settled = False

    def set_pause_adaptation(self, slot: int, on: bool) -> None:
        """Switch equation 2 on or off (e.g. off while the character speaks)."""
        self._check(slot)
        self.params.adapt[slot] = on

    def set_lod(self, slot: int, lod: int) -> None:
        """Level of detail: 0 = full (posture noise and foot wander on), >= 1 = far away
        (both off)."""
        self._check(slot)
        self.lod[slot] = lod
        self._relayout()

    def set_placement(self, slot: int, position: tuple[float, float, float] | None = None,
                      heading: float | None = None) -> None:  # fmt: skip
        self._check(slot)
        if position is not None:
            self.position[slot] = position
        if heading is not None:
            self.heading[slot] = heading

    def request_shift(self, slot: int, target: int, tick: int) -> None:
        """Shift to resting posture ``target`` (a ``Posture``) as soon as possible.

        A resting character starts the shift at ``tick``; one that is shifting does so
        after its current clip. Nothing happens if it already rests in ``target``.
        """
        self._check(slot)
        if target not in (int(Posture.LEFT), int(Posture.RIGHT), int(Posture.BOTH)):
            raise ValueError(f"target must be a resting posture (0, 1, 2), got {target}")
        self.forced_target[slot] = target
        if self.phase[slot] == Phase.REST:
            if int(self.category[slot]) == target:
                self.forced_target[slot] = -1
            else:  # (once the last cross-fade is over, as a rest is)
                fade_end = int(self.blend_start[slot] + self.blend_ticks[slot])
                self.next_event[slot] = max(min(int(self.next_event[slot]), tick), fade_end)

    def snapshot(self) -> dict[str, NDArray[Any]]:
        """The whole state as new arrays (``persist.snapshot``: slots, tracks, generators,
        caches, the last poses, profiles field by field), for :meth:`restore`."""
        from posecast.engine.idle import persist

        return persist.snapshot(self)

    def capture(self) -> Callable[[], dict[str, NDArray[Any]]]:
        """:meth:`snapshot` in two halves (``persist.capture``): the copies now, the
        arrays from them when the returned function is called (in another thread)."""
        from posecast.engine.idle import persist

        return persist.capture(self)

    def restore(self, arrays: dict[str, NDArray[Any]]) -> None:
        """Take the state of a :meth:`snapshot` (of a crowd on the same database): the next
        steps give, bit for bit, what the snapshotted crowd's would have given."""
        from posecast.engine.idle import persist

        poses = persist.restore(self, arrays)
        self.last_poses = None if poses is None else Poses(**poses)

    def export_slot(self, slot: int) -> dict[str, NDArray[Any]]:
        """One character's whole state (``persist.export_slot``), for :meth:`import_slot`
        into a crowd on the same database (another process's: a cluster moving it)."""
        from posecast.engine.idle import persist

        return persist.export_slot(self, slot)

    def import_slot(self, arrays: dict[str, NDArray[Any]], tick: int | None = None) -> int:
        """Add the character of an :meth:`export_slot`; returns its slot. Its next step
        here continues its motion from the step after the exported one, whatever this
        crowd's tick: tick numbers and the phases of its posture noise and feet's wander
        (functions of time) are shifted to this crowd's clock (``tick``, the tick of its
        last step; default ``last_tick``).

        Raises:
            persist.SnapshotError: another database, tick rate or format.
        """
        return self.import_slots([arrays], tick)[0]

    def import_slots(
        self, states: list[dict[str, NDArray[Any]]], tick: int | None = None
    ) -> list[int]:
        """:meth:`import_slot` of several characters at once (all checked before any is
        placed; their last poses join in one insertion); returns their slots."""
        from posecast.engine.idle import persist

        return self.import_batch(persist.stack(self, states), tick)

    def import_batch(self, batch: dict[str, NDArray[Any]], tick: int | None = None) -> list[int]:
        """:meth:`import_slots` of a batch of characters (``persist.stack``, or
        ``persist.rows_of_snapshot``: a stopped process's snapshot read directly), each
        array assigned once for all; returns their slots."""
        from posecast.engine.idle import persist

        if tick is None:
            tick = -1 if self.last_tick is None else self.last_tick
        slots, shifts, poses = persist.import_batch(self, batch, tick)
        if poses is not None:
            self.last_poses = Poses(**poses)
        moved = [(s, sh) for s, sh in zip(slots, shifts, strict=True) if sh]
        if moved:
            freq = np.asarray(self.lib.noise_freq, np.float32).astype(np.float64)
            rows = np.array([s for s, _ in moved], np.int64)
            dt = np.array([sh / self.tick_rate for _, sh in moved])[:, None]
            self.noise_phase[rows] -= dt * freq * self.params.noise_speed[rows][:, None]
            self.foot_phase[rows] -= dt * FOOT_FREQ.astype(np.float64)
        return slots

    # ------------------------------------------------------------------ decisions
    def generator(self, slot: int) -> np.random.Generator:
        """A copy of the character's generator in its current state (``streams``)."""
        self._check(slot)
        return self.streams.generator(slot)

    def _start_initial_rest(self, s: int, tick: int, rng: np.random.Generator) -> None:
        """Start ``s`` resting at the end of a balance shift drawn with ``rng`` (its new
        generator, which ``streams`` takes over for the rest's length and later draws)."""
        # Where the character stands: the end of a balance shift (of its performers), or
        # of any clip a database without shifts has (``IdleLibrary.hold_clips``).
        pool = self.lib.hold_clips
        mask = self.clip_masks[s]
        if mask is not None and mask[pool].any():
            pool = pool[mask[pool]]
        clip = int(pool[rng.integers(pool.size)])
        last = self.db.clip_length(clip) - 1
        f = int(self.db.clip_start[clip]) + last
        feet = self.lib.foot_pos[f].astype(np.float64)
        yaw = -float(self.lib.root_yaw[f])
        mid = _rot_y(np.float64(yaw), feet.mean(axis=0))
        off = np.array([-mid[0], 0.0, -mid[2]])
        for tr in (self.cur, self.prev):
            tr.clip[s] = clip
            tr.pos0[s] = last
            tr.t0[s] = tick
            tr.rate[s] = 0.0
            tr.yaw[s] = yaw
            tr.off[s] = off
            tr.sway[s] = self.params.sway[s]
        self.category[s] = int(self.db.clip_to[clip])
        self.feet.locked[s] = False
        self.feet.weight[s] = 0.0
        self.feet.last[s] = _rot_y(np.float64(yaw), feet) + off
        self.spawn_frame[s] = f
        self.pose_ref[s] = self.lib.performer_pose[self.lib.decisions.clip_performer[clip]]
        self._fresh.add(s)
        self.feet.last_root_yaw[s] = 0.0
        self.blend_start[s] = tick
        self.blend_ticks[s] = 0
        self.streams.load(s, rng)
        one = np.array([s], np.int64)
        self._begin_rests(one, tick, self.cur.clip[one], record=False)

    def _decide(self, due: NDArray[np.int64], tick: int) -> None:
        """Decisions of the characters ``due (D,)`` (slots, ascending) whose rest or clip
        ends at ``tick``, all at once; events are recorded in slot order."""
        first = len(self.events)
        resting = self.phase[due] == _REST
        ends = due[~resting]
        if ends.size:
            clips = self.cur.clip[ends]
            to = self._clip_to[clips]
            self.category[ends] = np.where(to >= 0, to, self.category[ends])
            # Hold the clip's last frame: the rest posture is where the shift ended.
            self.cur.pos0[ends] = self._track_pos(self.cur, ends, tick)
            self.cur.t0[ends] = tick
            self.cur.rate[ends] = 0.0
            self._begin_rests(ends, tick, clips)
        if ends.size < due.size:
            self._end_rests(due[resting], tick)
        if len(self.events) - first > 1:
            self.events[first:] = sorted(self.events[first:], key=lambda ev: ev.slot)

    def _begin_rests(self, slots: NDArray[np.int64], tick: int, clips: NDArray[np.int64],
                     record: bool = True) -> None:  # fmt: skip
        """Start a rest of ``slots (R,)`` at ``tick``, its length drawn from equation 2
        (one draw from each character's generator); ``clips (R,)`` the clips held."""
        p = self.params
        u = self.streams.random(slots)  # each generator's random(): its uniform(0.0, 1.0)
        fixed = p.pause_offset[slots]
        adapted = (p.alpha[slots] - self.emotion[slots, 1]) * p.beta[slots] * fixed
        offset = np.where(p.adapt[slots], adapted, fixed)
        pause = p.pause_min[slots] + u * np.maximum(offset, 0.0)
        ticks = np.maximum(1.0, np.rint(pause * self.tick_rate)).astype(np.int64)
        # A rest lasts at least until the last cross-fade is over: a clip that started
        # within a fade would cut it short, and the pose would jump to the faded-out clip.
        fade_end = self.blend_start[slots] + self.blend_ticks[slots]
        ticks = np.maximum(ticks, fade_end - tick)
        self.phase[slots] = int(Phase.REST)
        self.next_event[slots] = tick + ticks
        if record and self.record_events:
            cat, emo = self.category[slots].tolist(), self.emotion[slots].tolist()
            for s, clip, c, n, (e, a) in zip(slots.tolist(), clips.tolist(), cat,
                                             ticks.tolist(), emo, strict=True):  # fmt: skip
                self.events.append(Event(s, tick, "rest", clip, c, c, n, (e, a)))

    def _end_rests(self, slots: NDArray[np.int64], tick: int) -> None:
        """End the rests of ``slots (R,)``: each starts a supplemental idle (with the
        profile's probability) or a balance shift out of its resting posture, chosen by the
        rules of ``select_transition`` among the clips compatible with its pose
        (``MAX_JUNCTION_GAP``), avoiding the clip just played. Vectorized over characters as
        ``(R, W)`` bit rows over the idle clips (``decisions``), both pools of every row
        built before the draws; each character's generator draws what the one-character
        rules would draw, in the same order."""
        t = self.lib.decisions
        if t.num_columns == 0:  # no balance shift, no supplemental idle: rest on
            self._begin_rests(slots, tick, self.cur.clip[slots])
            return
        pools = self._pools
        n = slots.size
        m = self.mask_row[slots]
        at = self.category[slots].astype(np.int64) + 1  # index of the resting posture
        forced = self.forced_target[slots].astype(np.int64)
        self.forced_target[slots] = -1  # a requested shift is served (or met) now
        wants = (forced >= 0) & (forced != at - 1)
        cands = pools.shifts.reshape(-1, pools.shifts.shape[-1]).take(4 * m + at, axis=0)
        if wants.any():  # toward the requested posture, where a shift goes there
            w = np.flatnonzero(wants)
            w = w[pools.has_shift_to[m[w], at[w], forced[w]]]
            cands[w] = pools.shifts_to[m[w], at[w], forced[w]]
        draw = ~wants & pools.has_supplemental[m]

        held = self.cur.clip[slots]
        pos = self._track_pos(self.cur, slots, tick)
        frames = (self.frames.clip_start[held] + np.rint(pos)).astype(np.int64)
        col = t.column[held]
        gaps: NDArray[np.float64] | None = None
        if ((col >= 0) & (t.last_frame[col] == frames)).all():
            compatible = self._compatible.take(col, axis=0)  # each holds its clip's last frame
        else:
            gaps = gap_rows(t, self._rotations, held, frames)
            compatible = pack_rows(gaps <= MAX_JUNCTION_GAP)
        supp = pools.supplemental.take(m, axis=0)
        supp = prefer_rows(supp, supp & compatible)
        last = self.last_clip[slots]
        avoid = np.where(last >= 0, t.column[np.maximum(last, 0)], -1)
        # Each character draws a supplemental idle with the profile's probability (where
        # one is allowed and no shift was requested: random(), the same number as
        # uniform()), then one clip uniformly from the pool that won (integers()).
        is_supp = np.zeros(n, bool)
        d = np.flatnonzero(draw)
        if d.size:
            is_supp[d] = self.streams.random(slots[d]) < self.params.supp_rate[slots[d]]
        # A character with no shift to make (a database without balance shifts, or none
        # of its performers') and no supplemental idle rests on.
        go = is_supp | any_rows(cands)
        if not go.all():
            again = slots[~go]
            self._begin_rests(again, tick, self.cur.clip[again])
            if not go.any():
                return
            keep = np.flatnonzero(go)
            slots, n = slots[keep], keep.size
            cands, supp, is_supp, held = cands[keep], supp[keep], is_supp[keep], held[keep]
            pos, col, compatible = pos[keep], col[keep], compatible[keep]
            gaps = None if gaps is None else gaps[keep]
            avoid = avoid[keep]
        shift = np.zeros_like(cands)
        matched = np.zeros(n, bool)
        sh = np.flatnonzero(any_rows(cands))  # (a supplemental-only row has none)
        if sh.size:
            cs = cands[sh]
            shift[sh], matched[sh] = eligible_words(
                prefer_rows(cs, cs & compatible[sh]), self.emotion[slots[sh]], t.words,
                t.clip_performer[held[sh]], avoid[sh],
            )  # fmt: skip
        pool_words = np.where(is_supp[:, None], supp, shift)
        k = self.streams.integers(slots, count_rows(pool_words))
        rows = np.arange(n)
        pool = unpack_rows(pool_words, t.num_columns)
        chosen_col = kth_true(pool, k)
        matched |= is_supp
        clips = t.clips[chosen_col]
        self.phase[slots] = np.where(is_supp, int(Phase.SUPPLEMENTAL), int(Phase.SHIFT))
        gap = t.gap[col, chosen_col] if gaps is None else gaps[rows, chosen_col]
        self._start_clips(slots, tick, clips, gap, pos)
        self.last_clip[slots] = clips
        if self.record_events:
            emo = self.emotion[slots].tolist()
            for r, s in enumerate(slots.tolist()):
                c = int(clips[r])
                self.events.append(Event(
                    s, tick, "supplemental" if is_supp[r] else "shift", c,
                    int(self.db.clip_from[c]), int(self.db.clip_to[c]), 0,
                    (emo[r][0], emo[r][1]), bool(matched[r]),
                ))  # fmt: skip

    def _start_clips(self, slots: NDArray[np.int64], tick: int, clips: NDArray[np.int64],
                     gap: NDArray[np.float64], pos: NDArray[np.float64]) -> None:  # fmt: skip
        """Fade ``slots (R,)`` from whatever plays now into ``clips (R,)``, aligned to where
        each character stands; ``gap (R,)`` radians, the junction gap from the pose now to
        each clip's first frame (see ``MAX_JUNCTION_GAP``); ``pos (R,)`` the current
        track's position now (``_track_pos``)."""
        cur, prev, fs = self.cur, self.prev, self.feet
        # The outgoing track keeps playing (clamped at its end) during the fade.
        for name in ("clip", "rate", "yaw", "off", "sway"):
            getattr(prev, name)[slots] = getattr(cur, name)[slots]
        prev.pos0[slots] = pos
        prev.t0[slots] = tick
        f0 = self.frames.clip_start[clips]
        # Align each clip's feet (two points: heading and position) onto where the feet
        # stand now; with feet close together the foot line is unreliable and the root's
        # heading is used instead.
        h = np.where(fs.locked[slots][:, :, None], fs.lock[slots], fs.last[slots])  # (R, 2, 3)
        tf = self.lib.foot_pos[f0].astype(np.float64)
        dh, dt = h[:, 0] - h[:, 1], tf[:, 0] - tf[:, 1]  # (R, 3) left - right
        dhx, dhz, dtx, dtz = dh[:, 0], dh[:, 2], dt[:, 0], dt[:, 2]
        yaw = fs.last_root_yaw[slots] - self.lib.root_yaw[f0].astype(np.float64)
        feet_yaw = np.arctan2(dtz, dtx) - np.arctan2(dhz, dhx)
        d = feet_yaw - yaw
        # Trust the feet unless they disagree with the root by more than 45 degrees (feet
        # side by side but turned, or crossed).
        trust = (np.minimum(np.hypot(dhx, dhz), np.hypot(dtx, dtz)) > 0.1) & (
            np.abs(np.arctan2(np.sin(d), np.cos(d))) < math.pi / 4
        )
        yaw = np.where(trust, feet_yaw, yaw)
        c, sn = np.cos(yaw), np.sin(yaw)
        mt, mh = (tf[:, 0] + tf[:, 1]) / 2, (h[:, 0] + h[:, 1]) / 2  # (R, 3) midpoints
        tx, tz, mx, mz = mt[:, 0], mt[:, 2], mh[:, 0], mh[:, 2]
        rate = self.params.speed[slots] * self.db.fps / self.tick_rate
        cur.clip[slots] = clips
        cur.pos0[slots] = 0.0
        cur.t0[slots] = tick
        cur.rate[slots] = rate
        cur.yaw[slots] = yaw
        cur.sway[slots] = self.params.sway[slots]
        off = np.zeros((slots.size, 3))
        off[:, 0] = mx - (c * tx + sn * tz)
        off[:, 2] = mz - (-sn * tx + c * tz)
        cur.off[slots] = off
        self.blend_start[slots] = tick
        # Fade for the profile's blend time, longer when the poses differ a lot, so that
        # no joint turns faster than MAX_FADE_SPEED (the smoothstep's peak slope is 1.5).
        need = 1.5 * gap / MAX_FADE_SPEED * self.tick_rate
        base = self.params.blend_time[slots] * self.tick_rate
        self.blend_ticks[slots] = np.maximum(1.0, np.ceil(np.maximum(base, need))).astype(np.int64)
        length = self._clip_len[clips] - 1
        self.next_event[slots] = tick + np.maximum(1.0, np.ceil(length / rate)).astype(np.int64)

    def _track_pos(self, tr: Tracks, slots: NDArray[np.int64], tick: int) -> NDArray[np.float64]:
        """``(R,)`` float64 frames from the clip's start that track ``tr`` shows at
        ``tick`` for ``slots (R,)`` (clamped to the clip)."""
        length = (self._clip_len[tr.clip[slots]] - 1).astype(np.float64)
        pos = tr.pos0[slots] + tr.rate[slots] * (tick - tr.t0[slots])
        return np.minimum(np.maximum(pos, 0.0), length)

    # ------------------------------------------------------------------ the tick
    def step(self, tick: int, overlay: Overlay | None = None) -> Poses:
        """Advance every character to ``tick`` and return their poses.

        Ticks should increase by one per call (a skipped tick simply jumps ahead).
        ``overlay`` blends gesture layers over the idle pose of some characters.
        """
        dt = 1.0 / self.tick_rate if self.last_tick is None else \
            max(1, tick - self.last_tick) / self.tick_rate  # fmt: skip
        self.last_tick = tick
        idx = self._layout()[0]
        n = idx.size
        # Per-slot arrays are read as views where the slots are 0 .. n - 1 (the usual case:
        # slots are reused lowest first), else gathered.
        rows: slice | NDArray[np.int64] = slice(0, n) if n == 0 or idx[-1] == n - 1 else idx
        # 1. Decisions, only where a rest or a clip ended.
        due = idx[self.next_event[rows] <= tick]
        if due.size:
            self._decide(due, tick)

        # 2. Emotion smoothing toward the targets, where it is not settled.
        moving = self._smooth_emotions(idx, rows, dt)

        # 3. Coefficients over the basis: emotional resting-posture weights, then Perlin
        # noise on the principal components (only for characters with level of detail 0).
        coef = self._coefficients(idx, rows, tick, moving)
        ov = self._overlay_rows(idx, overlay)
        self._wander_feet(tick)

        # 4. Poses, chunk by chunk: one matrix product, then the element-wise pipeline.
        out = T.Output.empty(n, q16=self.kernels.packs_q16)
        state = T.State(self.cur, self.prev, self.blend_start, self.blend_ticks, self.heading,
                        self.position, self.feet, self.pose_ref)  # fmt: skip
        with _blas_single_thread():
            buf = np.empty((min(n, T.CHUNK), self.basis.shape[1]), np.float32)
            for a in range(0, n, T.CHUNK):
                b = min(a + T.CHUNK, n)
                delta = np.matmul(coef[a:b], self.basis, out=buf[: b - a])
                self.kernels.pose_chunk(state, self.frames, idx[a:b], tick, dt, delta,
                                        _rows(ov, a, b), out.rows(a, b))  # fmt: skip
        self.last_poses = Poses(tick, idx, out.root_pos, out.rotations, out.expmap, out.feet,
                                out.q16)  # fmt: skip
        self._fresh.clear()
        return self.last_poses

    def _foot_rows(self) -> tuple[slice | NDArray[np.int64], NDArray[np.float64],
                                  NDArray[np.float64]]:  # fmt: skip
        """The slots whose planted feet wander (level of detail 0, ``foot_amp > 0``) as
        per-slot rows (a slice where they are 0 .. m-1), their fractal amplitudes ``(m,
        4)`` and noise speeds ``(m,)`` (ones), kept until ``_relayout``."""
        if self._foot_cache is None:
            idx = self._layout()[0]
            sel = idx[(self.lod[idx] == 0) & (self.params.foot_amp[idx] > 0)]
            rows: slice | NDArray[np.int64] = sel
            if sel.size and sel[-1] == sel.size - 1:
                rows = slice(0, sel.size)
            amp = np.repeat(self.params.foot_amp[sel, None] / FRACTAL_STD, 4, axis=1)
            self._foot_cache = (rows, amp, np.ones(sel.size))
        return self._foot_cache

    def _wander_feet(self, tick: int) -> None:
        """Move the planted feet of ``_foot_rows`` by the change of their wander (fractal
        noise of ``foot_amp`` metres per axis, ``FOOT_FREQ``) since the last tick: the IK
        keeps them on their target, so they creep by millimetres as people's do."""
        rows, amp, ones = self._foot_rows()
        m = amp.shape[0]
        if not m:
            return
        off = np.empty((m, 4), np.float32)
        self.kernels.noise_coefficients(tick / self.tick_rate, FOOT_FREQ, ones,
                                        self.foot_phase[rows], amp, off)  # fmt: skip
        d = off - self.foot_off[rows]  # (m, 4): left x, left z, right x, right z
        self.foot_off[rows] = off
        locked = self.feet.locked[rows]
        lock = self.feet.lock[rows]  # (m, 2, 3), a view where rows is a slice
        lock[..., 0] += d[:, 0::2] * locked
        lock[..., 2] += d[:, 1::2] * locked
        if not isinstance(rows, slice):
            self.feet.lock[rows] = lock

    def last_expmap(self, slots: NDArray[np.int64]) -> NDArray[np.float32]:
        """``(n, J, 3)`` float32 exp maps of the characters in ``slots (n,)`` at their last
        output (``Poses.expmap``: character space, the root's without the scene heading);
        a character added since the last step: its first database frame."""
        slots = np.asarray(slots, np.int64)
        out = self.db.expmap[self.spawn_frame[slots]].astype(np.float32)
        p = self.last_poses
        if p is not None and p.slots.size and slots.size:
            at = np.minimum(np.searchsorted(p.slots, slots), p.slots.size - 1)
            seen = p.slots[at] == slots
            if self._fresh:  # a reused slot's last pose is its former character's
                seen &= ~np.isin(slots, np.fromiter(self._fresh, np.int64))
            out[seen] = p.expmap[at[seen]]
        return out

    def _smooth_emotions(
        self, idx: NDArray[np.int64], rows: slice | NDArray[np.int64], dt: float
    ) -> NDArray[np.int64]:
        """One step of every unsettled emotion of the characters ``idx (n,)`` (per-slot
        arrays indexed by ``rows``) toward its target, ``dt`` seconds (``Profile.
        emotion_tau``); returns ``(m,)`` the slots it stepped, ascending."""
        if dt != self._settled_dt:  # another step size: any emotion may move again
            self._settled_dt = dt
            self.settled[:] = False
            self._all_settled = False
        if self._all_settled:
            return np.zeros(0, np.int64)
        moving = idx[~self.settled[rows]]
        tau = self.params.tau[moving]
        k = np.where(tau > 0, 1.0 - np.exp(-dt / np.maximum(tau, 1e-9)), 1.0)
        emotion = self.emotion[moving]
        stepped = emotion + k[:, None] * (self.emotion_target[moving] - emotion)
        self.emotion[moving] = stepped
        # bit for bit (a zero's sign too): the next step's inputs would be these
        still = (stepped.view(np.int64) == emotion.view(np.int64)).all(axis=1)
        self.settled[moving] = still
        self._all_settled = bool(still.all())
        return moving

    def _coefficients(
        self,
        idx: NDArray[np.int64],
        rows: slice | NDArray[np.int64],
        tick: int,
        check: NDArray[np.int64],
    ) -> NDArray[np.float32]:
        """``(n, S + K)`` float32 coefficients of the characters ``idx (n,)`` (per-slot
        arrays indexed by ``rows``: ``idx`` or the same slots as a slice) over
        ``self.basis``; style weights are checked only for ``check (m,)`` (slots,
        ascending: those whose emotion or profile may have changed since the last tick,
        the others' are up to date). A view of ``self.coef`` where ``rows`` is a slice."""
        lib = self.lib
        n = idx.size
        s = lib.style_points.shape[0]
        kn = lib.noise_components.shape[0]
        if s and check.size:
            strength = self.params.emo_posture[check]
            emotion = self.emotion[check]
            seen = self.style_emotion[check]
            stale = (seen[:, 0] != emotion[:, 0]) | (seen[:, 1] != emotion[:, 1])
            stale |= self.style_strength[check] != strength
            if stale.any():
                redo = check[stale]
                self.coef[redo, :s] = K.style_weights(emotion[stale], lib.style_points,
                                                      strength[stale])  # fmt: skip
                self.style_emotion[redo] = emotion[stale]
                self.style_strength[redo] = strength[stale]
        coef = self.coef[rows]
        _, near, anyone, everyone = self._layout()
        if kn and anyone:
            sel = rows if everyone else idx[near]
            noise = np.empty((n if everyone else int(near.sum()), kn), np.float32)
            self.kernels.noise_coefficients(tick / self.tick_rate, lib.noise_freq,
                                            self.params.noise_speed[sel], self.noise_phase[sel],
                                            self.noise_amp[sel], noise)  # fmt: skip
            if everyone:
                coef[:, s:] = noise
            else:
                coef[:, s:] = 0.0
                coef[near, s:] = noise
        elif kn:
            coef[:, s:] = 0.0
        return coef

    @staticmethod
    def _overlay_rows(idx: NDArray[np.int64], overlay: Overlay | None) -> T.OverlayRows | None:
        if overlay is None or not overlay.slots.size:
            return None
        pos_in = np.searchsorted(idx, overlay.slots)
        ok = (pos_in < idx.size) & (idx[np.minimum(pos_in, idx.size - 1)] == overlay.slots)
        row = np.full(idx.size, -1, np.int64)
        row[pos_in[ok]] = np.flatnonzero(ok)
        return T.OverlayRows(
            row,
            np.ascontiguousarray(overlay.expmap, np.float32),
            np.ascontiguousarray(overlay.weight, np.float32),
        )


def _read_only(a: Any) -> NDArray[Any]:
    """A read-only plain ndarray view of a database array (memmaps index slowly)."""
    v = np.asarray(a).view(np.ndarray)
    v.setflags(write=False)
    return v


def _rows(ov: T.OverlayRows | None, a: int, b: int) -> T.OverlayRows | None:
    if ov is None:
        return None
    return T.OverlayRows(ov.row[a:b], ov.expmap, ov.weight)


class _blas_single_thread:
    """Run the tick's small matrix products on one BLAS thread (``threadpoolctl``, if
    installed): on a busy machine a threaded product of this size is many times slower."""

    _controller: Any = None
    _checked = False

    def __enter__(self) -> None:
        cls = type(self)
        if not cls._checked:
            cls._checked = True
            try:
                from threadpoolctl import ThreadpoolController
            except ImportError:
                cls._controller = None
            else:
                cls._controller = ThreadpoolController()
        self._limit = None
        if cls._controller is not None:
            self._limit = cls._controller.limit(limits=1, user_api="blas")

    def __exit__(self, *exc: object) -> None:
        if self._limit is not None:
            self._limit.restore_original_limits()


def _clamp_disc(e: NDArray[np.float64]) -> NDArray[np.float64]:
    r = float(np.hypot(e[0], e[1]))
    return e / r if r > 1.0 else e
