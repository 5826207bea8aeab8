"""Test-time optimization of ViTa-Zero: the spring energies and the solvers (no Systems here; the
System is tactile_refiner.py).

The unknown is the relative pose ``X_delta`` around the visual estimate ``X_WO`` in six parameters
``x = [w, t]``: a rotation ``w`` (angle-axis, in W) about the centre of the object's bounding box and
the motion ``t`` of that centre. The energy, with signed distance ``phi`` to the object surface
(negative inside), taxel positions ``S_j`` and outward pad normals ``n_j``, is

    E(x) = 1/2 sum_j (max(min_k phi(P_jk) - e_c, 0) / s_c)^2      attractive springs: each taxel's patch
                                                                   P_j (its centre S_j and the hand's points
                                                                   within r_p of it) onto the surface
         + 1/2 sum_i (min(phi(R_i) + e_r, 0) / s_r)^2             repulsive springs: robot points R_i deeper
                                                                   than e_r pushed out
         + 1/2 (|w| / s_w)^2 + 1/2 (|t| / s_t)^2                  L2 regularizer on the six parameters

(``taxel_patch_radius_m`` r_p 12 mm, ``contact_tolerance_m`` e_c 1 mm, ``penetration_tolerance_m`` e_r
2 mm; see taxel_patches for why a taxel is a patch.) With r_p = 0, the point model, the attractive
springs are two-sided on the centres, ``1/2 sum_j (phi(S_j) / s_c)^2``, with oriented probes
``1/2 sum_j ((phi(S_j + d n_j) + d) / s_c)^2 + 1/2 sum_j ((phi(S_j - d n_j) - d) / s_c)^2`` (solid just
behind the pad, free just in front of it, d = 1.5 mm).

Differences from the paper, and why:

* The paper's attractive energy is a single min over all (taxel, model point) pairs, which is at rest as
  soon as *one* taxel touches; its text says the spring rests only when the object touches *every*
  active taxel, so here each active taxel has its own spring, measured by the signed distance (exact
  to the surface, not to the nearest sampled model point).
* The paper's penetration term squares the mean signed distance over *all* robot points, which the many
  robot points far outside the object drive negative, so it vanishes exactly when it matters; here each
  penetrating robot point has its own spring that grows with its penetration depth.
* Weights are written as scales ``s`` (energy = sum of squared residuals in units of their scale), so
  the default solve is a maximum a-posteriori estimate: contacts to about 1 mm (``s_c``), penetration to
  0.5 mm (``s_r``), and the visual pose trusted to about 5 cm / 0.5 rad (``s_t``, ``s_w``). The paper's
  weights (k_a 1, k_r 1000, lambda 1000) assume ten Adam steps of lr 1e-3, where the step size, not the
  weights, bounds the motion; solved to convergence they would pin the pose to the visual estimate
  (lambda/k_a = 1000 m^-2 against contact errors of millimetres). In the scale form k_a = 1/s_c^2,
  k_r = 1/s_r^2, lambda = 1/s^2. The ``paper`` method keeps the paper's weights and ten Adam steps
  for the ablation tables.

Methods:

* ``converged`` (default), coarse to fine from several starts: the visual pose, the motion-initialized
  poses and seeded perturbations of them (Drake has no Levenberg-Marquardt, so the batched stages are
  LM in numpy):

  1. touch only, for every start: taxels and deeper probes (3 mm), no robot points. Fingers that a
     start pushes through a thin wall make the deepest false minima of the full energy; without the
     repulsive springs each start slides to where the pads rest on the right side of the surface. It
     costs a few dozen points per start.
  2. the full energy on a thinned robot cloud, for the best few of stage 1.
  3. the full energy to convergence, from the best of stage 2, on Drake's ``MathematicalProgram``:
     trust-region Gauss-Newton, one QP per step with one quadratic cost per energy term.

  Starts are ranked by energy plus a normal-consistency penalty (the object's outward normal under a
  pad must oppose the pad's normal). The L2 regularizer holds each candidate near the start it came
  from, so a lost visual pose does not drag the motion start back. The final pose is checked with
  Drake's exact signed-distance query at the worst taxels and the deepest robot point.
  The probes, the staging and the normal check are not in the paper; they are what makes a converged
  solve land in the right minimum (see ``vitadrake bench``'s robustness figure). Last, the pose is
  moved back towards the visual one as far as the touch energy allows (``_least_motion``), and
  ``acceptance`` (called by the TactileRefiner) keeps the visual pose unless the refined one
  explains the touch better within the visual estimate's uncertainty.
* ``paper``: ten Adam steps of lr 1e-3 on the same energy terms with the paper's weights, started
  from the motion initialization.
* ``icp``: point-to-point ICP of the active taxels onto the surface (the paper's Table III baseline).
"""

import dataclasses
import time
from typing import List, Optional, Sequence

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import (check_points, check_pose, delta_between, rigid_fit, rotation_exp,
                                    rotation_log, transform_points)

METHODS = ("converged", "paper", "icp")
SOLVERS = ("clarabel", "osqp")
CARRY_BY = ("palm", "taxels")
# touch_determination: a direction is constrained when a centimetre of motion along it moves the
# taxels a millimetre off the surface (root sum of squares), the contact springs' scale.
TOUCH_SINGULAR_VALUE_THRESHOLD = 0.1
# The support plane's points (support_points), as far apart as the robot cloud's (RobotModel), m.
SUPPORT_POINT_SPACING_M = 0.005


