"""The batched pose pipeline of the crowd (see ``reference`` for its stages).

``types``: the arrays it reads and writes; ``reference``: the numpy implementation;
``compiled``: the numba one (the ``fast`` extra), compiled for the vector width ``target``
chose. ``backend(name, wide_vectors=...)`` picks one.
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


def backend(name: str = "auto", *, wide_vectors: bool = True) -> Backend:
    """The backend called ``name``: ``"auto"`` (numba if installed, else numpy), ``"numpy"``
    or ``"numba"``. ``wide_vectors``: let the compiled kernels use 512-bit vectors on
    AVX-512 CPUs (``target.configure``; ignored by numpy).

    Raises:
        ValueError: an unknown name, ``"numba"`` without numba installed, or a vector width
            other than the one this process's compiled kernels were set up with.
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
    from posecast.engine.idle.kernels import target

    target.configure(wide_vectors=wide_vectors)  # before the import compiles anything
    from posecast.engine.idle.kernels import compiled

    return compiled.BACKEND
