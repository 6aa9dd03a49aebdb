"""Rigid transforms, rotations and the least-squares rigid fit (pure NumPy functions).

Naming convention: ``a_from_b`` is the transform that maps coordinates expressed in frame
``b`` to coordinates expressed in frame ``a``: ``p_a = a_from_b.apply(p_b)``. Composition
reads right to left, ``a_from_c = a_from_b @ b_from_c``, and ``a_from_b.inverse()`` is
``b_from_a``.

Quaternions are ``(w, x, y, z)``, MuJoCo's (and Meta-World's) order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from legion.errors import LegionError

#: How far from orthonormal (max |R^T R - I|) a rotation read from a file may be.
ORTHONORMAL_TOL = 1e-6
#: How far from 1 the norm of a quaternion read from a file may be.
QUATERNION_TOL = 1e-6


class RotationError(LegionError):
    """A matrix or quaternion that is not a proper rotation."""


def _vec3(x: Sequence[float] | np.ndarray, what: str = "vector") -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (3,):
        raise LegionError(f"{what} must have 3 components, got shape {v.shape}")
    return v


def rotation_defect(matrix: np.ndarray) -> tuple[float, float]:
    """``(max |R^T R - I|, det R)`` of a 3×3 matrix."""
    r = np.asarray(matrix, dtype=np.float64)
    return float(np.abs(r.T @ r - np.eye(3)).max()), float(np.linalg.det(r))


def check_rotation(matrix: np.ndarray, tol: float = ORTHONORMAL_TOL, what: str = "rotation"):
    """``matrix`` as a float 3×3 rotation, re-orthonormalised to machine precision; raises
    :class:`RotationError` naming ``what`` when it is not orthonormal with det = +1."""
    r = np.asarray(matrix, dtype=np.float64)
    if r.shape != (3, 3):
        raise RotationError(f"{what} must be a 3×3 matrix, got shape {r.shape}")
    if not np.isfinite(r).all():
        raise RotationError(f"{what} contains NaN or inf")
    err, det = rotation_defect(r)
    if det <= 0:
        raise RotationError(
            f"{what} has determinant {det:.6g}: a reflection or a degenerate matrix, "
            "not a rotation (det must be +1)"
        )
    if err > tol:
        raise RotationError(
            f"{what} is not orthonormal: max |R^T R - I| = {err:.3g} (tolerance {tol:g})"
        )
    return nearest_rotation(r)


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation closest to ``matrix`` in the Frobenius norm (SVD, det forced to +1)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def quat_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(q).all() or n < 1e-12:
        raise RotationError(f"a quaternion must be 4 finite numbers, not all zero; got {q}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (Shepperd)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        )
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (radians; the ROS/URDF convention)."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly (Haar measure) from SO(3)."""
    q = rng.normal(size=4)
    return quat_to_matrix(q)


@dataclass(frozen=True)
class RigidTransform:
    """``p ↦ rotation @ p + translation`` (see the module docstring for naming)."""

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        t = np.array(self.translation, dtype=np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise LegionError(
                f"a rigid transform needs a 3×3 rotation and a 3-vector translation, got "
                f"shapes {r.shape} and {t.shape}"
            )
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def identity(cls) -> RigidTransform:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_quaternion(
        cls, quaternion: Sequence[float], translation: Sequence[float]
    ) -> RigidTransform:
        return cls(quat_to_matrix(quaternion), _vec3(translation, "translation"))

    @property
    def quaternion(self) -> np.ndarray:
        return matrix_to_quat(self.rotation)

    @property
    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> RigidTransform:
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation)

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        if not isinstance(other, RigidTransform):
            return NotImplemented
        return RigidTransform(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (``(3,)`` or ``(n, 3)``)."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.rotation.T + self.translation

    def apply_vector(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate free vectors (displacements, velocities): no translation."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def apply_rotation(self, rotation: np.ndarray) -> np.ndarray:
        """Express an orientation (a rotation matrix of a body in frame ``b``) in frame ``a``."""
        return self.rotation @ np.asarray(rotation, dtype=np.float64)

    def to_dict(self) -> dict[str, list]:
        return {
            "translation": [float(x) for x in self.translation],
            "rotation": {"quaternion_wxyz": [float(x) for x in self.quaternion]},
        }

    def allclose(self, other: RigidTransform, atol: float = 1e-9) -> bool:
        return bool(
            np.allclose(self.rotation, other.rotation, atol=atol)
            and np.allclose(self.translation, other.translation, atol=atol)
        )


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (radians) of the rotation that takes ``b`` to ``a``."""
    c = (np.trace(np.asarray(a).T @ np.asarray(b)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


@dataclass(frozen=True)
class RigidFit:
    """The result of :func:`fit_rigid`."""

    transform: RigidTransform
    residuals: np.ndarray  # per-pair distance (m) after the fit

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2)))

    @property
    def max(self) -> float:
        return float(self.residuals.max())


def fit_rigid(
    points_b: np.ndarray, points_a: np.ndarray, weights: np.ndarray | None = None
) -> RigidFit:
    """The rigid transform ``a_from_b`` minimising ``Σ w_i |a_i - (R b_i + t)|²`` (Kabsch /
    Umeyama without scale, via SVD, with the reflection case corrected so det R = +1).

    Needs at least three pairs not all on one line.
    """
    b = np.asarray(points_b, dtype=np.float64)
    a = np.asarray(points_a, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 3 or a.shape != b.shape:
        raise LegionError(
            f"point pairs must be two (n, 3) arrays of the same shape, got {b.shape} and {a.shape}"
        )
    n = len(b)
    if n < 3:
        raise LegionError(f"a rigid fit needs at least 3 point pairs, got {n}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise LegionError("point pairs contain NaN or inf")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (n,) or (w < 0).any() or w.sum() <= 0:
        raise LegionError("weights must be n non-negative numbers with a positive sum")
    w = w / w.sum()
    cb, ca = w @ b, w @ a
    bc, ac = b - cb, a - ca
    for pts, name in ((bc, "first"), (ac, "second")):
        s = np.linalg.svd(pts * np.sqrt(w)[:, None], compute_uv=False)
        if s[0] < 1e-9 or s[1] < 1e-6 * max(s[0], 1e-3):
            raise LegionError(
                f"the {name} set of points is degenerate (all on one line or one point): "
                "measure points spread over the workspace, not along a line"
            )
    h = (bc * w[:, None]).T @ ac  # 3×3 cross-covariance
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = ca - r @ cb
    tf = RigidTransform(r, t)
    residuals = np.linalg.norm(tf.apply(b) - a, axis=1)
    return RigidFit(tf, residuals)
