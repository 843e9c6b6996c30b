"""What the compiled kernels are compiled for: the vector width, chosen before they load.

On CPUs with AVX-512, LLVM's default tuning prefers 256-bit vectors; the kernels' long
element-wise loops run ~20% faster with 512-bit ones (8 float64 lanes; measured on the
benchmark machine, BENCHMARKS.md). :func:`configure` ``(wide_vectors=True)`` sets numba's CPU
feature string (``numba.config.CPU_FEATURES``) to the host's plus ``-prefer-256-bit``,
unless the user has set one (numba's ``NUMBA_CPU_FEATURES``) or the CPU lacks AVX-512.

Numba fixes its compile target when the first function is decorated (importing
``compiled`` does that), so the choice is made once per process, before ``compiled`` is
imported: ``kernels.backend("numba", wide_vectors=...)`` calls :func:`configure` first, and
``compiled`` applies the default (wide vectors on) if nobody chose. Numba's cache keys on
the feature string: code compiled either way is never mixed up.
"""

from __future__ import annotations

from typing import Any

_chosen: bool | None = None
_features: str | None = None


def configure(*, wide_vectors: bool = True) -> str | None:
    """Choose the vector width of the compiled kernels (see the module docstring).

    Returns the CPU feature string set, or None when numba keeps its own (wide vectors off,
    a user's ``NUMBA_CPU_FEATURES``, no AVX-512). Calling it again with the same choice
    does nothing.

    Raises:
        ValueError: the other choice was made already in this process (the kernels may be
            compiled for it).
    """
    global _chosen, _features
    if _chosen is not None:
        if _chosen != wide_vectors:
            state = "on" if _chosen else "off"
            raise ValueError(
                f"the compiled kernels of this process are set up with wide vectors {state}; "
                "the vector width is chosen once per process, before the first numba backend"
            )
        return _features
    _chosen = wide_vectors
    import numba

    config: Any = numba.config
    if not wide_vectors or config.CPU_FEATURES is not None:
        return None
    from llvmlite import binding as ll

    features = ll.get_host_cpu_features().flatten()
    if "+avx512f" not in features.split(","):
        return None
    config.CPU_FEATURES = _features = features + ",-prefer-256-bit"
    return _features


def configured() -> bool:
    """Whether the vector width has been chosen in this process."""
    return _chosen is not None


def wide_vectors() -> bool:
    """Whether the compiled kernels use 512-bit vectors (False before :func:`configure`)."""
    return _features is not None
