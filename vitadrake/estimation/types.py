"""Values that travel on the estimator's abstract-valued ports."""

import dataclasses
from typing import List, Optional

import numpy as np
from pydrake.math import RigidTransform


@dataclasses.dataclass
class ActiveTaxels:
    """Taxels reading above their threshold, by forward kinematics at the measured joint angles."""

    indices: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))  # into the layout
    p_WS: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))            # (N, 3) in W
    n_WS: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))            # (N, 3) outward normals
    valid: bool = True
    problems: List[str] = dataclasses.field(default_factory=list)
    time_ms: float = 0.0                                                                      # stage time
    # Which hand each active taxel is on, and every hand's palm (RobotModel.palm_poses_W) in W at q,
    # (H, 4, 4): a held object moves with its hand's palm, not with fingers that close on it.
    hands: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    X_WH: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))
    # Whether each active taxel is a peak of the readings on its link (tactile_sensor.reading_peaks),
    # the taxel nearest its contact; the others may read a neighbour's load spread through the skin.
    # Empty: every taxel is taken as a peak.
    peak: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return len(self.indices)

    def peaks(self) -> np.ndarray:
        """``peak``, or all True when it was not given."""
        return self.peak if len(self.peak) == len(self.indices) else np.ones(len(self.indices), dtype=bool)


@dataclasses.dataclass
class RobotCloud:
    """The robot point cloud P_R in W at the measured joint angles."""

    p_WR: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    valid: bool = True
    problems: List[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class FrameMemory:
    """What the estimator remembers from the previous frame (held in the Context's state)."""

    has_pose: bool = False
    X_WO: RigidTransform = dataclasses.field(default_factory=RigidTransform)   # last good output pose
    refined: bool = False                                                      # did the last frame refine?
    contact_indices: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    contact_points_O: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    taxel_indices: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    p_WS: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    frame: int = 0
    # Where X_WO came from (a POSE_SOURCES name), and the active taxels of the frame before the last:
    # a vision pose not carried to its frame by the hand (``pose_behind``) is the backbone's pose of
    # the frame before (one frame of latency, see backbones.contract), so touch carries it over two
    # frames' motion when it takes over.
    pose_source: str = "none"
    previous_taxel_indices: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    previous_p_WS: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    # The hands' palms in W (ActiveTaxels.X_WH) at the last frame and the one before, for the carry.
    X_WH: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))
    previous_X_WH: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))
    # The hand of each of ``taxel_indices``, and the frames (``frame`` counts) at which ``taxel_indices``
    # and the one before were latched (-1: never; an unusable frame keeps the last ones, so they can be
    # older than the last frame): a palm's motion over one frame needs both ends (visual_latency.py).
    hands: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    taxels_frame: int = -1
    previous_taxels_frame: int = -1
    # Whether X_WO is a frame behind: a vision pose not carried to its frame (visual_latency.py).
    pose_behind: bool = False
    # The backbone's pose of the last frame, as it came (NaN when it had none); every frame latches it.
    X_WO_backbone: RigidTransform = dataclasses.field(default_factory=RigidTransform)


@dataclasses.dataclass
class Reseed:
    """The pose the backbone should track from on the next frame, when the estimator refined."""

    valid: bool = False
    X_WO: RigidTransform = dataclasses.field(default_factory=RigidTransform)


# Where a frame's output pose comes from (FrameResult.pose_source):
#   vision             the visual pose, feasible against touch and the robot's geometry
#   repaired_by_touch  the visual pose was infeasible and the refiner repaired it
#   held_by_touch      the backbone has lost the object: the last output pose carried with the palm of
#                      the hand that touches it and corrected by touch alone
#   last_good_pose     the frame could not be used: the last good pose, held
#   none               no pose yet (pose_valid False)
POSE_SOURCES = ("vision", "repaired_by_touch", "held_by_touch", "last_good_pose", "none")


@dataclasses.dataclass
class FrameResult:
    """Everything the estimator decided on one frame (the Diagram's outputs read this).

    ``pose_source`` (one of ``POSE_SOURCES``) says where ``X_WO_refined`` came from;
    ``constrained_directions`` (0..6) and ``touch_singular_values`` say how well the active taxels
    determine it (see ``refinement.touch_determination``): 6 means touch alone pins the pose.
    """

    X_WO_visual: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    X_WO_refined: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    pose_valid: bool = False
    refined: bool = False
    feasibility: Optional[object] = None          # FeasibilityReport of the visual pose
    feasibility_refined: Optional[object] = None  # FeasibilityReport of the output pose, when refined
    refinement: Optional[object] = None           # RefinementResult, when refined
    active_taxels: ActiveTaxels = dataclasses.field(default_factory=ActiveTaxels)
    timings_ms: dict = dataclasses.field(default_factory=dict)
    problems: List[str] = dataclasses.field(default_factory=list)
    frame: int = 0
    pose_source: str = "none"
    constrained_directions: int = 0
    touch_singular_values: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    # Whether a refined pose reseeds the backbone (PoseSelector: not for a repair within the visual
    # estimate's noise, which reseeding would fold into the tracker's drift; see RefinerParams).
    reseed: bool = True
    # The visual pose as checked: ``X_WO_visual`` (the backbone's, from the last frame's image) carried
    # to this frame by the palm of the hand that holds the object, when ``visual_carried``
    # (visual_latency.py); a ``vision`` output is this pose.
    X_WO_visual_now: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    visual_carried: bool = False
