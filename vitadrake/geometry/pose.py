"""Pose maths: checks, errors, and the six-parameter relative pose X_delta the refiner optimizes.

``X_delta`` is parametrized around a pose ``X_WO`` by ``x = [w, t]`` (angle-axis rotation ``w`` in W,
translation ``t`` in W, metres) as a rotation about the object origin ``p_WO`` followed by a shift:
``R_WO' = exp(w) R_WO`` and ``p_WO' = p_WO + t``, i.e. ``X_WO' = X_delta * X_WO`` with
``X_delta = [exp(w), p_WO + t - exp(w) p_WO]``. Rotating about the object rather than the world origin
keeps the rotation and translation parameters decoupled (a small rotation never moves the object far),
which is what makes an L2 regularizer on ``x`` meaningful.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix


_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def as_matrix(X) -> np.ndarray:
    """4x4 homogeneous matrix from a RigidTransform or a 4x4 array-like."""
    if isinstance(X, RigidTransform):
        return X.GetAsMatrix4()
    M = np.asarray(X, dtype=float)
    if M.shape != (4, 4):
        raise ValueError(f"expected a RigidTransform or a 4x4 matrix, got an array of shape {M.shape}")
    return M


def is_valid_pose(X) -> bool:
    """True when X is a finite rigid transform (orthonormal rotation, det +1)."""
    try:
        M = as_matrix(X)
    except (ValueError, TypeError):
        return False
    if not np.isfinite(M).all():
        return False
    R = M[:3, :3]
    return bool(np.abs(R.T @ R - _EYE3).max() <= 1e-6 and np.linalg.det(R) > 0
                and (M[3] == _LAST_ROW).all())


def check_pose(X, name: str) -> RigidTransform:
    """Return X as a RigidTransform, or raise ValueError naming ``name`` if it is not a valid pose."""
    try:
        M = as_matrix(X)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{name}: {e}") from None
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: pose has non-finite entries (NaN or inf); expected a finite rigid transform")
    if not is_valid_pose(M):
        raise ValueError(f"{name}: rotation part is not orthonormal with determinant +1")
    return RigidTransform(M) if not isinstance(X, RigidTransform) else X


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([w]x) for angle-axis vectors, batched: (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Angle-axis vector of a rotation matrix."""
    aa = RotationMatrix(np.asarray(R)).ToAngleAxis()
    return aa.axis() * aa.angle()


def skew(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return K


def apply_delta(X_WO: RigidTransform, x: np.ndarray) -> RigidTransform:
    """The pose ``X_delta(x) * X_WO`` (see the module docstring for the parametrization)."""
    x = np.asarray(x, dtype=float).reshape(6)
    R = rotation_exp(x[:3]) @ X_WO.rotation().matrix()
    return RigidTransform(RotationMatrix(_orthonormalize(R)), X_WO.translation() + x[3:])


def perturb_about(X_WO: RigidTransform, c_O: np.ndarray, w: np.ndarray, t: np.ndarray) -> RigidTransform:
    """X_WO rotated by angle-axis ``w`` (in W) about the point ``c_O`` of the object and then moved by ``t``."""
    R = rotation_exp(np.asarray(w, dtype=float)) @ X_WO.rotation().matrix()
    c_W = X_WO @ np.asarray(c_O, dtype=float)
    return RigidTransform(RotationMatrix(_orthonormalize(R)), c_W + np.asarray(t, dtype=float) - R @ c_O)


def delta_transform(X_WO: RigidTransform, x: np.ndarray) -> RigidTransform:
    """``X_delta`` itself: the transform that maps ``X_WO`` to ``apply_delta(X_WO, x)``."""
    return apply_delta(X_WO, x) @ X_WO.inverse()


def delta_between(X_WO: RigidTransform, X_WO_new: RigidTransform) -> np.ndarray:
    """The parameters ``x`` with ``apply_delta(X_WO, x) == X_WO_new``."""
    w = rotation_log(X_WO_new.rotation().matrix() @ X_WO.rotation().matrix().T)
    return np.concatenate([w, X_WO_new.translation() - X_WO.translation()])


def pose_error(X_a: RigidTransform, X_b: RigidTransform) -> tuple[float, float]:
    """(translation error in m, rotation error in rad) between two poses."""
    dt = float(np.linalg.norm(X_a.translation() - X_b.translation()))
    R = X_a.rotation().matrix().T @ X_b.rotation().matrix()
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return dt, angle


def transform_points(X_AB: RigidTransform, p_B: np.ndarray) -> np.ndarray:
    """Points (N, 3) in B expressed in A."""
    p_B = np.asarray(p_B, dtype=float).reshape(-1, 3)
    return p_B @ X_AB.rotation().matrix().T + X_AB.translation()


def _orthonormalize(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def check_points(p, name: str, allow_empty: bool = True) -> np.ndarray:
    """Return ``p`` as an (N, 3) float array, or raise ValueError naming ``name``."""
    a = np.asarray(p, dtype=float)
    if a.size == 0 and allow_empty:
        return a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an N x 3 array of points, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name}: expected at least one point, got none")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: points must be finite, got NaN or inf in rows "
                         f"{np.flatnonzero(~np.all(np.isfinite(a), axis=1)).tolist()}")
    return a


def rigid_fit(a: np.ndarray, b: np.ndarray) -> RigidTransform:
    """The rigid transform T minimizing sum |T a_i - b_i|^2 (Kabsch), ``a`` and ``b`` (N, 3), N >= 3."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return RigidTransform(RotationMatrix(R), cb - R @ ca)
