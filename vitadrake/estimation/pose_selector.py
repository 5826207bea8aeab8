"""PoseSelector: picks the estimator's output pose for a frame and gathers the frame's result."""

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.feasibility import FeasibilityReport
from vitadrake.estimation.tactile_refiner import Refinement
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, FrameResult
from vitadrake.geometry.pose import is_valid_pose


def select_pose(X_WO_visual, report: FeasibilityReport, refinement: Refinement, taxels: ActiveTaxels,
                memory: FrameMemory) -> FrameResult:
    """The visual pose when it is feasible, the refined pose when it was repaired, and the last good
    pose (with the problem reported) when the frame's inputs could not be used."""
    timings = {"tactile": taxels.time_ms, "feasibility": report.time_ms}
    # Copies: an evaluated RigidTransform port value is its cache entry, rewritten on the next frame,
    # and this result is latched in state.
    X_WO_visual = RigidTransform(X_WO_visual) if isinstance(X_WO_visual, RigidTransform) else RigidTransform()
    result = FrameResult(X_WO_visual=X_WO_visual,
                         feasibility=report, active_taxels=taxels, timings_ms=timings, frame=memory.frame)
    if report.valid and report.feasible:
        result.X_WO_refined, result.pose_valid = X_WO_visual, True
        return result
    if report.valid and refinement.result is not None and is_valid_pose(refinement.result.X_WO):
        result.X_WO_refined, result.pose_valid, result.refined = RigidTransform(refinement.result.X_WO), True, True
        result.refinement, result.feasibility_refined = refinement.result, refinement.feasibility
        timings["refinement"] = refinement.result.time_ms
        return result
    # Unusable frame: hold the last good pose and say why.
    result.problems = list(report.problems) + ([refinement.error] if refinement.error else [])
    if report.valid and not refinement.error:
        result.problems.append("refinement produced no valid pose")
    if memory.has_pose:
        result.X_WO_refined, result.pose_valid = RigidTransform(memory.X_WO), True
        result.problems.append("holding the last good pose")
    else:
        result.X_WO_refined, result.pose_valid = RigidTransform(), False
        result.problems.append("no valid pose yet: X_WO_refined is a placeholder (pose_valid is False)")
    return result


class PoseSelector(LeafSystem):
    """Inputs ``X_WO_visual``, ``feasibility``, ``refinement``, ``active_taxels``, ``memory``; output
    ``frame_result`` (:class:`FrameResult`)."""

    def __init__(self):
        super().__init__()
        self.DeclareAbstractInputPort("X_WO_visual", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("feasibility", AbstractValue.Make(FeasibilityReport()))
        self.DeclareAbstractInputPort("refinement", AbstractValue.Make(Refinement()))
        self.DeclareAbstractInputPort("active_taxels", AbstractValue.Make(ActiveTaxels()))
        self.DeclareAbstractInputPort("memory", AbstractValue.Make(FrameMemory()))
        self.DeclareAbstractOutputPort("frame_result", lambda: AbstractValue.Make(FrameResult()), self._calc)

    def _calc(self, context, output):
        output.set_value(select_pose(*(self.get_input_port(i).Eval(context) for i in range(5))))
