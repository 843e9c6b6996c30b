"""The PCA basis of the ``pca`` frame encoding.

A pose is coded as its root heading (an angle about +Y) and the first ``k`` principal
component coefficients of its *heading-free feature vector*: the exponential maps
(axis * radians) of all J local joint rotations, flattened to ``D = 3 * J`` floats, where
the root's rotation has its heading removed first (``q_root' = yaw(-h) * q_root``).
Removing the heading keeps a character's facing direction, which is arbitrary in the
scene, out of the linear model; the heading is sent exactly beside the coefficients.

The basis (``mean (D,)``, ``components (K, D)`` with orthonormal rows, float32) is sent to a
client once in a ``pca_basis`` message (:meth:`PcaBasis.to_message`); frames name it by its
16-bit ``basis_id``.
"""

from __future__ import annotations

import base64
import binascii
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quaternions as quat
from .errors import ErrorCode, ProtocolError

F32 = NDArray[np.float32]


def heading_free_features(rotations_xyzw: ArrayLike, heading: ArrayLike) -> NDArray[np.float64]:
    """Feature vectors ``(N, 3 * J)`` float64 of poses ``(N, J, 4)`` x, y, z, w.

    ``heading (N,)`` radians is removed from the root (joint 0) before taking exponential
    maps (angles in [0, pi]) of every joint.
    """
    q = quat.normalize(rotations_xyzw)
    q[:, 0] = quat.mul(quat.from_yaw(-np.asarray(heading, dtype=np.float64)), q[:, 0])
    return quat.to_expmap(q).reshape(q.shape[0], 3 * q.shape[1])


