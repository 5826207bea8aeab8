"""TactileRefiner: repairs an infeasible visual pose by test-time optimization (refinement.py), and
holds the pose by touch while the backbone has lost the object."""

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.backbones.contract import BackboneStatus
from vitadrake.estimation.feasibility import FeasibilityParams, FeasibilityReport, check_feasibility
from vitadrake.estimation.refinement import (RefinementResult, RefinerParams, acceptance, motion_initialization,
                                             refine_pose)
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, RobotCloud
from vitadrake.estimation.visual_latency import palm_motion
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import rigid_fit

# A rigid fit of the taxels' motion needs them spread this far (smallest extent, m); closer together
# (one pad) their rotation is noise and only their mean motion is used.
RIGID_FIT_MIN_SPREAD_M = 0.01


@dataclasses.dataclass
class Refinement:
    """The refiner's output: ``result`` is None when nothing was refined (feasible or invalid input)."""

    result: RefinementResult | None = None
    feasibility: FeasibilityReport | None = None   # of the refined pose
    error: str = ""                                # why refinement failed, if it raised


def motion_starts(memory: FrameMemory, taxels: ActiveTaxels, X_WO_visual: RigidTransform) -> list:
    """Initial poses from the motion of the taxels active in this frame and the last: the paper's
    mean-motion shift of the visual pose, and the last output pose carried along by the same shift."""
    if not memory.has_pose or len(taxels) == 0:
        return []
    common, now, prev = np.intersect1d(taxels.indices, memory.taxel_indices, return_indices=True)
    if len(common) == 0:
        return []
    return [motion_initialization(X_WO_visual, taxels.p_WS[now], memory.p_WS[prev]),
            motion_initialization(memory.X_WO, taxels.p_WS[now], memory.p_WS[prev])]


def vision_lost(status: BackboneStatus | None, memory: FrameMemory, params: RefinerParams) -> bool:
    """Whether the backbone says it has lost the object and there is a pose of ours to hold instead
    (before the first pose its guess is all there is), with holding on (``hold_when_lost``)."""
    return params.hold_when_lost and status is not None and status.state == "lost" and memory.has_pose


def carried_pose(memory: FrameMemory, taxels: ActiveTaxels, carry_by: str = "palm") -> RigidTransform | None:
    """The last output pose carried along with the hand that holds the object. ``carry_by="palm"``:
    by the motion of the palm (RobotModel.palm_poses_W) of the hand whose taxels touch it in both
    frames (most of them, when two hands do), since a held object moves with the palm while closing
    fingers slide and roll over it (a grasp's closing carried by the fingertips' motion walks the pose
    off a still object); when the hand poses are not known, or ``carry_by="taxels"``: by the taxels'
    rigid motion when they are spread out, else their mean motion. A vision pose not carried to its
    frame (``memory.pose_behind``, visual_latency.py) is the backbone's pose of the frame before it (one
    frame of latency), so it is carried from that frame when it is remembered. None when no taxel is active
    in both frames (nothing shows the object is held)."""
    if not memory.has_pose or len(taxels) == 0:
        return None
    indices, p_WS, X_WH = memory.taxel_indices, memory.p_WS, memory.X_WH
    if memory.pose_behind and len(np.intersect1d(taxels.indices, memory.previous_taxel_indices)):
        indices, p_WS, X_WH = memory.previous_taxel_indices, memory.previous_p_WS, memory.previous_X_WH
    common, now, prev = np.intersect1d(taxels.indices, indices, return_indices=True)
    if len(common) == 0:
        return None
    motion = palm_motion(X_WH, indices, taxels.X_WH, taxels.indices, taxels.hands) if carry_by == "palm" else None
    if motion is not None:
        return RigidTransform(motion) @ memory.X_WO
    p_now, p_prev = taxels.p_WS[now], p_WS[prev]
    spread = np.linalg.svd(p_prev - p_prev.mean(axis=0), compute_uv=False) if len(common) >= 3 else np.zeros(3)
    if spread[1] / np.sqrt(len(common)) < RIGID_FIT_MIN_SPREAD_M:
        return motion_initialization(memory.X_WO, p_now, p_prev)
    return rigid_fit(p_prev, p_now) @ memory.X_WO


def carried_result(X_WO: RigidTransform, report: FeasibilityReport, **fields) -> RefinementResult:
    """The RefinementResult of a pose carried with the hand and not refined (``chosen_start``
    "held: carried"), checked by ``report``; ``fields`` set more of it (the notes of a refused repair)."""
    e = float(np.nan)
    return RefinementResult(X_WO, np.zeros(6), "carried", e, e, chosen_start="held: carried", solver="none",
                            exact_contact_max_m=report.contact_distance_m, **fields)


def sure_touch(taxels: ActiveTaxels) -> tuple:
    """(p_WS, n_WS) of the taxels on which a repair must explain the touch better than the visual pose
    to replace it (``acceptance``): the peaks of their links' readings (``ActiveTaxels.peak``). Why: a
    repair overrules vision, so what justifies it must be sure. Beside a firm contact's taxel, one
    reading the load spread through the skin can have no point of its pad near the object at the true
    pose (an L-shaped bracket's fingertip pressed into the table at 46 N: 5 mm off); its spring made a
    pose 5-9 mm off explain the touch better than the correct visual one, and the repair was taken. The
    repair itself is solved on every active taxel, as is the pose held while vision is lost: there
    the others help more than they harm (measured: on the camera's occluded and out-of-view picks,
    solving on the peaks alone held the pose 0.3-5 mm worse)."""
    peaks = taxels.peaks()
    return taxels.p_WS[peaks], taxels.n_WS[peaks]


