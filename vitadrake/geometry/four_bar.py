"""The exact four-bar coupling of a PSYONIC Ability Hand finger: distal angle ``q2`` from proximal ``q1``.

Index, middle, ring and pinky each have one motor driving the proximal joint ``*_q1``; the distal joint
``*_q2`` follows through a crossed four-bar linkage. URDF cannot express a closed chain, so the
manufacturer's URDF (and ours) carries a linear stand-in ``<mimic multiplier="1.05851325">``. This module
computes the real linkage, numpy-vectorized, in the URDF's joint-angle convention.

The linkage (PSYONIC firmware, ``get_4bar_driven_angle``), in millimetres in the plane of the finger,
with the proximal pivot at the origin:

- ground pivot ``p3 = (9.47966, -0.62133)`` fixed to the palm;
- proximal link of length ``l1 = 38.6104`` from the origin to the distal pivot
  ``p1 = l1 (cos phi, sin phi)``, ``phi`` the firmware's proximal angle;
- coupler of length ``l2 = 36.875`` from ``p3`` to ``p2``;
- distal crank of length ``l3 = 9.1241`` from ``p1`` to ``p2``, rigid with the distal phalanx.

``p2`` is the intersection of circle(``p3``, ``l2``) and circle(``p1``, ``l3``) that the firmware picks
(its ``solutions[1]``), and the firmware's distal angle is the crank's direction relative to the
proximal link: ``psi = atan2(p2 - p1) - phi``.

Conventions (what we chose and why)
-----------------------------------
URDF convention: ``q1 = 0`` is the open finger, ``q2(0) = 0``, both increase as the finger closes.

- ``q1 = phi - Q1_OFFSET_RAD`` with ``Q1_OFFSET_RAD = atan2(3.257695, 38.472723) = 0.0844739 rad =
  4.840 deg``. The firmware's proximal link points from the proximal pivot to the distal pivot, while
  the URDF's ``*_L1`` x axis does not: the URDF places ``*_q2`` at ``(38.472723, 3.257695, 0) mm`` in
  ``*_L1``, i.e. at 4.840 deg from its x axis, at distance 38.6104 mm = ``l1``. That angle is exactly
  the ``+4.84 deg`` of the firmware comment (``q = DEG_TO_RAD*(hand_q + 4.84)``), and the URDF's own
  ``*_L1`` collision origin is rotated by the same 0.0844739 rad.
- ``q2 = psi(phi) - Q2_OFFSET_RAD`` with ``Q2_OFFSET_RAD = psi(Q1_OFFSET_RAD) = 0.711012 rad``, so that
  ``q2(0) = 0`` exactly, as the URDF's joint limits and mimic stand-in assume. (A purely geometric
  reading of the URDF -- its ``*_L2`` x axis along the crank, ``*_q2`` origin yaw 0.766 rad -- would give
  an offset of ``0.766 - 0.0844739 = 0.6815 rad`` and ``q2(0) = 0.0295 rad``. That 1.7 deg is a
  disagreement between the manufacturer's URDF and its firmware, far above the URDF's 3-decimal
  rounding; we zero at the open finger because the URDF's joint limits and mimic stand-in do.)

With these offsets ``q2`` runs from 0 to ``1.8327 rad`` over the joint range ``q1 in [0, 1.74]``
(stand-in: 1.8418); the largest difference from the stand-in ``1.05851325 q1`` over that range is
0.0534 rad (3.06 deg) near ``q1 = 1.03 rad``; ``MAX_DEVIATION_FROM_LINEAR_RAD`` (0.06 rad) bounds it.

Valid range
-----------
``q1`` must lie in ``[Q1_MIN_RAD, Q1_MAX_RAD]`` = ``[-0.2632, 2.2379] rad``: above ``Q1_MAX_RAD`` the
linkage cannot be assembled (``|p1 - p3| > l2 + l3``, the coupler and crank are stretched straight and
``dq2/dq1`` is infinite there); below ``Q1_MIN_RAD`` the chosen branch folds back (``dq2/dq1 = 0`` at
``Q1_MIN_RAD`` and negative beyond), so ``q2`` would no longer be a monotone function of ``q1``. The
physical joint range ``[0, 1.74]`` lies well inside. ``proximal_angle`` accepts
``q2 in [Q2_MIN_RAD, Q2_MAX_RAD]`` = ``[q2(Q1_MIN_RAD), q2(Q1_MAX_RAD)]`` = ``[-0.0989, 2.5724] rad``.
"""

from __future__ import annotations

import math

import numpy as np

