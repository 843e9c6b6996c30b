"""Running gesture layers: every active behaviour's motion, sampled and combined per tick.

The realizer turns each behaviour of each character into one *row* here: a time warp
(knots: engine ticks -> clip seconds), one or two clips in a shared ``ClipBank`` (the
neutral take and an emotional one, blended by ``alpha``), modifiers (amplitude scale,
mirror / symmetrise), an optional PCA filter, per-joint weights and fades. Rows are added
and removed in Python when a behaviour starts or ends; ``GestureLayers.sample`` does one
tick for all rows at once with array operations:

1. warp: each row's tick maps through its piecewise-linear knots to clip time (phases are
   stretched so that sync points land where the schedule put them);
2. sample both clips at that time (linear between frames), blend them by ``alpha``
   (exp-map space), apply the mode operation and the amplitude scale;
3. filter: rows with a PCA filter get ``pcafilter``'s upper-body scaling (additive rows
   the filter of their offset from neutral, ``x -> x C^T S C``, so they add nothing at
   rest); protected joints get their unfiltered rotation back. Rows with an *estimate*
   mask get those dependent joints (spine, neck, clavicles) from ``dependent``'s model of
   their keyed arms and head (additive rows the estimate's change from the neutral
   posture's), every other joint as sampled;
4. weights: activation ``a`` = smoothstep fades (in, out before the end, out after an
   interruption), ``w_j = a * W_j`` with the row's base weight per joint
   (0 for the lower body: 100% idle; ``upperWeight`` = 0.75 for the joints it drives; 1
   for protected joints);
5. combine per character: *base* rows (gestures, pointing, gaze) as a priority-weighted
   mean ``g_b = sum(w p x) / sum(w p)`` with ``w_b = max(w)``; *additive* rows (head
   nods, shakes, tilts) add on top: the overlay is ``g = (w_b g_b + sum(w_a y_a)) / w``
   with ``w = max(w_b, max w_a)``, so a fading gesture leaves no trace and a nod alone is
   blended over idle like any gesture.

The result is one ``crowd.Overlay`` for the characters with running rows: the crowd then
computes ``idle + w (g - idle)`` per joint, before foot IK.

Fade-in timing: a row's fade-in starts at its ``fade_start`` tick (the realizer puts it up
to one fade before the behaviour's start when the block leaves room, the clip holding its
first frame meanwhile, so that the gesture moves at full weight and the fade does not add
hand speed to its stroke). The fade rises over the ``fade_in + 1`` ticks from the tick
*before* ``fade_start``, when the request arrived: ``a = smoothstep((tick - fade_start +
1) / (fade_in + 1))``, so the row's first tick already carries it (weight ``smoothstep(1 /
(fade_in + 1))``, 1% for a 15-tick fade) and a request changes the stream at the next
tick, not one later.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS, UPPER_DIM, UPPER_INDEX
from posecast.engine.database.motiondb import PCAModel
from posecast.engine.gesture.dependent import DEPENDENT_JOINTS, DependentModel
from posecast.engine.gesture.lexicon import apply_mode_ops
from posecast.engine.idle.crowd import Overlay

__all__ = ["KNOTS", "ClipBank", "GestureLayers", "RowSpec"]

#: Knots per row (the seven sync points plus up to nine more strokes).
KNOTS = 16
#: The upper body is one run of joints (``skeleton.UPPER_INDEX``): a slice, not a gather.
_UP = slice(int(UPPER_INDEX[0]), int(UPPER_INDEX[-1]) + 1)
assert np.array_equal(np.arange(NUM_JOINTS)[_UP], UPPER_INDEX)
_DEP = np.array([CANONICAL.index[n] for n in DEPENDENT_JOINTS], dtype=np.int64)


class ClipBank:
    """Clips as one concatenated ``(F, 25, 3)`` float32 array, referenced by offset.

    Static clips (the lexicon) stay forever; dynamic ones (a pointing aimed at one
    target) are reference-counted and the bank is compacted when more than half of its
    dynamic frames are dead (``compact`` returns the offset remapping).
    """

    def __init__(self, capacity: int = 4096) -> None:
        self.frames = np.zeros((max(16, capacity), NUM_JOINTS, 3), dtype=np.float32)
        self.used = 0
        self.static_end = 0
        self._dyn: dict[int, list[int]] = {}  # offset -> [length, refcount]
        self.dead = 0

    def _reserve(self, n: int) -> int:
        if self.used + n > self.frames.shape[0]:
            cap = max(self.frames.shape[0] * 2, self.used + n)
            grown = np.zeros((cap, NUM_JOINTS, 3), dtype=np.float32)
            grown[: self.used] = self.frames[: self.used]
            self.frames = grown
        off = self.used
        self.used += n
        return off

    def add(self, expmap: NDArray[Any], static: bool = False) -> int:
        """Store ``expmap (F, 25, 3)``; returns its offset. Static clips first."""
        e = np.asarray(expmap, dtype=np.float32)
        if e.ndim != 3 or e.shape[1:] != (NUM_JOINTS, 3) or e.shape[0] < 1:
            raise ValueError(f"clip must have shape (F >= 1, {NUM_JOINTS}, 3), got {e.shape}")
        if static and self.used != self.static_end:
            raise ValueError("static clips must be added before any dynamic clip")
        off = self._reserve(e.shape[0])
        self.frames[off : off + e.shape[0]] = e
        if static:
            self.static_end = self.used
        else:
            self._dyn[off] = [e.shape[0], 1]
        return off

    def retain(self, off: int) -> None:
        if off >= self.static_end:
            self._dyn[off][1] += 1

    def release(self, off: int) -> None:
        """Drop one reference to a dynamic clip (static clips ignore this)."""
        if off < self.static_end:
            return
        ent = self._dyn[off]
        ent[1] -= 1
        if ent[1] == 0:
            del self._dyn[off]
            self.dead += ent[0]

    def needs_compaction(self) -> bool:
        live = self.used - self.static_end - self.dead
        return self.dead > max(4096, live)

    def compact(self) -> dict[int, int]:
        """Move live dynamic clips together; returns ``{old offset: new offset}``."""
        remap: dict[int, int] = {}
        pos = self.static_end
        for off in sorted(self._dyn):
            n = self._dyn[off][0]
            if off != pos:
                self.frames[pos : pos + n] = self.frames[off : off + n]
            remap[off] = pos
            pos += n
        self._dyn = {remap[o]: v for o, v in self._dyn.items()}
        self.used = pos
        self.dead = 0
        return remap


@dataclass
class RowSpec:
    """One behaviour of one character, as the realizer hands it over.

    Attributes:
        slot: the character's crowd slot.
        knots_t: ``(k,)`` engine ticks (float) of the sync points, non-decreasing, k <= 16.
        knots_a, knots_b: ``(k,)`` clip seconds of those sync points in clips a and b.
        clip_a, clip_b: ``(offset, frames, fps)`` in the bank.
        alpha: blend weight of clip b.
        t_start, t_end: first and last tick of the behaviour (float ticks).
        fade_in, fade_out: fade lengths, ticks.
        fade_start: first tick of the fade-in (<= ``t_start``; before it the clip holds
            its first frame), None for ``t_start``.
        scale: amplitude factor about neutral.
        mode_op: ``gesture.OP_*``.
        filter_scales: ``(K,)`` PCA filter scales, or None for no filter.
        keep: ``(25,)`` bool protected joints (not filtered; weight 1 set in ``weight``).
        estimate: ``(25,)`` bool dependent joints to estimate from the keyed ones with the
            layers' ``DependentModel`` (a subset of ``dependent.DEPENDENT_JOINTS``), or
            None for none.
        priority: ``(25,)`` combination priority.
        weight: ``(25,)`` base weight per joint.
        additive: added on top of base rows (head gestures).
        persistent: holds its last pose after ``t_end`` until interrupted (gaze shifts).
    """

    slot: int
    knots_t: NDArray[np.float64]
    knots_a: NDArray[np.float64]
    knots_b: NDArray[np.float64]
    clip_a: tuple[int, int, float]
    clip_b: tuple[int, int, float]
    alpha: float
    t_start: float
    t_end: float
    fade_in: float
    fade_out: float
    scale: float
    mode_op: int
    filter_scales: NDArray[np.float64] | None
    keep: NDArray[np.bool_]
    priority: NDArray[np.float32]
    weight: NDArray[np.float32]
    additive: bool = False
    persistent: bool = False
    fade_start: float | None = None
    estimate: NDArray[np.bool_] | None = None


def _smoothstep(x: NDArray[np.float64]) -> NDArray[np.float64]:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


_FIELDS: dict[str, tuple[tuple[int, ...], Any, Any]] = {
    "used": ((), bool, False), "slot": ((), np.int64, 0), "kt": ((KNOTS,), np.float64, 0.0),
    "ka": ((KNOTS,), np.float64, 0.0), "kb": ((KNOTS,), np.float64, 0.0),
    "off_a": ((), np.int64, 0), "len_a": ((), np.int64, 1), "fps_a": ((), np.float64, 30.0),
    "off_b": ((), np.int64, 0), "len_b": ((), np.int64, 1), "fps_b": ((), np.float64, 30.0),
    "alpha": ((), np.float64, 0.0), "t0": ((), np.float64, 0.0), "t1": ((), np.float64, 0.0),
    "tin": ((), np.float64, 0.0),
    "fin": ((), np.float64, 0.0), "fout": ((), np.float64, 0.0),
    "tint": ((), np.float64, np.inf), "fint": ((), np.float64, 1.0),
    "scale": ((), np.float64, 1.0), "op": ((), np.int64, 0), "filt": ((), bool, False),
    "fid": ((), np.int64, 0),
    "additive": ((), bool, False), "persistent": ((), bool, False),
    "keep": ((NUM_JOINTS,), bool, False), "prio": ((NUM_JOINTS,), np.float64, 0.0),
    "w": ((NUM_JOINTS,), np.float64, 0.0),
    "hasest": ((), bool, False), "est": ((len(_DEP),), bool, False),
}  # fmt: skip


class GestureLayers:
    """The table of running rows (struct of arrays) and the per-tick sampler.

    Args:
        pca: the upper-body PCA the filter uses (``MotionDB.pca_upper``).
        capacity: initial number of rows (grows by doubling).
        dependent: the dependent-joint model for rows with an ``estimate`` mask.
    """

    def __init__(self, pca: PCAModel, capacity: int = 64,
                 dependent: DependentModel | None = None) -> None:  # fmt: skip
        if pca.dim != UPPER_DIM:
            raise ValueError(f"pca must be the upper-body model of dimension {UPPER_DIM}")
        self.pca = pca
        self._comp = pca.components.astype(np.float64)
        self._mean = pca.mean.astype(np.float64)
        self.dependent = dependent
        self._dep_neutral = dependent.neutral_prediction() if dependent is not None else None
        self.bank = ClipBank()
        self.capacity = 0
        self.a: dict[str, NDArray[Any]] = {}
        # Distinct filters as 48 x 48 matrices C^T diag(s) C: most rows share the default,
        # so a tick needs one matrix product per filter in use, not per row.
        self._filters: list[NDArray[np.float64]] = []
        self._filter_ids: dict[bytes, int] = {}
        self._grow(max(1, capacity))

    def _grow(self, n: int) -> None:
        for name, (shape, dt, fill) in _FIELDS.items():
            new = np.full((n, *shape), fill, dtype=dt)
            if self.capacity:
                new[: self.capacity] = self.a[name]
            self.a[name] = new
        self.capacity = n

    @property
    def num_rows(self) -> int:
        return int(self.a["used"].sum())

    def add(self, spec: RowSpec) -> int:
        """Add a row; returns its index."""
        free = np.flatnonzero(~self.a["used"])
        if free.size == 0:
            self._grow(self.capacity * 2)
            free = np.flatnonzero(~self.a["used"])
        r = int(free[0])
        k = spec.knots_t.shape[0]
        if not 2 <= k <= KNOTS or spec.knots_a.shape != (k,) or spec.knots_b.shape != (k,):
            raise ValueError(f"a row needs 2..{KNOTS} knots with matching clip times")
        a = self.a
        for name in _FIELDS:
            a[name][r] = _FIELDS[name][2]
        for dst, src in (("kt", spec.knots_t), ("ka", spec.knots_a), ("kb", spec.knots_b)):
            a[dst][r, :k] = src
            a[dst][r, k:] = src[-1]
        a["used"][r] = True
        a["slot"][r] = spec.slot
        a["off_a"][r], a["len_a"][r], a["fps_a"][r] = spec.clip_a
        a["off_b"][r], a["len_b"][r], a["fps_b"][r] = spec.clip_b
        a["alpha"][r] = spec.alpha
        a["t0"][r], a["t1"][r] = spec.t_start, spec.t_end
        tin = spec.t_start if spec.fade_start is None else spec.fade_start
        if not tin <= spec.t_start:
            raise ValueError(f"fade_start {tin} is after t_start {spec.t_start}")
        a["tin"][r] = tin
        a["fin"][r], a["fout"][r] = spec.fade_in, spec.fade_out
        a["scale"][r], a["op"][r] = spec.scale, spec.mode_op
        a["filt"][r] = spec.filter_scales is not None
        if spec.filter_scales is not None:
            a["fid"][r] = self._filter_id(spec.filter_scales)
        a["additive"][r], a["persistent"][r] = spec.additive, spec.persistent
        a["keep"][r], a["prio"][r], a["w"][r] = spec.keep, spec.priority, spec.weight
        if spec.estimate is not None:
            est = np.asarray(spec.estimate, dtype=bool)
            if est.shape != (NUM_JOINTS,) or np.any(np.delete(est, _DEP)):
                raise ValueError("estimate must be a (25,) mask of dependent joints")
            if self.dependent is None and est.any():
                raise ValueError("a row with an estimate needs layers with a dependent model")
            a["hasest"][r], a["est"][r] = bool(est.any()), est[_DEP]
        return r

    def _filter_id(self, scales: NDArray[np.float64]) -> int:
        s = np.asarray(scales, dtype=np.float64)
        if s.shape != (self.pca.num_components,):
            raise ValueError(f"filter scales must have shape ({self.pca.num_components},)")
        key = s.tobytes()
        if key not in self._filter_ids:
            self._filters.append((self._comp.T * s) @ self._comp)
            self._filter_ids[key] = len(self._filters) - 1
        return self._filter_ids[key]

    def interrupt(self, row: int, tick: float, fade: float) -> None:
        """Fade the row out over ``fade`` ticks from ``tick`` (earliest interruption wins)."""
        a = self.a
        if tick + fade < a["tint"][row] + a["fint"][row]:
            a["tint"][row], a["fint"][row] = float(tick), max(float(fade), 1e-9)

    def stop_tick(self, row: int) -> float:
        """The last tick the row contributes to."""
        a = self.a
        end = np.inf if a["persistent"][row] else a["t1"][row]
        return float(min(end, a["tint"][row] + a["fint"][row]))

    def finished(self, tick: int) -> NDArray[np.int64]:
        """Rows whose last tick is before ``tick``."""
        a = self.a
        end = np.where(a["persistent"], np.inf, a["t1"])
        stop = np.minimum(end, a["tint"] + a["fint"])
        return np.flatnonzero(a["used"] & (stop < tick))

    def remove(self, row: int) -> None:
        a = self.a
        if not a["used"][row]:
            return
        self.bank.release(int(a["off_a"][row]))
        if a["off_b"][row] != a["off_a"][row]:
            self.bank.release(int(a["off_b"][row]))
        a["used"][row] = False
        if self.bank.needs_compaction():
            remap = self.bank.compact()
            used = np.flatnonzero(a["used"])
            for key in ("off_a", "off_b"):
                col = a[key]
                for r in used[col[used] >= self.bank.static_end]:
                    col[r] = remap[int(col[r])]

    # ------------------------------------------------------------------ sampling
    def _warp(self, kt: NDArray[np.float64], ku: NDArray[np.float64],
              tick: float | NDArray[np.float64]) -> NDArray[np.float64]:  # fmt: skip
        rows = np.arange(kt.shape[0])
        tick = np.asarray(tick, dtype=np.float64)
        j = np.clip(np.sum(kt <= tick[..., None], axis=1) - 1, 0, KNOTS - 2)
        t0, t1 = kt[rows, j], kt[rows, j + 1]
        span = t1 - t0
        frac = np.clip(np.where(span > 1e-12, (tick - t0) / np.where(span > 1e-12, span, 1.0),
                                1.0), 0.0, 1.0)  # fmt: skip
        return ku[rows, j] + frac * (ku[rows, j + 1] - ku[rows, j])

    def _frames(self, u: NDArray[np.float64], off: NDArray[np.int64], n: NDArray[np.int64],
                fps: NDArray[np.float64]) -> NDArray[np.float64]:  # fmt: skip
        f = np.clip(u * fps, 0.0, (n - 1).astype(np.float64))
        i0 = np.floor(f).astype(np.int64)
        i1 = np.minimum(i0 + 1, n - 1)
        w = (f - i0)[:, None, None]
        x0 = self.bank.frames[off + i0].astype(np.float64)
        x1 = self.bank.frames[off + i1].astype(np.float64)
        return x0 + w * (x1 - x0)

    def activation(self, rows: NDArray[np.int64], tick: float | NDArray[np.float64]
                   ) -> NDArray[np.float64]:  # fmt: skip
        """``(m,)`` fade activation of ``rows`` at ``tick`` (a float, or ``(m,)`` one per
        row), in [0, 1]."""
        a = self.a
        fin = a["fin"][rows]
        fout = a["fout"][rows]
        up = np.where(fin > 0, _smoothstep((tick - a["tin"][rows] + 1.0) / (fin + 1.0)), 1.0)
        down = np.where(fout > 0, _smoothstep((a["t1"][rows] - tick) / np.maximum(fout, 1e-9)),
                        1.0)  # fmt: skip
        down = np.where(a["persistent"][rows], 1.0, down)
        cut = _smoothstep((a["tint"][rows] + a["fint"][rows] - tick) / a["fint"][rows])
        return np.minimum(np.minimum(up, down), cut)

    def poses(self, rows: NDArray[np.int64], tick: float | NDArray[np.float64]
              ) -> NDArray[np.float64]:  # fmt: skip
        """``(m, 25, 3)`` filtered, modified poses of ``rows`` at ``tick`` (a float, or
        ``(m,)`` one per row: a row repeated at several ticks)."""
        a = self.a
        tick = np.asarray(tick, dtype=np.float64)
        kt = a["kt"][rows]
        xa = self._frames(self._warp(kt, a["ka"][rows], tick), a["off_a"][rows],
                          a["len_a"][rows], a["fps_a"][rows])  # fmt: skip
        alpha = a["alpha"][rows]
        blend = np.flatnonzero(alpha > 0)
        if blend.size:
            rb = rows[blend]
            tb = tick if tick.ndim == 0 else tick[blend]
            xb = self._frames(self._warp(kt[blend], a["kb"][rb], tb), a["off_b"][rb],
                              a["len_b"][rb], a["fps_b"][rb])  # fmt: skip
            xa[blend] += alpha[blend, None, None] * (xb - xa[blend])
        x = apply_mode_ops(xa, a["op"][rows]) * a["scale"][rows, None, None]
        filt = np.flatnonzero(a["filt"][rows])
        if filt.size:
            rf = rows[filt]
            up = x[filt, _UP].reshape(filt.size, UPPER_DIM)
            # base rows: mean + (x - mean) M; additive rows (offsets from neutral): x M
            addf = a["additive"][rf]
            beta = np.where(addf, 0.0, 1.0)[:, None] if addf.any() else 1.0
            dev = up - beta * self._mean
            fid = a["fid"][rf]
            if np.all(fid == fid[0]):  # one filter for all (the default): one product
                y = dev @ self._filters[int(fid[0])]
            else:
                y = np.empty_like(up)
                for f in np.unique(fid):
                    sel = fid == f
                    y[sel] = dev[sel] @ self._filters[int(f)]
            y += beta * self._mean
            keep = a["keep"][rf][:, _UP]
            y3 = y.reshape(filt.size, -1, 3)
            if keep.any():
                y3 = np.where(keep[:, :, None], up.reshape(filt.size, -1, 3), y3)
            x[filt, _UP] = y3
        est = np.flatnonzero(a["hasest"][rows])
        if est.size:
            assert self.dependent is not None and self._dep_neutral is not None
            re = rows[est]
            pred = self.dependent.predict(x[est])  # (n, 9, 3)
            adde = a["additive"][re]
            if adde.any():  # an offset from neutral: the estimate's change from neutral's
                pred[adde] -= self._dep_neutral
            sel = a["est"][re][:, :, None]
            x[est[:, None], _DEP[None, :]] = np.where(sel, pred, x[est][:, _DEP])
        return x

    def sample(self, tick: int) -> Overlay | None:
        """The combined overlay of every running row at ``tick``, or None."""
        a = self.a
        end = np.where(a["persistent"], np.inf, a["t1"])
        stop = np.minimum(end, a["tint"] + a["fint"])
        rows = np.flatnonzero(a["used"] & (a["tin"] <= tick) & (tick <= stop))
        if rows.size == 0:
            return None
        rows = rows[np.argsort(a["slot"][rows], kind="stable")]
        x = self.poses(rows, float(tick))
        w = self.activation(rows, float(tick))[:, None] * a["w"][rows]  # (m, J)
        slots = a["slot"][rows]
        add = a["additive"][rows]
        if slots.size < 2 or not np.any(slots[1:] == slots[:-1]):
            # one row per character (the common case): the combination below reduces to
            # g = x where the row counts (w p > 0 for a base row, w > 0 for an additive
            # one) and 0 elsewhere, with weight w
            counts = np.where(add[:, None], w, w * a["prio"][rows]) > 0
            g1 = np.where(counts[:, :, None], x, 0.0)
            return Overlay(slots.astype(np.int64), g1.astype(np.float32), np.clip(w, 0.0, 1.0))
        uniq, starts, inv = np.unique(slots, return_index=True, return_inverse=True)
        # Rows grouped per character as a dense (characters, rows per character, ...)
        # block: sums and maxima over axis 1 (faster than ufunc.reduceat on 3-d arrays).
        rank = np.arange(rows.size) - starts[inv]
        k = int(rank.max()) + 1

        def grouped(v: NDArray[np.float64]) -> NDArray[np.float64]:
            d = np.zeros((uniq.size, k, *v.shape[1:]))
            d[inv, rank] = v
            return d

        wb = np.where(add[:, None], 0.0, w)
        wa = np.where(add[:, None], w, 0.0)
        wp = wb * a["prio"][rows]
        num = grouped(wp[:, :, None] * x).sum(axis=1)
        den = grouped(wp).sum(axis=1)
        gb = num / np.where(den > 0, den, 1.0)[:, :, None]
        wbm = grouped(wb).max(axis=1)
        adds = grouped(wa[:, :, None] * x).sum(axis=1)
        wam = grouped(wa).max(axis=1)
        wt = np.maximum(wbm, wam)
        g = (wbm[:, :, None] * gb + adds) / np.where(wt > 0, wt, 1.0)[:, :, None]
        return Overlay(uniq.astype(np.int64), g.astype(np.float32), np.clip(wt, 0.0, 1.0))