def hold_by_touch(model: ObjectModel, taxels: ActiveTaxels, cloud: RobotCloud, memory: FrameMemory,
                  params: RefinerParams, feasibility_params: FeasibilityParams) -> Refinement:
    """The backbone has lost the object: its frozen pose says nothing, so the last output pose is
    carried with the hand that holds it (``carried_pose``), checked against
    touch and the robot's geometry like a visual pose, and repaired by touch alone when infeasible."""
    if not (taxels.valid and cloud.valid) or len(taxels) == 0:
        return Refinement()
    X_start = carried_pose(memory, taxels, params.carry_by)
    if X_start is None:
        X_start = memory.X_WO

    def check(X):
        return check_feasibility(model, X, taxels.p_WS, taxels.indices, cloud.p_WR, memory.contact_indices,
                                 memory.contact_points_O, feasibility_params)

    carried = check(X_start)
    if carried.feasible:
        return Refinement(carried_result(X_start, carried), carried)
    result = refine_pose(model, X_start, taxels.p_WS, taxels.n_WS, cloud.p_WR, params)
    # The carried pose is the prior here, as the visual pose is for a repair: a held object moves with
    # its palm, so a touch-only optimum far from where the palm carried it (a fingertip pressing in
    # while the hand closes made one turned over and 10 cm away explain the taxels best) is a new
    # error, not a repair. Beyond ``hold_max_sigma`` of it the carried pose is kept, for the next frame.
    acceptance(model, X_start, result, taxels.p_WS, taxels.n_WS, cloud.p_WR, params, held=True)
    if not result.accepted:
        return Refinement(carried_result(X_start, carried, notes=list(result.notes), accepted=False,
                                         visual_sigmas=result.visual_sigmas), carried)
    result.chosen_start = f"held: {result.chosen_start}"
    return Refinement(result, check(result.X_WO))


def refine_frame(model: ObjectModel, X_WO_visual, taxels: ActiveTaxels, cloud: RobotCloud,
                 report: FeasibilityReport, memory: FrameMemory, params: RefinerParams,
                 feasibility_params: FeasibilityParams, visual_status: BackboneStatus | None = None) -> Refinement:
    if vision_lost(visual_status, memory, params):
        return hold_by_touch(model, taxels, cloud, memory, params, feasibility_params)
    if not report.valid or report.feasible:
        return Refinement()
    # The last output pose carried with the hand: where vision has failed, it bounds the repair.
    X_carried = carried_pose(memory, taxels, params.carry_by) if memory.has_pose else None
    if X_carried is None and memory.has_pose:
        X_carried = memory.X_WO
    result = refine_pose(model, X_WO_visual, taxels.p_WS, taxels.n_WS, cloud.p_WR, params,
                         extra_starts=motion_starts(memory, taxels, X_WO_visual))
    # The refined pose replaces the visual one only when it explains the sure touch better without
    # leaving the visual estimate's uncertainty (otherwise PoseSelector keeps the visual pose).
    p_WS, n_WS = sure_touch(taxels)
    acceptance(model, X_WO_visual, result, p_WS, n_WS, cloud.p_WR, params, X_prior=X_carried)
    prev_idx = memory.contact_indices if memory.has_pose else None
    prev_pts = memory.contact_points_O if memory.has_pose else None
    after = check_feasibility(model, result.X_WO, taxels.p_WS, taxels.indices, cloud.p_WR, prev_idx, prev_pts,
                              feasibility_params)
    return Refinement(result, after)


class TactileRefiner(LeafSystem):
    """Inputs ``X_WO_visual``, ``active_taxels``, ``robot_points_W``, ``feasibility`` (of the visual pose),
    ``memory`` and, optionally, ``visual_status`` (the backbone's BackboneStatus; unconnected: taken to
    be tracking); output ``refinement`` (:class:`Refinement`): the optimized pose when the visual pose
    was infeasible or the backbone has lost the object (then from the last pose, by touch alone),
    nothing otherwise."""

    def __init__(self, model: ObjectModel, params: RefinerParams = RefinerParams(),
                 feasibility_params: FeasibilityParams = FeasibilityParams()):
        super().__init__()
        params.validate()
        self._model = model
        # Build Drake's exact query now (tens of milliseconds), not on the first infeasible frame.
        model.exact_signed_distance(np.zeros((1, 3)))
        self._params = params
        self._feasibility_params = feasibility_params
        self.DeclareAbstractInputPort("X_WO_visual", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("active_taxels", AbstractValue.Make(ActiveTaxels()))
        self.DeclareAbstractInputPort("robot_points_W", AbstractValue.Make(RobotCloud()))
        self.DeclareAbstractInputPort("feasibility", AbstractValue.Make(FeasibilityReport()))
        self.DeclareAbstractInputPort("memory", AbstractValue.Make(FrameMemory()))
        self.DeclareAbstractInputPort("visual_status", AbstractValue.Make(BackboneStatus()))
        self.DeclareAbstractOutputPort("refinement", lambda: AbstractValue.Make(Refinement()), self._calc)

    def _calc(self, context, output):
        inputs = [self.get_input_port(i).Eval(context) for i in range(5)]
        status = self.get_input_port(5)
        status = status.Eval(context) if status.HasValue(context) else None
        try:
            output.set_value(refine_frame(self._model, *inputs, self._params, self._feasibility_params, status))
        except Exception as e:  # one bad frame must not stop a running Diagram; the selector reports it
            output.set_value(Refinement(error=f"refinement failed: {type(e).__name__}: {e}"))