# Linkage dimensions (PSYONIC firmware), millimetres, in the proximal joint's plane.
GROUND_PIVOT_MM = (9.47966, -0.62133)
PROXIMAL_LINK_LENGTH_MM = 38.6104  # l1: proximal pivot -> distal pivot
COUPLER_LENGTH_MM = 36.875  # l2: ground pivot -> crank end
DISTAL_CRANK_LENGTH_MM = 9.1241  # l3: distal pivot -> crank end

# The URDF's *_q2 origin in *_L1, millimetres; its direction is the firmware's proximal link.
DISTAL_PIVOT_IN_L1_MM = (38.472723, 3.257695)
Q1_OFFSET_RAD = math.atan2(DISTAL_PIVOT_IN_L1_MM[1], DISTAL_PIVOT_IN_L1_MM[0])  # 0.0844739 = 4.840 deg

# URDF joint range of *_q1 and the manufacturer's linear stand-in for the coupling.
Q1_JOINT_LOWER_RAD = 0.0
Q1_JOINT_UPPER_RAD = 1.74
LINEAR_STANDIN_MULTIPLIER = 1.05851325
# Documented bound of |distal_angle(q1) - LINEAR_STANDIN_MULTIPLIER * q1| over the joint range
# (measured: 0.0534 rad near q1 = 1.03 rad).
MAX_DEVIATION_FROM_LINEAR_RAD = 0.06

_P3 = np.array(GROUND_PIVOT_MM, dtype=float)
_L1 = PROXIMAL_LINK_LENGTH_MM
_L2 = COUPLER_LENGTH_MM
_L3 = DISTAL_CRANK_LENGTH_MM


def _wrap(angle):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def _linkage(phi):
    """Crank end p2 (..., 2) and the firmware's distal angle psi for firmware proximal angles phi.

    No range checks: callers keep phi within the assembly range. h**2 is clamped at 0 so that the exact
    end points do not turn into NaN through rounding."""
    c, s = np.cos(phi), np.sin(phi)
    p1 = np.stack([_L1 * c, _L1 * s], axis=-1)
    # get_intersection_circles(o0 = p3, r0 = l2, o1 = p1, r1 = l3), solutions[1].
    dv = p1 - _P3
    d = np.hypot(dv[..., 0], dv[..., 1])
    a = (_L2 * _L2 - _L3 * _L3 + d * d) / (2.0 * d)
    h = np.sqrt(np.maximum(_L2 * _L2 - a * a, 0.0))
    px = _P3[0] + a * dv[..., 0] / d
    py = _P3[1] + a * dv[..., 1] / d
    p2 = np.stack([px - h * dv[..., 1] / d, py + h * dv[..., 0] / d], axis=-1)
    theta = np.arctan2(p2[..., 1] - p1[..., 1], p2[..., 0] - p1[..., 0])  # crank direction
    return p1, p2, theta, _wrap(theta - phi)