@dataclasses.dataclass
class RefinerParams:
    method: str = "converged"
    # Energy terms, each switchable for the ablations.
    attraction: bool = True
    repulsion: bool = True
    regularization: bool = True
    motion_initialization: bool = True
    # While the backbone says it has lost the object, hold the pose by touch (tactile_refiner.py);
    # off, the backbone's frozen pose is checked like any other (the backbone-alone baseline).
    hold_when_lost: bool = True
    # The table the object rests on, as a horizontal plane at this height in W (m): a repaired or held
    # pose may not go through it, the plane's points under the object being repulsive points like the
    # robot's (see support_points). None: no support known; in simulation the station takes the scene's
    # table top (vitadrake.station.estimator_params), on hardware set it to the table's height in W.
    # ``support_plane`` False ignores it. Why: the grasp's closing fingers push an object on the table,
    # and touch-only holds solved there turned the stapler 18-39 degrees about a horizontal axis, 13-58
    # mm into the table (synthetic backbone, out-of-view pick, seeds 0 and 2).
    support_plane: bool = True
    support_plane_z_m: Optional[float] = None
    # What carries a held pose from frame to frame (tactile_refiner.carried_pose): ``palm``, the palm
    # of the hand whose taxels touch it (RobotModel.palm_poses_W: a held object moves with the palm;
    # closing fingers slide and roll over it), or ``taxels``, the active taxels' own motion.
    carry_by: str = "palm"
    # Scales of the converged solve (see the module docstring).
    contact_scale_m: float = 0.001
    penetration_scale_m: float = 0.0005
    prior_translation_scale_m: float = 0.05
    prior_rotation_scale_rad: float = 0.5
    # Multi-start: ``num_starts`` starts through the touch-only stage, the best ``num_screened`` of
    # them through the full-energy screening, the best of those to convergence.
    num_starts: int = 8
    num_screened: int = 3
    coarse_iterations: int = 4
    coarse_probe_depth_m: float = 0.003
    start_translation_m: float = 0.01
    start_rotation_rad: float = 0.09
    screen_iterations: int = 3
    screen_robot_point_spacing_m: float = 0.008
    normal_consistency_weight: float = 4.0
    # Depth of the oriented probes behind and in front of each taxel (0 turns them off; the patch
    # model has none, see RefinementProblem).
    probe_depth_m: float = 0.0015
    # The sensing model (see taxel_patches): an active taxel's contact lies on the hand within this
    # radius of its centre (0: at the centre, the paper's point model, with two-sided springs).
    taxel_patch_radius_m: float = 0.012
    # A patch counts as touching within this distance of the surface: the robot cloud samples the hand
    # 5 mm apart, so a contact between samples leaves the nearest one up to about a millimetre off (at
    # the ground-truth pose of the shipped pick task the median patch is 0.2-1.1 mm off).
    contact_tolerance_m: float = 0.001
    # Robot points count as penetrating only deeper than this: a gripping pad's contact compresses
    # (the simulator's compliant contact and a real skin alike) and the object's grid is exact to
    # about a millimetre near edges; at the ground-truth pose of the shipped pick task the deepest
    # robot point is 1.9-2.3 mm inside the object in half of the frames.
    penetration_tolerance_m: float = 0.002
    # Acceptance (tactile_refiner.refine_frame): a refined pose replaces the visual one only when it
    # explains the touch better, its touch energy (the springs without the regularizer, in units of
    # their scales) lower by at least ``accept_min_improvement``, and stays within ``accept_max_sigma``
    # standard deviations of the visual estimate (``visual_translation_sigma_m`` for the centre,
    # ``visual_rotation_sigma_rad`` for the rotation about it). Otherwise the visual pose is kept.
    # The uncertainty bound presumes vision is within it; where the touch itself shows it is not (the
    # median active taxel lies more than ``vision_failed_touch_gap_m`` off the surface at the visual
    # pose, a lower bound on that pose's error; at the ground truth of the shipped pick task it is
    # about 4 mm), vision has failed and the bound is lifted: a drifting tracker that does not say it
    # is lost is repaired however far it went.
    vision_failed_touch_gap_m: float = 0.02
    accept_min_improvement: float = 1.0
    visual_translation_sigma_m: float = 0.01
    visual_rotation_sigma_rad: float = 0.05
    accept_max_sigma: float = 3.0
    # A pose held by touch (and a repair where vision has failed) is bounded by the last output pose
    # carried with the hand instead: within this many of the same standard deviations of it (20: a
    # radian, or 20 cm). A held object can slip or be pushed centimetres while the fingers close, but
    # not turn a radian in the hand between two frames; a touch that fits the object two ways (turned
    # over, say) leaves that bound, and the pose is kept. Measured: the repairs that caught up with a
    # fast carry moved 3-15 deviations; those that turned the spray nozzle over moved 52-60.
    hold_max_sigma: float = 20.0
    # Least motion (converged solve): the refined pose is moved back towards the visual one as far as
    # the touch energy rises by at most this much (negative: off). See _least_motion.
    least_motion_slack: float = 0.5
    # Whether a repaired pose reseeds the backbone (the paper's loop), and then only when it moved the
    # visual pose by at least ``reseed_min_sigma`` of its standard deviations (above). Off by default:
    # a repair keeps the visual estimate's per-frame noise in the directions touch leaves free, and
    # where the touch model is wrong at the truth it moves the pose away from it; reseeding folds
    # either into the tracker's drift, frame after frame. Measured with the synthetic backbone on the
    # pick task, seed 0: reseeding on every repair, the tracked pose walked 13-28 mm off (alone 5-11
    # mm) while each frame's output was better than its input; reseeding on repairs of 1 sigma or
    # more, the mug's tracked pose went 17-26 mm off after seven of them, in frames whose ground truth
    # explains the touch worse than the visual pose did (touch energy 47-105 against 16-63).
    # Held-by-touch poses always reseed (the backbone has lost the object).
    reseed_repairs: bool = False
    reseed_min_sigma: float = 1.0
    seed: int = 0
    # Final solve: trust-region Gauss-Newton, each step a MathematicalProgram QP solved by this solver.
    solver: str = "clarabel"
    max_solver_iterations: int = 50
    energy_tolerance: float = 1e-3
    # Robot points farther outside the object than this at the visual pose cannot come into contact
    # within the search range and are dropped before optimizing.
    cull_distance_m: float = 0.02
    final_cull_distance_m: float = 0.006
    # Thin the robot cloud to one point per cube of this size before optimizing (0: use it as given;
    # RobotModel's cloud is already 5 mm apart, thinning a denser cloud costs a sort per frame).
    robot_point_spacing_m: float = 0.0
    # The paper preset.
    paper_k_a: float = 1.0
    paper_k_r: float = 1000.0
    paper_lambda: float = 1000.0
    adam_learning_rate: float = 1e-3
    adam_iterations: int = 10
    # ICP baseline.
    icp_iterations: int = 30

    @classmethod
    def paper(cls, **overrides) -> "RefinerParams":
        return cls(method="paper", **overrides)

    @classmethod
    def icp(cls, **overrides) -> "RefinerParams":
        return cls(method="icp", **overrides)

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"refiner method {self.method!r} is unknown; expected one of {METHODS}")
        if self.solver not in SOLVERS:
            raise ValueError(f"refiner solver {self.solver!r} is unknown; expected one of {SOLVERS}")
        for name in ("contact_scale_m", "penetration_scale_m", "prior_translation_scale_m",
                     "prior_rotation_scale_rad", "visual_translation_sigma_m", "visual_rotation_sigma_rad",
                     "accept_max_sigma", "vision_failed_touch_gap_m", "hold_max_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"refiner parameter {name} must be positive, got {getattr(self, name)}")
        if self.num_starts < 1:
            raise ValueError(f"refiner num_starts must be at least 1, got {self.num_starts}")
        z = self.support_plane_z_m
        if z is not None and not (isinstance(z, (int, float)) and not isinstance(z, bool) and np.isfinite(z)):
            raise ValueError(f"refiner parameter support_plane_z_m must be a finite height in metres or None, got {z!r}")
        if self.carry_by not in CARRY_BY:
            raise ValueError(f"refiner carry_by {self.carry_by!r} is unknown; expected one of {CARRY_BY}")


@dataclasses.dataclass
class RefinementResult:
    X_WO: RigidTransform
    x: np.ndarray                       # the six parameters of X_delta around the visual pose
    method: str
    energy_initial: float
    energy_final: float
    num_starts: int = 1
    chosen_start: str = "visual"
    iterations: int = 0
    solver: str = ""
    solver_success: bool = True
    exact_contact_max_m: float = 0.0    # max |phi| over active taxels, Drake's exact query
    exact_penetration_max_m: float = 0.0  # deepest checked robot (or table) point, exact query (>= 0)
    time_ms: float = 0.0
    exact_check_ms: float = 0.0
    notes: List[str] = dataclasses.field(default_factory=list)
    # Set by acceptance (see acceptance()): whether the refined pose replaces the visual one.
    accepted: bool = True
    touch_energy_visual: float = float("nan")
    touch_energy_refined: float = float("nan")
    visual_sigmas: float = float("nan")   # how far from the visual estimate, in its standard deviations
    # The median |signed distance| of the active taxels at the visual pose (acceptance): how far the
    # touch alone shows the visual pose to be off.
    visual_touch_gap_m: float = float("nan")
    # How far from acceptance's X_prior (the last pose carried with the hand), in the same deviations.
    prior_sigmas: float = float("nan")


class RefinementProblem:
    """The energy of one frame, evaluated for a batch of candidate poses at once."""

    def __init__(self, model: ObjectModel, X_WO: RigidTransform, p_WS: np.ndarray, n_WS: np.ndarray,
                 p_WR: np.ndarray, params: RefinerParams, weights: Optional[tuple] = None,
                 robot_point_spacing_m: Optional[float] = None, presorted: bool = False,
                 patch_points_W: Optional[np.ndarray] = None):
        self.model = model
        self.X0 = X_WO
        self.params = params
        # Rotations act about the object's centre (the centre of its bounding box), not the mesh
        # origin, which may sit at a corner or the base: a degree then moves every point alike.
        self.c_O = model.center_O
        self.p_WS = np.asarray(p_WS, dtype=float).reshape(-1, 3) if params.attraction else np.zeros((0, 3))
        self.n_WS = np.asarray(n_WS, dtype=float).reshape(-1, 3)[: len(self.p_WS)]
        p_WR = np.asarray(p_WR, dtype=float).reshape(-1, 3) if params.repulsion else np.zeros((0, 3))
        if len(p_WR) and not presorted:
            p_WR = cull_robot_points(model, X_WO, p_WR, params.cull_distance_m)
        spacing = params.robot_point_spacing_m if robot_point_spacing_m is None else robot_point_spacing_m
        self.p_WR = _voxel_subsample(p_WR, spacing)
        # Contact patches: an active taxel says the object touches its pad somewhere within
        # ``taxel_patch_radius_m`` of the taxel's centre, not at the centre (see taxel_patches). With
        # radius 0 the centre is the contact (the point model, the paper's).
        self.patch_model = params.taxel_patch_radius_m > 0
        if patch_points_W is None:
            patch_points_W = taxel_patches(self.p_WS, p_WR, params.taxel_patch_radius_m)
        patch_points_W = np.asarray(patch_points_W, dtype=float)[: len(self.p_WS)]
        self.patch_size = patch_points_W.shape[1] if len(self.p_WS) else 1
        # Oriented probes (point model only): a pad presses from outside, so a point just behind the
        # taxel (along its normal) must be inside the object and one just in front of it outside. They
        # tell the right side of a thin wall from the wrong one, which the taxel alone cannot. They
        # assume the contact at the taxel's centre and along its normal, which a pad-edge contact or a
        # neighbour's load breaks (see taxel_patches), so the patch model has none.
        delta = 0.0 if self.patch_model else params.probe_depth_m
        if delta > 0 and len(self.p_WS):
            probes = [self.p_WS + delta * self.n_WS, self.p_WS - delta * self.n_WS]
            targets = [np.full(len(self.p_WS), -delta), np.full(len(self.p_WS), delta)]
        else:
            probes, targets = [], []
        self.num_patch_points = len(self.p_WS) * self.patch_size
        self.points_W = np.concatenate([patch_points_W.reshape(-1, 3), *probes, self.p_WR])
        self.probe_targets = np.concatenate(targets) if targets else np.zeros(0)
        # Residuals: one per taxel (its patch's nearest point), one per probe, one per robot point.
        self.num_taxels = len(self.p_WS) + len(self.probe_targets)
        self.penetration_tolerance = params.penetration_tolerance_m
        self.contact_tolerance = params.contact_tolerance_m
        if weights is None:  # (attraction, repulsion, rotation prior, translation prior), as 1/scale^2
            weights = (1.0 / params.contact_scale_m**2, 1.0 / params.penetration_scale_m**2,
                       1.0 / params.prior_rotation_scale_rad**2, 1.0 / params.prior_translation_scale_m**2)
        k_a, k_r, k_w, k_t = weights
        if not params.regularization:
            k_w = k_t = 0.0
        self.sqrt_k_a, self.sqrt_k_r = np.sqrt(k_a), np.sqrt(k_r)
        self.prior_weights = np.array([k_w] * 3 + [k_t] * 3)
        self._prior_hessian = np.diag(self.prior_weights)[None]

    def _residuals(self, phi: np.ndarray, J: Optional[np.ndarray]):
        """Weighted residuals (K, n + m) of the taxels and probes (n) and the robot points (m), and
        their Jacobians (K, n + m, 6) when ``J`` (the per-point d phi / d x, (K, P, 6)) is given, from
        the signed distances ``phi`` (K, P) of ``points_W``."""
        K, N, S = len(phi), len(self.p_WS), self.patch_size
        a = self.num_patch_points
        b = a + len(self.probe_targets)
        patch = phi[:, :a].reshape(K, N, S)
        nearest = np.argmin(patch, axis=2)                                   # (K, N)
        phi_c = np.take_along_axis(patch, nearest[..., None], axis=2)[..., 0]
        if self.patch_model:
            # One-sided: touching (or inside: the repulsive springs see that) is at rest, and so is a
            # patch within the contact tolerance (the contact lies between the cloud's samples).
            gap = phi_c - self.contact_tolerance
            on = gap > 0.0
            r_c = np.where(on, gap, 0.0)
        else:
            on = np.ones_like(phi_c, dtype=bool)
            r_c = phi_c
        r_p = phi[:, a:b] - self.probe_targets
        depth = phi[:, b:] + self.penetration_tolerance
        inside = depth < 0.0
        r_r = np.where(inside, depth, 0.0)
        r = np.concatenate([self.sqrt_k_a * r_c, self.sqrt_k_a * r_p, self.sqrt_k_r * r_r], axis=1)
        if J is None:
            return r, None
        J_c = np.take_along_axis(J[:, :a].reshape(K, N, S, 6), nearest[..., None, None], axis=2)[:, :, 0]
        J_c = J_c * (self.sqrt_k_a * on)[..., None]
        J_r = J[:, b:] * (self.sqrt_k_r * inside)[..., None]
        return r, np.concatenate([J_c, self.sqrt_k_a * J[:, a:b], J_r], axis=1)

    def evaluate(self, R: np.ndarray, p: np.ndarray, x: np.ndarray, jacobian: bool = True):
        """Energies (K,) of poses (R (K,3,3), p (K,3)) whose parameters around the visual pose are
        ``x`` (K, 6); with ``jacobian`` also the gradient (K, 6) and the Gauss-Newton Hessian (K, 6, 6)."""
        K = len(R)
        d = self.points_W[None, :, :] - p[:, None, :]                  # (K, P, 3) lever arms in W
        p_O = np.matmul(d, R)                                           # rows R^T d ...
        p_O += self.c_O                                                 # ... from the centre
        phi, g_O = self.model.signed_distance(p_O.reshape(-1, 3))
        phi = phi.reshape(K, -1)
        prior = x * self.prior_weights
        if not jacobian:
            r, _ = self._residuals(phi, None)
            return 0.5 * (np.einsum("kp,kp->k", r, r) + np.einsum("kc,kc->k", prior, x))
        g_W = np.matmul(g_O.reshape(K, -1, 3), R.transpose(0, 2, 1))
        J = np.empty(phi.shape + (6,))
        # d phi / d w = g_W x d (written out: np.cross is slow on small arrays), d phi / d t = -g_W.
        gx, gy, gz = g_W[..., 0], g_W[..., 1], g_W[..., 2]
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        J[..., 0] = gy * dz - gz * dy
        J[..., 1] = gz * dx - gx * dz
        J[..., 2] = gx * dy - gy * dx
        J[..., 3:] = -g_W
        r, J = self._residuals(phi, J)
        energy = 0.5 * (np.einsum("kp,kp->k", r, r) + np.einsum("kc,kc->k", prior, x))
        Jt = J.transpose(0, 2, 1)
        grad = np.matmul(Jt, r[..., None])[..., 0] + prior
        H = np.matmul(Jt, J) + self._prior_hessian
        return energy, grad, H

    def normal_penalty(self, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Normal-consistency penalty (K,) of poses (R, p): a taxel presses from outside, so the
        object's outward normal under it must oppose the taxel's outward normal."""
        m = len(self.n_WS)
        if m == 0:
            return np.zeros(len(R))
        d = self.p_WS[None] - p[:, None]
        _, g_O = self.model.signed_distance((np.matmul(d, R) + self.c_O).reshape(-1, 3))
        g_W = np.matmul(g_O.reshape(len(R), m, 3), R.transpose(0, 2, 1))
        cos = (g_W * self.n_WS[None]).sum(axis=2) / np.maximum(np.linalg.norm(g_W, axis=2), 1e-12)
        return 0.5 * np.sum(np.maximum(0.0, cos) ** 2, axis=1)

    def pivot_poses(self, X_list: Sequence[RigidTransform]):
        """Rotations (K, 3, 3) and centre positions (K, 3) in W of object poses."""
        R = np.stack([X.rotation().matrix() for X in X_list])
        return R, np.stack([X.translation() for X in X_list]) + R @ self.c_O

    def pose_from_pivot(self, R: np.ndarray, p: np.ndarray) -> RigidTransform:
        return RigidTransform(RotationMatrix(R), p - R @ self.c_O)

    def delta(self, X: RigidTransform) -> np.ndarray:
        """Parameters (rotation about the centre, motion of the centre) of X around the visual pose."""
        w = rotation_log(X.rotation().matrix() @ self.X0.rotation().matrix().T)
        R0 = self.X0.rotation().matrix()
        return np.concatenate([w, X.translation() + X.rotation().matrix() @ self.c_O
                               - self.X0.translation() - R0 @ self.c_O])

    def quadratic_terms(self, R: np.ndarray, p: np.ndarray, x: np.ndarray):
        """Gauss-Newton models (H, g, c) of the attractive, repulsive and L2 terms at one pose, each
        1/2 dx^T H dx + g^T dx + c, and the total energy."""
        d = self.points_W - p[0]
        p_O = d @ R[0] + self.c_O
        phi, g_O = self.model.signed_distance(p_O)
        g_W = g_O @ R[0].T
        J = np.concatenate([np.cross(g_W, d), -g_W], axis=1)
        r, J = self._residuals(phi[None], J[None])
        n = self.num_taxels
        r_a, J_a, r_r, J_r = r[0, :n], J[0, :n], r[0, n:], J[0, n:]
        Wp = np.diag(self.prior_weights)
        terms = [(J_a.T @ J_a, J_a.T @ r_a, 0.5 * r_a @ r_a),
                 (J_r.T @ J_r, J_r.T @ r_r, 0.5 * r_r @ r_r),
                 (Wp, self.prior_weights * x[0], 0.5 * x[0] @ (self.prior_weights * x[0]))]
        return terms, float(sum(c for _, _, c in terms))

    def energy_and_gradient(self, dx: np.ndarray, X_base: Optional[RigidTransform] = None,
                            x_base: Optional[np.ndarray] = None) -> tuple[float, np.ndarray]:
        """Energy and gradient at ``X_base`` rotated by ``dx[:3]`` about the object centre and moved
        by ``dx[3:]``, whose parameters around the visual pose are taken as ``x_base + dx`` (first order in the rotation, ample for the small
        rotations of a refinement). Defaults: ``X_base`` the visual pose, ``x_base`` zero."""
        X_base = self.X0 if X_base is None else X_base
        x_base = np.zeros(6) if x_base is None else x_base
        R, p = self.pivot_poses([X_base])
        R = rotation_exp(dx[:3]) @ R[0]
        e, g, _ = self.evaluate(R[None], p + dx[3:], (x_base + dx)[None])
        # The Jacobian is for rotation increments on the left of the current rotation: exact at
        # dx = 0, and the optimizers re-linearize around their iterates.
        return float(e[0]), g[0]


def taxel_patches(p_WS: np.ndarray, p_WR: np.ndarray, radius: float, max_points: int = 24) -> np.ndarray:
    """The contact patch of each active taxel: its centre and the robot points (the hand's surface)
    within ``radius`` of it, nearest first, (N, K, 3) with short patches padded by the centre.

    Why: a taxel reads the load of a contact anywhere on its pad, not only at its centre. A pad that
    meets a face at a slight angle touches it at the pad's edge, millimetres from every taxel centre,
    and the skin spreads a contact's load onto the neighbouring taxels (on the Ability Hand a side
    taxel reads a load on the palmar pad). Measured on the shipped pick task at the ground-truth pose:
    the median active taxel centre is 3.8 mm off the surface, 42% are more than 5 mm off and 35% have
    a normal that does not oppose the surface's. Springs pulling every centre onto the surface move a
    correct pose the wrong way. What the reading does say is that the object touches the hand near
    the taxel: the nearest point of the patch is on the surface. The patch is taken from the robot
    cloud (points on the hand's collision surface) rather than a disc in the taxel's tangent plane,
    which would stand off a curved fingertip at its rim. ``radius`` 0 gives the centres alone."""
    p_WS = np.asarray(p_WS, dtype=float).reshape(-1, 3)
    p_WR = np.asarray(p_WR, dtype=float).reshape(-1, 3)
    n = len(p_WS)
    if radius <= 0 or n == 0 or len(p_WR) == 0:
        return p_WS[:, None, :].copy()
    # Only robot points within the radius of some taxel matter: cull before the (N, M) distances.
    lo, hi = p_WS.min(axis=0) - radius, p_WS.max(axis=0) + radius
    near = p_WR[np.all((p_WR >= lo) & (p_WR <= hi), axis=1)]
    if len(near) == 0:
        return p_WS[:, None, :].copy()
    d2 = np.einsum("nmc,nmc->nm", p_WS[:, None] - near[None], p_WS[:, None] - near[None])
    k = min(max_points - 1, len(near))
    order = np.argsort(d2, axis=1)[:, :k]
    chosen = near[order]                                                  # (N, k, 3)
    inside = np.take_along_axis(d2, order, axis=1) <= radius**2
    chosen = np.where(inside[..., None], chosen, p_WS[:, None, :])
    return np.concatenate([p_WS[:, None, :], chosen], axis=1)


def cull_robot_points(model: ObjectModel, X_WO: RigidTransform, p_WR: np.ndarray, distance: float,
                      spacing: float = 0.0) -> np.ndarray:
    """The robot points closer to the object surface than ``distance`` at pose ``X_WO``, thinned to
    one per cube of side ``spacing`` (when positive)."""
    c_W = X_WO @ model.center_O
    # A bounding-sphere test first: most of an arm and hand is nowhere near the object.
    offset = p_WR - c_W
    reach = model.center_radius + distance
    p_WR = p_WR[np.einsum("ij,ij->i", offset, offset) < reach**2]
    if spacing > 0:
        p_WR = _voxel_subsample(p_WR, spacing)
    phi, _ = model.signed_distance(transform_points(X_WO.inverse(), p_WR))
    return p_WR[phi < distance]


def support_height(params: RefinerParams) -> Optional[float]:
    """The support plane's height the refiner keeps its poses above, or None (unknown, or switched off)."""
    return params.support_plane_z_m if params.support_plane else None


def support_points(model: ObjectModel, X_WO: RigidTransform, z: Optional[float], distance: float,
                   spacing: float = SUPPORT_POINT_SPACING_M) -> np.ndarray:
    """Points (K, 3) in W on the support plane at height ``z`` closer to the object's surface than
    ``distance`` at pose ``X_WO``: a grid of spacing ``spacing`` fixed in W (so a pose's points do
    not shift from frame to frame) over the disc where the object's bounding sphere, grown by
    ``distance``, meets the plane. Empty when ``z`` is None or the object is farther from the plane.

    Why points: the refiner's repulsive springs already push robot points out of the object; points
    of the table top under it are repulsive points like those, so the table needs no energy term of
    its own. Sampled 5 mm apart, a rounded bottom sags less than a millimetre between them (within
    ``penetration_tolerance_m``)."""
    if z is None:
        return np.zeros((0, 3))
    if not np.isfinite(X_WO.translation()).all():
        return np.zeros((0, 3))
    c_W = X_WO @ model.center_O
    reach = model.center_radius + distance
    height = c_W[2] - z
    if abs(height) >= reach:
        return np.zeros((0, 3))
    r = np.sqrt(reach**2 - height**2)
    i = np.arange(np.floor((c_W[0] - r) / spacing), np.ceil((c_W[0] + r) / spacing) + 1)
    j = np.arange(np.floor((c_W[1] - r) / spacing), np.ceil((c_W[1] + r) / spacing) + 1)
    x, y = np.meshgrid(i * spacing, j * spacing, indexing="ij")
    inside = (x - c_W[0]) ** 2 + (y - c_W[1]) ** 2 <= r**2
    p_WE = np.stack([x[inside], y[inside], np.full(int(inside.sum()), float(z))], axis=1)
    return cull_robot_points(model, X_WO, p_WE, distance)


def obstacle_points(model: ObjectModel, X_WO: RigidTransform, p_WS: np.ndarray, p_WR: np.ndarray,
                    params: RefinerParams, spacing: float = 0.0) -> tuple:
    """(points, patches): what may not enter the object near pose ``X_WO`` -- the robot points within
    ``cull_distance_m`` of it (thinned to ``spacing``) and the support plane's points under it -- and
    the active taxels' contact patches, built from the robot points alone (a taxel touches the object,
    never the table). The solve (refine_pose) and its acceptance use the same."""
    if len(p_WR):
        p_WR = cull_robot_points(model, X_WO, p_WR, params.cull_distance_m, spacing)
    patches = taxel_patches(p_WS, p_WR, params.taxel_patch_radius_m)
    table = support_points(model, X_WO, support_height(params), params.cull_distance_m)
    return np.concatenate([p_WR, table]), patches


def _voxel_subsample(points: np.ndarray, spacing: float) -> np.ndarray:
    """One point per occupied cube of side ``spacing`` (the first in input order, so deterministic)."""
    if len(points) == 0 or spacing <= 0:
        return points
    keys = np.floor(points / spacing).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def _levenberg_marquardt(problem: RefinementProblem, R, p, x, iterations: int):
    """Batched LM on all candidates; returns the updated (R, p, x, energy)."""
    K = len(R)
    mu = np.full(K, 1e-3)
    energy, grad, H = problem.evaluate(R, p, x)
    eye = np.eye(6)[None]
    for _ in range(iterations):
        A = H + mu[:, None, None] * (eye * (np.einsum("kii->ki", H)[:, :, None] + 1e-9))
        step = -np.linalg.solve(A, grad[..., None])[..., 0]
        R_new = rotation_exp(step[:, :3]) @ R
        p_new = p + step[:, 3:]
        x_new = x + step
        e_new, g_new, H_new = problem.evaluate(R_new, p_new, x_new)
        better = e_new < energy
        R = np.where(better[:, None, None], R_new, R)
        p = np.where(better[:, None], p_new, p)
        x = np.where(better[:, None], x_new, x)
        energy = np.where(better, e_new, energy)
        grad = np.where(better[:, None], g_new, grad)
        H = np.where(better[:, None, None], H_new, H)
        mu = np.where(better, mu / 3.0, mu * 4.0)
    return R, p, x, energy


def motion_initialization(X_WO: RigidTransform, p_WS_now: np.ndarray, p_WS_prev: np.ndarray) -> RigidTransform:
    """The paper's initialization: the pose shifted by the mean motion of the taxels active in both frames."""
    if len(p_WS_now) == 0:
        return X_WO
    shift = np.mean(np.asarray(p_WS_now) - np.asarray(p_WS_prev), axis=0)
    return RigidTransform(X_WO.rotation(), X_WO.translation() + shift)


def touch_determination(model: ObjectModel, X_WO: RigidTransform, p_WS: np.ndarray,
                        threshold: float = TOUCH_SINGULAR_VALUE_THRESHOLD) -> tuple:
    """How well the active taxels ``p_WS`` (N, 3) determine the pose ``X_WO``: (constrained
    directions 0..6, singular values (6,), largest first).

    The singular values are those of the contact Jacobian d phi(S_j) / d x at ``X_WO``, with the six
    parameters as the refiner's (rotation about the object's centre, motion of the centre) and the
    rotation measured in metres at the object's farthest surface point from its centre, so all six
    are lengths: sigma_k is how far (root sum of squares over the taxels) the taxels leave the
    surface per metre of motion along the k-th direction. A direction counts as constrained when
    sigma_k >= ``threshold`` (0.1: a centimetre of motion moves the taxels a millimetre off the
    surface). Taxels all on one flat face leave three directions free (sliding and turning in the
    face); a pinch across several faces pins all six. The Gauss-Newton information of the contact
    springs is J^T J / s_c^2, so 1 / (sigma_k / s_c) is the standard deviation touch leaves along
    the k-th direction.
    """
    p_WS = np.asarray(p_WS, dtype=float).reshape(-1, 3)
    sigma = np.zeros(6)
    if len(p_WS) == 0:
        return 0, sigma
    R = X_WO.rotation().matrix()
    c_W = X_WO @ model.center_O
    _, g_O = model.signed_distance(transform_points(X_WO.inverse(), p_WS))
    g_W = g_O @ R.T
    lever = max(float(np.max(np.linalg.norm(model.points_O - model.center_O, axis=1))), 1e-3)
    J = np.concatenate([np.cross(g_W, p_WS - c_W) / lever, -g_W], axis=1)
    s = np.linalg.svd(J, compute_uv=False)
    sigma[:len(s)] = s
    return int(np.sum(sigma >= threshold)), sigma


def touch_gap(model: ObjectModel, X_WO: RigidTransform, p_WS: np.ndarray) -> float:
    """The median |signed distance| of the taxels ``p_WS`` (N, 3, in W) to the object at ``X_WO``: a
    lower bound on how far that pose is off, by the touch alone (0 with no taxel)."""
    if not len(p_WS):
        return 0.0
    return float(np.median(np.abs(model.signed_distance(transform_points(X_WO.inverse(), p_WS))[0])))


def uncertainty_sigmas(model: ObjectModel, X_from: RigidTransform, X_to: RigidTransform,
                       params: RefinerParams = RefinerParams()) -> float:
    """How far ``X_to`` is from ``X_from`` in the visual estimate's standard deviations: the rotation
    (``visual_rotation_sigma_rad``) and the motion of the object's centre (``visual_translation_sigma_m``)."""
    R_from, R_to = X_from.rotation().matrix(), X_to.rotation().matrix()
    w = rotation_log(R_to @ R_from.T)
    t = X_to.translation() + R_to @ model.center_O - X_from.translation() - R_from @ model.center_O
    return float(np.sqrt(np.sum((w / params.visual_rotation_sigma_rad) ** 2)
                         + np.sum((t / params.visual_translation_sigma_m) ** 2)))


def acceptance(model: ObjectModel, X_visual: RigidTransform, result: RefinementResult, p_WS: np.ndarray,
               n_WS: np.ndarray, p_WR: np.ndarray, params: RefinerParams = RefinerParams(),
               X_prior: Optional[RigidTransform] = None, held: bool = False) -> RefinementResult:
    """Decide whether ``result`` (refined from ``X_visual``) replaces the visual pose; sets its
    ``accepted``, ``touch_energy_visual``, ``touch_energy_refined`` and ``visual_sigmas`` (and a note
    when rejected) and returns it.

    Why: a visual pose the touch cannot fault must not be moved. The feasibility check that starts a
    refinement is coarse (a taxel centre up to theta_c off the surface, a share of voxels), and the
    optimum of the energy is a compromise of its springs; a refined pose that does not explain the
    touch better, in the refiner's own sensing model (contact patches, penetration beyond the
    tolerance), or that jumps outside what the visual estimate can be off by, is more likely a new
    error than a repair, so the visual pose is kept -- unless the touch itself puts the visual pose
    beyond that uncertainty (``visual_touch_gap_m`` above ``vision_failed_touch_gap_m``): then vision has failed, and a
    repair that explains the touch better is taken however far it moved from the visual pose, as long
    as it lies within ``hold_max_sigma`` of ``X_prior`` (the last output pose carried with the hand,
    when there is one and the touch does not put it, too, beyond ``vision_failed_touch_gap_m``):
    where vision has failed, what the object can have done in the hand since the last frame bounds
    the repair instead. Unbounded, a touch that fits the object two ways took the other one
    (measured: the spray nozzle's grasp, where the tracker had turned the pose 70 degrees about the
    nozzle's axis, was repaired to a pose turned 150 degrees and 105 mm off, then held there).
    ``held``: ``X_visual`` is the pose carried with the hand while the backbone has lost the object;
    the repair is taken within ``hold_max_sigma`` of it, whatever the touch gap."""
    p_WS = np.asarray(p_WS, dtype=float).reshape(-1, 3)
    p_WR = np.asarray(p_WR, dtype=float).reshape(-1, 3)
    # The table counts as in the solve: a repair through it explains nothing better.
    p_WR, patches = obstacle_points(model, X_visual, p_WS, p_WR, params)
    data = dataclasses.replace(params, regularization=False, attraction=True, repulsion=True)
    problem = RefinementProblem(model, X_visual, p_WS, n_WS, p_WR, data, presorted=True, patch_points_W=patches)
    R, p = problem.pivot_poses([X_visual, result.X_WO])
    e_visual, e_refined = problem.evaluate(R, p, np.zeros((2, 6)), jacobian=False)
    sigmas = uncertainty_sigmas(model, X_visual, result.X_WO, params)
    result.touch_energy_visual, result.touch_energy_refined = float(e_visual), float(e_refined)
    result.visual_sigmas = sigmas
    gap = touch_gap(model, X_visual, p_WS)
    result.visual_touch_gap_m = gap
    vision_failed = gap > params.vision_failed_touch_gap_m
    gain = e_visual - e_refined
    # The carried pose bounds the repair only while the touch does not show that it, too, has failed
    # (a tracker that drifted off without saying so for many frames left its poses in the output).
    if X_prior is not None and touch_gap(model, X_prior, p_WS) > params.vision_failed_touch_gap_m:
        X_prior = None
    prior_sigmas = uncertainty_sigmas(model, X_prior, result.X_WO, params) if X_prior is not None else float("nan")
    result.prior_sigmas = prior_sigmas
    near_prior = X_prior is None or prior_sigmas <= params.hold_max_sigma
    if held:   # X_visual is the pose carried with the hand (hold_by_touch): its own bound
        result.accepted = bool(gain >= params.accept_min_improvement and sigmas <= params.hold_max_sigma)
    else:
        result.accepted = bool(gain >= params.accept_min_improvement
                               and (sigmas <= params.accept_max_sigma or (vision_failed and near_prior)))
    if result.accepted and sigmas > params.accept_max_sigma and not held:
        result.notes.append(f"the touch puts the visual pose at least {1e3 * gap:.0f} mm off, beyond its "
                            f"uncertainty: vision taken to have failed, the repair accepted {sigmas:.1f} standard "
                            "deviations from it" + (f" ({prior_sigmas:.1f} from the last pose carried with the hand)"
                                                    if X_prior is not None else ""))
    if not result.accepted and held:
        result.notes.append(f"held pose's repair rejected, the carried pose kept: touch energy {e_visual:.2f} -> "
                            f"{e_refined:.2f} (needs a gain of {params.accept_min_improvement:g}), {sigmas:.1f} "
                            f"standard deviations from it (at most {params.hold_max_sigma:g})")
    elif not result.accepted:
        far = (f"{prior_sigmas:.1f} from the last pose carried with the hand (at most {params.hold_max_sigma:g}), "
               if vision_failed and X_prior is not None else "")
        result.notes.append(f"refined pose rejected, the visual pose kept: touch energy {e_visual:.2f} -> "
                            f"{e_refined:.2f} (needs a gain of {params.accept_min_improvement:g}), "
                            f"{sigmas:.1f} standard deviations from the visual estimate, {far}"
                            f"(at most {params.accept_max_sigma:g})")
    return result


def refine_pose(model: ObjectModel, X_WO: RigidTransform, p_WS: np.ndarray, n_WS: np.ndarray,
                p_WR: np.ndarray, params: RefinerParams = RefinerParams(),
                extra_starts: Sequence[RigidTransform] = (), exact_check: bool = True) -> RefinementResult:
    """Refine the visual pose ``X_WO`` against active taxels (positions ``p_WS``, outward normals
    ``n_WS``, both (N, 3) in W) and the robot cloud ``p_WR`` (M, 3).

    ``extra_starts`` are further initial poses (the motion initialization); they are used only when
    ``params.motion_initialization`` is set.
    """
    params.validate()
    X_WO = check_pose(X_WO, "X_WO (visual pose)")
    p_WS = check_points(p_WS, "p_WS (active taxel positions)")
    n_WS = check_points(n_WS, "n_WS (active taxel normals)")
    if n_WS.shape != p_WS.shape:
        raise ValueError(f"n_WS (active taxel normals): expected one normal per taxel, {p_WS.shape}, got {n_WS.shape}")
    extra_starts = [check_pose(X, f"extra_starts[{i}]") for i, X in enumerate(extra_starts)]
    start = time.perf_counter()
    extra = list(extra_starts) if params.motion_initialization else []
    # Keep the robot points that can come near the object within the search range (thinned, if asked)
    # and the table under it; the taxels' contact patches from the robot cloud (fixed: only the object moves).
    p_WR = check_points(p_WR, "p_WR (robot point cloud)")
    p_WR, patches = obstacle_points(model, X_WO, p_WS, p_WR, params, params.robot_point_spacing_m)
    if params.method == "icp":
        result = _refine_icp(model, X_WO, p_WS, params, extra)
    elif params.method == "paper":
        result = _refine_paper(model, X_WO, p_WS, n_WS, p_WR, params, extra, patches)
    else:
        # The converged solve narrows the robot cloud to the points near the surface at its last
        # stage; those are the ones that can penetrate the result.
        result, p_WR = _refine_converged(model, X_WO, p_WS, n_WS, p_WR, params, extra, patches)
    if exact_check:
        check_start = time.perf_counter()
        # p_WR holds the robot points near the object by now (culled above).
        _exact_check(model, result, p_WS, p_WR)
        result.exact_check_ms = (time.perf_counter() - check_start) * 1e3
    result.time_ms = (time.perf_counter() - start) * 1e3
    return result


def _refine_converged(model, X0, p_WS, n_WS, p_WR, params, extra, patches):
    problem = RefinementProblem(model, X0, p_WS, n_WS, p_WR, params, presorted=True, patch_points_W=patches)
    # Coarse to fine: starts are screened against a thinner robot cloud.
    screening = RefinementProblem(model, X0, p_WS, n_WS, p_WR, params, presorted=True,
                                  robot_point_spacing_m=params.screen_robot_point_spacing_m, patch_points_W=patches)
    e0 = problem.evaluate(*problem.pivot_poses([X0]), np.zeros((1, 6)), jacobian=False)[0]
    if len(problem.points_W) == 0:
        return RefinementResult(X0, np.zeros(6), "converged", float(e0), float(e0),
                                notes=["nothing to refine against"]), p_WR
    # Candidate starts: the visual pose, the motion-initialized poses, seeded perturbations of both
    # (made directly in the centre parametrization: rotation about the centre, motion of the centre).
    labels = ["visual"] + [f"motion{i}" for i in range(len(extra))]
    R_base, p_base = problem.pivot_poses([X0] + extra)
    # The L2 regularizer holds each candidate near the start it came from (the visual pose, or a
    # motion-initialized pose): a lost visual pose must not drag the motion start back to it.
    x_base = np.zeros((len(labels), 6))
    n_random = max(0, params.num_starts - len(labels))
    rng = np.random.default_rng(params.seed)
    w = rng.normal(size=(n_random, 3))
    w *= (params.start_rotation_rad * rng.uniform(0.3, 1.0, n_random) / np.linalg.norm(w, axis=1))[:, None]
    t = rng.normal(size=(n_random, 3))
    t *= (params.start_translation_m * rng.uniform(0.3, 1.0, n_random) / np.linalg.norm(t, axis=1))[:, None]
    base = np.arange(n_random) % len(labels)
    R = np.concatenate([R_base, rotation_exp(w) @ R_base[base]])
    p = np.concatenate([p_base, p_base[base] + t])
    x = np.concatenate([x_base, x_base[base] + np.hstack([w, t])])
    labels += [f"{labels[b]}+perturbation{i}" for i, b in enumerate(base)]
    index = np.arange(len(labels))
    # Stage 1, touch only: the taxels and deeper oriented probes, no robot points. Fingers that a
    # start pushes through a thin wall create the deepest false minima of the full energy; without
    # the repulsive springs every start slides to where the pads rest on the right side of the
    # surface, and it costs little (a few dozen points per start), so many starts are affordable.
    if params.coarse_iterations > 0 and params.attraction and len(problem.p_WS):
        touch = RefinementProblem(model, X0, p_WS, n_WS, np.zeros((0, 3)),
                                  dataclasses.replace(params, repulsion=False, probe_depth_m=params.coarse_probe_depth_m),
                                  patch_points_W=patches)
        R, p, x, energy = _levenberg_marquardt(touch, R, p, x, params.coarse_iterations)
        score = energy + params.normal_consistency_weight * touch.normal_penalty(R, p)
        keep = np.argsort(score)[:params.num_screened]
        R, p, x, index = R[keep], p[keep], x[keep], index[keep]
    # Stage 2, the full energy on a thinner robot cloud, for the best few.
    R, p, x, energy = _levenberg_marquardt(screening, R, p, x, params.screen_iterations)
    score = energy + params.normal_consistency_weight * screening.normal_penalty(R, p)
    best = int(np.argmin(score))
    X_best = problem.pose_from_pivot(R[best], p[best])
    # Stage 3, converged solve of the full energy on MathematicalProgram from the best start. What is
    # left to move is millimetres, so only robot points near the surface there can matter.
    final = RefinementProblem(model, X0, p_WS, n_WS,
                              cull_robot_points(model, X_best, problem.p_WR, params.final_cull_distance_m),
                              params, presorted=True, robot_point_spacing_m=0.0, patch_points_W=patches)
    X_opt, solver_name, success, iterations = _solve_program(final, X_best, x[best], model.radius, params)
    if params.least_motion_slack >= 0:
        X_opt = _least_motion(model, X0, X_opt, p_WS, n_WS, problem.p_WR, patches, params)
    # What the exact check looks at: the robot points that were near the surface for the final solve.
    p_WR_final = final.p_WR
    best = int(index[best])
    e_opt = problem.evaluate(*problem.pivot_poses([X_opt]), problem.delta(X_opt)[None], jacobian=False)[0]
    notes = [] if success else [f"{solver_name} stopped after {iterations} iterations without converging"]
    result = RefinementResult(X_opt, problem.delta(X_opt), "converged", float(e0), float(e_opt),
                              num_starts=len(labels), chosen_start=labels[best], iterations=iterations,
                              solver=solver_name, solver_success=success, notes=notes)
    return result, p_WR_final


def _least_motion(model, X0, X_opt, p_WS, n_WS, p_WR, patches, params, steps: int = 20) -> RigidTransform:
    """The pose nearest the visual one, on the way from it to ``X_opt``, that explains the touch about
    as well as ``X_opt`` (touch energy within ``least_motion_slack`` of it).

    Why: the patch model's touch energy is flat wherever every patch touches and no robot point is
    deeper than the tolerance, and the regularizer is too weak (it must let a lost pose be repaired)
    to choose within that set: the solve stops wherever its start slid to. Among the poses that
    explain the touch equally well the visual estimate's evidence favours the nearest; motion along
    directions the touch leaves free is not needed and is given back."""
    data = RefinementProblem(model, X0, p_WS, n_WS, p_WR, dataclasses.replace(params, regularization=False),
                             presorted=True, patch_points_W=patches)
    x = data.delta(X_opt)
    alpha = np.linspace(0.0, 1.0, steps + 1)
    R0, p0 = data.pivot_poses([X0])
    R = rotation_exp(alpha[:, None] * x[None, :3]) @ R0[0]
    p = p0[0] + alpha[:, None] * x[None, 3:]
    energy = data.evaluate(R, p, np.zeros((len(alpha), 6)), jacobian=False)
    # The end of the path is X_opt itself (the same parameters), so some alpha always qualifies.
    first = int(np.flatnonzero(energy <= energy[-1] + params.least_motion_slack)[0])
    return X_opt if first == steps else data.pose_from_pivot(R[first], p[first])


class _TrustRegionProgram:
    """Trust-region Gauss-Newton on Drake's MathematicalProgram.

    Each iteration is one MathematicalProgram over the six parameters of the pose increment, with one
    quadratic cost per energy term (the Gauss-Newton model 1/2 |J dx + r|^2 of the attractive springs,
    of the repulsive springs and of the L2 regularizer) and a bounding-box trust region, solved by a QP
    solver (Clarabel). The program is built once and its coefficients updated each iteration; steps are
    accepted on the true energy and the trust region grows or shrinks with the agreement. This is the
    least-squares structure that Drake's general NLP solvers cannot exploit: SNOPT on the same energy
    (piecewise-smooth through the signed-distance grid) took hundreds of evaluations here, often over a
    thousand; this takes three to ten steps from the screened start.
    """

    def __init__(self, solver_name: str):
        from pydrake.solvers import ClarabelSolver, MathematicalProgram, OsqpSolver

        self.prog = MathematicalProgram()
        self.dx = self.prog.NewContinuousVariables(6, "dx")
        zeros = np.zeros((6, 6))
        self.costs = [self.prog.AddQuadraticCost(zeros, np.zeros(6), self.dx, is_convex=True) for _ in range(3)]
        self.box = self.prog.AddBoundingBoxConstraint(-np.ones(6), np.ones(6), self.dx)
        self.solver = OsqpSolver() if solver_name == "osqp" else ClarabelSolver()

    def step(self, terms, radius_vector: np.ndarray):
        for cost, (H, g, c) in zip(self.costs, terms):
            cost.evaluator().UpdateCoefficients(H, g, c, True)
        self.box.evaluator().set_bounds(-radius_vector, radius_vector)
        result = self.solver.Solve(self.prog)
        if not result.is_success():
            return None
        return result.GetSolution(self.dx)


def _solve_program(problem: RefinementProblem, X_start: RigidTransform, x_start: np.ndarray, radius: float,
                   params: RefinerParams):
    """Minimize the energy over increments around ``X_start``; returns (pose, solver, success, iterations)."""
    program = _TrustRegionProgram(params.solver)
    # Trust region in millimetres at the object's surface for all six parameters.
    unit = np.array([1.0 / max(radius, 0.01)] * 3 + [1.0] * 3)
    trust = 0.005
    x = x_start.copy()
    R, p = problem.pivot_poses([X_start])
    terms, energy = problem.quadratic_terms(R, p, x[None])
    iterations = 0
    converged = False
    for iterations in range(1, params.max_solver_iterations + 1):
        dx = program.step(terms, trust * unit)
        if dx is None:
            break
        predicted = -sum(0.5 * dx @ H @ dx + g @ dx for H, g, _ in terms)
        if predicted < params.energy_tolerance:  # the Gauss-Newton model sees nothing left to gain
            converged = True
            break
        R_new = rotation_exp(dx[:3]) @ R[0]
        p_new = p[0] + dx[3:]
        terms_new, energy_new = problem.quadratic_terms(R_new[None], p_new[None], (x + dx)[None])
        actual = energy - energy_new
        if actual > 0:
            R, p, x = R_new[None], p_new[None], x + dx
            terms, energy = terms_new, energy_new
            if actual > 0.75 * predicted and np.max(np.abs(dx) / unit) > 0.9 * trust:
                trust *= 2.0
            elif actual < 0.25 * predicted:
                trust *= 0.5
        else:
            trust *= 0.25
        # Converged when the step is below a micrometre or the energy no longer changes. The energy
        # is a sum of squared residuals in units of their scales (1 mm for a contact), so a change
        # of 1e-3 is a thousandth of one contact's millimetre.
        if np.max(np.abs(dx) / unit) < 1e-6 or trust < 1e-7 or (0 <= actual < params.energy_tolerance):
            converged = True
            break
    return problem.pose_from_pivot(R[0], p[0]), f"MathematicalProgram/{program.solver.solver_id().name()}", \
        converged, iterations


def _refine_paper(model, X0, p_WS, n_WS, p_WR, params, extra, patches):
    weights = (params.paper_k_a, params.paper_k_r, params.paper_lambda, params.paper_lambda)
    problem = RefinementProblem(model, X0, p_WS, n_WS, p_WR, params, weights=weights, presorted=True,
                                patch_points_W=patches)
    x = problem.delta(extra[0]) if extra else np.zeros(6)
    e0, _ = problem.energy_and_gradient(np.zeros(6))
    m = np.zeros(6)
    v = np.zeros(6)
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    for k in range(1, params.adam_iterations + 1):
        _, g = problem.energy_and_gradient(x)
        m = beta1 * m + (1 - beta1) * g
        v = beta2 * v + (1 - beta2) * g * g
        x = x - params.adam_learning_rate * (m / (1 - beta1**k)) / (np.sqrt(v / (1 - beta2**k)) + eps)
    e, _ = problem.energy_and_gradient(x)
    R0, p0 = problem.pivot_poses([X0])
    X = problem.pose_from_pivot(rotation_exp(x[:3]) @ R0[0], p0[0] + x[3:])
    return RefinementResult(X, x, "paper", e0, e, chosen_start="motion" if extra else "visual",
                            iterations=params.adam_iterations, solver="adam")


def _refine_icp(model, X0, p_WS, params, extra):
    p_WS = np.asarray(p_WS, dtype=float).reshape(-1, 3)
    X = extra[0] if extra else X0

    def mean_sq(Xc):
        return float(np.mean(model.signed_distance(transform_points(Xc.inverse(), p_WS))[0] ** 2)) if len(p_WS) else 0.0

    e0 = mean_sq(X0)
    iterations = 0
    for iterations in range(1, params.icp_iterations + 1):
        if len(p_WS) == 0:
            break
        q_W = transform_points(X, model.closest_surface_points(transform_points(X.inverse(), p_WS)))
        T = rigid_fit(q_W, p_WS) if len(p_WS) >= 3 else RigidTransform(p_WS.mean(0) - q_W.mean(0))
        X = T @ X
        if np.linalg.norm(T.translation()) < 1e-7 and T.rotation().ToAngleAxis().angle() < 1e-7:
            break
    return RefinementResult(X, delta_between(X0, X), "icp", e0, mean_sq(X), iterations=iterations, solver="icp")


def _exact_check(model: ObjectModel, result: RefinementResult, p_WS, p_WR, num_points: int = 3):
    """Re-measure the final pose with Drake's exact query at the points the grid finds worst: the
    ``num_points`` taxels farthest from the surface and the deepest robot point (each exact query
    costs tens of microseconds, so the check is kept to the points that decide the verdict)."""
    X_OW = result.X_WO.inverse()
    p_OS = transform_points(X_OW, p_WS)
    if len(p_OS):
        phi, _ = model.signed_distance(p_OS)
        worst = np.argsort(-np.abs(phi))[:num_points]
        result.exact_contact_max_m = float(np.max(np.abs(model.exact_signed_distance(p_OS[worst])[0])))
    p_OR = transform_points(X_OW, p_WR)
    if len(p_OR):
        phi, _ = model.signed_distance(p_OR)
        deepest = int(np.argmin(phi))
        if phi[deepest] < 0.002:
            exact, _ = model.exact_signed_distance(p_OR[deepest:deepest + 1])
            result.exact_penetration_max_m = float(max(0.0, -exact[0]))
