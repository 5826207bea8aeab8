"""Whether a body stands where it is put on a plane: its centre of mass over the part of it that rests
on the plane (its footprint). Geometry only: numpy and scipy's convex hull."""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

# The vertices this close to the lowest one rest on the plane (a face tessellated in metres, or one
# a CAD export leaves a rounding off level), m.
FOOTPRINT_HEIGHT_M = 0.001
# A body stands when its centre of mass is within this of being over its footprint, m.
STAND_TOLERANCE_M = 0.002


def not_standing(p_W: np.ndarray, p_WCm: np.ndarray) -> str:
    """Why a body whose vertices are ``p_W`` and centre of mass ``p_WCm`` would not stand on a level
    plane under it, in words ('' when it stands: ``overhang_m`` within ``STAND_TOLERANCE_M``)."""
    overhang = overhang_m(p_W, p_WCm)
    if overhang <= STAND_TOLERANCE_M:
        return ""
    n = len(footprint_xy(p_W))
    return (f"its centre of mass lies {1000 * overhang:.1f} mm outside the part of it resting on the table "
            f"({n} {'vertex' if n == 1 else 'vertices'} within {1000 * FOOTPRINT_HEIGHT_M:.0f} mm of its lowest), "
            "so it would tip over before anything touches it")


def footprint_xy(p_W: np.ndarray, height_m: float = FOOTPRINT_HEIGHT_M) -> np.ndarray:
    """The horizontal coordinates (N x 2) of the points ``p_W`` (N x 3) within ``height_m`` of the lowest."""
    p_W = np.asarray(p_W, dtype=float)
    return p_W[p_W[:, 2] <= p_W[:, 2].min() + height_m, :2]


def overhang_m(p_W: np.ndarray, p_WCm: np.ndarray, height_m: float = FOOTPRINT_HEIGHT_M) -> float:
    """How far the centre of mass ``p_WCm`` lies, horizontally, outside the convex hull of the body's
    footprint (``footprint_xy`` of its vertices ``p_W``): 0 when it is over it, when the body stands. A
    footprint of one point or a line (a cone on its tip, a cylinder on its side) has no inside: the
    distance to it, which is 0 only when the centre of mass is right over it."""
    foot = footprint_xy(p_W, height_m)
    c = np.asarray(p_WCm, dtype=float)[:2]
    hull = None
    if len(foot) >= 3:
        try:
            hull = ConvexHull(foot)
        except QhullError:      # collinear (or all one point): no inside
            hull = None
    if hull is not None:
        if np.all(hull.equations[:, :2] @ c + hull.equations[:, 2] <= 1e-12):
            return 0.0
        a = foot[hull.vertices]                 # counter-clockwise corners; edges to the next one
        b = np.roll(a, -1, axis=0)
    else:
        # A point or a line: the segment between its two ends along its own direction.
        centred = foot - foot.mean(axis=0)
        direction = np.linalg.svd(centred, full_matrices=False)[2][0] if len(foot) > 1 else np.zeros(2)
        along = centred @ direction
        a, b = foot[[int(np.argmin(along))]], foot[[int(np.argmax(along))]]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", c - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - c, axis=1)))
