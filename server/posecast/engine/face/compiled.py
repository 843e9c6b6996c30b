"""The compiled composition of ``face.compose`` (numba, the ``fast`` extra): imported only
when the numba backend is used; cached next to this module (``cache=True``)."""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["kernel"]


# exact float32: no fastmath contraction or reassociation (the numpy path's roundings);
# no NaN or infinity can occur (finite inputs, clipped), which lets min/max vectorize
@nb.njit(cache=True, nogil=True, error_model="numpy", fastmath={"nnan", "ninf", "nsz"})
def kernel(base, idx, noise, sacc, gaze, bstart, blen, tick, t_start, t_ch, t_gain, look,
           blink, clip, limits, lid_follow, closing, planes, eyes):  # fmt: skip
    # rows first (the copy, then a noise row's terms and its clip), then one loop over
    # the characters for the eyes and the blinks; noise is (K, n) here
    n = idx.size
    ns = planes.shape[0]
    f0 = np.float32(0.0)
    f1 = np.float32(1.0)
    dense = n == 0 or idx[n - 1] == n - 1  # slots 0 .. n - 1: contiguous rows
    for k in range(ns):
        if k == blink[0] or k == blink[1]:
            continue  # written by the character loop
        row = planes[k]
        brow = base[k]
        if dense:  # an explicit loop: numba's slice assignment is several times slower
            for i in range(n):
                row[i] = brow[i]
        else:
            for i in range(n):
                row[i] = brow[idx[i]]
        a, b = t_start[k], t_start[k + 1]
        if a == b:
            continue
        for t in range(a, b):
            ch = noise[t_ch[t]]
            g = t_gain[t]
            for i in range(n):
                row[i] += ch[i] * g
        for i in range(n):
            row[i] = min(max(row[i], f0), f1)
    ylim, up, down = limits[0], limits[1], limits[2]
    iy, iu, idn = np.float32(1.0 / ylim), np.float32(1.0 / up), np.float32(1.0 / down)
    fy, fu, fd = np.float32(ylim), np.float32(up), np.float32(down)
    follow = np.float32(lid_follow)
    b0, b1 = blink[0], blink[1]
    # the eyes: angles, then each eyeLook row in its own pass
    yaw = np.empty(n, np.float32)
    pitch = np.empty(n, np.float32)
    for i in range(n):
        s = idx[i]
        y = min(max(sacc[s, 0] + gaze[i, 0], -fy), fy)
        p = min(max(sacc[s, 1] + gaze[i, 1], -fd), fu)
        yaw[i] = y
        pitch[i] = p
        eyes[i, 0, 0] = y
        eyes[i, 1, 0] = y
        eyes[i, 0, 1] = p
        eyes[i, 1, 1] = p
    r0, r1, r2, r3 = planes[look[0]], planes[look[1]], planes[look[2]], planes[look[3]]
    r4, r5, r6, r7 = planes[look[4]], planes[look[5]], planes[look[6]], planes[look[7]]
    for i in range(n):
        v = max(yaw[i], f0) * iy
        r0[i] = v
        r1[i] = v
    for i in range(n):
        v = max(-yaw[i], f0) * iy
        r2[i] = v
        r3[i] = v
    for i in range(n):
        v = max(pitch[i], f0) * iu
        r4[i] = v
        r5[i] = v
    for i in range(n):
        v = max(-pitch[i], f0) * idn
        r6[i] = v
        r7[i] = v
    # the lids: the base and the downward look's share, then the blinks running
    for bk in (b0, b1):
        row = planes[bk]
        brow = base[bk]
        if dense:
            for i in range(n):
                row[i] = brow[i] + follow * r6[i]
        else:
            for i in range(n):
                row[i] = brow[idx[i]] + follow * r6[i]
    for i in range(n):
        s = idx[i]
        el = tick - bstart[s]
        if el < blen[s]:
            ph = el / blen[s]
            if ph < 0.0:
                lid = 0.0
            elif ph < closing:
                x = min(max(ph / closing, 0.0), 1.0)
                lid = x * x * (3.0 - 2.0 * x)
            else:
                x = min(max((ph - closing) / (1.0 - closing), 0.0), 1.0)
                lid = 1.0 - x * x * (3.0 - 2.0 * x)
            lf = np.float32(lid)
            planes[b0, i] += lf
            planes[b1, i] += lf
    for bk in (b0, b1):
        row = planes[bk]
        for i in range(n):
            row[i] = min(max(row[i], f0), f1)