def _dpsi_dphi(phi):
    """d psi / d phi from the loop-closure constraint |p1(phi) + l3 u(theta) - p3|^2 = l2^2."""
    p1, p2, theta, _ = _linkage(phi)
    w = p2 - _P3
    dp1 = np.stack([-p1[..., 1], p1[..., 0]], axis=-1)  # d p1 / d phi
    dcrank = _L3 * np.stack([-np.sin(theta), np.cos(theta)], axis=-1)  # d p2 / d theta at fixed p1
    num = np.sum(w * dp1, axis=-1)
    den = np.sum(w * dcrank, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        dtheta = -num / den
    return dtheta - 1.0


def _assembly_limits_phi():
    """Firmware proximal angles at which |p1 - p3| = l2 + l3 (coupler and crank in line)."""
    r3 = math.hypot(*GROUND_PIVOT_MM)
    ang3 = math.atan2(GROUND_PIVOT_MM[1], GROUND_PIVOT_MM[0])
    dmax = _L2 + _L3
    cos_delta = (_L1 * _L1 + r3 * r3 - dmax * dmax) / (2.0 * _L1 * r3)
    delta = math.acos(cos_delta)
    return ang3 - delta, ang3 + delta


def _fold_point_phi(lo, hi):
    """The phi in (lo, hi) where d psi / d phi = 0 (bisection; the derivative is negative at lo)."""
    a, b = lo, hi
    for _ in range(200):
        m = 0.5 * (a + b)
        if float(_dpsi_dphi(np.array(m))) < 0.0:
            a = m
        else:
            b = m
        if b - a < 1e-15:
            break
    return 0.5 * (a + b)


_PHI_ASSEMBLY_LO, _PHI_ASSEMBLY_HI = _assembly_limits_phi()
# Fold point of the branch, searched between the assembly limit and the open finger.
_PHI_FOLD = _fold_point_phi(_PHI_ASSEMBLY_LO + 1e-9, Q1_OFFSET_RAD)

Q2_OFFSET_RAD = float(_linkage(np.array(Q1_OFFSET_RAD))[3])  # psi at the open finger, 0.711012
Q1_MIN_RAD = _PHI_FOLD - Q1_OFFSET_RAD  # -0.2632: dq2/dq1 = 0
Q1_MAX_RAD = _PHI_ASSEMBLY_HI - Q1_OFFSET_RAD  # 2.2379: the linkage stretches straight
Q2_MIN_RAD = float(_wrap(_linkage(np.array(_PHI_FOLD))[3] - Q2_OFFSET_RAD))  # -0.0989
Q2_MAX_RAD = float(_wrap(_linkage(np.array(_PHI_ASSEMBLY_HI))[3] - Q2_OFFSET_RAD))  # 2.5724


def _as_checked_array(x, name, lo, hi, what):
    arr = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = arr[~np.isfinite(arr)].ravel()[:3]
        raise ValueError(f"{name} must be finite, got {bad.tolist()}")
    outside = (arr < lo) | (arr > hi)
    if np.any(outside):
        bad = arr[outside].ravel()[:3]
        raise ValueError(
            f"{name} outside the Ability Hand four-bar's valid range [{lo:.6f}, {hi:.6f}] rad "
            f"({what}); got {bad.tolist()}"
        )
    return arr


def _result(arr, like):
    return float(arr) if np.ndim(like) == 0 else arr


def distal_angle(q1):
    """Distal joint angle ``q2`` (rad) of an Ability Hand finger for proximal angle(s) ``q1`` (rad).

    URDF convention (``q2(0) = 0``, see the module docstring). Accepts a scalar (returns a float) or an
    array (returns an array of the same shape). Raises ``ValueError`` for non-finite ``q1`` or ``q1``
    outside ``[Q1_MIN_RAD, Q1_MAX_RAD]``.
    """
    q = _as_checked_array(q1, "q1", Q1_MIN_RAD, Q1_MAX_RAD, "proximal angle")
    psi = _linkage(q + Q1_OFFSET_RAD)[3]
    return _result(_wrap(psi - Q2_OFFSET_RAD), q1)


def distal_angle_derivative(q1):
    """``dq2/dq1`` (dimensionless) at proximal angle(s) ``q1`` (rad), from the linkage's loop closure.

    Positive inside the valid range; 0 at ``Q1_MIN_RAD`` and +inf at ``Q1_MAX_RAD``. Same input rules
    as :func:`distal_angle`.
    """
    q = _as_checked_array(q1, "q1", Q1_MIN_RAD, Q1_MAX_RAD, "proximal angle")
    d = _dpsi_dphi(q + Q1_OFFSET_RAD)
    # dq2/dq1 >= 0 on the whole valid range; at the stretched end its denominator vanishes and rounding
    # can give any sign or NaN there, at the fold end it is a rounded zero.
    near_stretch = q > 0.5 * (Q1_MIN_RAD + Q1_MAX_RAD)
    d = np.where(~np.isfinite(d) | ((d < 0.0) & near_stretch), np.inf, np.maximum(d, 0.0))
    return _result(d, q1)


def proximal_angle(q2, tol_rad: float = 1e-13):
    """Inverse of :func:`distal_angle`: the proximal angle(s) ``q1`` (rad) giving distal angle(s) ``q2``.

    Vectorized bisection on ``[Q1_MIN_RAD, Q1_MAX_RAD]`` (``q2`` is strictly increasing there) followed by
    Newton polishing. Raises ``ValueError`` for non-finite ``q2`` or ``q2`` outside
    ``[Q2_MIN_RAD, Q2_MAX_RAD]``.
    """
    target = _as_checked_array(q2, "q2", Q2_MIN_RAD, Q2_MAX_RAD, "distal angle")
    t = np.atleast_1d(target).astype(float).ravel()
    lo = np.full(t.shape, Q1_MIN_RAD)
    hi = np.full(t.shape, Q1_MAX_RAD)

    def f(q):
        return _wrap(_linkage(q + Q1_OFFSET_RAD)[3] - Q2_OFFSET_RAD)

    # Bisection to ~1e-7 rad, then a few Newton steps kept inside the bracket.
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = f(mid) < t
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
        if np.max(hi - lo) < 1e-7:
            break
    q = 0.5 * (lo + hi)
    for _ in range(5):
        err = f(q) - t
        if np.max(np.abs(err)) < tol_rad:
            break
        d = _dpsi_dphi(q + Q1_OFFSET_RAD)
        ok = np.isfinite(d) & (d > 1e-9)
        step = np.where(ok, err / np.where(ok, d, 1.0), 0.0)
        q = np.clip(q - step, lo, hi)
    q = q.reshape(np.shape(target))
    return _result(q, q2)
