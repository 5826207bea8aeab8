"""PoseSelector: picks the estimator's output pose for a frame and gathers the frame's result."""

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.backbones.contract import BackboneStatus
from vitadrake.estimation.feasibility import FeasibilityReport
from vitadrake.estimation.refinement import RefinerParams, touch_determination
from vitadrake.estimation.tactile_refiner import Refinement, vision_lost
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, FrameResult
from vitadrake.estimation.visual_latency import VisualPoseNow
from vitadrake.geometry.pose import is_valid_pose


def select_pose(X_WO_visual, report: FeasibilityReport, refinement: Refinement, taxels: ActiveTaxels,
                memory: FrameMemory, visual_status: BackboneStatus | None = None, model=None,
                params: RefinerParams = RefinerParams(), visual_now: VisualPoseNow | None = None) -> FrameResult:
    """The visual pose when it is feasible, the refined pose when it was repaired, the pose held by
    touch when the backbone has lost the object, and the last good pose (with the problem reported)
    when the frame's inputs could not be used. ``pose_source`` says which (see ``POSE_SOURCES``);
    with ``model`` (the ObjectModel) the result also says how well touch determines the pose.
    ``visual_now``: the visual pose carried to this frame (visual_latency.py), the one checked and
    output as ``vision``; ``X_WO_visual`` (the backbone's) is kept in the result as it came."""
    result = _select(X_WO_visual, report, refinement, taxels, memory, vision_lost(visual_status, memory, params),
                     params, visual_now)
    if model is not None and result.pose_valid and taxels.valid and len(taxels):
        result.constrained_directions, result.touch_singular_values = touch_determination(
            model, result.X_WO_refined, taxels.p_WS)
    return result


def _select(X_WO_visual, report, refinement, taxels, memory, lost: bool, params: RefinerParams,
            visual_now: VisualPoseNow | None) -> FrameResult:
    timings = {"tactile": taxels.time_ms, "feasibility": report.time_ms}
    # Copies: an evaluated RigidTransform port value is its cache entry, rewritten on the next frame,
    # and this result is latched in state.
    X_WO_backbone = RigidTransform(X_WO_visual) if isinstance(X_WO_visual, RigidTransform) else RigidTransform()
    carried = visual_now is not None and visual_now.carried
    X_WO_visual = RigidTransform(visual_now.X_WO) if carried else X_WO_backbone
    result = FrameResult(X_WO_visual=X_WO_backbone, X_WO_visual_now=X_WO_visual, visual_carried=carried,
                         feasibility=report, active_taxels=taxels, timings_ms=timings, frame=memory.frame)
    if lost:
        # The backbone's pose is a frozen guess: never output it, whatever the check says.
        if refinement.result is not None and is_valid_pose(refinement.result.X_WO):
            _take_refinement(result, refinement, timings)
            result.pose_source = "held_by_touch"
            return result
        if refinement.error:
            result.problems.append(refinement.error)
        result.X_WO_refined, result.pose_valid, result.pose_source = RigidTransform(memory.X_WO), True, "last_good_pose"
        result.problems.append("the backbone has lost the object and no taxel holds it: holding the last good pose")
        return result
    if report.valid and report.feasible:
        result.X_WO_refined, result.pose_valid, result.pose_source = X_WO_visual, True, "vision"
        return result
    if report.valid and refinement.result is not None and not refinement.result.accepted:
        # The refinement did not explain the touch better (refinement.acceptance): keep the visual
        # pose, and do not reseed the backbone with it.
        result.X_WO_refined, result.pose_valid, result.pose_source = X_WO_visual, True, "vision"
        result.refinement = refinement.result
        timings["refinement"] = refinement.result.time_ms
        result.problems.extend(refinement.result.notes[-1:])
        return result
    if report.valid and refinement.result is not None and is_valid_pose(refinement.result.X_WO):
        _take_refinement(result, refinement, timings)
        result.pose_source = "repaired_by_touch"
        # A repair is output but, by default, does not reseed the tracker (RefinerParams.reseed_repairs),
        # unless the touch showed that vision failed (refinement.acceptance): a tracker that drifted off
        # without saying so would otherwise never come back.
        vision_failed = refinement.result.visual_touch_gap_m > params.vision_failed_touch_gap_m
        result.reseed = vision_failed or (params.reseed_repairs
                                          and not (refinement.result.visual_sigmas < params.reseed_min_sigma))
        return result
    # Unusable frame: hold the last good pose and say why.
    result.problems = list(report.problems) + ([refinement.error] if refinement.error else [])
    if report.valid and not refinement.error:
        result.problems.append("refinement produced no valid pose")
    if memory.has_pose:
        result.X_WO_refined, result.pose_valid, result.pose_source = RigidTransform(memory.X_WO), True, "last_good_pose"
        result.problems.append("holding the last good pose")
    else:
        result.X_WO_refined, result.pose_valid, result.pose_source = RigidTransform(), False, "none"
        result.problems.append("no valid pose yet: X_WO_refined is a placeholder (pose_valid is False)")
    return result


def _take_refinement(result: FrameResult, refinement: Refinement, timings: dict) -> None:
    result.X_WO_refined, result.pose_valid, result.refined = RigidTransform(refinement.result.X_WO), True, True
    result.refinement, result.feasibility_refined = refinement.result, refinement.feasibility
    timings["refinement"] = refinement.result.time_ms


class PoseSelector(LeafSystem):
    """Inputs ``X_WO_visual``, ``feasibility``, ``refinement``, ``active_taxels``, ``memory`` and,
    optionally, ``visual_status`` (the backbone's BackboneStatus; unconnected: the backbone is taken
    to be tracking) and ``visual_pose_now`` (VisualLatency's; unconnected: the visual pose as it is); output ``frame_result`` (:class:`FrameResult`). With ``model`` (the
    ObjectModel) each result says how well touch determines its pose; ``params`` (RefinerParams)
    says whether a lost backbone's pose is held by touch (``hold_when_lost``)."""

    def __init__(self, model=None, params: RefinerParams = RefinerParams()):
        super().__init__()
        self._model = model
        self._params = params
        self.DeclareAbstractInputPort("X_WO_visual", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("feasibility", AbstractValue.Make(FeasibilityReport()))
        self.DeclareAbstractInputPort("refinement", AbstractValue.Make(Refinement()))
        self.DeclareAbstractInputPort("active_taxels", AbstractValue.Make(ActiveTaxels()))
        self.DeclareAbstractInputPort("memory", AbstractValue.Make(FrameMemory()))
        self.DeclareAbstractInputPort("visual_status", AbstractValue.Make(BackboneStatus()))
        self.DeclareAbstractInputPort("visual_pose_now", AbstractValue.Make(VisualPoseNow()))
        self.DeclareAbstractOutputPort("frame_result", lambda: AbstractValue.Make(FrameResult()), self._calc)

    def _calc(self, context, output):
        inputs = [self.get_input_port(i).Eval(context) for i in range(5)]
        status, now = self.get_input_port(5), self.get_input_port(6)
        output.set_value(select_pose(*inputs, status.Eval(context) if status.HasValue(context) else None,
                                     model=self._model, params=self._params,
                                     visual_now=now.Eval(context) if now.HasValue(context) else None))
