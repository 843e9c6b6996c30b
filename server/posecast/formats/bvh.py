"""Biovision Hierarchy (BVH) motion files: a numpy parser and writer.

Reading accepts what real files contain: any channel order per joint; 3-, 6- (or any
0..6-) channel joints, with the rotation order read from the channel list even when the
position channels come first; CRLF or LF; ``JOINT name {`` on one line or ``{`` on the
next; tabs or spaces; End Sites; a ``Frames:`` count that disagrees with the rows present
(a ``BVHWarning``, and the rows actually present are used); Euler angles past 180 degrees
(they become quaternions). Any malformed file raises ``BVHError`` naming the file, the
line and what was expected, and nothing else.

Conventions of the result (``BVHMotion``):

* lengths in metres, after the unit factor ``scale`` (see ``read_bvh``'s ``units``);
* a joint's position channels *replace* its OFFSET (how Blender, MotionBuilder and most
  readers interpret them): ``positions[f, j]`` is the offset unless the joint has
  position channels, then the channel values (an axis without a channel keeps the
  offset's component);
* rotations are local unit quaternions w, x, y, z, the product of the joint's rotation
  channels in the order listed (intrinsic Euler, ``rotations.quat_from_euler``).

Writing (``write_bvh``) produces metres, 6 channels on the root and 3 on every other
joint, in one Euler order.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import check_parents

__all__ = [
    "CMU_UNIT",
    "UNIT_FACTORS",
    "BVHError",
    "BVHMotion",
    "BVHWarning",
    "estimate_scale",
    "parse_bvh",
    "read_bvh",
    "write_bvh",
]


class BVHError(ValueError):
    """A malformed BVH file: the message reads ``"<file>:<line>: <what was expected>"``."""


class BVHWarning(UserWarning):
    """A BVH file that is usable but not quite right (e.g. a wrong ``Frames:`` count)."""


#: Metres per file unit for the ``units`` names ``read_bvh`` accepts.
#: CMU's unit is the one its ASF/AMC skeletons use: 1/0.45 inch (2.54 / 0.45 cm).
CMU_UNIT = 0.0254 / 0.45
UNIT_FACTORS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": CMU_UNIT,
}

#: Typical standing height of an adult, metres; ``units="auto"`` picks the unit that
#: makes the skeleton's estimated height nearest to it (in log scale).
TYPICAL_HEIGHT = 1.7
#: The longest tip-to-tip path of a human skeleton (fingertip to toe tip) over its
#: standing height: 1.36 for the canonical skeleton; over the standing extent of joints
#: and End Sites at frame 0 in shared/mocap, ACCAD 1.40, Bandai 1.37-1.43, ReActIdle
#: 1.45-1.51, CMU 1.56 (fingers, wide hips). Turns that pose-independent length into a
#: height estimate.
DIAMETER_PER_HEIGHT = 1.4

_CHANNELS = {
    f"{axis}{kind}".upper(): (f"{axis}{kind}", kind, i)
    for kind in ("position", "rotation")
    for i, axis in enumerate("XYZ")
}
_TOKEN = re.compile(r"[{}]|[^\s{}]+")
_MAX_CHANNELS = 6


@dataclass
class BVHMotion:
    """A BVH file's skeleton and motion, in metres and quaternions.

    Attributes:
        names: joint names, length J, in file (depth-first) order.
        parents: ``(J,)`` int64, parent index, -1 for the root (topological order).
        offsets: ``(J, 3)`` float64, metres, OFFSET of each joint in its parent's frame.
        end_offsets: ``(J, 3)`` float64, metres, End Site offset per joint (0 if none).
        has_end: ``(J,)`` bool, whether the joint has an End Site.
        channels: per joint, its channel names in file order (``"Xposition"``, ...).
        fps: frames per second (1 / Frame Time, snapped to an integer within 0.05%).
        positions: ``(F, J, 3)`` float64, metres, local translation of each joint per
            frame: the offset, or the position channels where the joint has them.
        rotations: ``(F, J, 4)`` float64, local unit quaternions w, x, y, z.
        source: file name (or the ``name`` given to ``parse_bvh``).
        scale: metres per file unit that was applied to every length.
    """

    names: list[str]
    parents: NDArray[np.int64]
    offsets: NDArray[np.float64]
    end_offsets: NDArray[np.float64]
    has_end: NDArray[np.bool_]
    channels: list[list[str]]
    fps: float
    positions: NDArray[np.float64]
    rotations: NDArray[np.float64]
    source: str
    scale: float

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def frame_time(self) -> float:
        """Seconds per frame."""
        return 1.0 / self.fps

    @property
    def root_positions(self) -> NDArray[np.float64]:
        """``(F, 3)`` float64, metres: the root's translation per frame."""
        return self.positions[:, 0]

    def index(self, name: str) -> int:
        """Index of the joint called ``name``; KeyError if there is none."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no joint named {name!r}") from None


# ---------------------------------------------------------------------------------------
# Reading


def _show(tok: str | None) -> str:
    if tok is None:
        return "end of file"
    if len(tok) > 40:
        tok = tok[:37] + "..."
    return repr(tok)


class _Tokens:
    """Whitespace/brace tokens of the lines of a file, with 1-based line numbers."""

    def __init__(self, lines: list[str], name: str) -> None:
        self.lines = lines
        self.name = name
        self._gen = self._tokens()
        self._peeked: tuple[str, int] | None = None
        self.line = 1

    def _tokens(self) -> Iterator[tuple[str, int]]:
        for i, text in enumerate(self.lines):
            for tok in _TOKEN.findall(text):
                yield tok, i + 1

    def next(self) -> str | None:
        if self._peeked is not None:
            tok, self.line = self._peeked
            self._peeked = None
            return tok
        item = next(self._gen, None)
        if item is None:
            self.line = len(self.lines)
            return None
        tok, self.line = item
        return tok

    def error(self, msg: str) -> BVHError:
        return BVHError(f"{self.name}:{self.line}: {msg}")

    def expect(self, word: str, context: str) -> None:
        tok = self.next()
        if tok is None or tok.upper() != word.upper():
            raise self.error(f"expected {word!r} {context}, got {_show(tok)}")

    def number(self, what: str) -> float:
        tok = self.next()
        try:
            val = float(tok) if tok is not None else math.nan
        except ValueError:
            val = math.nan
        if not math.isfinite(val):
            raise self.error(f"expected a number for {what}, got {_show(tok)}")
        return val

    def integer(self, what: str) -> int:
        tok = self.next()
        if tok is None or not re.fullmatch(r"[+]?\d+", tok):
            raise self.error(f"expected a non-negative integer for {what}, got {_show(tok)}")
        return int(tok)

    def name_token(self, keyword: str) -> str:
        tok = self.next()
        if tok is None or tok in "{}":
            raise self.error(f"expected a joint name after {keyword}, got {_show(tok)}")
        return tok


@dataclass
class _Joint:
    name: str
    parent: int
    line: int
    offset: tuple[float, float, float] | None = None
    channels: list[str] | None = None
    end: tuple[float, float, float] | None = None


def _parse_hierarchy(tk: _Tokens) -> list[_Joint]:
    tk.expect("HIERARCHY", "at the start of the file")
    tk.expect("ROOT", "after HIERARCHY")
    joints = [_Joint(tk.name_token("ROOT"), -1, tk.line)]
    tk.expect("{", "after ROOT name")
    seen = {joints[0].name}
    stack = [0]
    while stack:
        j = joints[stack[-1]]
        tok = tk.next()
        word = tok.upper() if tok is not None else None
        if word == "OFFSET":
            if j.offset is not None:
                raise tk.error(f"second OFFSET in joint {j.name!r}")
            j.offset = (
                tk.number(f"OFFSET x of {j.name!r}"),
                tk.number(f"OFFSET y of {j.name!r}"),
                tk.number(f"OFFSET z of {j.name!r}"),
            )
        elif word == "CHANNELS":
            if j.channels is not None:
                raise tk.error(f"second CHANNELS in joint {j.name!r}")
            n = tk.integer(f"the CHANNELS count of {j.name!r}")
            if n > _MAX_CHANNELS:
                raise tk.error(f"expected at most {_MAX_CHANNELS} CHANNELS in {j.name!r}, got {n}")
            j.channels = []
            for _ in range(n):
                c = tk.next()
                info = _CHANNELS.get(c.upper()) if c is not None else None
                if info is None:
                    raise tk.error(
                        f"expected a channel name (Xposition ... Zrotation) in joint "
                        f"{j.name!r}, got {_show(c)}"
                    )
                if info[0] in j.channels:
                    raise tk.error(f"duplicate channel {info[0]!r} in joint {j.name!r}")
                j.channels.append(info[0])
        elif word == "JOINT":
            name = tk.name_token("JOINT")
            line = tk.line
            tk.expect("{", "after JOINT name")
            if name in seen:
                raise BVHError(f"{tk.name}:{line}: duplicate joint name {name!r}")
            seen.add(name)
            joints.append(_Joint(name, stack[-1], line))
            stack.append(len(joints) - 1)
        elif word == "END":
            tk.expect("Site", "after End")
            tk.expect("{", "after End Site")
            if j.end is not None:
                raise tk.error(f"second End Site in joint {j.name!r}")
            tk.expect("OFFSET", "in End Site")
            j.end = (
                tk.number(f"End Site x of {j.name!r}"),
                tk.number(f"End Site y of {j.name!r}"),
                tk.number(f"End Site z of {j.name!r}"),
            )
            tk.expect("}", f"closing the End Site of {j.name!r}")
        elif word == "}":
            if j.offset is None:
                raise tk.error(f"joint {j.name!r} (line {j.line}) has no OFFSET")
            stack.pop()
        elif tok is None:
            raise tk.error(f"unexpected end of file in joint {j.name!r}: expected '}}'")
        else:
            raise tk.error(
                f"expected OFFSET, CHANNELS, JOINT, End Site or '}}' in joint {j.name!r}, "
                f"got {_show(tok)}"
            )
    return joints


def _keyword_value(tk: _Tokens, keyword: str, context: str) -> str | None:
    """Consume ``keyword:`` (as ``kw:``, ``kw :`` or ``kw:value``); return a glued value."""
    tok = tk.next()
    up = tok.upper() if tok is not None else ""
    kw = keyword.upper()
    if tok is None or not (up == kw or up.startswith(kw + ":")):
        raise tk.error(f"expected '{keyword}:' {context}, got {_show(tok)}")
    if up == kw:
        tk.expect(":", f"after {keyword}")
        return None
    rest = tok[len(kw) + 1 :]
    return rest or None


def _parse_motion_header(tk: _Tokens) -> tuple[int, float, int]:
    """Parse ``MOTION / Frames: n / Frame Time: t``; return (n, t, index of next line)."""
    tok = tk.next()
    if tok is not None and tok.upper() == "ROOT":
        raise tk.error("expected 'MOTION', got a second ROOT (one skeleton per file)")
    if tok is None or tok.upper() != "MOTION":
        raise tk.error(f"expected 'MOTION' after the hierarchy, got {_show(tok)}")
    glued = _keyword_value(tk, "Frames", "after MOTION")
    if glued is not None:
        if not re.fullmatch(r"[+]?\d+", glued):
            raise tk.error(f"expected a non-negative integer for Frames, got {_show(glued)}")
        frames = int(glued)
    else:
        frames = tk.integer("Frames")
    tk.expect("Frame", "after the Frames line")
    glued = _keyword_value(tk, "Time", "after Frame")
    if glued is not None:
        try:
            dt = float(glued)
        except ValueError:
            dt = math.nan
        if not math.isfinite(dt):
            raise tk.error(f"expected a number for Frame Time, got {_show(glued)}")
    else:
        dt = tk.number("Frame Time")
    if dt <= 0:
        raise tk.error(f"expected a positive Frame Time, got {dt:g}")
    line = tk.line
    extra = tk.next()
    if extra is not None and tk.line == line:
        raise tk.error(f"expected the end of the Frame Time line, got {_show(extra)}")
    return frames, dt, line


def _row_error(lines: list[str], first: int, width: int, name: str) -> BVHError:
    """Find the first bad frame row (slow path, only after the fast parse failed)."""
    for i, text in enumerate(lines):
        toks = text.split()
        if not toks:
            continue
        where = f"{name}:{first + i + 1}"
        if len(toks) != width:
            return BVHError(
                f"{where}: expected {width} values per frame row (the CHANNELS total), "
                f"got {len(toks)}"
            )
        for t in toks:
            try:
                v = float(t)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                return BVHError(
                    f"{where}: expected a finite number in the frame row, got {_show(t)}"
                )
        try:
            np.loadtxt([text], dtype=np.float64, comments=None)
        except ValueError:
            return BVHError(f"{where}: expected {width} numbers in the frame row")
    return BVHError(f"{name}:{first + 1}: expected {width} numbers per frame row")


def _parse_rows(lines: list[str], first: int, width: int, name: str) -> NDArray[np.float64]:
    """Frame rows ``lines`` (starting at 0-based line ``first``) as ``(F, width)``."""
    nonblank = [s for s in lines if s.strip()]
    if not nonblank:
        return np.zeros((0, width))
    if width == 0:
        raise BVHError(f"{name}:{first + 1}: expected no frame values (no CHANNELS), got some")
    try:
        data = np.loadtxt(nonblank, dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        raise _row_error(lines, first, width, name) from None
    if data.shape[1] != width or not np.all(np.isfinite(data)):
        raise _row_error(lines, first, width, name)
    return data


def _decode(raw: bytes) -> str:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text


def estimate_scale(parents: NDArray[np.int64], offsets: ArrayLike, end_offsets: ArrayLike) -> float:
    """Metres per file unit, guessed from the skeleton's size (``units="auto"``).

    The rule: the skeleton's *diameter* (its longest leaf-to-leaf path, summing OFFSET and
    End Site lengths, so independent of the rest pose: Bandai's bones all point along +X)
    is about ``DIAMETER_PER_HEIGHT`` times a person's height. The unit among
    ``UNIT_FACTORS`` (m, cm, mm, inch, CMU's 1/0.45 inch) that makes that height nearest
    to ``TYPICAL_HEIGHT`` (1.7 m, in log scale) wins. Neighbouring factors differ by at
    least 2.2x (inch to CMU), so any height estimate from 1.15 m to 2.5 m picks the right
    unit; on shared/mocap the estimates are 1.3 to 1.7 m. A skeleton of zero size (or
    absurd numbers) is taken to be in metres.
    """
    with np.errstate(all="ignore"):
        off = np.linalg.norm(np.asarray(offsets, dtype=np.float64), axis=-1)
        end = np.linalg.norm(np.asarray(end_offsets, dtype=np.float64), axis=-1)
    n = len(parents)
    # Branch lengths meeting at each joint: its End Site, and each child's longest path.
    top1 = end.copy()
    top2 = np.zeros(n)
    for j in range(n - 1, 0, -1):  # children before parents
        p = parents[j]
        via = top1[j] + off[j]
        if via > top1[p]:
            top1[p], top2[p] = via, top1[p]
        elif via > top2[p]:
            top2[p] = via
    # Tip-to-tip paths only: a root with one child is not a tip (Bandai's joint_Root sits
    # metres away from the hips, on the floor), unless the tree never branches.
    meets = top2 > 0
    diameter = float(np.max((top1 + top2)[meets])) if np.any(meets) else float(top1[0])
    if not (math.isfinite(diameter) and diameter > 0):  # no size, or absurd numbers
        return 1.0
    height = diameter / DIAMETER_PER_HEIGHT
    return min(UNIT_FACTORS.values(), key=lambda f: abs(math.log(height * f / TYPICAL_HEIGHT)))


def _resolve_units(units: str | float, parents: NDArray[np.int64], off: Any, end: Any) -> float:
    if isinstance(units, str):
        key = units.lower()
        if key == "auto":
            return estimate_scale(parents, off, end)
        if key not in UNIT_FACTORS:
            raise ValueError(
                f"units must be 'auto', {sorted(UNIT_FACTORS)} or a number, got {units!r}"
            )
        return UNIT_FACTORS[key]
    f = float(units)
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"units as a number must be positive and finite, got {units!r}")
    return f


def _snap_fps(dt: float) -> float:
    fps = 1.0 / dt
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) <= 5e-4 * r else fps


def parse_bvh(text: str, name: str = "<string>", *, units: str | float = "auto") -> BVHMotion:
    """Parse BVH ``text``; ``name`` appears in error messages and ``BVHMotion.source``.

    ``units``: see ``read_bvh``. Raises ``BVHError`` for malformed text and warns with
    ``BVHWarning`` when the ``Frames:`` count disagrees with the rows present.
    """
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise BVHError(f"{name}:{line}: expected text, got a NUL byte (binary file?)")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    tk = _Tokens(lines, name)
    joints = _parse_hierarchy(tk)
    frames, dt, data_line = _parse_motion_header(tk)

    nj = len(joints)
    parents = np.array([j.parent for j in joints], dtype=np.int64)
    offsets = np.array([j.offset for j in joints], dtype=np.float64).reshape(nj, 3)
    has_end = np.array([j.end is not None for j in joints], dtype=bool)
    end_offsets = np.array(
        [j.end if j.end is not None else (0.0, 0.0, 0.0) for j in joints], dtype=np.float64
    ).reshape(nj, 3)
    channels = [list(j.channels or []) for j in joints]
    width = sum(len(c) for c in channels)

    data = _parse_rows(lines[data_line:], data_line, width, name)
    nf = data.shape[0]
    if width == 0:
        nf = frames
    elif nf != frames:
        warnings.warn(
            f"{name}: the header says Frames: {frames} but {nf} frame rows follow; "
            f"using the {nf} rows",
            BVHWarning,
            stacklevel=2,
        )

    scale = _resolve_units(units, parents, offsets, end_offsets)
    positions, rotations = _channels_to_arrays(channels, offsets, data, nf)
    return BVHMotion(
        names=[j.name for j in joints],
        parents=parents,
        offsets=offsets * scale,
        end_offsets=end_offsets * scale,
        has_end=has_end,
        channels=channels,
        fps=_snap_fps(dt),
        positions=positions * scale,
        rotations=rotations,
        source=name,
        scale=scale,
    )


def _channels_to_arrays(
    channels: list[list[str]], offsets: NDArray[np.float64], data: NDArray[np.float64], nf: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local translations ``(F, J, 3)`` and quaternions ``(F, J, 4)`` from the rows."""
    nj = len(channels)
    positions = np.broadcast_to(offsets, (nf, nj, 3)).copy()
    rotations: NDArray[np.float64] = np.zeros((nf, nj, 4))
    rotations[..., 0] = 1.0
    pos_dst: list[int] = []
    pos_src: list[int] = []
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    partial: list[tuple[int, list[tuple[int, int]]]] = []
    col = 0
    for j, chans in enumerate(channels):
        rot: list[tuple[int, int]] = []  # (axis, column)
        for c in chans:
            _, kind, axis = _CHANNELS[c.upper()]
            if kind == "position":
                pos_dst.append(3 * j + axis)
                pos_src.append(col)
            else:
                rot.append((axis, col))
            col += 1
        if len(rot) == 3:
            order = "".join("XYZ"[a] for a, _ in rot)
            js, cols = groups.setdefault(order, ([], []))
            js.append(j)
            cols.append([c for _, c in rot])
        elif rot:
            partial.append((j, rot))
    if nf == 0:
        return positions, rotations
    flat = positions.reshape(nf, 3 * nj)
    flat[:, pos_dst] = data[:, pos_src]
    rad = np.deg2rad(data)
    for order, (js, cols) in groups.items():
        rotations[:, js] = R.quat_from_euler(rad[:, np.array(cols)], order)
    for j, rot in partial:  # one or two rotation channels: multiply them in order
        q = R.quat_identity((nf,))
        for axis, column in rot:
            q = R.quat_mul(q, R.quat_from_axis_angle(np.eye(3)[axis], rad[:, column]))
        rotations[:, j] = q
    return positions, rotations


def read_bvh(path: str | os.PathLike[str], *, units: str | float = "auto") -> BVHMotion:
    """Read a BVH file into metres and quaternions.

    Args:
        path: the file.
        units: the file's length unit: ``"auto"`` (guess from the skeleton's size, see
            ``estimate_scale``), one of ``"m"``, ``"cm"``, ``"mm"``, ``"inch"``,
            ``"cmu"`` (1/0.45 inch, the CMU database's unit), or metres per unit as a
            number.

    Raises:
        BVHError: the file is malformed (the message names file, line and expectation).
        OSError: the file cannot be read.
    """
    p = Path(path)
    raw = p.read_bytes()
    return parse_bvh(_decode(raw), p.name, units=units)


# ---------------------------------------------------------------------------------------
# Writing


def _fmt_rows(data: NDArray[np.float64], decimals: int) -> Iterator[str]:
    fmt = " ".join([f"%.{decimals}f"] * data.shape[1]) + "\n"
    for row in data:
        yield fmt % tuple(row)


def write_bvh(
    path_or_file: str | os.PathLike[str] | IO[str],
    names: Sequence[str],
    parents: ArrayLike,
    offsets: ArrayLike,
    end_offsets: ArrayLike,
    fps: float,
    root_pos: ArrayLike,
    rotations: ArrayLike,
    order: str = "ZXY",
) -> None:
    """Write a skeleton and its motion as BVH, in metres.

    Args:
        path_or_file: a path, or an open text file.
        names: J joint names (no whitespace or braces, unique).
        parents: ``(J,)`` int, topological order, ``parents[0] == -1``.
        offsets: ``(J, 3)`` metres, OFFSET of each joint (the root's is written as is;
            readers take the root's position from its channels).
        end_offsets: ``(J, 3)`` metres, End Site offsets, written for leaf joints (every
            leaf gets an End Site; non-leaf entries are ignored).
        fps: frames per second, > 0.
        root_pos: ``(F, 3)`` metres, root translation per frame.
        rotations: ``(F, J, 4)`` local unit quaternions w, x, y, z.
        order: Euler order of every joint's rotation channels (one of
            ``rotations.EULER_ORDERS``). Angles are unwrapped over time, so curves have
            no 360-degree jumps.

    Joints are written depth-first (children in index order); reading the file back
    gives the joints in that order. Raises ValueError on inconsistent arguments.
    """
    order = order.upper()
    if order not in R.EULER_ORDERS:
        raise ValueError(f"order must be one of {R.EULER_ORDERS}, got {order!r}")
    par = check_parents(parents)
    nj = len(par)
    if len(names) != nj:
        raise ValueError(f"names has {len(names)} entries, parents {nj}")
    for n in names:
        if not n or _TOKEN.fullmatch(n) is None or n in "{}":
            raise ValueError(f"joint name {n!r} must be one token without spaces or braces")
    if len(set(names)) != nj:
        raise ValueError("joint names must be unique")
    off = np.asarray(offsets, dtype=np.float64)
    end = np.asarray(end_offsets, dtype=np.float64)
    if off.shape != (nj, 3) or end.shape != (nj, 3):
        raise ValueError(
            f"offsets and end_offsets must have shape ({nj}, 3), got {off.shape}, {end.shape}"
        )
    q = np.asarray(rotations, dtype=np.float64)
    if q.ndim != 3 or q.shape[1:] != (nj, 4):
        raise ValueError(f"rotations must have shape (F, {nj}, 4), got {q.shape}")
    nf = q.shape[0]
    rp = np.asarray(root_pos, dtype=np.float64)
    if rp.shape != (nf, 3):
        raise ValueError(f"root_pos must have shape ({nf}, 3), got {rp.shape}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(rp))):
        raise ValueError("rotations and root_pos must be finite")

    children: list[list[int]] = [[] for _ in range(nj)]
    for j in range(1, nj):
        children[par[j]].append(j)
    rot_names = " ".join(f"{a}rotation" for a in order)
    out: list[str] = ["HIERARCHY\n"]
    dfs: list[int] = []
    # Depth-first without recursion: (joint, depth, opening?) actions on a stack.
    stack: list[tuple[int, int, bool]] = [(0, 0, True)]
    while stack:
        j, depth, opening = stack.pop()
        pad = "\t" * depth
        if not opening:
            if not children[j]:
                e = end[j]
                out.append(
                    f"{pad}\tEnd Site\n{pad}\t{{\n"
                    f"{pad}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}\n{pad}\t}}\n"
                )
            out.append(f"{pad}}}\n")
            continue
        dfs.append(j)
        o = off[j]
        out.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {names[j]}\n{pad}{{\n")
        out.append(f"{pad}\tOFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}\n")
        pos = "Xposition Yposition Zposition " if j == 0 else ""
        out.append(f"{pad}\tCHANNELS {6 if j == 0 else 3} {pos}{rot_names}\n")
        stack.append((j, depth, False))
        stack.extend((c, depth + 1, True) for c in reversed(children[j]))

    euler = np.rad2deg(R.euler_from_quat(R.quat_normalize(q[:, dfs]), order))  # (F, J, 3)
    if nf > 1:
        euler = np.rad2deg(np.unwrap(np.deg2rad(euler), axis=0))
    data = np.concatenate([rp, euler.reshape(nf, 3 * nj)], axis=1)
    out.append(f"MOTION\nFrames: {nf}\nFrame Time: {1.0 / fps:.8f}\n")

    def write(f: IO[str]) -> None:
        f.write("".join(out))
        f.writelines(_fmt_rows(data, 6))

    if isinstance(path_or_file, str | os.PathLike):
        with open(path_or_file, "w", encoding="utf-8", newline="\n") as f:
            write(f)
    else:
        write(path_or_file)
