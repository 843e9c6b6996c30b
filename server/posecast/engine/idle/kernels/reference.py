"""The per-tick pose pipeline of the crowd, for a chunk of characters: the numpy reference.

``Crowd.step`` runs decisions and emotion smoothing itself, computes each character's
*coefficients* (emotional-style weights and posture-noise amplitudes, ``coefficients``),
and then, in chunks of about ``CHUNK`` characters (so that a chunk's temporaries stay in
the CPU's cache), turns them into one matrix product with the library's *basis* (BLAS)
and calls a backend's ``pose_chunk``. Two backends compute the same thing:

* ``numpy`` (this module): vectorized numpy, the reference and the fallback;
* ``numba`` (``compiled``): compiled loops, one pass per character, used when numba
  is installed (``pip install posecast[fast]``).

``posecast.engine.idle.kernels.backend(name)`` picks one: ``"auto"`` (numba if importable,
else numpy), ``"numpy"``, ``"numba"``.
Both give the same poses within float32 rounding (``tests/engine/test_kernels.py``).

Precision: per-joint work (sampling, cross-fades, exp map -> quaternion) runs in float32
in the numpy backend and in float64 registers in the numba one; character state, the root
and the legs (foot planting, IK) are float64 in both; outputs are float32.

The stages of ``pose_chunk``, per character:

1. sample the current track (lerp of two database frames), turn it from clip space into
   character space (yaw about +Y, then an offset);
2. while a cross-fade runs, sample the previous track too and slerp joint rotations;
3. add ``delta`` (emotional posture offsets plus posture noise, one row of 78: root
   position then 25 exp maps) and blend the gesture overlay;
4. exp maps -> quaternions; leg forward kinematics; foot planting (lock, IK weight ramp,
   pelvis drop, two-joint IK);
5. place the character in the scene and write the outputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.ik import LEG_JOINTS, leg_fk, solve_legs
from posecast.engine.core.noise import FRACTAL_STD, fractal1d
from posecast.engine.core.skeleton import NUM_JOINTS
from posecast.engine.idle.kernels import types as T
from posecast.engine.idle.kernels.types import (
    Backend,
    FootState,
    Frames,
    Output,
    OverlayRows,
    State,
    Tracks,
)


# --------------------------------------------------------------------------- coefficients
def basis(style_offsets: NDArray[Any], noise_components: NDArray[Any]) -> NDArray[np.float32]:
    """``(S + K, 3 + 3J)`` float32: style offsets (root position zero) over noise PCs.

    A character's ``delta`` row is its coefficients ``(S + K,)`` times this matrix. The
    noise rows leave the legs' joints out (``LEG_JOINTS``): the feet are planted by IK,
    which overrides the legs' noise but for the knee's swing plane, and noise there made
    the solution flip by a few degrees from one tick to the next.
    """
    s = style_offsets.shape[0]
    b = np.zeros((s + noise_components.shape[0], 3 + 3 * NUM_JOINTS), np.float32)
    b[:s, 3:] = np.asarray(style_offsets, np.float32).reshape(s, 3 * NUM_JOINTS)
    b[s:] = noise_components
    legs = 3 + 3 * LEG_JOINTS.reshape(-1)
    b[s:, (legs[:, None] + np.arange(3)[None, :]).reshape(-1)] = 0.0
    return b


def style_weights(
    emotion: NDArray[np.float64], points: NDArray[Any], strength: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``(n, S)`` weights of the emotional resting styles: a Gaussian kernel on the disc.

    ``emotion (n, 2)`` (e, a); ``points (S, 2)`` each style's place; ``strength (n,)``
    the profile's emotional-posture weight. The neutral posture at the origin competes
    with the styles (its weight is in the normalisation only).
    """
    pts = np.asarray(points, np.float64)
    sigma2 = 2 * T.STYLE_SIGMA**2
    # k_s = exp(-|e - p_s|^2 / sigma2), k_0 = exp(-|e|^2 / sigma2); dividing all of them
    # by k_0 leaves exp((2 e.p_s - |p_s|^2) / sigma2): one small product, no (n, S, 2)
    # temporary, and no underflow far from the origin.
    z = emotion @ (pts.T * (2.0 / sigma2)) - np.sum(pts**2, axis=1) / sigma2
    k = np.exp(z)
    w = k / (1.0 + k.sum(axis=1, keepdims=True))
    w *= strength[:, None]
    return w


def noise_coefficients(
    t: float,
    freq: NDArray[Any],
    speed: NDArray[np.float64],
    phase: NDArray[np.float64],
    amp: NDArray[np.float64],
    out: NDArray[np.float32],
) -> None:
    """Perlin noise coefficients ``out (n, K)`` of the posture PCs at time ``t`` seconds.

    ``freq (K,)`` Hz per PC; ``speed (n,)`` the profile's noise speed; ``phase (n, K)``
    each character's phases; ``amp (n, K)`` the amplitude (0 switches a row off).
    """
    x = t * np.asarray(freq, np.float64)[None, :] * speed[:, None] + phase
    out[:] = fractal1d(x) * amp