def poses_from_features(features: ArrayLike, heading: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`heading_free_features`: ``(N, 3 * J)`` -> ``(N, J, 4)`` x, y, z, w."""
    f = np.asarray(features, dtype=np.float64)
    q = quat.from_expmap(f.reshape(f.shape[0], f.shape[1] // 3, 3))
    q[:, 0] = quat.mul(quat.from_yaw(np.asarray(heading, dtype=np.float64)), q[:, 0])
    return q


@dataclass(frozen=True, eq=False)
class PcaBasis:
    """A PCA basis of heading-free poses of J joints.

    Attributes:
        basis_id: 0..65535, written in every ``pca`` frame coded with this basis.
        mean: ``(D,)`` float32, the mean feature vector, D = 3 * J (radians).
        components: ``(K, D)`` float32, principal axes as orthonormal rows, strongest first.
    """

    basis_id: int
    mean: F32
    components: F32

    def __post_init__(self) -> None:
        mean = np.ascontiguousarray(self.mean, dtype=np.float32)
        comps = np.ascontiguousarray(self.components, dtype=np.float32)
        if mean.ndim != 1 or mean.shape[0] % 3 != 0 or mean.shape[0] == 0:
            raise ValueError(f"mean must have shape (3 * J,), got {mean.shape}")
        if comps.ndim != 2 or comps.shape[1] != mean.shape[0] or comps.shape[0] == 0:
            raise ValueError(f"components must have shape (K, {mean.shape[0]}), got {comps.shape}")
        if comps.shape[0] > comps.shape[1]:
            raise ValueError(f"at most {comps.shape[1]} components, got {comps.shape[0]}")
        if not 0 <= self.basis_id <= 0xFFFF:
            raise ValueError(f"basis_id must be in 0..65535, got {self.basis_id}")
        mean.setflags(write=False)
        comps.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "components", comps)

    @property
    def num_joints(self) -> int:
        return int(self.mean.shape[0]) // 3

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    @classmethod
    def fit(cls, rotations_wxyz: ArrayLike, num_components: int, basis_id: int = 0) -> PcaBasis:
        """Fit a basis to sample poses ``(M, J, 4)`` w, x, y, z (the engine's order).

        Each sample's own heading is removed. Component signs are fixed (the entry of
        largest magnitude is positive) so the same samples give the same bytes anywhere.
        """
        q = np.asarray(rotations_wxyz, dtype=np.float64)
        if q.ndim != 3 or q.shape[-1] != 4:
            raise ValueError(f"rotations_wxyz must have shape (M, J, 4), got {q.shape}")
        q = quat.xyzw_from_wxyz(q)
        x = heading_free_features(q, quat.yaw(q[:, 0]))
        if not 1 <= num_components <= min(x.shape):
            raise ValueError(f"num_components must be in 1..{min(x.shape)}, got {num_components}")
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        vt = vt[:num_components]
        big = np.take_along_axis(vt, np.argmax(np.abs(vt), axis=1)[:, None], axis=1)
        vt = vt * np.sign(big)
        return cls(basis_id, mean.astype(np.float32), vt.astype(np.float32))

    def project(self, features: ArrayLike, k: int) -> NDArray[np.float64]:
        """Coefficients ``(N, k)`` float64 of feature vectors ``(N, D)``."""
        x = np.asarray(features, dtype=np.float64) - self.mean
        return x @ self.components[:k].T.astype(np.float64)

    def project_planes(self, expmaps: NDArray[np.float32], k: int) -> NDArray[np.float32]:
        """Coefficients ``(N, k)`` float32 of features given as planes ``(3, N, J)`` float32.

        The encoder's fast path: ``sum_c r_c @ B_c - mean @ B`` with ``B_c (J, k)`` the
        components' entries of axis c, so the features are never interleaved.
        """
        comps = self.components[:k].reshape(k, self.num_joints, 3)
        out: NDArray[np.float32] = expmaps[0] @ comps[:, :, 0].T
        out += expmaps[1] @ comps[:, :, 1].T
        out += expmaps[2] @ comps[:, :, 2].T
        out -= self.mean @ self.components[:k].T
        return out

    def reconstruct(self, coefficients: ArrayLike, heading: ArrayLike) -> NDArray[np.float64]:
        """Poses ``(N, J, 4)`` x, y, z, w float64 from ``(N, k)`` coefficients and headings."""
        c = np.asarray(coefficients, dtype=np.float64)
        k = c.shape[1]
        x = self.mean.astype(np.float64) + c @ self.components[:k].astype(np.float64)
        return poses_from_features(x, heading)

    def to_message(self) -> dict[str, Any]:
        """The ``pca_basis`` server message (SPEC.md), arrays as base64 little-endian float32."""
        return {
            "type": "pca_basis",
            "id": self.basis_id,
            "joints": self.num_joints,
            "num_components": self.num_components,
            "features": "expmap_heading_free",
            "mean": base64.b64encode(self.mean.astype("<f4").tobytes()).decode("ascii"),
            "components": base64.b64encode(self.components.astype("<f4").tobytes()).decode("ascii"),
        }

    @classmethod
    def from_message(cls, msg: Mapping[str, Any]) -> PcaBasis:
        """Read a ``pca_basis`` message; raises :class:`ProtocolError` when it is malformed."""
        basis_id = _int_field(msg, "id", 0, 0xFFFF)
        joints = _int_field(msg, "joints", 1, 0xFFFF)
        k = _int_field(msg, "num_components", 1, 3 * joints)
        mean = _f32_field(msg, "mean", 3 * joints)
        comps = _f32_field(msg, "components", k * 3 * joints).reshape(k, 3 * joints)
        return cls(basis_id, mean, comps)


def _int_field(msg: Mapping[str, Any], name: str, lo: int, hi: int) -> int:
    v = msg.get(name)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise ProtocolError(
            ErrorCode.INVALID_FIELD, f"pca_basis.{name} must be an integer in {lo}..{hi}"
        )
    return v


def _f32_field(msg: Mapping[str, Any], name: str, count: int) -> F32:
    v = msg.get(name)
    if not isinstance(v, str):
        raise ProtocolError(ErrorCode.INVALID_FIELD, f"pca_basis.{name} must be a base64 string")
    try:
        raw = base64.b64decode(v, validate=True)
    except (binascii.Error, ValueError) as e:
        raise ProtocolError(ErrorCode.INVALID_FIELD, f"pca_basis.{name} is not base64: {e}") from e
    if len(raw) != 4 * count:
        raise ProtocolError(
            ErrorCode.INVALID_FIELD,
            f"pca_basis.{name} must hold {count} float32 ({4 * count} bytes), got {len(raw)} bytes",
        )
    a = np.frombuffer(raw, dtype="<f4").astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise ProtocolError(ErrorCode.INVALID_FIELD, f"pca_basis.{name} holds non-finite values")
    return a
