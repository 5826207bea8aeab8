"""The three feasibility constraints of ViTa-Zero, as plain functions (the System is in
feasibility_checker.py).

* contact: every active taxel lies within ``theta_c`` of the object surface. The paper writes a single
  min over all (taxel, surface point) pairs, which one touching taxel would satisfy; its text says
  *each* taxel must touch, so the value here is the max over active taxels of the distance to the
  surface (|signed distance|).
* penetration: the share of the object's voxels V_O occupied by robot points P_R is at most ``theta_p``.
* kinematic: the contact patch on the object (the surface points nearest to the active taxels, in the
  object frame) moves at most ``theta_d`` between frames. Only taxels active in both frames are
  compared, so a finger that makes or breaks contact is not a jump; the value is the mean over those
  taxels of how far each one's contact point moved on the object. (The distance between the patches'
  centroids would miss the flips the constraint is for: half a turn of a mug held all round moves
  every contact to the other side and leaves the centroid where it was.)
"""

import dataclasses
from typing import List

import numpy as np

from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import check_points, check_pose, transform_points


@dataclasses.dataclass
class FeasibilityParams:
    contact_threshold_m: float = 0.05       # theta_c (paper 0.05)
    penetration_threshold: float = 0.008    # theta_p, a ratio of voxels (paper 0.008)
    kinematic_threshold_m: float = 0.03     # theta_d (paper 0.03)


@dataclasses.dataclass
class FeasibilityReport:
    """Which constraints held for one pose, with their measured values.

    ``valid`` is False when the inputs could not be used (the problems say why); the constraint flags
    are then False and the estimator passes the last good pose through.
    """

    valid: bool = True
    feasible: bool = True
    contact_ok: bool = True
    penetration_ok: bool = True
    kinematic_ok: bool = True
    contact_distance_m: float = 0.0
    penetration_ratio: float = 0.0
    kinematic_motion_m: float = 0.0
    num_active_taxels: int = 0
    active_taxel_indices: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    contact_points_O: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    problems: List[str] = dataclasses.field(default_factory=list)
    time_ms: float = 0.0   # time the check took, set by the FeasibilityChecker

    @classmethod
    def invalid(cls, problems: List[str]) -> "FeasibilityReport":
        return cls(valid=False, feasible=False, contact_ok=False, penetration_ok=False, kinematic_ok=False,
                   contact_distance_m=np.nan, penetration_ratio=np.nan, kinematic_motion_m=np.nan,
                   problems=list(problems))

    def summary(self) -> str:
        if not self.valid:
            return "invalid input: " + "; ".join(self.problems)
        flags = [f"contact {'ok' if self.contact_ok else 'FAIL'} ({self.contact_distance_m * 1e3:.1f} mm)",
                 f"penetration {'ok' if self.penetration_ok else 'FAIL'} ({self.penetration_ratio:.4f})",
                 f"kinematic {'ok' if self.kinematic_ok else 'FAIL'} ({self.kinematic_motion_m * 1e3:.1f} mm)"]
        return ", ".join(flags)


def contact_distance(model: ObjectModel, p_OS: np.ndarray) -> float:
    """Max over taxels of the distance to the surface; 0 when no taxel is active."""
    if len(p_OS) == 0:
        return 0.0
    phi, _ = model.signed_distance(p_OS)
    return float(np.max(np.abs(phi)))


def patch_motion(indices: np.ndarray, points_O: np.ndarray, previous_indices: np.ndarray,
                 previous_points_O: np.ndarray) -> float:
    """Mean motion on the object of the contact points of the taxels active in both frames."""
    common, now_pos, prev_pos = np.intersect1d(indices, previous_indices, return_indices=True)
    if len(common) == 0:
        return 0.0
    return float(np.mean(np.linalg.norm(points_O[now_pos] - previous_points_O[prev_pos], axis=1)))


def check_feasibility(model: ObjectModel, X_WO, p_WS: np.ndarray, active_indices: np.ndarray,
                      p_WR: np.ndarray, previous_indices: np.ndarray | None = None,
                      previous_contacts_O: np.ndarray | None = None,
                      params: FeasibilityParams = FeasibilityParams()) -> FeasibilityReport:
    """Test pose ``X_WO`` against the active taxels ``p_WS`` (N, 3; their taxel indices
    ``active_indices``), the robot cloud ``p_WR`` (M, 3) and the previous frame's contact patch."""
    X_WO = check_pose(X_WO, "X_WO")
    p_WS = check_points(p_WS, "p_WS (active taxel positions)")
    p_WR = check_points(p_WR, "p_WR (robot point cloud)")
    active_indices = np.asarray(active_indices, dtype=int).reshape(-1)
    if len(active_indices) != len(p_WS):
        raise ValueError(f"active_indices: expected one index per active taxel ({len(p_WS)}), got {len(active_indices)}")
    X_OW = X_WO.inverse()
    p_OS = transform_points(X_OW, p_WS)
    penetration = model.penetration_ratio(transform_points(X_OW, p_WR)) if len(p_WR) else 0.0
    if len(p_OS):
        phi_grad = model.signed_distance(p_OS)
        contact = float(np.max(np.abs(phi_grad[0])))
        contacts_O = model.closest_surface_points(p_OS, phi_grad)
    else:
        contact, contacts_O = 0.0, np.zeros((0, 3))
    motion = 0.0
    if previous_indices is not None and previous_contacts_O is not None:
        motion = patch_motion(np.asarray(active_indices), contacts_O, np.asarray(previous_indices),
                              np.asarray(previous_contacts_O))
    contact_ok = contact <= params.contact_threshold_m
    penetration_ok = penetration <= params.penetration_threshold
    kinematic_ok = motion <= params.kinematic_threshold_m
    return FeasibilityReport(valid=True, feasible=contact_ok and penetration_ok and kinematic_ok,
                             contact_ok=contact_ok, penetration_ok=penetration_ok, kinematic_ok=kinematic_ok,
                             contact_distance_m=contact, penetration_ratio=penetration, kinematic_motion_m=motion,
                             num_active_taxels=len(p_WS), active_taxel_indices=np.asarray(active_indices, dtype=int),
                             contact_points_O=contacts_O)