# --------------------------------------------------------------------------- the chunk
def _rot_y(yaw: Any, v: NDArray[Any]) -> NDArray[Any]:
    """Rotate ``v (..., 3)`` about +Y by ``yaw (...)`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


def _smoothstep(x: NDArray[Any]) -> NDArray[Any]:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def nearest_equivalent(r: NDArray[Any], ref: NDArray[Any]) -> NDArray[Any]:
    """Of the exp maps equivalent to ``r (..., 3)``, the one nearest ``ref (..., 3)``."""
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    u = r / np.maximum(theta, 1e-12)
    best = r
    d_best = np.sum((r - ref) ** 2, axis=-1)
    for k in (-1.0, 1.0):
        cand = u * (theta + 2.0 * np.pi * k)
        d = np.sum((cand - ref) ** 2, axis=-1)
        better = (d < d_best)[..., None] & (theta > 1e-9)
        best = np.where(better, cand, best)
        d_best = np.minimum(d, d_best)
    return best


def sample(
    fr: Frames, tr: Tracks, slots: NDArray[np.int64], tick: int, pose_ref: NDArray[np.float32]
) -> tuple[NDArray[np.float64], NDArray[np.float32], NDArray[np.bool_]]:
    """Character-space root position ``(n, 3)`` float64 (its clip-space horizontal
    position scaled by the track's ``sway``), exp maps ``(n, J, 3)`` float32 (the root's
    including the track's yaw; the upper body's scaled by ``sway`` about the slot's row
    of ``pose_ref (C, J, 3)``) and foot contacts ``(n, 2)`` of one track."""
    clip = tr.clip[slots]
    start = fr.clip_start[clip]
    length = fr.clip_stop[clip] - start - 1
    pos = np.clip(tr.pos0[slots] + tr.rate[slots] * (tick - tr.t0[slots]), 0.0, length)
    i0 = np.floor(pos).astype(np.int64)
    a = pos - i0
    f0 = start + i0
    f1 = start + np.minimum(i0 + 1, length)
    e0 = fr.expmap[f0]
    exp = e0 + a.astype(np.float32)[:, None, None] * (fr.expmap[f1] - e0)
    # the character's sway: the upper body about its reference pose (float32)
    j0 = T.SWAY_FIRST_JOINT
    ref = pose_ref[slots, j0:]
    sw = tr.sway[slots].astype(np.float32)[:, None, None]
    exp[:, j0:] = ref + sw * (exp[:, j0:] - ref)
    r0 = fr.root_pos[f0].astype(np.float64)
    root = r0 + a[:, None] * (fr.root_pos[f1] - r0)
    root[:, 0] *= tr.sway[slots]  # the character's sway (about the clip's feet midpoint)
    root[:, 2] *= tr.sway[slots]
    contact = fr.contacts[np.where(a < 0.5, f0, f1)]
    # Clip space -> character space: rotate about +Y by yaw, then translate.
    yaw = tr.yaw[slots]
    root = _rot_y(yaw, root) + tr.off[slots]
    q_root = R.quat_mul(R.quat_from_yaw(yaw), R.quat_from_expmap(exp[:, 0].astype(np.float64)))
    exp[:, 0] = R.expmap_from_quat(q_root)
    return root, exp, contact


def pose_chunk(
    st: State,
    fr: Frames,
    slots: NDArray[np.int64],
    tick: int,
    dt: float,
    delta: NDArray[np.float32],
    ov: OverlayRows | None,
    out: Output,
) -> None:
    """Poses of the characters in ``slots (n,)`` at ``tick`` into ``out``; updates the foot
    state. ``dt`` seconds since the last tick; ``delta (n, 3 + 3J)``."""
    n = slots.size
    root, exp, contact = sample(fr, st.cur, slots, tick, st.pose_ref)
    prog = (tick - st.blend_start[slots]) / np.maximum(st.blend_ticks[slots], 1)
    fading = np.flatnonzero(prog < 1.0)
    if fading.size:
        proot, pexp, pcontact = sample(fr, st.prev, slots[fading], tick, st.pose_ref)
        w = _smoothstep(prog[fading])
        root[fading] = proot + w[:, None] * (root[fading] - proot)
        # Cross-fade on the sphere of rotations (exp-map lerp distorts large angle
        # differences between clips), then take the exp map nearest the incoming clip's
        # so the representation is continuous when the fade ends.
        cur = exp[fading]
        wj = np.broadcast_to(w.astype(np.float32)[:, None], (w.size, NUM_JOINTS))
        q = R.quat_slerp(R.quat_from_expmap(pexp), R.quat_from_expmap(cur), wj)
        exp[fading] = nearest_equivalent(R.expmap_from_quat(q), cur)
        contact[fading] &= pcontact

    # Emotional resting postures and posture noise, one product for both (done by the
    # caller); then the gesture overlay.
    root += delta[:, :3]
    exp += delta[:, 3:].reshape(n, NUM_JOINTS, 3)
    if ov is not None:
        rows = np.flatnonzero(ov.row >= 0)
        if rows.size:
            k = ov.row[rows]
            g = ov.expmap[k]
            exp[rows] += ov.weight[k][:, :, None] * (g - exp[rows])

    quats = R.quat_from_expmap(exp)
    legs = _plant_feet(st.feet, slots, root, quats, contact, dt)

    head = st.heading[slots]
    pos = st.position[slots]
    out.root_pos[:] = _rot_y(head, root) + pos
    out.rotations[:] = quats
    out.rotations[:, 0] = R.quat_mul(R.quat_from_yaw(head), quats[:, 0].astype(np.float64))
    out.feet[:] = _rot_y(head[:, None], st.feet.last[slots]) + pos[:, None]
    out.expmap[:] = exp
    out.expmap[:, LEG_JOINTS.reshape(-1)] = R.expmap_from_quat(legs).reshape(n, 6, 3)


def _plant_feet(
    fs: FootState, slots: NDArray[np.int64], root: NDArray[np.float64],
    quats: NDArray[np.float32], contact: NDArray[np.bool_], dt: float,
) -> NDArray[np.float64]:  # fmt: skip
    """Lock planted feet and bend the legs onto them; updates ``root`` (pelvis drop),
    ``quats`` (leg joints) and ``fs``. Returns the legs' local rotations ``(n, 2, 3, 4)``
    float64."""
    q_root = quats[:, 0].astype(np.float64)
    leg = quats[:, LEG_JOINTS].astype(np.float64)
    glob, pos = leg_fk(root, q_root, leg)
    ankle = pos[:, :, 2]
    locked = fs.locked[slots]
    lock = fs.lock[slots]
    stray = np.linalg.norm(ankle - lock, axis=-1) > T.RELOCK_DISTANCE
    new = contact & (~locked | stray)
    # Plant where the foot is shown now (the last output), so that planting while the
    # previous plant is still being released does not make the foot jump.
    lock = np.where(new[..., None], fs.last[slots], lock)
    locked = contact
    ramp = dt / T.IK_RAMP
    w0 = fs.weight[slots]
    weight = np.clip(w0 + np.where(locked, ramp, -ramp), 0.0, 1.0)
    # A foot planted again while its release is under way stays where it is shown (weight
    # 1 on the new plant, which is where it is): ramping up again from part way made it
    # follow the animation for a tick, then turn back, a kink of the whole leg.
    weight = np.where(new & (w0 > 0.0), 1.0, weight)
    active = np.flatnonzero(weight.max(axis=1) > 0)
    if active.size:
        # Lower the pelvis where a planted foot would need a (nearly) straight leg:
        # near full extension the knee angle is too sensitive to follow smoothly.
        a_pos = pos[active]
        w = weight[active]
        target = a_pos[:, :, 2] + w[..., None] * (lock[active] - a_pos[:, :, 2])
        d = target - a_pos[:, :, 0]
        reach = T.MAX_REACH * (
            np.linalg.norm(a_pos[:, :, 1] - a_pos[:, :, 0], axis=-1)
            + np.linalg.norm(a_pos[:, :, 2] - a_pos[:, :, 1], axis=-1)
        )
        horiz2 = d[..., 0] ** 2 + d[..., 2] ** 2
        need = -d[..., 1] - np.sqrt(np.maximum(reach**2 - horiz2, 0.0))
        drop = np.maximum(need.max(axis=1), 0.0)
        root[active, 1] -= drop
        a_pos[..., 1] -= drop[:, None, None]
        new_leg, new_ankle = solve_legs(glob[active], a_pos, q_root[active], lock[active], w)
        leg[active] = new_leg
        quats[active[:, None], LEG_JOINTS.reshape(1, -1)] = new_leg.reshape(-1, 6, 4)
        ankle[active] = new_ankle
    fs.lock[slots] = lock
    fs.locked[slots] = locked
    fs.weight[slots] = weight
    fs.last[slots] = ankle
    fs.last_root_yaw[slots] = R.quat_yaw(q_root)
    return leg


# --------------------------------------------------------------------------- backends
NUMPY = Backend("numpy", pose_chunk, noise_coefficients)


def noise_amplitudes(
    noise_std: NDArray[Any], amplitude: NDArray[np.float64], on: NDArray[np.bool_]
) -> NDArray[np.float64]:
    """``(n, K)`` noise amplitude per character and PC: the PC's spread times the
    profile's amplitude over the fractal's own spread; zero where ``on (n,)`` is False."""
    amp = np.asarray(noise_std, np.float64)[None, :] * (amplitude[:, None] / FRACTAL_STD)
    amp[~on] = 0.0
    return amp
