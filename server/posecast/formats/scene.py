"""Named scene points for gaze and pointing targets, from the command line or a JSON file.

``--point NAME=x,y,z`` (``parse_point``) and a scene file (``parse_scene``, ``load_scene``)::

    {"points": {"door": [-3.0, 1.6, 2.0], "lamp": [5, 1.2, 1]}}

Positions are metres in the scene frame (Y up), three finite numbers with absolute values
up to ``MAX_COORDINATE``; names are non-empty, at most 128 characters, without spaces or
commas (a target ``"x,y,z"`` is a direction, a name a point). Every error is a
``SceneError`` (a ``ValueError``) naming the point and what is wrong with it.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["MAX_COORDINATE", "SceneError", "load_scene", "parse_point", "parse_scene"]

#: Largest coordinate accepted, metres.
MAX_COORDINATE = 1.0e5
_NAME = re.compile(r"^[^\s,=]{1,128}\Z")

Point = tuple[float, float, float]


class SceneError(ValueError):
    """A scene point or file that cannot be used; the message says which and why."""


def _name(name: Any, where: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name) or not name.isprintable():
        raise SceneError(f"{where}: point name {name!r} must be 1 to 128 printable characters "
                         "without spaces, commas or '='")  # fmt: skip
    return name


def _coords(values: Any, where: str) -> Point:
    if not isinstance(values, list | tuple) or len(values) != 3:
        raise SceneError(f"{where}: a position is three numbers x, y, z (metres), got {values!r}")
    out = []
    for axis, v in zip("xyz", values, strict=True):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise SceneError(f"{where}: {axis} must be a number, got {v!r}")
        f = float(v)
        if not math.isfinite(f) or abs(f) > MAX_COORDINATE:
            raise SceneError(f"{where}: {axis} must be finite and within +-{MAX_COORDINATE:g} m, "
                             f"got {v!r}")  # fmt: skip
        out.append(f)
    return out[0], out[1], out[2]


def parse_point(text: str) -> tuple[str, Point]:
    """``"NAME=x,y,z"`` -> ``(name, (x, y, z))``. Raises SceneError."""
    name, sep, rest = text.partition("=")
    if not sep:
        raise SceneError(f"point {text!r}: expected NAME=x,y,z")
    name = _name(name.strip(), f"point {text!r}")
    parts = [p.strip() for p in rest.split(",")]
    if len(parts) != 3:
        raise SceneError(f"point {name!r}: expected three numbers x,y,z, got {rest!r}")
    values: list[float] = []
    for axis, p in zip("xyz", parts, strict=True):
        try:
            values.append(float(p))
        except ValueError:
            raise SceneError(f"point {name!r}: {axis} must be a number, got {p!r}") from None
    return name, _coords(values, f"point {name!r}")


def parse_scene(obj: Any, where: str = "scene") -> dict[str, Point]:
    """A decoded scene object -> ``{name: (x, y, z)}``. Raises SceneError."""
    if not isinstance(obj, Mapping):
        raise SceneError(f"{where}: a scene is a JSON object {{\"points\": {{...}}}}, got "
                         f"{type(obj).__name__}")  # fmt: skip
    extra = set(obj) - {"points"}
    if extra:
        raise SceneError(f"{where}: unknown key(s) {sorted(map(str, extra))} (expected 'points')")
    points = obj.get("points", {})
    if not isinstance(points, Mapping):
        raise SceneError(f"{where}: 'points' must be an object of name: [x, y, z]")
    out: dict[str, Point] = {}
    for name, pos in points.items():
        n = _name(name, where)
        out[n] = _coords(pos, f"{where}: point {n!r}")
    return out


def load_scene(path: str | Path) -> dict[str, Point]:
    """Read a scene file (JSON, see the module docstring). Raises SceneError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"{p}: cannot read the scene: {getattr(e, 'strerror', None) or e}"
                         ) from None  # fmt: skip
    try:
        obj = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as e:
        raise SceneError(f"{p}: not valid JSON: {e}") from None
    return parse_scene(obj, str(p))


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")
