"""Arrays indexed by character slot: the storage pattern of every per-character table."""

from __future__ import annotations

from typing import Any

import numpy as np


class SlotArrays:
    """Mixin of dataclasses whose every field is an array indexed by slot on axis 0."""

    __dataclass_fields__: dict[str, Any]

    def grow(self, n: int) -> None:
        """Reallocate every array with ``n`` slots, keeping the rows there are (zeros after)."""
        for name in self.__dataclass_fields__:
            a = getattr(self, name)
            b = np.zeros((n, *a.shape[1:]), dtype=a.dtype)
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def copy_rows(self, dst: int, src: SlotArrays) -> None:
        """Copy slot ``dst`` of every array from ``src`` (same fields)."""
        for name in self.__dataclass_fields__:
            getattr(self, name)[dst] = getattr(src, name)[dst]
