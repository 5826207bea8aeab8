"""TactileRefiner: repairs an infeasible visual pose by test-time optimization (refinement.py)."""

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.feasibility import FeasibilityParams, FeasibilityReport, check_feasibility
from vitadrake.estimation.refinement import RefinementResult, RefinerParams, motion_initialization, refine_pose
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, RobotCloud
from vitadrake.geometry.object_model import ObjectModel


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


def refine_frame(model: ObjectModel, X_WO_visual, taxels: ActiveTaxels, cloud: RobotCloud,
                 report: FeasibilityReport, memory: FrameMemory, params: RefinerParams,
                 feasibility_params: FeasibilityParams) -> Refinement:
    if not report.valid or report.feasible:
        return Refinement()
    result = refine_pose(model, X_WO_visual, taxels.p_WS, taxels.n_WS, cloud.p_WR, params,
                         extra_starts=motion_starts(memory, taxels, X_WO_visual))
    prev_idx = memory.contact_indices if memory.has_pose else None
    prev_pts = memory.contact_points_O if memory.has_pose else None
    after = check_feasibility(model, result.X_WO, taxels.p_WS, taxels.indices, cloud.p_WR, prev_idx, prev_pts,
                              feasibility_params)
    return Refinement(result, after)


class TactileRefiner(LeafSystem):
    """Inputs ``X_WO_visual``, ``active_taxels``, ``robot_points_W``, ``feasibility`` (of the visual pose)
    and ``memory``; output ``refinement`` (:class:`Refinement`): the optimized pose when the visual pose
    was infeasible, nothing otherwise."""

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
        self.DeclareAbstractOutputPort("refinement", lambda: AbstractValue.Make(Refinement()), self._calc)

    def _calc(self, context, output):
        inputs = [self.get_input_port(i).Eval(context) for i in range(5)]
        try:
            output.set_value(refine_frame(self._model, *inputs, self._params, self._feasibility_params))
        except Exception as e:  # one bad frame must not stop a running Diagram; the selector reports it
            output.set_value(Refinement(error=f"refinement failed: {type(e).__name__}: {e}"))
