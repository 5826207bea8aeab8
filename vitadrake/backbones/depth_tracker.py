"""DepthTracker: a model-based depth tracker (point-to-plane ICP) that needs no learned weights.

A visual backbone (ports per :mod:`vitadrake.backbones.contract`) that tracks the object's pose from
the depth image alone, given the object's surface samples and normals (``points_O``, ``normals_O`` of
an :class:`~vitadrake.geometry.object_model.ObjectModel`, or any object with those two arrays). It
fails the way model-based trackers fail: when the depth evidence of the object is gone (covered by
the hand, out of view) its fitness drops and it reports "lost"; nothing injects failures.

Each frame (``period_s``), all in the camera frame C (``X_CO = X_WC^-1 X_WO``; ``X_WC`` from its input,
identity when unconnected; intrinsics from the ``CameraInfo`` given at construction):

**Tracking step** from the previous pose (or from ``reseed_pose.X_WO`` when ``reseed_pose.valid``):

1. *Segmentation.* The model's surface points are projected into the image at the previous pose and
   splatted into a mask, dilated by a disk of ``mask_margin_px`` pixels (it also fills the gaps between
   projected samples); depth pixels in the mask whose depth lies within the model's depth range at
   that pose +- ``depth_margin_m`` are back-projected to points (no label image is used unless
   ``use_label_image``). With ``support_plane_ring_px`` > 0 (20 by default; 0 turns it off), the points
   within ``support_plane_tolerance_m`` of the supporting plane are dropped: the plane holding most of
   the depth points in a ring that many pixels wide around the dilated silhouette (``support_plane``,
   RANSAC with a fixed seed; none when no plane holds half of them, as when the object is lifted). A
   low or thin object otherwise takes the table around it into the segmentation, and ICP slides the
   model along the table's plane. With ``exclude_robot`` (on by
   default) the robot's pixels (the ``robot_mask`` input, vitadrake.robot_mask: the robot's own model at
   its joint angles, taken from the camera's label image in simulation and rendered from the measured
   or recorded joints on hardware and in replay) are left out: a hand that
   closes on the object puts its fingers inside the object's dilated silhouette and depth window, and
   ICP pulled the pose onto them (the spray nozzle turned 30 degrees in one frame as the hand
   arrived). Their depth still occludes the model in the fitness (below). At most ``icp_points`` of
   them (a deterministic even subsample) enter ICP.
2. *Point-to-plane ICP* from the previous pose, ``icp_iterations`` Gauss-Newton steps on six
   parameters (rotation about the model's centre and translation, applied in O): correspondences are
   the nearest model surface points (a KD-tree over ``points_O``, built once), kept when closer than a
   distance gate that shrinks geometrically from ``gate_start_m`` to ``gate_end_m`` and when the model
   point faces the camera; residuals ``n . (q - m)`` get Cauchy weights ``1 / (1 + (r / robust_scale_m)^2)``;
   a tiny Levenberg damping keeps unobservable directions (a single visible face, a cylinder's axis)
   from moving.
3. *Fitness* at the result: of the model points *expected visible* (facing the camera, the cosine
   between normal and ray at least ``min_facing_cos`` since grazing faces get too few pixels, inside the
   image, and not occluded, i.e. not behind measured depth closer than them by more than
   ``occlusion_tolerance_m``), the share that has a segmented depth point within
   ``inlier_distance_m``. The denominator is at least ``min_evidence_share`` times the number of
   camera-facing model points in the image: an object hidden behind the hand has most of its points
   "occluded", and without that floor the few left would vouch for it; with it, fitness falls as
   the evidence disappears (fully covered: 0). Fitness >= ``lost_fitness``: status "tracking",
   confidence = fitness, pose = the ICP result. Below: status "lost", confidence 0, and the pose
   freezes at the last tracked pose. *Leaving the image*: the tracker is also lost when the share of
   the camera-facing model surface inside the image falls below ``min_in_view_share`` times the largest
   share it has tracked (``in_view_reference``, in the state): what is left of an object leaving the
   image does not hold its pose (``sim_pick_out_of_view``: with a third of the camera in view the
   tracker slid 12 mm along the image's edge, then 25 mm, still "tracking"), while an object cut by the
   image's edge where it stands (the tape roll under the narrow camera: a third of it in view) is
   registered and tracked as it is. Registration and re-registration take the same test.

**Registration** (first frame, and every frame while lost): candidates are (a) ICP from the
``initial_pose`` input when it is a valid pose, (b) ICP from the frozen pose when lost (the object may
reappear where it was), (c) when a mask is available (the ``label_image`` pixels equal to
``object_label`` with ``use_label_image``; else a connected ``object_mask`` input, an ``ImageLabel16I``
whose non-zero pixels are the object) with at least ``min_mask_pixels`` valid depth pixels: a global
search of ``registration_directions`` (Fibonacci sphere) x ``registration_inplane`` rotations, each
placed so that its visible surface centroid is the mask's 3-D centroid (the surface facing the camera
and not hidden behind the model's own nearer surface, ``view_weights``), refined all at once by
``registration_iterations`` vectorized ICP steps on ``registration_points`` mask points, ranked by
a coarse fitness times the *coverage* (share of mask points within ``inlier_distance_m`` of the
model; fitness alone cannot tell a small face laid inside a larger observed one) times the *mask
recall* (share of the mask's pixels the model's projected silhouette covers: coverage cannot tell a
part turned out of sight, such as a mug's handle turned behind the cup, whose surface still passes
within millimetres of the handle's depth points); the best ``registration_refine`` are refined by the
full tracking ICP on the mask points and ranked again by full fitness x coverage x mask recall. An
occluder only removes pixels from the mask, so the recall costs no pose under occlusion. With
``registration_turns`` the best is then tried turned by each of the 23 quarter and half turns of the
model's principal axes about its centre, each refined by the tracking ICP; of the turns that score within
``registration_tie`` of it or better, the one with the lowest ICP cost (``icp_costs``: the Cauchy
cost of each depth point's point-to-plane residual) replaces it when its cost is lower by more than
``registration_turn_z`` standard errors of the points' paired differences. The score counts points
within ``inlier_distance_m`` and cannot tell a body all but symmetric under such turns from itself
turned (the toy block, whose stud stands 4 mm proud, was turned a half turn at 3 of 5 seeds); the fit
of the few points that differ can, when they are enough to stand out of the noise. In these
fitnesses a model point that falls on a mask pixel without depth is not expected: the camera loses
thin parts (a mug's handle is all edge, ``DepthNoise``), and counting them unmatched favoured a pose
that turns them out of sight. Both scores are also multiplied by one minus the share of the model's
points more than ``registration_support_tolerance_m`` behind the plane the depth round the mask lies
on (``plane_around``: the table the object stands on): from straight above, a mug upside down with
its closed bottom on the depth of its inside bottom, its body under the table, explained the depth as
well as the truth. The best candidate wins if its fitness reaches ``lost_fitness``; that fitness, and
the status's confidence, are the tracking fitness at its pose, with the depthless pixels counted.
Otherwise: a lost tracker stays lost (frozen); before the first pose the output is the initial pose
(status "lost", it is a pose the depth does not confirm) when one was given, else NaN with status
"not_initialized".

A reseed whose ICP result does not reach ``lost_fitness`` still moves the output to the reseed pose
(status "lost"): the estimator knows where the object is better than the absent evidence, and the
next frames re-register from it.

State (in the Context): the latched pose and status (frame count, lost flag), plus the last fitness,
the counts behind it and where the pose came from (``source``). Everything is a deterministic function
of the inputs and the state (no randomness), so clones of a Context replay exactly.

Cost: one tracking step at 320x240 with a 2048-point model is a few ms to ~20 ms (see the issue's
report); a mask registration is ~1.1-1.4 s on a 2-core 2 GHz Xeon (the mask recall is ~0.25 s of
it; the visible-surface placement ~0.05 s, 0.7-0.8 s in all on a 2-core AMD EPYC), run only on the
first frame and while lost with a mask. The turns (``registration_turns``) make it 1.1-1.5 times as long
(23 more poses refined one by one).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo, ImageLabel16I
from scipy.ndimage import binary_dilation, distance_transform_edt, minimum_filter
from scipy.spatial import cKDTree

from vitadrake.backbones.contract import BackboneBase, BackboneState, BackboneStatus, nan_pose
from vitadrake.geometry.pose import rotation_exp
from vitadrake.profiling import section

LABEL = "depth_tracker"


@dataclasses.dataclass
class DepthTrackerParams:
    """Settings of :class:`DepthTracker` (see the module docstring). Units: m, pixels."""

    mask_margin_px: int = 6              # dilation of the projected model (segmentation)
    depth_margin_m: float = 0.03         # depth window around the model's depth range (segmentation)
    icp_iterations: int = 10
    icp_points: int = 800                # at most this many depth points enter ICP
    gate_start_m: float = 0.02           # correspondence distance gate, first iteration ...
    gate_end_m: float = 0.005            # ... shrinking geometrically to this on the last
    robust_scale_m: float = 0.003        # Cauchy weight scale of point-to-plane residuals
    inlier_distance_m: float = 0.004     # fitness: a model point is matched by a depth point this close
    occlusion_tolerance_m: float = 0.01  # fitness: measured depth this much closer occludes a model point
    min_facing_cos: float = 0.3          # fitness: expected visible only if facing the camera this squarely
    min_evidence_share: float = 0.25     # fitness denominator >= this x camera-facing model points in view
    min_in_view_share: float = 0.5       # lost below this x the largest share of the object seen in the image
    lost_fitness: float = 0.5            # fitness below this: "lost"
    min_icp_points: int = 20             # fewer segmented points: no ICP step (pose kept, fitness decides)
    min_depth_m: float = 0.01            # depth outside [min, max] is no measurement
    max_depth_m: float = 10.0
    use_label_image: bool = False        # declare and use a label_image input for registration masks
    object_label: int = 1
    min_mask_pixels: int = 30
    registration_directions: int = 60
    registration_inplane: int = 6
    registration_iterations: int = 8
    registration_points: int = 300
    registration_gate_start_m: float = 0.04
    registration_refine: int = 5
    registration_model_points: int = 512  # model points used for the coarse hypothesis scores
    # The best registration is also tried turned by the quarter and half turns of the model's principal
    # axes; of the turns that score as well (within registration_tie), the closest fit replaces it when
    # it fits the depth points closer by more than registration_turn_z standard errors (best_turn): a toy
    # block whose only asymmetry is a stud of a few depth pixels scores the same turned.
    registration_turns: bool = True
    registration_tie: float = 0.02
    registration_turn_z: float = 2.0
    # A registration hypothesis is scored down by the share of its model points farther than this behind
    # the plane the depth round the mask lies on (the table it stands on; 0: off): seen from above, a mug
    # turned upside down with its closed bottom on the depth of its inside bottom, the rest of it under
    # the table, explains the depth as well as the truth.
    registration_support_tolerance_m: float = 0.01
    # The supporting plane, dropped from the segmentation (0: off): found in a ring this wide around the
    # silhouette; points within the tolerance of it dropped. On by default: measured on every shipped
    # object and task and on meshes kept aside (README, Simulation). See the module docstring.
    support_plane_ring_px: int = 20
    support_plane_tolerance_m: float = 0.005
    # Drop the robot's pixels (the ``robot_mask`` input) from the segmentation; their depth still
    # occludes the model in the fitness. See the module docstring.
    exclude_robot: bool = True

    def validate(self) -> None:
        for name in ("mask_margin_px", "icp_iterations", "icp_points", "min_icp_points", "min_mask_pixels",
                     "registration_directions", "registration_inplane", "registration_iterations",
                     "registration_points", "registration_refine", "registration_model_points",
                     "support_plane_ring_px"):
            v = getattr(self, name)
            zero_ok = name in ("mask_margin_px", "support_plane_ring_px")
            if not (isinstance(v, (int, np.integer)) and v >= (0 if zero_ok else 1)):
                raise ValueError(f"DepthTrackerParams.{name} must be a {'non-negative' if zero_ok else 'positive'} "
                                 f"integer, got {v!r}")
        for name in ("depth_margin_m", "gate_start_m", "gate_end_m", "robust_scale_m", "inlier_distance_m",
                     "occlusion_tolerance_m", "min_depth_m", "max_depth_m", "registration_gate_start_m",
                     "support_plane_tolerance_m", "registration_turn_z"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"DepthTrackerParams.{name} must be positive and finite, got {v}")
        v = self.registration_support_tolerance_m
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"DepthTrackerParams.registration_support_tolerance_m must be non-negative and finite "
                             f"(0: off), got {v}")
        for name in ("min_evidence_share", "min_in_view_share", "lost_fitness", "min_facing_cos"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"DepthTrackerParams.{name} must be within [0, 1], got {v}")
        if self.max_depth_m <= self.min_depth_m:
            raise ValueError(f"DepthTrackerParams.max_depth_m ({self.max_depth_m}) must exceed min_depth_m "
                             f"({self.min_depth_m})")
        if not (np.isfinite(self.registration_tie) and 0.0 <= self.registration_tie <= 1.0):
            raise ValueError(f"DepthTrackerParams.registration_tie must be within [0, 1] (a share of the registration "
                             f"score), got {self.registration_tie}")
        for name in ("exclude_robot", "registration_turns"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"DepthTrackerParams.{name} must be true or false, got {getattr(self, name)!r}")
        if not -32768 <= int(self.object_label) <= 32767:
            raise ValueError(f"DepthTrackerParams.object_label must fit an int16 label image, got {self.object_label}")


@dataclasses.dataclass
class DepthTrackerState(BackboneState):
    """What the depth tracker remembers (in the Context)."""

    fitness: float = 0.0          # fitness of the last frame's best pose (also while lost)
    matched_points: int = 0       # model points matched by depth points
    expected_points: int = 0      # model points expected visible
    scene_points: int = 0         # depth points segmented for ICP
    source: str = ""              # "track", "reseed", "initial_pose", "last_pose", "mask" or ""
    in_view: float = 0.0          # the last frame's pose: share of its camera-facing surface in the image
    in_view_reference: float = 0.0  # the largest such share of a tracked pose so far


@dataclasses.dataclass
class _Fit:
    R: np.ndarray        # R_CO
    t: np.ndarray        # p_CO
    fitness: float
    matched: int
    expected: int
    scene_points: int
    source: str
    in_view: float = 1.0       # the share of the camera-facing model surface inside the image


# --- geometry helpers (vectorized numpy) ----------------------------------------------------------

def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (golden-angle spiral), (n, 3)."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + np.sqrt(5.0)) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def _frames_with_third_axis(v: np.ndarray) -> np.ndarray:
    """Right-handed orthonormal frames (n, 3, 3) whose third column is the unit vector v (n, 3)."""
    helper = np.where(np.abs(v[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(helper, v)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(v, e1)
    return np.stack([e1, e2, v], axis=2)


def rotation_hypotheses(d_C: np.ndarray, n_directions: int, n_inplane: int) -> np.ndarray:
    """Rotations R_CO (n_directions * n_inplane, 3, 3): each turns one Fibonacci direction of O towards
    the camera (onto -d_C, d_C the viewing ray) and rolls it about the ray by one of n_inplane angles."""
    d = np.asarray(d_C, dtype=float) / np.linalg.norm(d_C)
    F = _frames_with_third_axis(fibonacci_sphere(n_directions))          # [e1 e2 v] in O
    G0 = _frames_with_third_axis(-d[None])[0]                           # [a1 a2 -d] in C
    angles = 2.0 * np.pi * np.arange(n_inplane) / n_inplane
    c, s = np.cos(angles), np.sin(angles)
    g1 = c[:, None] * G0[:, 0] + s[:, None] * G0[:, 1]
    g2 = -s[:, None] * G0[:, 0] + c[:, None] * G0[:, 1]
    G = np.stack([g1, g2, np.broadcast_to(G0[:, 2], g1.shape)], axis=2)  # (n_inplane, 3, 3)
    R = np.einsum("aij,dkj->daik", G, F)                                # G F^T
    return R.reshape(-1, 3, 3)


def axis_turns() -> np.ndarray:
    """The 23 rotations (23, 3, 3) other than the identity that map the coordinate axes onto themselves
    (the quarter and half turns about them and the turns about the cube's diagonals)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0 and not np.array_equal(M, np.eye(3)):
                out.append(M)
    return np.array(out)


def backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (n, 3) of pixels (u, v) (column, row) with depth z."""
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1)


def _even_subsample(n: int, k: int) -> np.ndarray:
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).round().astype(np.intp)


# support_plane: RANSAC trials, the inlier distance, the share of the points the plane must hold, and
# the fewest points it is looked for in.
SUPPORT_PLANE_TRIALS = 60
SUPPORT_PLANE_INLIER_M = 0.003
SUPPORT_PLANE_MIN_SHARE = 0.5
SUPPORT_PLANE_MIN_POINTS = 50


def support_plane(points: np.ndarray, max_points: int = 2000) -> Optional[tuple]:
    """(unit normal, a point on it) of the plane within ``SUPPORT_PLANE_INLIER_M`` of the most of ``points``
    (n, 3), when it holds at least ``SUPPORT_PLANE_MIN_SHARE`` of them, else None (also for fewer than
    ``SUPPORT_PLANE_MIN_POINTS`` points). RANSAC over ``SUPPORT_PLANE_TRIALS`` triples drawn with a fixed
    seed from an even subsample of at most ``max_points``: the same points give the same plane."""
    points = points[_even_subsample(len(points), max_points)]
    if len(points) < SUPPORT_PLANE_MIN_POINTS:
        return None
    triples = points[np.random.default_rng(0).integers(0, len(points), size=(SUPPORT_PLANE_TRIALS, 3))]
    n = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    if not ok.any():
        return None
    n, p0 = n[ok] / norm[ok, None], triples[ok, 0]
    inliers = np.sum(np.abs(np.einsum("tj,nj->tn", n, points) - np.sum(n * p0, axis=1)[:, None])
                     < SUPPORT_PLANE_INLIER_M, axis=1)
    best = int(np.argmax(inliers))
    return (n[best], p0[best]) if inliers[best] >= SUPPORT_PLANE_MIN_SHARE * len(points) else None


def _disk(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius * radius + 1e-9


class DepthTracker(BackboneBase):
    """Model-based depth tracker (see the module docstring). Inputs: ``depth_image`` (required),
    ``X_WC``, ``initial_pose``, ``reseed_pose``, ``object_mask`` (``ImageLabel16I``, non-zero = object),
    ``robot_mask`` (``ImageLabel16I``, non-zero = the robot's pixels; read only with ``exclude_robot``),
    and ``label_image`` with ``use_label_image``; ``color_image`` is declared and never read.
    Outputs ``X_WO``, ``status`` (label "depth_tracker", synthetic False)."""

    def __init__(self, object_model, camera_info: CameraInfo, period_s: float = 1.0 / 30.0,
                 params: Optional[DepthTrackerParams] = None, offset_s: float = 0.0):
        params = copy.deepcopy(params) if params is not None else DepthTrackerParams()
        params.validate()
        self.params = params
        p_O = np.asarray(getattr(object_model, "points_O", None), dtype=float)
        n_O = np.asarray(getattr(object_model, "normals_O", None), dtype=float)
        if p_O.ndim != 2 or p_O.shape[1] != 3 or len(p_O) < 10 or n_O.shape != p_O.shape:
            raise ValueError("DepthTracker needs an object model with points_O and normals_O, two N x 3 arrays "
                             f"(N >= 10), got shapes {p_O.shape} and {n_O.shape}")
        if not (np.isfinite(p_O).all() and np.isfinite(n_O).all()):
            raise ValueError("DepthTracker: the object model's points_O / normals_O must be finite")
        self._p_O = p_O
        self._n_O = n_O / np.maximum(np.linalg.norm(n_O, axis=1, keepdims=True), 1e-12)
        self._center_O = 0.5 * (p_O.min(axis=0) + p_O.max(axis=0))
        self._tree_O = cKDTree(p_O)
        # How far apart the model's points lie (the silhouette's grain, mask_recall).
        self._point_spacing_O = float(np.median(self._tree_O.query(p_O, k=2)[0][:, 1]))
        self._diagonal_O = float(np.linalg.norm(p_O.max(axis=0) - p_O.min(axis=0)))
        if not self._diagonal_O > 0.0:
            raise ValueError("DepthTracker: the object model's points_O are all one point; expected surface samples")
        # Turns of the model about its principal axes, through its centre (registration_turns): S_O (23, 3, 3).
        _, axes_O = np.linalg.eigh(np.cov((p_O - p_O.mean(axis=0)).T))
        self._turns_O = axes_O @ axis_turns() @ axes_O.T
        coarse = _even_subsample(len(p_O), params.registration_model_points)
        self._p_O_coarse, self._n_O_coarse = p_O[coarse], self._n_O[coarse]
        self._K = np.array(camera_info.intrinsic_matrix(), dtype=float)
        self._size = (int(camera_info.width()), int(camera_info.height()))
        super().__init__(period_s, DepthTrackerState(status=BackboneStatus(label=LABEL)),
                         label_image=params.use_label_image, offset_s=offset_s)
        self._mask_port = self.DeclareAbstractInputPort("object_mask", AbstractValue.Make(ImageLabel16I()))
        self._robot_mask_port = self.DeclareAbstractInputPort("robot_mask", AbstractValue.Make(ImageLabel16I()))
        self.set_name("depth_tracker")

    # --- inputs ---------------------------------------------------------------------------------
    def _check_size(self, name: str, image) -> None:
        if (image.width(), image.height()) != self._size:
            raise ValueError(f"DepthTracker: {name} is {image.width()}x{image.height()} (width x height), but "
                             f"the camera_info given at construction expects {self._size[0]}x{self._size[1]}")

    def read_depth(self, context) -> np.ndarray:
        """The depth image (H, W) in metres, NaN where there is no measurement."""
        port = self.inputs["depth_image"]
        # Evaluating the port renders (or runs DepthNoise, its own section) when not cached; so does
        # HasValue, which evaluates a connected port.
        with section("render"):
            if not port.HasValue(context):
                raise RuntimeError("DepthTracker: input 'depth_image' is not connected; the tracker needs depth")
            image = port.Eval(context)
        self._check_size("depth_image", image)
        z = np.array(image.data[:, :, 0], dtype=np.float64)
        p = self.params
        z[~((z > p.min_depth_m) & (z < p.max_depth_m))] = np.nan  # also NaN, inf and 0
        return z

    def _read_label_port(self, context, port, name: str) -> Optional[np.ndarray]:
        """The (H, W) values of an ImageLabel16I input of the camera's size, or None when unconnected."""
        if not port.HasValue(context):
            return None
        image = port.Eval(context)
        self._check_size(name, image)
        return image.data[:, :, 0]

    def read_mask(self, context) -> Optional[np.ndarray]:
        """The registration mask (H, W) bool, or None when no mask input is available."""
        if self.params.use_label_image:
            data = self._read_label_port(context, self.inputs["label_image"], "label_image")
            return None if data is None else data == self.params.object_label
        data = self._read_label_port(context, self._mask_port, "object_mask")
        return None if data is None else data != 0

    def read_robot_mask(self, context) -> Optional[np.ndarray]:
        """The robot's pixels (H, W) bool with ``exclude_robot``, else None (the port is then never
        evaluated: in simulation it renders a label image). Unconnected, nothing is left out: the
        station refuses that case (vitadrake.station.add_estimation), a Diagram of one's own may
        have no robot in view."""
        if not self.params.exclude_robot:
            return None
        data = self._read_label_port(context, self._robot_mask_port, "robot_mask")
        return None if data is None else data != 0

    # --- the algorithm (camera frame) -------------------------------------------------------------
    def segment(self, z: np.ndarray, R: np.ndarray, t: np.ndarray,
                excluded: Optional[np.ndarray] = None) -> np.ndarray:
        """Depth points (n, 3) in C inside the dilated projection of the model at pose (R, t), leaving out
        the pixels of ``excluded`` (H, W) bool (the robot's, with ``exclude_robot``)."""
        p, K = self.params, self._K
        H, W = z.shape
        pc = self._p_O @ R.T + t
        pc = pc[pc[:, 2] > p.min_depth_m]
        if len(pc) == 0:
            return np.zeros((0, 3))
        u = np.rint(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(np.intp)
        v = np.rint(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(np.intp)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        if not inside.any():
            return np.zeros((0, 3))
        u, v = u[inside], v[inside]
        m = p.mask_margin_px
        u0, u1 = max(u.min() - m, 0), min(u.max() + m + 1, W)
        v0, v1 = max(v.min() - m, 0), min(v.max() + m + 1, H)
        roi = np.zeros((v1 - v0, u1 - u0), dtype=bool)
        roi[v - v0, u - u0] = True
        if m > 0:
            roi = binary_dilation(roi, structure=_disk(m))
        zr = z[v0:v1, u0:u1]
        with np.errstate(invalid="ignore"):
            keep = roi & (zr > pc[:, 2].min() - p.depth_margin_m) & (zr < pc[:, 2].max() + p.depth_margin_m)
        if excluded is not None:
            keep &= ~excluded[v0:v1, u0:u1]
        vv, uu = np.nonzero(keep)
        P = backproject(uu + u0, vv + v0, zr[vv, uu], K)
        if len(P):
            plane = self._ring_plane(z, roi, u0, v0)
            if plane is not None:
                n, p0 = plane
                P = P[np.abs((P - p0) @ n) > p.support_plane_tolerance_m]
        return P

    def _ring_plane(self, z: np.ndarray, inner: np.ndarray, u0: int, v0: int) -> Optional[tuple]:
        """``support_plane`` of the depth in the ring ``support_plane_ring_px`` wide round ``inner``, a
        dilated silhouette given as a window of the image whose corner is pixel (u0, v0); None when the
        ring is off or no plane holds half of it."""
        p, K = self.params, self._K
        g = p.support_plane_ring_px
        if g <= 0:
            return None
        H, W = z.shape
        u1, v1 = u0 + inner.shape[1], v0 + inner.shape[0]
        # The ring around the dilated silhouette, in a window g pixels larger each way.
        a0, a1, b0, b1 = max(u0 - g, 0), min(u1 + g, W), max(v0 - g, 0), min(v1 + g, H)
        grown = np.zeros((b1 - b0, a1 - a0), dtype=bool)
        grown[v0 - b0:v1 - b0, u0 - a0:u1 - a0] = inner
        zb = z[b0:b1, a0:a1]
        with np.errstate(invalid="ignore"):
            # Within g pixels of the silhouette: the dilation by a disk of radius g, by the distance
            # transform (the same pixels; a 41-pixel disk's dilation took 20-30 ms a frame).
            ring = ((distance_transform_edt(~grown) <= g) & ~grown & np.isfinite(zb)
                    & (zb > p.min_depth_m) & (zb < p.max_depth_m))
        rv, ru = np.nonzero(ring)
        return support_plane(backproject(ru + a0, rv + b0, zb[rv, ru], K))

    def plane_around(self, z: np.ndarray, silhouette: np.ndarray) -> Optional[tuple]:
        """(unit normal towards the camera, a point on it) in C of the plane the depth in a ring
        ``support_plane_ring_px`` wide round ``silhouette`` (H, W) bool, dilated by ``mask_margin_px``,
        lies on: the ring the segmentation finds the table in (``_ring_plane``); None when none holds
        half of it or the ring is off."""
        if not silhouette.any():
            return None
        H, W = z.shape
        m = self.params.mask_margin_px
        vv, uu = np.nonzero(silhouette)
        u0, u1 = max(uu.min() - m, 0), min(uu.max() + m + 1, W)
        v0, v1 = max(vv.min() - m, 0), min(vv.max() + m + 1, H)
        inner = silhouette[v0:v1, u0:u1]
        if m > 0:
            inner = binary_dilation(inner, structure=_disk(m))
        plane = self._ring_plane(z, inner, u0, v0)
        if plane is None:
            return None
        n, p0 = plane
        return (-n, p0) if n @ p0 > 0 else (n, p0)       # the camera (C's origin) on the normal's side

    def share_behind(self, R: np.ndarray, t: np.ndarray, plane: Optional[tuple]) -> np.ndarray:
        """Share of the coarse model points at each pose R (h, 3, 3), t (h, 3) (h,) farther than
        ``registration_support_tolerance_m`` behind ``plane`` (from ``plane_around``; None: 0)."""
        tolerance = self.params.registration_support_tolerance_m
        if plane is None or tolerance <= 0:
            return np.zeros(len(R))
        n, p0 = plane
        # n . (R p + t - p0) = (R^T n) . p + n . (t - p0)
        heights = np.einsum("hji,j->hi", R, n) @ self._p_O_coarse.T + ((t - p0) @ n)[:, None]
        return (heights < -tolerance).mean(axis=1)

    def mask_points(self, z: np.ndarray, mask: np.ndarray) -> np.ndarray:
        vv, uu = np.nonzero(mask & np.isfinite(z))
        return backproject(uu, vv, z[vv, uu], self._K)

    def icp(self, R: np.ndarray, t: np.ndarray, P: np.ndarray, gates: np.ndarray):
        """Point-to-plane ICP of ``len(R)`` hypotheses at once: R (h, 3, 3), t (h, 3) poses X_CO, P (m, 3)
        depth points in C, one Gauss-Newton step per gate. Returns the refined (R, t)."""
        p = self.params
        R, t = np.array(R, dtype=float), np.array(t, dtype=float)
        h, m = len(R), len(P)
        c = self._center_O
        eye6 = np.eye(6)
        for gate in gates:
            q = np.einsum("hji,hmj->hmi", R, P[None] - t[:, None])          # R^T (p - t): points in O
            d, idx = self._tree_O.query(q.reshape(-1, 3), distance_upper_bound=gate, workers=-1 if h > 1 else 1)
            ok = np.isfinite(d).reshape(h, m)
            idx = np.where(ok, idx.reshape(h, m), 0)
            mp, n = self._p_O[idx], self._n_O[idx]
            cam_O = -np.einsum("hji,hj->hi", R, t)                          # camera origin in O
            ok &= np.einsum("hmi,hmi->hm", n, cam_O[:, None] - mp) > 0      # model point faces the camera
            r = np.einsum("hmi,hmi->hm", n, q - mp)
            w = ok / (1.0 + (r / p.robust_scale_m) ** 2)
            # J = [(q - c) x n, n] (h, m, 6), the cross product written out: np.cross's own axis
            # handling cost more than its arithmetic here (same products, same result).
            a = q - c
            J = np.empty((h, m, 6))
            J[..., 0] = a[..., 1] * n[..., 2] - a[..., 2] * n[..., 1]
            J[..., 1] = a[..., 2] * n[..., 0] - a[..., 0] * n[..., 2]
            J[..., 2] = a[..., 0] * n[..., 1] - a[..., 1] * n[..., 0]
            J[..., 3:] = n
            Jw = J * w[..., None]                     # (a three-operand einsum here costs ~5x the matmul)
            A = np.swapaxes(Jw, 1, 2) @ J
            b = -(np.swapaxes(Jw, 1, 2) @ r[..., None])[..., 0]
            A += (1e-6 * np.trace(A, axis1=1, axis2=2)[:, None, None] / 6.0 + 1e-12) * eye6
            x = np.linalg.solve(A, b[..., None])[..., 0]
            x[ok.sum(axis=1) < 6] = 0.0
            Rd = rotation_exp(x[:, :3])                                     # T q = Rd (q - c) + c + v
            RdT = np.swapaxes(Rd, 1, 2)
            t = t + np.einsum("hij,hj->hi", R, c - np.einsum("hij,hj->hi", RdT, c + x[:, 3:]))
            R = R @ RdT
            if np.abs(x).max() < 1e-7:
                break
        U, _, Vt = np.linalg.svd(R)  # keep rotations orthonormal
        D = np.ones((h, 3))
        D[:, 2] = np.linalg.det(U @ Vt)
        return (U * D[:, None, :]) @ Vt, t

    def fitness(self, R: np.ndarray, t: np.ndarray, z: np.ndarray, scene_tree: Optional[cKDTree],
                coarse: bool = False, unmeasured: Optional[np.ndarray] = None):
        """(fitness, matched, expected, in view) arrays (h,) of poses R (h, 3, 3), t (h, 3) against depth
        z; in view: the share of the camera-facing model points that project inside the image.
        ``unmeasured`` (H, W) bool: pixels known to show the object but without depth (the mask's, in a
        registration); a model point there is not expected, since nothing was measured to match it."""
        p, K = self.params, self._K
        P, N = (self._p_O_coarse, self._n_O_coarse) if coarse else (self._p_O, self._n_O)
        H, W = z.shape
        pc = np.einsum("hij,nj->hni", R, P) + t[:, None]
        nc = np.einsum("hij,nj->hni", R, N)
        zc = pc[..., 2]
        # Facing the camera: the cosine between the normal and the ray back to the camera is at least
        # min_facing_cos (grazing faces get too few depth pixels to be matched within inlier_distance_m).
        cos = -np.einsum("hni,hni->hn", nc, pc) / np.maximum(np.linalg.norm(pc, axis=2), 1e-12)
        front = (cos >= p.min_facing_cos) & (zc > p.min_depth_m)
        zs = np.where(front, zc, 1.0)
        u = np.rint(K[0, 0] * pc[..., 0] / zs + K[0, 2])
        v = np.rint(K[1, 1] * pc[..., 1] / zs + K[1, 2])
        cand = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        zm = np.full(cand.shape, np.nan)
        zm[cand] = z[v[cand].astype(np.intp), u[cand].astype(np.intp)]
        with np.errstate(invalid="ignore"):
            occluded = zm < zc - p.occlusion_tolerance_m                     # NaN (no depth) never occludes
        expected = cand & ~occluded
        if unmeasured is not None:
            at = np.zeros(cand.shape, dtype=bool)
            at[cand] = unmeasured[v[cand].astype(np.intp), u[cand].astype(np.intp)]
            expected &= ~at
        matched = np.zeros(cand.shape, dtype=bool)
        if scene_tree is not None and expected.any():
            d, _ = scene_tree.query(pc[expected], distance_upper_bound=p.inlier_distance_m,
                                    workers=-1 if len(R) > 1 else 1)
            matched[expected] = np.isfinite(d)
        n_front, n_exp, n_match = cand.sum(1), expected.sum(1), matched.sum(1)
        denom = np.maximum(np.maximum(n_exp, p.min_evidence_share * n_front), 1)
        fit = np.where(n_front > 0, n_match / denom, 0.0)
        in_view = n_front / np.maximum(front.sum(1), 1)      # the camera-facing surface's share in the image
        return fit, n_match, n_exp, in_view

    def _gates(self, start: float, n: int) -> np.ndarray:
        end = min(self.params.gate_end_m, start)
        return np.geomspace(start, end, n) if n > 1 else np.array([end])

    def track(self, z: np.ndarray, X_CO: RigidTransform, source: str = "track",
              excluded: Optional[np.ndarray] = None) -> _Fit:
        """One tracking step from X_CO (segment, leaving out ``excluded`` pixels; ICP; fitness)."""
        R = X_CO.rotation().matrix()[None]
        t = X_CO.translation()[None]
        P = self.segment(z, R[0], t[0], excluded)
        return self._refine_and_score(z, R, t, P, source)

    def _refine_and_score(self, z, R, t, P, source, unmeasured: Optional[np.ndarray] = None) -> _Fit:
        p = self.params
        if len(P) >= p.min_icp_points:
            sub = P[_even_subsample(len(P), p.icp_points)]
            R, t = self.icp(R, t, sub, self._gates(p.gate_start_m, p.icp_iterations))
        tree = cKDTree(P) if len(P) else None
        fit, matched, expected, in_view = self.fitness(R, t, z, tree, unmeasured=unmeasured)
        return _Fit(R[0], t[0], float(fit[0]), int(matched[0]), int(expected[0]), len(P), source, float(in_view[0]))

    def icp_costs(self, R: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
        """The ICP's own cost of each depth point at each pose (h, m): the Cauchy cost
        ``log(1 + (r / robust_scale_m)^2)`` of the point-to-plane residual r of each of the depth points P
        (m, 3) to its nearest model point."""
        q = np.einsum("hji,hmj->hmi", R, P[None] - t[:, None])
        _, idx = self._tree_O.query(q.reshape(-1, 3), workers=-1 if len(R) > 1 else 1)
        idx = idx.reshape(len(R), len(P))
        r = np.einsum("hmi,hmi->hm", self._n_O[idx], q - self._p_O[idx])
        return np.log1p((r / self.params.robust_scale_m) ** 2)

    def coverage(self, R: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Share of the depth points P (m, 3) within ``inlier_distance_m`` of the model at each pose (h,)."""
        q = np.einsum("hji,hmj->hmi", R, P[None] - t[:, None])
        d, _ = self._tree_O.query(q.reshape(-1, 3), distance_upper_bound=self.params.inlier_distance_m,
                                  workers=-1 if len(R) > 1 else 1)
        return np.isfinite(d).reshape(len(R), len(P)).mean(axis=1)

    def mask_recall(self, R: np.ndarray, t: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Share of the mask's pixels that the model's silhouette covers at each pose R (h, 3, 3), t (h, 3)
        (h,): the model's points projected, each grown to a disk whose radius is how far the points lie
        apart in the image (enough to close the silhouette's gaps; twice that covered the shipped mug's
        handle, 3 pixels wide beside the cup, from the cup's own points at seed 3). Coverage is measured
        in 3-D within ``inlier_distance_m`` and cannot see a part of the mask left unexplained when a
        pose's surface passes near it: a mug turned so that its handle hides behind the cup still lies
        within millimetres of most of the handle's pixels, but leaves its outline uncovered. An
        occluder only removes pixels from the mask, so it costs no pose."""
        vv, uu = np.nonzero(mask)
        if len(vv) == 0:
            return np.ones(len(R))
        K = self._K
        pc = np.einsum("hij,nj->hni", R, self._p_O) + t[:, None]
        zc = np.maximum(pc[..., 2], self.params.min_depth_m)
        # The points' spacing on the object (their median nearest-neighbour distance), in pixels at the
        # mask's depth. Where it spans several pixels (a close object, a fine camera) the test runs on
        # cells of about that size, so its cost does not grow with the image; the disk's radius is one
        # spacing.
        spacing_px = self._point_spacing_O * K[0, 0] / max(float(np.median(zc)), 1e-6)
        cell = max(1, int(spacing_px // 1.5))
        radius = int(np.ceil(spacing_px / cell))
        cv, cu = vv // cell, uu // cell
        v0, u0 = cv.min() - radius, cu.min() - radius
        shape = (cv.max() + radius - v0 + 1, cu.max() + radius - u0 + 1)
        u = np.floor((K[0, 0] * pc[..., 0] / zc + K[0, 2] + 0.5) / cell).astype(np.intp) - u0
        v = np.floor((K[1, 1] * pc[..., 1] / zc + K[1, 2] + 0.5) / cell).astype(np.intp) - v0
        inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
        hit = np.zeros((len(R),) + shape, dtype=bool)
        hit[np.nonzero(inside)[0], v[inside], u[inside]] = True
        grown = np.zeros_like(hit)
        for dv, du in np.argwhere(_disk(radius)) - radius:
            grown[:, max(dv, 0):shape[0] + min(dv, 0), max(du, 0):shape[1] + min(du, 0)] |= \
                hit[:, max(-dv, 0):shape[0] - max(dv, 0), max(-du, 0):shape[1] - max(du, 0)]
        return grown[:, cv - v0, cu - u0].mean(axis=1)

    def view_weights(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Each model point's weight in the image (h, n) at each pose R (h, 3, 3), t (h, 3), by the model
        alone: the pixels a patch of surface there covers (the cosine between its normal and the ray
        back to the camera, over its depth squared), 0 where it faces away or lies behind the model's
        own nearer surface. The z-buffer is coarse, its cells about as wide as the points lie apart in
        the image: each point is compared with the nearest depth in the 3 x 3 cells round its own (one
        cell may hold no sample of a near surface, and a far one would show through it), and is hidden
        when farther than that by ``occlusion_tolerance_m`` or by the depth its own slant spans across
        the neighbourhood, whichever is more."""
        p, K = self.params, self._K
        pc = self._p_O @ np.swapaxes(R, 1, 2) + t[:, None]         # (h, n, 3): a matmul, 5x faster than einsum
        # n_C . p_C = n_O . p_O + n_O . (R^T t)
        n_dot_p = np.sum(self._n_O * self._p_O, axis=1) + np.einsum("hji,hj->hi", R, t) @ self._n_O.T
        facing = n_dot_p < 0
        zc = np.maximum(pc[..., 2], p.min_depth_m)
        centre_depth = np.maximum(R[:, 2] @ self._center_O + t[:, 2], p.min_depth_m)[:, None]
        # Cells 0.7 point spacings wide (each pose's own): the 3 x 3 round a point still spans two
        # spacings, so a surface leaves no empty neighbourhood, and an occluding contour spreads as
        # little as it can. At least 1/128 of the model's diagonal: the grid stays small whatever the points.
        cell = max(0.7 * self._point_spacing_O, self._diagonal_O / 128.0) * K[0, 0] / centre_depth
        u = np.floor((K[0, 0] * pc[..., 0] / zc + K[0, 2]) / cell).astype(np.intp)
        v = np.floor((K[1, 1] * pc[..., 1] / zc + K[1, 2]) / cell).astype(np.intp)
        u -= u.min(axis=1, keepdims=True) - 1                      # a cell of margin on each side
        v -= v.min(axis=1, keepdims=True) - 1
        h, width, height = len(R), int(u.max()) + 2, int(v.max()) + 2
        key = (np.arange(h)[:, None] * height + v) * width + u
        nearest = np.full(h * height * width, np.inf)
        np.minimum.at(nearest, key[facing], zc[facing])
        nearest = minimum_filter(nearest.reshape(h, height, width), size=(1, 3, 3), mode="nearest").reshape(-1)
        cos = np.clip(-n_dot_p / np.linalg.norm(pc, axis=2), 0.0, 1.0)
        # The slant is capped where the fitness stops expecting a face (min_facing_cos): beyond it a
        # surface is all but edge-on, and its weight is small anyway.
        capped = np.maximum(cos, p.min_facing_cos)
        across_m = 2.0 * cell * zc / K[0, 0]
        tolerance = np.maximum(p.occlusion_tolerance_m, across_m * np.sqrt(1.0 - capped ** 2) / capped)
        return np.where(facing & (zc <= nearest[key] + tolerance), cos / zc ** 2, 0.0)

    def _registration_scores(self, fits: list, P: np.ndarray, mask: np.ndarray, plane: Optional[tuple]) -> np.ndarray:
        """A registration's ranking of refined poses (len(fits),): fitness x coverage x mask recall x the
        share in front of the supporting plane."""
        R, t = np.array([f.R for f in fits]), np.array([f.t for f in fits])
        return (np.array([f.fitness for f in fits]) * self.coverage(R, t, P) * self.mask_recall(R, t, mask)
                * (1.0 - self.share_behind(R, t, plane)))

    def best_turn(self, best: _Fit, z: np.ndarray, mask: np.ndarray, P: np.ndarray, unmeasured: np.ndarray,
                  plane: Optional[tuple]) -> _Fit:
        """``best`` or one of its 23 turns about the model's centre c by the quarter and half turns of the
        model's principal axes (R' = R S, t' = t + R c - R' c), each refined by the tracking ICP on the
        mask's points P. The score counts points within ``inlier_distance_m`` and cannot see a stud that
        stands about that far proud, so of the turns that score at least as well as ``best`` less
        ``registration_tie``, the one the depth points fit closest (``icp_costs``) replaces ``best`` if it
        fits them closer than ``best`` does by more than ``registration_turn_z`` standard errors of the
        points' paired differences; else ``best`` stays. Without that margin the closest fit was noise as
        often as not: on meshes made for checking it turned a D-shaped shaft whose flat is 4 mm deep at 4
        of 5 views, and a notched brick at one. A turn that only scores higher is not taken either: a
        cube with one dimple was turned 119 degrees so, fitting its points worse. Only turns compete:
        among the registration's other hypotheses the closest fit was the shipped mug turned 55 degrees,
        its handle out of sight (sim_static, seed 1)."""
        p = self.params
        R_turned = best.R @ self._turns_O
        t_turned = best.t + best.R @ self._center_O - R_turned @ self._center_O
        turns = [best] + [self._refine_and_score(z, R_turned[i:i + 1], t_turned[i:i + 1], P, "mask", unmeasured)
                          for i in range(len(R_turned))]
        scores = self._registration_scores(turns, P, mask, plane)
        tied = np.flatnonzero(scores >= scores[0] - p.registration_tie)   # best itself is the first
        if len(tied) < 2 or len(P) < 2:
            return best
        costs = self.icp_costs(np.array([turns[i].R for i in tied]), np.array([turns[i].t for i in tied]), P)
        gain = costs[0] - costs                                            # (len(tied), m): > 0 fits closer
        mean = gain.mean(axis=1)
        clear = (mean > 0.0) & (mean > p.registration_turn_z * gain.std(axis=1, ddof=1) / np.sqrt(len(P)))
        if not clear.any():
            return best
        return turns[int(tied[np.flatnonzero(clear)[np.argmax(mean[clear])]])]

    def register_from_mask(self, z: np.ndarray, mask: np.ndarray) -> Optional[_Fit]:
        """Global registration from a mask: rotation hypotheses around the mask's 3-D centroid, ranked by
        fitness x coverage (the share of mask points the model explains: fitness alone cannot tell a
        small face laid inside a larger observed one) x mask recall (the share of the mask's pixels
        the model's silhouette covers: coverage cannot tell a part of the object turned out of sight)."""
        p = self.params
        P = self.mask_points(z, mask)
        if len(P) < p.min_mask_pixels:
            return None
        centroid = P.mean(axis=0)
        R = rotation_hypotheses(centroid, p.registration_directions, p.registration_inplane)
        d = centroid / np.linalg.norm(centroid)
        # Place each hypothesis so that the centroid of its visible surface is the mask's centroid: first
        # by its camera-facing surface, then by the part of it that its own nearer surface leaves in
        # view there, weighted as the depth image samples it (view_weights). An open container's facing
        # surface includes the inside of its bottom, hidden behind its near wall: placed by it, a bucket
        # sat 2.3 cm off along its axis, where its walls leave ICP no pull, and the registration turned
        # it upside down.
        Rp = np.einsum("hij,nj->hni", R, self._p_O_coarse)
        facing = np.einsum("hij,nj,i->hn", R, self._n_O_coarse, d) < 0
        count = np.maximum(facing.sum(axis=1), 1)
        t = centroid - np.einsum("hni,hn->hi", Rp, facing) / count[:, None]
        weights = self.view_weights(R, t)
        visible_centroid_O = (weights @ self._p_O) / np.maximum(weights.sum(axis=1), 1e-12)[:, None]
        t = centroid - np.einsum("hij,hj->hi", R, visible_centroid_O)
        sub = P[_even_subsample(len(P), p.registration_points)]
        R, t = self.icp(R, t, sub, self._gates(p.registration_gate_start_m, p.registration_iterations))
        tree = cKDTree(P)
        # The mask's pixels without depth (a thin handle is all edge, and the camera loses it) are the
        # object's, but nothing there can match a model point: a pose showing its handle there must not
        # score below one that turns the handle out of sight (the shipped mug at seed 3: 58 degrees).
        unmeasured = mask & ~np.isfinite(z)
        plane = self.plane_around(z, mask)
        fit, _, _, _ = self.fitness(R, t, z, tree, coarse=True, unmeasured=unmeasured)
        score = (fit * self.coverage(R, t, sub) * self.mask_recall(R, t, mask)
                 * (1.0 - self.share_behind(R, t, plane)))
        best = np.argsort(-score, kind="stable")[:p.registration_refine]
        fits = [self._refine_and_score(z, R[i:i + 1], t[i:i + 1], P, "mask", unmeasured) for i in best]
        best = fits[int(np.argmax(self._registration_scores(fits, P, mask, plane)))]
        if p.registration_turns:
            best = self.best_turn(best, z, mask, P, unmeasured, plane)
        # Chosen with the depthless pixels left out, the pose still vouches for itself (lost_fitness, the
        # status's confidence) by the fitness every tracked pose is held to: left out there too, a bottle
        # seen from above (30 of its 119 mask pixels with depth) rose from 0.34 to 0.53 and passed 14 cm off.
        fit, matched, expected, _ = self.fitness(best.R[None], best.t[None], z, tree)
        return dataclasses.replace(best, fitness=float(fit[0]), matched=int(matched[0]), expected=int(expected[0]))

    # --- the frame update ---------------------------------------------------------------------------
    def _state(self, mode: str, X_WO: RigidTransform, frame: int, fit: Optional[_Fit],
               reference: float) -> DepthTrackerState:
        confidence = fit.fitness if (mode == "tracking" and fit is not None) else 0.0
        extra = {} if fit is None else dict(fitness=fit.fitness, matched_points=fit.matched,
                                            expected_points=fit.expected, scene_points=fit.scene_points,
                                            source=fit.source, in_view=fit.in_view)
        if mode == "tracking":
            reference = max(reference, fit.in_view)
        return DepthTrackerState(X_WO=X_WO, status=BackboneStatus(mode, float(np.clip(confidence, 0, 1)), LABEL,
                                                                  False, frame), in_view_reference=reference, **extra)

    def _holds(self, fit: Optional[_Fit], reference: float) -> bool:
        """Whether ``fit`` vouches for its pose: fitness at least ``lost_fitness``, and not leaving the image
        (its share in view at least ``min_in_view_share`` x the largest share tracked, ``reference``)."""
        p = self.params
        return fit is not None and fit.fitness >= p.lost_fitness and fit.in_view >= p.min_in_view_share * reference

    def frame_update(self, context, state: DepthTrackerState) -> DepthTrackerState:
        z = self.read_depth(context)
        robot = self.read_robot_mask(context)
        X_WC = self.read_camera_pose(context)
        X_CW = X_WC.inverse()
        frame = state.status.frame + 1
        mode = state.status.state

        def world(fit: _Fit) -> RigidTransform:
            return X_WC @ RigidTransform(RotationMatrix(fit.R), fit.t)

        ref = state.in_view_reference
        reseed = self.read_reseed(context)
        if reseed is not None:
            fit = self.track(z, X_CW @ reseed, "reseed", robot)
            if self._holds(fit, ref):
                return self._state("tracking", world(fit), frame, fit, ref)
            return self._state("lost", copy.deepcopy(reseed), frame, fit, ref)
        if mode == "tracking":
            fit = self.track(z, X_CW @ state.X_WO, "track", robot)
            if self._holds(fit, ref):
                return self._state("tracking", world(fit), frame, fit, ref)
            return self._state("lost", copy.deepcopy(state.X_WO), frame, fit, ref)

        # Not initialized or lost: (re-)registration.
        candidates = []
        if mode == "lost":
            candidates.append(self.track(z, X_CW @ state.X_WO, "last_pose", robot))
        initial = self.read_initial_pose(context)
        if initial is not None:
            candidates.append(self.track(z, X_CW @ initial, "initial_pose", robot))
        mask = self.read_mask(context)
        if mask is not None:
            fit = self.register_from_mask(z, mask)
            if fit is not None:
                candidates.append(fit)
        holding = [f for f in candidates if self._holds(f, ref)]
        best = max(holding or candidates, key=lambda f: f.fitness) if candidates else None
        if holding:
            return self._state("tracking", world(best), frame, best, ref)
        if mode == "lost":
            return self._state("lost", copy.deepcopy(state.X_WO), frame, best, ref)
        if initial is not None:
            return self._state("lost", copy.deepcopy(initial), frame, best, ref)
        return self._state("not_initialized", nan_pose(), frame, best, ref)


def params_from_backbone_config(config) -> DepthTrackerParams:
    """DepthTrackerParams from a scenario's ``BackboneConfig`` (``backbone.parameters``): the names are the
    fields of :class:`DepthTrackerParams` (numbers; ``use_label_image`` and ``exclude_robot`` as
    true/false). Unknown names are an error naming the field, never ignored."""
    fields = {f.name: f for f in dataclasses.fields(DepthTrackerParams)}
    values = {}
    for key, value in config.parameters.items():
        where = f"scenario field 'backbone.parameters.{key}'"
        if key not in fields:
            raise ValueError(f"{where}: unknown to the depth tracker; known: {', '.join(fields)}")
        kind = fields[key].type
        if kind in (bool, "bool"):
            text = str(value).strip().lower()
            if text not in ("true", "false", "1", "0", "1.0", "0.0"):
                raise ValueError(f"{where}: expected true or false, got {value!r}")
            values[key] = text in ("true", "1", "1.0")
            continue
        number = config.number(key)
        if kind in (int, "int"):
            if number != int(number):
                raise ValueError(f"{where}: expected an integer, got {value!r}")
            number = int(number)
        values[key] = number
    params = DepthTrackerParams(**values)
    try:
        params.validate()
    except ValueError as error:
        raise ValueError(f"scenario field 'backbone.parameters': {error}") from None
    return params
