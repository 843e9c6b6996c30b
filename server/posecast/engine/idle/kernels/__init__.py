"""The batched pose pipeline of the crowd (see ``reference`` for its stages).

``types``: the arrays it reads and writes; ``reference``: the numpy implementation;
``compiled``: the numba one (the ``fast`` extra). ``backend(name)`` picks one.
"""

from __future__ import annotations

from posecast.engine.idle.kernels.types import BACKENDS, Backend


def numba_available() -> bool:
    """True if numba can be imported (the ``fast`` extra is installed)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def backend(name: str = "auto") -> Backend:
    """The backend called ``name`` (see the module docstring).

    Raises:
        ValueError: an unknown name, or ``"numba"`` without numba installed.
    """
    if name not in BACKENDS:
        raise ValueError(f"engine backend must be one of {BACKENDS}, got {name!r}")
    if name == "auto":
        name = "numba" if numba_available() else "numpy"
    if name == "numpy":
        from posecast.engine.idle.kernels.reference import NUMPY

        return NUMPY
    if not numba_available():
        raise ValueError("the numba engine backend needs numba: pip install 'posecast[fast]'")
    from posecast.engine.idle.kernels import compiled

    return compiled.BACKEND
